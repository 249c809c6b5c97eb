"""Device slot layout: a :class:`wvp.mesh.Topology` mapped onto the padded, shell-sorted blocks the kernels
reduce over."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tolerances import BLOCK_DIM

__all__ = ["RING_START", "BlockLayout", "block_layout", "padded_runs"]
from .mesh import Topology


@dataclass(frozen=True, eq=False)
class BlockLayout:
    """Shell-sorted, block-padded slot layout of a topology for the tiled Warp kernels.

    Each shell's vertices occupy a run of slots whose length is a multiple of ``block_dim``; the same for
    its triangles (real ones, then the virtual cap triangles of its boundary loops). So every block of a
    launch ``[frames, slot_count]`` lies in one frame and one shell, and a block reduction adds into one
    ``[frame, shell]`` cell. Padding slots hold vertex -1 and contribute zero.

    Attributes:
        slot_count, triangle_slot_count: padded sizes (multiples of ``block_dim``).
        vertex_of_slot: int32 [slot_count], welded vertex or -1.
        slot_of_vertex: int32 [vertex_count], slot or -1 (a vertex no triangle uses).
        slot_shell: int32 [slot_count], shell of the slot (padding: the shell of its run).
        block_shell: int32 [slot_count / block_dim]; triangle_block_shell likewise for triangles.
        incidence_offsets: int32 [slot_count + 1]; incidence_pairs int32 [nnz, 2]: for the slot's vertex
            ``a`` in triangle ``(a, b, c)`` the slots of ``(b, c)``, so ``(b - a) x (c - a)`` is the face
            normal; incidence_triangle int32 [nnz], the triangle slot.
        triangle_slots: int32 [triangle_slot_count, 3]: vertex slots; a virtual cap triangle has
            ``-(loop + 2)`` in column 0 (its loop's centroid); padding rows are all -1.
        triangle_of_slot: int32 [triangle_slot_count], index into ``Topology.triangles`` or -1.
        ring_offsets: int32 [slot_count + 1]; ring int32 [entries]: the slot's one-ring as ordered fans,
            each neighbour read once. A slot that is one closed fan lists its neighbours ``q_0 .. q_{m-1}``
            (no flag; triangles ``(a, q_{k-1}, q_k)``, ``q_{-1} = q_{m-1}``). Any other slot (boundary,
            non-manifold, several fans) lists each fan as ``q_0 | RING_START, q_1 .. q_m`` (triangles
            ``(a, q_k, q_{k+1})``); so its first entry is flagged exactly when it is not one closed fan.
        loop_next: int32 [slot_count], slot of the next vertex along the slot's boundary loop, or -1.
        slot_loop: int32 [slot_count], loop of the slot or -1.
        loop_offsets: int32 [loop_count + 1], loop_members int32 [sum of loop lengths] (slots, in order).
        shell_loop_offsets: int32 [shell_count + 1]: loops of shell s are ``loop_order[a:b]``.
        loop_order: int32 [loop_count], loop ids sorted by shell.
    """

    block_dim: int
    slot_count: int
    triangle_slot_count: int
    vertex_of_slot: np.ndarray
    slot_of_vertex: np.ndarray
    slot_shell: np.ndarray
    block_shell: np.ndarray
    incidence_offsets: np.ndarray
    incidence_pairs: np.ndarray
    incidence_triangle: np.ndarray
    triangle_slots: np.ndarray
    triangle_of_slot: np.ndarray
    triangle_block_shell: np.ndarray
    ring_offsets: np.ndarray
    ring: np.ndarray
    loop_next: np.ndarray
    slot_loop: np.ndarray
    loop_offsets: np.ndarray
    loop_members: np.ndarray
    shell_loop_offsets: np.ndarray
    loop_order: np.ndarray


#: Flag of a fan's first entry in ``BlockLayout.ring`` (slot indices stay below it).
RING_START = 1 << 30


def _ring_fans(a: np.ndarray, b: np.ndarray, c: np.ndarray, slot_count: int) -> dict:
    """``ring_offsets`` and ``ring`` (see :class:`BlockLayout`) from the incidences ``(a; b, c)``.

    Incidence ``(a; b, c)`` (triangle ``(a, b, c)``) is followed in its fan by ``(a; c, d)``. A directed
    edge ``(a, b)`` used twice (non-manifold) leaves those incidences as fans of one triangle. Vectorised:
    chains are walked from their heads all at once; a closed fan is cut at its smallest incidence, found by
    pointer doubling. A slot that is one closed fan (every interior vertex of a closed manifold) drops
    the flag and the repeated first entry."""
    if slot_count >= RING_START:
        raise ValueError(f"{slot_count} slots exceed the ring encoding ({RING_START})")
    a, b, c = (np.asarray(x, dtype=np.int64) for x in (a, b, c))
    n = len(a)
    if n == 0:
        return {"ring_offsets": np.zeros(slot_count + 1, dtype=np.int32), "ring": np.zeros(0, dtype=np.int32)}
    key = a * slot_count + b
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    same = sorted_key[1:] == sorted_key[:-1]
    ambiguous = np.zeros(n, dtype=bool)
    ambiguous[order[1:][same]] = True
    ambiguous[order[:-1][same]] = True
    want = a * slot_count + c
    pos = np.minimum(np.searchsorted(sorted_key, want), n - 1)
    succ = np.where(sorted_key[pos] == want, order[pos], -1)
    succ[ambiguous] = -1
    succ[(succ >= 0) & ambiguous[np.maximum(succ, 0)]] = -1
    pred = np.full(n, -1, dtype=np.int64)
    linked = np.flatnonzero(succ >= 0)
    pred[succ[linked]] = linked

    head = np.full(n, -1, dtype=np.int64)
    rank = np.zeros(n, dtype=np.int64)

    def walk(starts):
        front, heads, step = starts, starts, 0
        while len(front):
            head[front], rank[front] = heads, step
            nxt = succ[front]
            keep = (nxt >= 0) & (head[np.maximum(nxt, 0)] < 0)
            front, heads, step = nxt[keep], heads[keep], step + 1

    walk(np.flatnonzero(pred < 0))  # open fans (boundary vertices, lone triangles)
    cyclic = np.flatnonzero(head < 0)  # the rest lie on closed fans
    closed_head = np.zeros(n, dtype=bool)
    if len(cyclic):
        label = np.arange(n)
        jump = np.where(succ >= 0, succ, np.arange(n))
        while True:  # doubling: after round r each label is the minimum of 2^r successors
            smaller = np.minimum(label[cyclic], label[jump[cyclic]])
            if np.array_equal(smaller, label[cyclic]):
                break  # unchanged -> constant on every cycle (its minimum)
            label[cyclic] = smaller
            jump[cyclic] = jump[jump[cyclic]]
        starts = cyclic[label[cyclic] == cyclic]
        succ[pred[starts]] = -1
        walk(starts)
        closed_head[starts] = True
    sort = np.lexsort((rank, head, a))
    first = rank[sort] == 0
    # A slot whose incidences form one closed fan lists q_0 .. q_{m-1} unflagged (q_{m-1} closes it);
    # any other slot lists each fan as q_0 | RING_START, q_1 .. q_m.
    fans = np.bincount(a[sort][first], minlength=slot_count)
    closed = np.bincount(a[sort][first], weights=closed_head[head[sort][first]], minlength=slot_count)
    simple = (fans == 1) & (closed == 1)
    flagged = first & ~simple[a[sort]]
    counts = 1 + flagged.astype(np.int64)
    pos = np.cumsum(counts) - 1  # where each incidence's c entry goes
    ring = np.empty(int(counts.sum()), dtype=np.int64)
    ring[pos] = c[sort]
    ring[pos[flagged] - 1] = b[sort][flagged] | RING_START
    per_slot = np.bincount(a[sort], weights=counts, minlength=slot_count).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(per_slot)])
    return {"ring_offsets": offsets.astype(np.int32), "ring": ring.astype(np.int32)}


def padded_runs(group_of_item: np.ndarray, group_count: int, block_dim: int):
    """Sort items by group and pad every group's run to a multiple of block_dim.

    Returns (item_of_slot with -1 padding, slot_of_item, group_of_slot)."""
    sizes = np.bincount(group_of_item, minlength=group_count)
    padded = np.maximum(((sizes + block_dim - 1) // block_dim) * block_dim, block_dim)
    starts = np.concatenate([[0], np.cumsum(padded)[:-1]])
    order = np.argsort(group_of_item, kind="stable")
    rank = np.arange(len(order)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    slot_of_item = np.empty(len(group_of_item), dtype=np.int64)
    slot_of_item[order] = starts[group_of_item[order]] + rank
    total = int(padded.sum())
    item_of_slot = np.full(total, -1, dtype=np.int64)
    item_of_slot[slot_of_item] = np.arange(len(group_of_item))
    group_of_slot = np.repeat(np.arange(group_count), padded)
    return item_of_slot, slot_of_item, group_of_slot


def block_layout(topo: Topology, *, block_dim: int = BLOCK_DIM) -> BlockLayout:
    """Map ``topo`` onto the padded slot layout used by every Warp kernel (see :class:`BlockLayout`)."""
    used = np.flatnonzero(topo.shell_of_vertex >= 0)
    vslot_items, vslot_of_item, slot_shell = padded_runs(topo.shell_of_vertex[used], topo.shell_count, block_dim)
    vertex_of_slot = np.where(vslot_items >= 0, used[np.maximum(vslot_items, 0)], -1).astype(np.int32)
    slot_of_vertex = np.full(topo.vertex_count, -1, dtype=np.int64)
    slot_of_vertex[used] = vslot_of_item

    tri = topo.triangles
    tri_s = slot_of_vertex[tri]  # [T, 3] vertex slots
    # Virtual cap triangles: (centroid of loop, loop[i+1], loop[i]).
    cap_rows, cap_shell = [], []
    loop_next = np.full(len(vertex_of_slot), -1, dtype=np.int64)
    slot_loop = np.full(len(vertex_of_slot), -1, dtype=np.int64)
    members = []
    for li, loop in enumerate(topo.boundary_loops):
        s = slot_of_vertex[loop]
        nxt = np.roll(s, -1)
        loop_next[s] = nxt
        slot_loop[s] = li
        members.append(s)
        cap_rows.append(np.stack([np.full(len(s), -(li + 2)), nxt, s], axis=1))
        cap_shell.append(np.full(len(s), topo.loop_shell[li]))
    if cap_rows:
        all_rows = np.concatenate([tri_s, *cap_rows])
        all_shell = np.concatenate([topo.shell_of_triangle, *cap_shell])
    else:
        all_rows, all_shell = tri_s, topo.shell_of_triangle
    t_items, t_slot_of_item, t_slot_shell = padded_runs(all_shell, topo.shell_count, block_dim)
    triangle_slots = np.full((len(t_items), 3), -1, dtype=np.int64)
    valid = t_items >= 0
    triangle_slots[valid] = all_rows[t_items[valid]]
    triangle_of_slot = np.where(valid & (t_items < len(tri)), t_items, -1)

    # Incidence in slot space: for corner a of triangle (a, b, c) the pair (b, c).
    rot = np.concatenate([tri_s, tri_s[:, [1, 2, 0]], tri_s[:, [2, 0, 1]]])
    tri_slot_of_real = t_slot_of_item[: len(tri)]
    rot_tri = np.tile(tri_slot_of_real, 3)
    order = np.argsort(rot[:, 0], kind="stable")
    counts = np.bincount(rot[:, 0], minlength=len(vertex_of_slot))
    incidence_offsets = np.concatenate([[0], np.cumsum(counts)])

    loop_order = np.argsort(topo.loop_shell, kind="stable")
    shell_loop_offsets = np.concatenate(
        [[0], np.cumsum(np.bincount(topo.loop_shell, minlength=topo.shell_count))]
    )
    loop_lengths = [len(m) for m in members]
    return BlockLayout(
        block_dim=block_dim,
        slot_count=len(vertex_of_slot),
        triangle_slot_count=len(t_items),
        vertex_of_slot=vertex_of_slot,
        slot_of_vertex=slot_of_vertex.astype(np.int32),
        slot_shell=slot_shell.astype(np.int32),
        block_shell=slot_shell[::block_dim].astype(np.int32),
        incidence_offsets=incidence_offsets.astype(np.int32),
        incidence_pairs=rot[order][:, 1:].astype(np.int32),
        incidence_triangle=rot_tri[order].astype(np.int32),
        **_ring_fans(rot[:, 0], rot[:, 1], rot[:, 2], len(vertex_of_slot)),
        triangle_slots=triangle_slots.astype(np.int32),
        triangle_of_slot=triangle_of_slot.astype(np.int32),
        triangle_block_shell=t_slot_shell[::block_dim].astype(np.int32),
        loop_next=loop_next.astype(np.int32),
        slot_loop=slot_loop.astype(np.int32),
        loop_offsets=np.concatenate([[0], np.cumsum(loop_lengths, dtype=np.int64)]).astype(np.int32),
        loop_members=(np.concatenate(members) if members else np.zeros(0)).astype(np.int32),
        shell_loop_offsets=shell_loop_offsets.astype(np.int32),
        loop_order=loop_order.astype(np.int32),
    )
