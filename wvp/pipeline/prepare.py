"""Mesh preparation: topology, welding, normals and the float32 floor, built once per mesh."""

from __future__ import annotations

import numpy as np

from ..core.corrector import check_encloses_volume as _check_shell_volumes
from ..geometry import signed_volume
from ..mesh import Topology, doubled_areas
from ..tolerances import tol


# ---- topology and normals -------------------------------------------------------------------------
def build_topology(
    face_vertex_counts,
    face_vertex_indices,
    *,
    orientation="rightHanded",
    rest_points=None,
    weld: bool = True,
    point_count: int | None = None,
):
    """wvp.Topology of a USD mesh; with ``weld`` coincident rest points (glTF seams) become one vertex."""
    return Topology.from_faces(
        face_vertex_counts,
        face_vertex_indices,
        orientation=orientation,
        weld_points=rest_points if weld else None,
        point_count=point_count,
    )


def check_encloses_volume(rest_points, topo) -> None:
    """Raise ValueError when a shell of the rest pose encloses (almost) no volume (tol.flat_volume)."""
    rest = np.asarray(rest_points, dtype=np.float64)
    _check_shell_volumes(signed_volume(rest, topo), rest)


def compute_normals(
    points,
    face_vertex_counts,
    face_vertex_indices,
    *,
    interpolation="vertex",
    orientation="rightHanded",
    weld_map=None,
    rest_points=None,
    rest_normals=None,
    topology=None,
) -> np.ndarray:
    """Normals of polygon frames, in a USD normals interpolation.

    Args:
        points: float [F, V, 3] (or [V, 3]).
        interpolation: ``vertex``/``varying`` -> [F, V, 3], area-weighted smooth normals;
            ``faceVarying`` -> [F, len(indices), 3]: with ``rest_points`` [V, 3] and ``rest_normals``
            [len(indices), 3] (the authored corner normals of the rest pose) each corner's authored normal
            rotated by its face's rotation from the rest pose (:mod:`wvp.normals`), so authored hard edges
            stay hard; without them the smooth vertex normal at every corner; ``uniform`` ->
            [F, face_count, 3]; ``constant`` -> [F, 1, 3].
        weld_map: int [V] input point -> welded vertex; split copies of a vertex (UV seams) then share
            one smooth normal, so seams do not show.
        topology: the unwelded :class:`wvp.Topology` of these faces (``point_count`` = V), reused across
            calls on the same mesh; built here when None.
    Returns float32 unit normals (zero where undefined); ``leftHanded`` flips the winding.
    """
    if interpolation == "faceVarying" and rest_points is not None and rest_normals is not None:
        from ..normals import carry_corner_normals

        return carry_corner_normals(rest_points, points, face_vertex_counts, face_vertex_indices,
                                    rest_normals)
    pts = np.asarray(points, dtype=np.float64)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    counts = np.asarray(face_vertex_counts, dtype=np.int64)
    idx = np.asarray(face_vertex_indices, dtype=np.int64)
    point_count = pts.shape[1]
    # the same fan triangulation (and leftHanded reversal) as the correction; no welding: point ids
    topo = topology or Topology.from_faces(counts, idx, orientation=orientation, point_count=point_count)
    a, b, c = topo.triangles.T
    tri_face = topo.triangle_face
    key = np.arange(point_count) if weld_map is None else np.asarray(weld_map, dtype=np.int64)
    key_count = int(key.max()) + 1 if key.size else 0
    out_frames = []
    for frame in pts:
        n_tri = np.cross(frame[b] - frame[a], frame[c] - frame[a])
        face_n = np.zeros((len(counts), 3))
        for k in range(3):
            face_n[:, k] = np.bincount(tri_face, weights=n_tri[:, k], minlength=len(counts))
        if interpolation == "uniform":
            out = face_n
        elif interpolation == "constant":
            out = face_n.sum(axis=0, keepdims=True)
        else:
            vert_n = np.zeros((key_count, 3))
            corner_face = np.repeat(np.arange(len(counts)), counts)
            corner_key = key[idx]
            for k in range(3):
                vert_n[:, k] = np.bincount(corner_key, weights=face_n[corner_face, k], minlength=key_count)
            out = vert_n[key] if interpolation in ("vertex", "varying") else vert_n[corner_key]
        length = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.divide(out, length, out=np.zeros_like(out), where=length > 0)
        out_frames.append(out.astype(np.float32))
    result = np.stack(out_frames)
    return result[0] if single else result


def _corner_normals_for(src, normals_mode):
    """A :class:`wvp.normals.CornerNormals` for ``src`` when its authored normals are faceVarying with
    rest values and are recomputed, built once per mesh (the rest-pose half); else None."""
    if (normals_mode != "recompute" or src.normals is None or src.normals.interpolation != "faceVarying"
            or src.rest_normals is None or src.rest_points is None):
        return None
    from ..normals import CornerNormals

    return CornerNormals(src.rest_points, src.face_vertex_counts, src.face_vertex_indices, src.rest_normals)


def _normals_for(src, points, normals_mode, *, weld_map, topology=None, corner_normals=None):
    """The normals written for ``points`` of ``src`` (None: none are written); ``corner_normals`` from
    :func:`_corner_normals_for` carries authored faceVarying normals (else :func:`compute_normals`)."""
    if src.normals is None or normals_mode != "recompute":
        return None
    if corner_normals is not None:
        return corner_normals(points)
    return compute_normals(
        points,
        src.face_vertex_counts,
        src.face_vertex_indices,
        interpolation=src.normals.interpolation,
        orientation=src.orientation,
        weld_map=weld_map,
        rest_points=src.rest_points,
        rest_normals=src.rest_normals,
        topology=topology,
    )


