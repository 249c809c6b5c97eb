"""The OpenCL kernels' padded slot layout of a topology, built on :func:`wvp.slots.padded_runs` (the Warp
layout's own builder): vertices and real triangles sorted by shell, each shell's run padded to a multiple of
the work-group size, so a work-group never spans two shells (see the ``kernels_cl`` headers)."""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np

from ..mesh import Topology
from ..slots import padded_runs

__all__ = ["ClLayout", "cl_layout", "to_slots"]


@dataclasses.dataclass(frozen=True, eq=False)
class ClLayout:
    """Shell-sorted, block-padded vertex and triangle order of a topology for the OpenCL kernels.

    Attributes:
        block: work-group size. vp, tp: padded vertex and triangle slot counts (multiples of ``block``).
        slot_of_vertex: int64 [vertex_count], -1 for a vertex no triangle uses; vertex_of_slot: int64 [vp].
        vertex_shell: int32 [vp] (-1 padding); tri: int32 [3 tp] vertex slots; tri_shell: int32 [tp].
        vt_offsets, vt_triangles: int32 CSR vertex slot -> incident triangle slots.
        shell_vtile, shell_ttile: int32 [shells + 1], each shell's range of work-groups.
        loop_offsets, loop_vertices (slots), loop_shell: the boundary loops.
    """

    block: int
    vp: int
    tp: int
    slot_of_vertex: np.ndarray
    vertex_of_slot: np.ndarray
    vertex_shell: np.ndarray
    tri: np.ndarray
    tri_shell: np.ndarray
    vt_offsets: np.ndarray
    vt_triangles: np.ndarray
    shell_vtile: np.ndarray
    shell_ttile: np.ndarray
    loop_offsets: np.ndarray
    loop_vertices: np.ndarray
    loop_shell: np.ndarray


def _tiles(group_of_slot: np.ndarray, group_count: int, block: int) -> np.ndarray:
    """int32 [groups + 1]: the first work-group of each group's padded run (and the end)."""
    return np.concatenate([[0], np.cumsum(np.bincount(group_of_slot, minlength=group_count))]).astype(np.int32) // block


def _build(topo: Topology, block: int) -> ClLayout:
    shells = int(topo.shell_count)
    used = np.flatnonzero(topo.shell_of_vertex >= 0)
    v_items, v_slot, v_group = padded_runs(topo.shell_of_vertex[used], shells, block)
    vp = len(v_items)
    slot_of_vertex = np.full(int(topo.vertex_count), -1, dtype=np.int64)
    slot_of_vertex[used] = v_slot
    vertex_of_slot = np.where(v_items >= 0, used[np.maximum(v_items, 0)], -1).astype(np.int64)
    vertex_shell = np.where(v_items >= 0, v_group, -1).astype(np.int32)
    t_items, t_slot, t_group = padded_runs(np.asarray(topo.shell_of_triangle, dtype=np.int64), shells, block)
    tp = len(t_items)
    tri = np.zeros((tp, 3), dtype=np.int32)
    tri[t_slot] = slot_of_vertex[np.asarray(topo.triangles, dtype=np.int64).reshape(-1, 3)]
    tri_shell = np.where(t_items >= 0, t_group, -1).astype(np.int32)
    corner_vertex = tri[t_slot].ravel()  # vertex slot of every corner of every real triangle
    order = np.argsort(corner_vertex, kind="stable")
    vt_offsets = np.concatenate([[0], np.cumsum(np.bincount(corner_vertex, minlength=vp))]).astype(np.int32)
    loops = [np.asarray(loop, dtype=np.int64) for loop in topo.boundary_loops]
    loop_offsets = np.concatenate([[0], np.cumsum([len(loop) for loop in loops])]).astype(np.int32)
    loop_vertices = (np.concatenate([slot_of_vertex[loop] for loop in loops]) if loops else np.zeros(0)).astype(np.int32)
    return ClLayout(
        block=block, vp=vp, tp=tp, slot_of_vertex=slot_of_vertex, vertex_of_slot=vertex_of_slot,
        vertex_shell=vertex_shell, tri=tri.ravel(), tri_shell=tri_shell, vt_offsets=vt_offsets,
        vt_triangles=np.repeat(t_slot, 3)[order].astype(np.int32), shell_vtile=_tiles(v_group, shells, block),
        shell_ttile=_tiles(t_group, shells, block), loop_offsets=loop_offsets, loop_vertices=loop_vertices,
        loop_shell=np.asarray(topo.loop_shell, dtype=np.int32).reshape(-1),
    )


_LAYOUTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def cl_layout(topo: Topology, block: int) -> ClLayout:
    """The :class:`ClLayout` of ``topo`` for work-groups of ``block`` (cached per topology)."""
    per_topo = _LAYOUTS.setdefault(topo, {})
    if block not in per_topo:
        per_topo[block] = _build(topo, block)
    return per_topo[block]


def to_slots(welded: np.ndarray, layout: ClLayout) -> np.ndarray:
    """[F, vertex_count, 3] welded vertices -> float32 [F, vp, 4] in slot order (padding slots zero)."""
    out = np.zeros((welded.shape[0], layout.vp, 4), dtype=np.float32)
    real = layout.vertex_of_slot >= 0
    out[:, real, :3] = welded[:, layout.vertex_of_slot[real]]
    return out
