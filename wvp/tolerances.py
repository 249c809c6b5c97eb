"""The one place where wvp's numerical tolerances and defaults live (tests use these, not magic numbers)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    """Numerical tolerances and limits, all dimensionless unless stated.

    Attributes:
        weld: points closer than ``weld * bounding-box diagonal`` on the reference pose are one vertex.
        volume: relative volume error the wvp defaults aim for (docs/method.md §4: every frame ≤ 1e-6).
        flip_margin: the exact step (wvp mode) goes at most this fraction of the way to the step at which
            some triangle's normal would turn 90° against the input (docs/method.md §4), so no step can
            fold the surface; a uniform push is never held back.
        flip_horizon: a triangle that provably cannot turn 90° within this many linear steps (a lower bound
            of its quadratic, no root solved) reports the horizon as its no-flip bound, so one pass's exact
            step goes at most ``flip_margin × flip_horizon`` linear steps on its account.
        degenerate_area: a reference triangle whose doubled area is below ``degenerate_area * L²``
            (L = bounding-box diagonal) has no deformation gradient; the identity is used instead.
        float32_points: relative precision to expect from float32 positions (tests compare against it).
        float32_volume: relative accuracy of a volume summed from float32 cross products (the vertex-major
            CUDA kernels; ≈ 5e-9 measured on the regular cylinders, whose repeated rings are the worst case).
        deformation_range: a per-frame DG field (dimensionless) whose max − min is at most this is constant:
            its min–max normalisation is 0 everywhere instead of amplified float32 noise.
        flat_volume: a shell whose rest volume is at most ``flat_volume × (bounding-box diagonal)³`` encloses
            nothing to preserve (a ground plane, a card): the USD pipeline skips such a mesh.
        time_code: authored time samples within ``time_code`` (in time codes) of a requested frame or of the
            stage's start/end belong to it: exporters write drifting codes such as ``5.0000004``.
        convergence_slack: a corrected mesh has converged when its worst relative volume error is at most
            ``convergence_slack × max(tolerance, float32 floor)`` (the stop test runs on float32 sums).
        normal_resolution: an input triangle's normal ``n = (b − a) × (c − a)`` is float32 rounding when
            ``|n|² ≤ (normal_resolution · m)² · 2 (|b − a|² + |c − a|²)``, ``m`` its largest coordinate (a few
            ulps of the coordinates, carried through the cross product): a triangle the deformer collapsed,
            whose normal points wherever the rounding does. The no-flip safeguard then sets it no bound, as it
            sets none for a triangle already folded (docs/method.md §4).
        float32_floor: the relative volume error float32 positions can resolve on a shell, estimated as
            ``float32_floor × max|p| × area / volume`` (half an ulp of the largest coordinate moving every
            point across the surface): 1e6 from the origin it exceeds any tolerance.
    """

    weld: float = 1e-6
    volume: float = 1e-6
    flip_margin: float = 0.5
    flip_horizon: float = 16.0
    degenerate_area: float = 1e-12
    float32_points: float = 2e-6
    float32_volume: float = 1e-8
    deformation_range: float = 1e-4
    flat_volume: float = 1e-6
    time_code: float = 1e-4
    convergence_slack: float = 10.0
    float32_floor: float = 6e-8
    normal_resolution: float = 4.8e-7


tol = Tolerances()

#: Threads per block in every tiled reduction; padded layouts round each shell up to a multiple of it.
BLOCK_DIM = 256
