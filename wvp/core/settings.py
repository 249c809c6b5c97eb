"""The correction's options, once: a frozen, validated :class:`CorrectionSettings` and its command-line flags.

Every entry point that corrects (``wvp.correct_points``, ``VolumeCorrector``, the USD pipeline, the OpenCL
backend, ``wvp correct``) takes one ``CorrectionSettings``; the JSON report records it whole
(:meth:`CorrectionSettings.to_dict`). The method behind each field is in ``docs/method.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import numbers
from dataclasses import dataclass

METHODS = ("global", "deformation", "local")
MODES = ("wvp", "paper")
MEASURES = ("frobenius", "strain")
WEIGHTINGS = ("complement", "direct")
INFLUENCES = ("none", "cluster", "paper", "falloff")
SOLVERS = ("joint", "cluster")
#: The VRG seedings of the local method's clusters (:mod:`wvp.cluster`).
SEEDINGS = ("farthest", "random")

#: DG measure and weighting of each mode when not given: the thesis's ‖Q‖_F with complement weights in
#: both (the strain measure weighted directly localises the correction but is an option: docs/method.md §5).
DEFORMATION_DEFAULTS = {"wvp": ("frobenius", "complement"), "paper": ("frobenius", "complement")}
#: The same for ``method="local"``: in wvp mode the rotation-free strain weighted directly, so a cluster's
#: step goes where it deformed and a cluster part that only moved rigidly stays put (``wvp bench local``);
#: paper mode keeps the thesis's.
LOCAL_DEFAULTS = {"wvp": ("strain", "direct"), "paper": ("frobenius", "complement")}
#: Most passes per frame when none is given: 8, and 24 for ``method="local"``, whose frames that cannot restore
#: every cluster take the shell-level step in their last passes (a frame stops once it meets the tolerance,
#: so the budget costs only the frames that need it; with 16, one frame of Cylinder 2's 512 at 40 clusters
#: ended at 2.2e-6, restored at pass 20; docs/performance.md, "Local method accuracy").
ITERATIONS, LOCAL_ITERATIONS = 8, 24


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


@dataclass(frozen=True)
class CorrectionSettings:
    """What to correct and how; validated on construction (``ValueError`` naming the field).

    Attributes:
        method: ``"global"`` (along the volume gradient, method §4) or ``"deformation"`` (weighted by the
            deformation gradient, §5).
        mode: ``"wvp"`` (the exact step: each shell's cubic ``V(t)`` along the weighted gradient solved
            for the rest volume, under a safeguard that keeps every triangle's normal within 90° of the
            input's; stops at ``max(tolerance, float32 floor)`` or when the error stops falling) or
            ``"paper"`` (the thesis equations literally: prism volume, Eq. 2.3 / 3.4).
        reference: the deformation reference pose: ``"rest"``, ``"previous"`` (pose to pose) or a number,
            the reference frame: a frame index for :func:`wvp.correct_points`, a time code for the USD
            pipeline. The volume target is always the rest volume.
        iterations: maximum correction steps per frame (≥ 0); None: :data:`ITERATIONS`, or
            :data:`LOCAL_ITERATIONS` for ``method="local"``, resolved on construction.
        tolerance: a shell stops once ``|V - V⁰| / |V⁰| ≤ tolerance`` (≥ 0).
        deformation_measure: ``"frobenius"`` (‖Q‖_F, Eq. 3.2) or ``"strain"`` (‖QᵀQ − I‖_F); None: the
            default of ``mode`` (:data:`DEFORMATION_DEFAULTS`; :data:`LOCAL_DEFAULTS` for ``method="local"``),
            resolved on construction.
        deformation_weighting: ``"complement"`` (1 − DGV, the thesis) or ``"direct"`` (DGV); None likewise.
        clusters: ``k``, the deformation clusters of ``method="local"`` (thesis Ch. 4; ≥ 1, at least one
            per edge-connected shell, at most the triangles): VRG's seeds; wvp mode merges enclaves into their
            hosts (:attr:`enclaves`), so fewer clusters may remain.
        smooth: ``S``, Eq. 4.3 smoothing rounds of the clusters' ΔV (≥ 0; the thesis used 0 and 2).
        influence: the local method's step weights: ``"none"`` (each vertex's DGV, Eq. 4.2), ``"cluster"``
            (the cluster's mean, Eq. 4.4), ``"paper"`` or ``"falloff"`` (the §4.4 influence spheres, Eq. 4.5).
        seeding: the clusters' VRG seeds: ``"farthest"`` (deterministic) or ``"random"`` (the thesis).
        cluster_seed: the random generator's seed of ``seeding="random"`` (≥ 0).
        solver: ``"joint"`` (all clusters at once: the ``k×k`` system of how every cluster's step changes
            every cluster's volume, beyond the thesis) or ``"cluster"`` (each cluster's own step, the thesis); wvp
            mode only: ``mode="paper"`` always takes Eq. 4.2's own step per cluster, so its solver resolves to
            ``"cluster"`` on construction whichever is given (what a report records is what ran).
    """

    method: str = "global"
    mode: str = "wvp"
    reference: str | int | float = "rest"
    iterations: int | None = None
    tolerance: float = 1e-7
    deformation_measure: str | None = None
    deformation_weighting: str | None = None
    clusters: int = 14
    smooth: int = 0
    influence: str = "none"
    seeding: str = "farthest"
    cluster_seed: int = 0
    solver: str = "joint"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        ref = self.reference
        if not (ref in ("rest", "previous") or (isinstance(ref, numbers.Real) and not isinstance(ref, bool))):
            raise ValueError(f"reference must be 'rest', 'previous' or a frame, got {ref!r}")
        if self.iterations is None:
            object.__setattr__(self, "iterations", LOCAL_ITERATIONS if self.method == "local" else ITERATIONS)
        if not _is_int(self.iterations) or self.iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {self.iterations!r}")
        if not isinstance(self.tolerance, numbers.Real) or isinstance(self.tolerance, bool) or not self.tolerance >= 0:
            raise ValueError(f"tolerance must be a number >= 0, got {self.tolerance!r}")
        measure, weighting = (LOCAL_DEFAULTS if self.method == "local" else DEFORMATION_DEFAULTS)[self.mode]
        object.__setattr__(self, "deformation_measure", self.deformation_measure or measure)
        object.__setattr__(self, "deformation_weighting", self.deformation_weighting or weighting)
        if self.deformation_measure not in MEASURES:
            raise ValueError(f"deformation_measure must be one of {MEASURES}, got {self.deformation_measure!r}")
        if self.deformation_weighting not in WEIGHTINGS:
            raise ValueError(
                f"deformation_weighting must be one of {WEIGHTINGS}, got {self.deformation_weighting!r}")
        for name, low in (("clusters", 1), ("smooth", 0), ("cluster_seed", 0)):
            value = getattr(self, name)
            if not _is_int(value) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name, choices in (("influence", INFLUENCES), ("seeding", SEEDINGS), ("solver", SOLVERS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        if self.mode == "paper":
            object.__setattr__(self, "solver", "cluster")  # Eq. 4.2's step per cluster: paper mode has no other
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "tolerance", float(self.tolerance))

    @classmethod
    def build(cls, settings: CorrectionSettings | None = None, **options) -> CorrectionSettings:
        """``settings`` (default: the defaults) with the given fields replaced; a None option keeps the
        field. ``TypeError`` for a name that is no field."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise TypeError(f"unknown correction option(s): {', '.join(unknown)}")
        given = {k: v for k, v in options.items() if v is not None}
        if settings is None:
            return cls(**given)
        if not isinstance(settings, cls):
            raise TypeError(f"settings must be a CorrectionSettings, got {type(settings).__name__}")
        return dataclasses.replace(settings, **given) if given else settings

    @property
    def deformation_weights(self) -> bool:
        """True when the step weights come from the deformation gradient (``deformation``, ``local``)."""
        return self.method in ("deformation", "local")

    @property
    def enclaves(self) -> str:
        """What the local method's clustering does with enclaves (:func:`wvp.cluster.merge_enclaves`):
        ``"merge"`` in wvp mode, whose cluster volumes are capped; ``"keep"`` VRG's clusters in paper mode."""
        return "keep" if self.mode == "paper" else "merge"

    @property
    def fixed_reference(self) -> bool:
        """True when ``reference`` names a frame (not the rest pose nor the previous frame)."""
        return self.reference not in ("rest", "previous")

    def to_dict(self) -> dict:
        """Every field, JSON-ready (what the report records)."""
        return dataclasses.asdict(self)


def _reference(text: str):
    if text in ("rest", "previous"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rest, previous or a frame (time code), got {text!r}") from None


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1 (ArgumentTypeError, with the text, otherwise)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _whole(text: str) -> int:
    """argparse type: an integer ≥ 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    """argparse type: a finite number > 0 (ArgumentTypeError, with the text, otherwise)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def add_correction_args(parser: argparse.ArgumentParser, *, reference: bool = True) -> None:
    """Add the flags of every :class:`CorrectionSettings` field to ``parser`` (``--method``, ``--mode``,
    ``--reference`` unless ``reference=False``, ``--iterations``, ``--tolerance``, ``--deformation-measure``,
    ``--deformation-weighting``, and the local method's ``--clusters``, ``--smooth``, ``--influence``,
    ``--seeding``, ``--cluster-seed``, ``--solver``), defaults shown; read them back with :func:`settings_from_args`."""
    d = CorrectionSettings()
    parser.add_argument("--method", choices=METHODS, default=d.method,
                        help="global (along the volume gradient), deformation-weighted, or local (per deformation "
                        "cluster, thesis ch. 4; default %(default)s)")
    parser.add_argument("--mode", choices=MODES, default=d.mode,
                        help="wvp (improved) or paper (the thesis equations literally; default %(default)s)")
    if reference:
        parser.add_argument("--reference", type=_reference, default=d.reference, metavar="rest|previous|FRAME",
                            help="deformation reference: rest pose, previous frame, or a frame (time code); "
                            "default %(default)s")
    parser.add_argument("--iterations", type=positive_int, default=None,
                        help=f"maximum correction steps per frame (default {ITERATIONS}; {LOCAL_ITERATIONS} for "
                        "--method local)")
    parser.add_argument("--tolerance", type=_positive, default=d.tolerance,
                        help="relative volume error to stop at (default %(default)s)")
    parser.add_argument("--deformation-measure", choices=MEASURES, default=None,
                        help="deformation method: ||Q||_F (thesis) or the rotation-free strain ||Q^T Q - I||_F "
                        "(default: the mode's, frobenius; local wvp: strain)")
    parser.add_argument("--deformation-weighting", choices=WEIGHTINGS, default=None,
                        help="deformation method: 1 - DGV (thesis) or DGV (with strain: correct where it "
                        "deformed; default: the mode's, complement; local wvp: direct)")
    parser.add_argument("--clusters", type=positive_int, default=d.clusters,
                        help="local method: deformation clusters k, VRG's seeds (wvp mode merges a cluster enclosed by "
                        "one other into it, so fewer may remain; default %(default)s)")
    parser.add_argument("--smooth", type=_whole, default=d.smooth,
                        help="local method: Eq. 4.3 smoothing rounds of the clusters' volume change (default %(default)s)")
    parser.add_argument("--influence", choices=INFLUENCES, default=d.influence,
                        help="local method: step weights: none (DGV), cluster (Eq. 4.4), paper or falloff "
                        "(influence spheres, Eq. 4.5; default %(default)s)")
    parser.add_argument("--seeding", choices=SEEDINGS, default=d.seeding,
                        help="local method: cluster seeds, farthest-point or random (default %(default)s)")
    parser.add_argument("--cluster-seed", type=_whole, default=d.cluster_seed,
                        help="local method: seed of --seeding random (default %(default)s)")
    parser.add_argument("--solver", choices=SOLVERS, default=d.solver,
                        help="local method, wvp mode: the joint k x k solve, or each cluster's own step (thesis; "
                        "paper mode always steps per cluster; default %(default)s)")


def settings_from_args(args: argparse.Namespace) -> CorrectionSettings:
    """The :class:`CorrectionSettings` of flags added by :func:`add_correction_args`."""
    return CorrectionSettings(
        method=args.method, mode=args.mode, reference=getattr(args, "reference", "rest"),
        iterations=args.iterations, tolerance=args.tolerance, deformation_measure=args.deformation_measure,
        deformation_weighting=args.deformation_weighting, clusters=args.clusters, smooth=args.smooth,
        influence=args.influence, seeding=args.seeding, cluster_seed=args.cluster_seed, solver=args.solver)
