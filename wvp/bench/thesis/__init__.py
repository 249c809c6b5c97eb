"""``wvp bench thesis``: the thesis's Chapter 5 redone with wvp's own numbers, as a report with figures.

    wvp bench thesis [--quick | --smoke] --out DIR [--devices cpu,cuda:0] [--opencl-devices all] [--no-preview]

writes ``DIR/report.md``, ``DIR/report.json`` (schema ``wvp.bench.thesis/1``) and one PNG per figure.
Every figure is drawn from the data in ``report.json`` (the JSON is written first and the figures are
drawn from it), so the pictures, the Markdown tables and the JSON say the same thing.

The sections are measured in :mod:`.measures`, drawn in :mod:`.figures`, and run and written in
:mod:`.report`. The scenes are :data:`wvp.scenes.SCENES` (the thesis's models of Tables 5.1–5.2 with their motions). The
sections, in :data:`FIGURES` order:

- ``fig5_1`` / ``fig5_2``: worst relative volume error and frames/s per scene for the input and every
  method of the package (global and deformation; paper and wvp mode; rest and previous (P2P) DG
  references; the strain/direct option), at the package defaults (``iterations=8``, ``tolerance=1e-7``);
- ``fig5_3``: time of a volume computation against a whole correction, per model;
- ``fig5_4`` / ``fig5_5``: time (building the clusters; correcting a frame) and frames/s of the local method
  against the number of clusters (15, 20, 25, 40, 70, 120), paper and wvp mode, global DG P2P as the line;
- ``fig5_6`` / ``fig5_7``: every local variant of ``wvp bench local`` (S 0 and 2, every influence mode, the
  thesis's per-cluster and the joint solve; 14 clusters on Multi and Cylinder 1, 35 on the sphere and
  Cylinder 2) against global DG P2P, in paper and wvp mode: worst shell error, motion away from the joint,
  seam (``wvp bench local``'s measures), and frames/s;
- ``fig5_8`` / ``fig5_10``: ``wvp bench opencl`` (the thesis design, the improved OpenCL path and Warp,
  paper mode, 3 fixed steps) over LD–UHD, and the share of each stage of a frame;
- ``fig5_9``: frames/s and the error reached against the number of iterations;
- ``where``: motion away from the deforming region per method (volume put back where nothing deformed);
- ``truth``: RMS and largest distance to the volume-exact analytic bend (``wvp.scenes.analytic_bend``);
- ``accuracy``: frames/s to a relative volume error ≤ 1e-6 per backend and mesh size (``wvp bench
  opencl --mode wvp --tolerance 1e-6 --iterations 16``; the thesis design in its own paper mode);
- ``previews``: a rendered strip per Table 5.1 scene, input | corrected | displacement (``wvp preview``).

Adding a section is one entry in :data:`FIGURES`: a function ``(ctx) -> dict`` that measures, and one
``(fig, data)`` that draws.

Frames/s here never include rendering (the thesis's do); upload, setup, iterations and download do.
A benchmark: it measures and reports, it never asserts.
"""


from .measures import ACCURACY, METHODS, MODES, PROFILES, SCHEMA, TABLE_5_1, Profile
from .report import FIGURES, fmt, main, run_thesis

__all__ = ["ACCURACY", "FIGURES", "METHODS", "MODES", "PROFILES", "SCHEMA", "TABLE_5_1", "Profile", "fmt", "main", "run_thesis"]
