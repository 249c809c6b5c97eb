"""Per-cluster volumes (§4.3, Eq. 4.3): closed cluster loops, volume change and its smoothing."""

from __future__ import annotations

import numpy as np

from ..mesh import Topology
from .vrg import _whole

VOLUME_MODES = ("wvp", "paper")


def cluster_loops(topo: Topology, labels, count: int) -> list:
    """The boundary loops of every cluster: a list [k] of lists of int32 arrays (welded vertex ids), each
    loop running along its boundary edges as in the cluster's triangles, so the cap fan
    ``(centroid, loop[i+1], loop[i])`` faces outward (:class:`wvp.mesh.Topology`'s convention). A shell's
    own open boundary is part of the loops of the clusters along it."""
    labels = np.asarray(labels)
    out = []
    for c in range(count):
        tri = topo.triangles[labels == c]
        sub = Topology.from_faces(np.full(len(tri), 3), tri.ravel(), point_count=topo.vertex_count)
        out.append(list(sub.boundary_loops))
    return out


def _frames64(points, topo: Topology) -> np.ndarray:
    arr = np.asarray(points.numpy() if hasattr(points, "numpy") else points, dtype=np.float64)
    arr = arr[None] if arr.ndim == 2 else arr
    if arr.ndim != 3 or arr.shape[1:] != (topo.point_count, 3):
        raise ValueError(f"points must have shape [{topo.point_count}, 3] or [frames, {topo.point_count}, 3], "
                         f"got {arr.shape}")
    return arr[:, topo.weld_representative]


def cluster_volumes(points, topo: Topology, labels, count: int, *, mode: str = "wvp", loops=None) -> np.ndarray:
    """float64 [F, k]: the volume of every cluster in every frame (§4.3; module docstring for the modes).

    Args:
        points: [points, 3] or [F, points, 3], input point order.
        topo: the mesh topology; labels: int [T] clusters; count: ``k``.
        mode: ``"wvp"`` (closed by virtual caps) or ``"paper"`` (Eq. 2.1 prisms).
        loops: :func:`cluster_loops` of ``labels`` (``"wvp"``), computed when not given.
    """
    if mode not in VOLUME_MODES:
        raise ValueError(f"mode must be one of {VOLUME_MODES}, got {mode!r}")
    x = _frames64(points, topo)
    lab = np.asarray(labels, dtype=np.int64)
    if lab.shape != (topo.triangle_count,) or (len(lab) and (lab.min() < 0 or lab.max() >= count)):
        raise ValueError(f"labels must be [{topo.triangle_count}] cluster ids in [0, {count})")
    tri = topo.triangles
    out = np.zeros((x.shape[0], count))
    if mode == "wvp":
        if loops is None:
            loops = cluster_loops(topo, lab, count)
        members = [(c, loop) for c, per in enumerate(loops) for loop in per]
        length = np.array([len(loop) for _, loop in members], dtype=np.int64)
        if members:
            member = np.concatenate([loop for _, loop in members]).astype(np.int64)
            nxt = np.concatenate([np.roll(loop, -1) for _, loop in members]).astype(np.int64)
            loop_of = np.repeat(np.arange(len(members)), length)
            cap_cluster = np.array([c for c, _ in members], dtype=np.int64)[loop_of]
            starts = np.concatenate([[0], np.cumsum(length)[:-1]])
        size = np.maximum(np.bincount(lab, minlength=count), 1)
    for f, xf in enumerate(x):  # one frame at a time: memory stays O(T)
        a, b, c = xf[tri[:, 0]], xf[tri[:, 1]], xf[tri[:, 2]]
        if mode == "paper":
            prism = (a[:, 2] + b[:, 2] + c[:, 2]) * (
                (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / 6.0
            out[f] = np.bincount(lab, weights=prism, minlength=count)
            continue
        centroid = (a + b + c) / 3.0
        origin = np.stack([np.bincount(lab, weights=centroid[:, i], minlength=count) for i in range(3)],
                          axis=1) / size[:, None]
        o = origin[lab]
        cone = np.einsum("ti,ti->t", a - o, np.cross(b - o, c - o)) / 6.0
        out[f] = np.bincount(lab, weights=cone, minlength=count)
        if members:
            centre = np.add.reduceat(xf[member], starts, axis=0) / length[:, None]
            oc = origin[cap_cluster]
            fan = np.einsum("ti,ti->t", centre[loop_of] - oc, np.cross(xf[nxt] - oc, xf[member] - oc)) / 6.0
            out[f] += np.bincount(cap_cluster, weights=fan, minlength=count)  # (centroid, loop[i+1], loop[i])
    return out


def cluster_volume_change(reference_points, points, topo: Topology, labels, count: int, *,
                          mode: str = "wvp", loops=None) -> np.ndarray:
    """float64 [F, k]: ``ΔV_c = Vol_c(reference) − Vol_c(frame)`` for every frame of ``points``."""
    if mode == "wvp" and loops is None:
        loops = cluster_loops(topo, labels, count)
    ref = cluster_volumes(reference_points, topo, labels, count, mode=mode, loops=loops)
    if ref.shape[0] != 1:
        raise ValueError(f"reference_points must be one pose, got {ref.shape[0]} frames")
    return ref - cluster_volumes(points, topo, labels, count, mode=mode, loops=loops)


def smooth_volume_changes(delta, neighbour_offsets, neighbour_indices, cluster_shell, smooth: int) -> np.ndarray:
    """Eq. 4.3, ``smooth`` Jacobi rounds, then each shell's total restored (module docstring).

    Args:
        delta: float [k] or [F, k], ``ΔV_c``.
        neighbour_offsets, neighbour_indices: the cluster graph (CSR).
        cluster_shell: int [k], shell of each cluster (the totals kept).
        smooth: ``S`` ≥ 0 (0 returns ``delta`` unchanged, as float64).

    Returns:
        float64, the shape of ``delta``.
    """
    smooth = _whole(smooth, "smooth", 0)
    dv = np.asarray(delta, dtype=np.float64)
    single = dv.ndim == 1
    dv = dv[None] if single else dv
    k = dv.shape[1]
    offsets = np.asarray(neighbour_offsets, dtype=np.int64)
    if offsets.shape != (k + 1,):
        raise ValueError(f"neighbour_offsets must have {k + 1} entries for {k} clusters, got {offsets.shape}")
    shell = np.asarray(cluster_shell, dtype=np.int64)
    degree = np.diff(offsets)
    rows = np.repeat(np.arange(k), degree)
    cols = np.asarray(neighbour_indices, dtype=np.int64)
    out = dv.copy()
    for _ in range(int(smooth)):
        total = out.copy()
        np.add.at(total.T, rows, out[:, cols].T)
        out = total / (degree + 1)
    if smooth:
        shells = int(shell.max()) + 1
        residual = np.zeros((dv.shape[0], shells))
        size = np.zeros((dv.shape[0], shells))
        np.add.at(residual.T, shell, (dv - out).T)
        np.add.at(size.T, shell, np.abs(out).T)
        members = np.bincount(shell, minlength=shells)
        share = np.where(size[:, shell] > 0, np.abs(out) / np.where(size > 0, size, 1.0)[:, shell],
                         1.0 / members[shell])
        out = out + residual[:, shell] * share
    return out[0] if single else out