def surface_faces(face_vertex_counts, face_vertex_indices, hole_indices=None):
    """``(counts, indices)`` of the faces that are surface: those listed in ``hole_indices`` (USD
    ``holeIndices``) removed, so a mesh with holes is treated as open there."""
    counts = np.asarray(face_vertex_counts)
    indices = np.asarray(face_vertex_indices)
    holes = np.asarray(hole_indices if hole_indices is not None else [], dtype=np.int64)
    holes = holes[(holes >= 0) & (holes < len(counts))]
    if not holes.size or np.any(counts < 0):
        return counts, indices
    keep = np.ones(len(counts), dtype=bool)
    keep[holes] = False
    return counts[keep], indices[np.repeat(keep, counts)]


def _mesh_topology(src, *, weld, strict, rest_points=None):
    """``(topology, winding)`` of ``src`` (a :class:`wvp.usd.MeshSource` or an :class:`AnimatedMesh`):
    hole faces left out, welded on ``rest_points`` (default ``src.rest_points``), every shell wound
    consistently (:func:`wvp.mesh.consistent_winding`; the winding says what was re-oriented). NumPy only
    (SciPy's k-d tree when there are seams to weld), no Warp. Raises ValueError for a mesh that cannot be
    corrected, naming the face and the time code of the faces (``strict``: also an open one, or one
    whose faces had to be re-oriented)."""
    from ..mesh import consistent_winding

    rest_points = src.rest_points if rest_points is None else rest_points
    at = f"faces at time code {float(src.time_codes[0])!r}"
    counts, indices = surface_faces(src.face_vertex_counts, src.face_vertex_indices, src.hole_indices)
    holes = len(src.face_vertex_counts) - len(counts)
    try:
        topo = build_topology(
            counts,
            indices,
            orientation=src.orientation,
            rest_points=rest_points,
            weld=weld,
            point_count=src.point_count,
        )
    except ValueError as exc:
        raise ValueError(f"{at}: {exc}" + (f" (numbering without the {holes} hole faces)" if holes else "")) from None
    winding = consistent_winding(topo)
    if winding.nonorientable_shells:
        raise ValueError(
            f"{at}: shell(s) {', '.join(map(str, winding.nonorientable_shells))} cannot be wound consistently "
            "(non-orientable surface); no volume to preserve"
        )
    if winding.reoriented_shells:
        if strict:
            raise ValueError(
                f"{at}: faces {', '.join(map(str, winding.flipped_faces[:8]))}"
                + (" ..." if len(winding.flipped_faces) > 8 else "")
                + f" of shell(s) {', '.join(map(str, winding.reoriented_shells))} are wound against their "
                "neighbours; --strict refuses to re-orient them"
            )
        topo = build_topology(
            counts,
            winding.face_vertex_indices,
            orientation=src.orientation,
            rest_points=rest_points,
            weld=weld,
            point_count=src.point_count,
        )
    if strict and not topo.is_closed:
        raise ValueError(
            f"open mesh ({len(topo.open_shells)} open shell(s)); --strict refuses to close "
            "open meshes virtually"
        )
    return topo, winding


def float32_floor(rest_points, topo, *, max_abs_coordinate: float) -> np.ndarray:
    """Per shell, the relative volume error float32 positions can resolve:
    ``tol.float32_floor × max|p| × area / |volume|`` (float64 [shells]; see :class:`wvp.tolerances.Tolerances`)."""
    area = 0.5 * doubled_areas(topo.triangles, np.asarray(rest_points, dtype=np.float64)[topo.weld_representative])
    shell_area = np.bincount(topo.shell_of_triangle, weights=area, minlength=topo.shell_count)
    volume = np.abs(np.asarray(signed_volume(np.asarray(rest_points, dtype=np.float64), topo)).reshape(-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(volume > 0, tol.float32_floor * max_abs_coordinate * shell_area / volume, np.inf)


def convergence(shell_error, shell_floor, tolerance) -> np.ndarray:
    """bool [shells]: the worst relative error of each shell (over the frames) is at most
    ``tol.convergence_slack × max(tolerance, float32 floor)``."""
    bound = tol.convergence_slack * np.maximum(float(tolerance), np.asarray(shell_floor))
    return np.asarray(shell_error) <= bound


def _check_finite(time_codes, points) -> None:
    """ValueError naming the authored time code and the point of the first NaN/Inf in ``points`` [n, V, 3]."""
    # NaN propagates through min and max, and an Inf is one of them: two passes without a temporary decide;
    # the per-point mask is built only to name the bad point
    if points.size == 0 or (np.isfinite(points.min()) and np.isfinite(points.max())):
        return
    finite = np.isfinite(points).all(axis=2)
    frame, point = (int(i[0]) for i in np.nonzero(~finite))
    raise ValueError(f"time code {float(time_codes[frame])!r}: point {point} is NaN or Inf")


def _max_abs(points) -> float:
    """max |coordinate| of ``points`` (0.0 when empty; NaN when any is NaN), as ``max(-min, max)``: no
    temporary the size of ``points``."""
    points = np.asarray(points)
    return float(np.maximum(-points.min(), points.max())) if points.size else 0.0


def _converged(res, skip: int, tolerance: float) -> np.ndarray:
    """bool [F]: every shell of each frame of ``res`` (from frame ``skip`` on) within ``tolerance`` of its
    target, relative: ``|V - V⁰| <= tolerance · |V⁰|``."""
    after = np.asarray(res.volume_after, dtype=np.float64)[skip:]
    target = np.asarray(res.target_volume, dtype=np.float64)
    return np.all(np.abs(after - target) <= tolerance * np.abs(target), axis=1)
