"""Host-side mesh topology: triangulation, welding, edges, incidence, shells and boundary loops (NumPy).

A :class:`Topology` is built once per mesh from USD-style face data and never changes; every derived
array is computed at construction. Vertex ids in the derived arrays are *welded* vertex ids: points that
coincide on the reference pose (UV/normal seams of glTF meshes) are one vertex, so a seam-split mesh is
seen as the closed surface it is. :func:`wvp.slots.block_layout` maps that topology onto the padded,
shell-sorted slot layout the Warp kernels reduce over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tolerances import tol

__all__ = ["Topology", "Winding", "consistent_winding"]



def _as_int_array(values, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        arr = arr.reshape(-1)
    if arr.size and not np.issubdtype(arr.dtype, np.integer) and not np.all(np.equal(np.mod(arr, 1), 0)):
        raise ValueError(f"{name} must hold integers")
    return arr.astype(np.int64)


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph on nodes ``0 .. n-1`` with edges ``(a[k], b[k])``: the
    lowest node of every node's component, int64 [n].

    Vectorised min-label hooking with pointer jumping: each round hooks every root to the smallest root
    an edge leads to, then jumps every node to its root; edges inside one component are dropped. NumPy
    only, so building a topology needs no SciPy import (0.3-0.5 s) unless seams are to be welded."""
    label = np.arange(n, dtype=np.int64)
    a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    while len(a):
        la, lb = label[a], label[b]
        cross = la != lb
        a, b, la, lb = a[cross], b[cross], la[cross], lb[cross]
        if not len(a):
            break
        np.minimum.at(label, np.maximum(la, lb), np.minimum(la, lb))  # la, lb are roots: hook them
        while True:
            jumped = label[label]
            if np.array_equal(jumped, label):
                break
            label = jumped
    return label


#: Cells per axis the broad phase of :func:`_weld_map` can pack into one int64 key (21 bits each).
_CELL_LIMIT = (1 << 21) - 3


def bounding_box(points: np.ndarray, rows=None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lo, hi)``, float64 [3]: the axis-aligned bounds of ``points`` [N, 3] (of its ``rows`` when given:
    an index or boolean array), reduced one column at a time (NumPy's ``min(axis=0)`` over an [N, 3] array is
    an order of magnitude slower); None when there is no row."""
    cols = [points[:, k] if rows is None else points[rows, k] for k in range(3)]
    if cols[0].size == 0:
        return None
    return np.array([float(c.min()) for c in cols]), np.array([float(c.max()) for c in cols])


def bounding_diagonal(points: np.ndarray, rows=None) -> float:
    """The length of the diagonal of :func:`bounding_box`; 0.0 when there is no row."""
    box = bounding_box(points, rows)
    return 0.0 if box is None else float(np.linalg.norm(box[1] - box[0]))


def doubled_areas(triangles: np.ndarray, welded: np.ndarray) -> np.ndarray:
    """float64 [T]: ``|(b − a) × (c − a)|`` of each triangle (int [T, 3] into ``welded`` [vertex_count, 3]),
    formed a coordinate at a time (1-D gathers; the same floats as ``np.linalg.norm(np.cross(…), axis=1)``)."""
    cols = np.asarray(welded, dtype=np.float64).T
    tri = np.asarray(triangles).T
    e1 = [cols[k][tri[1]] - cols[k][tri[0]] for k in range(3)]
    e2 = [cols[k][tri[2]] - cols[k][tri[0]] for k in range(3)]
    nx, ny, nz = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0])
    return np.sqrt(nx * nx + ny * ny + nz * nz)


def mean_edge_length(topo, points) -> float:
    """Mean edge length of ``points`` [point_count, 3] welded (``topo.edges`` of the weld representatives),
    in float64, a coordinate at a time (the floats of ``np.linalg.norm`` over [E, 3] differences, 5x
    faster); 1.0 for a mesh without edges or of zero size (a length scale, never 0)."""
    ends = topo.weld_representative[topo.edges]  # [E, 2]
    first, second = np.ascontiguousarray(ends[:, 0]), np.ascontiguousarray(ends[:, 1])
    squares = np.zeros(len(ends))
    points = np.asarray(points)
    for c in range(3):
        column = np.ascontiguousarray(points[:, c], dtype=np.float64)
        delta = np.take(column, first)
        delta -= np.take(column, second)
        delta *= delta
        squares += delta
    length = float(np.mean(np.sqrt(squares))) if len(ends) else 0.0
    return length if np.isfinite(length) and length > 0.0 else 1.0


def _may_have_close_pairs(points: np.ndarray, tolerance: float) -> bool:
    """False only when no two of ``points`` [N, 3] lie within ``tolerance`` of each other: two such points
    share a cell of size ``tolerance`` or lie in neighbouring ones, so every point alone in its cell with
    its 26 neighbour cells empty proves there is nothing to weld (then the k-d tree is not needed)."""
    if len(points) < 2:
        return False
    if not tolerance > 0:
        return True
    cell = np.floor((points - points.min(axis=0)) / tolerance).astype(np.int64) + 1  # >= 1: room for -1
    if cell.max() >= _CELL_LIMIT:
        return True

    def pack(c):
        return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]

    keys = np.sort(pack(cell))
    if np.any(keys[1:] == keys[:-1]):
        return True
    # half of the 26 neighbour offsets suffice: a pair found through +d is also found through -d
    offsets = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
               if (dx, dy, dz) > (0, 0, 0)]
    for d in offsets:
        probe = pack(cell + np.asarray(d, dtype=np.int64))
        at = np.minimum(np.searchsorted(keys, probe), len(keys) - 1)
        if np.any(keys[at] == probe):
            return True
    return False


def _weld_map(points: np.ndarray, used: np.ndarray, tolerance: float) -> np.ndarray:
    """Group coincident points; returns the group id of every point, groups numbered by lowest member."""
    n = len(points)
    idx = np.flatnonzero(used)
    if not _may_have_close_pairs(points[idx], tolerance):
        return np.arange(n, dtype=np.int64)
    from scipy.spatial import cKDTree

    pairs = cKDTree(points[idx]).query_pairs(r=tolerance, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n, dtype=np.int64)
    # Groups are numbered by their lowest member so welded ids keep the input order.
    return _components(n, idx[pairs[:, 0]], idx[pairs[:, 1]])


@dataclass(frozen=True, eq=False)
class Topology:
    """Fixed connectivity of an animated mesh, fan-triangulated, with welded seams.

    Build it with :meth:`from_faces`. All arrays are NumPy; vertex ids are welded ids unless the name
    says ``point``.

    Attributes:
        point_count: number of input points.
        vertex_count: number of welded vertices.
        weld_map: int32 [point_count], input point -> welded vertex.
        weld_representative: int32 [vertex_count], the lowest input point of each welded vertex.
        welded_point_count: input points merged into another point by welding.
        face_count: number of input polygons.
        triangles: int32 [T, 3], counter-clockwise seen from outside (``leftHanded`` already reversed).
        triangle_face: int32 [T], source polygon of each triangle.
        edges: int32 [E, 2], unique undirected edges, ``edges[:, 0] < edges[:, 1]``.
        nonmanifold_edges: int32 [K, 2], edges with more than two incident triangles.
        shell_count: number of connected components.
        shell_of_vertex: int32 [vertex_count] (-1 for a vertex no triangle uses).
        shell_of_triangle: int32 [T].
        shell_closed: bool [shell_count], no boundary edge in the shell.
        boundary_loops: list of int32 arrays; each follows the direction of its boundary edges in the
            triangles, so the cap fan ``(centroid, loop[i+1], loop[i])`` faces outward.
        loop_shell: int32 [loop_count].
        vertex_triangle_offsets: int32 [vertex_count + 1], CSR row starts of vertex -> triangle.
        vertex_triangle_indices: int32 [nnz], triangles incident to each vertex.
    """

    point_count: int
    vertex_count: int
    weld_map: np.ndarray
    weld_representative: np.ndarray
    welded_point_count: int
    face_count: int
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    orientation: str
    triangles: np.ndarray
    triangle_face: np.ndarray
    edges: np.ndarray
    nonmanifold_edges: np.ndarray
    shell_count: int
    shell_of_vertex: np.ndarray
    shell_of_triangle: np.ndarray
    shell_closed: np.ndarray
    boundary_loops: list
    loop_shell: np.ndarray
    vertex_triangle_offsets: np.ndarray
    vertex_triangle_indices: np.ndarray

    @property
    def triangle_count(self) -> int:
        return len(self.triangles)

    @property
    def loop_count(self) -> int:
        return len(self.boundary_loops)

    @property
    def is_closed(self) -> bool:
        """True when every shell is closed (no boundary edge anywhere)."""
        return bool(np.all(self.shell_closed))

    @property
    def open_shells(self) -> list[int]:
        return [int(s) for s in np.flatnonzero(~self.shell_closed)]

    def weld(self, points):
        """Points at the welded vertices: ``[..., point_count, 3] -> [..., vertex_count, 3]``."""
        points = np.asarray(points)
        if points.shape[-2] != self.point_count:
            raise ValueError(f"expected {self.point_count} points, got {points.shape[-2]}")
        return points[..., self.weld_representative, :]

    @classmethod
    def from_faces(
        cls,
        face_vertex_counts,
        face_vertex_indices,
        *,
        orientation: str = "rightHanded",
        weld_points=None,
        point_count: int | None = None,
    ) -> Topology:
        """Build the topology of a polygon mesh given as USD ``faceVertexCounts`` / ``faceVertexIndices``.

        Args:
            face_vertex_counts: int [face_count], vertices of each polygon (each ≥ 3).
            face_vertex_indices: int [sum(face_vertex_counts)], point indices, polygon after polygon.
            orientation: ``"rightHanded"`` (counter-clockwise faces) or ``"leftHanded"`` (reversed).
            weld_points: optional [point_count, 3] reference positions; points closer than
                ``tol.weld`` × bounding-box diagonal become one vertex.
            point_count: number of points (default: ``len(weld_points)``, else ``max index + 1``).

        Raises:
            ValueError: empty mesh, a face with fewer than 3 vertices, counts that do not add up to the
                number of indices, a negative index or one beyond the points given, bad orientation.
        """
        counts = _as_int_array(face_vertex_counts, "face_vertex_counts")
        indices = _as_int_array(face_vertex_indices, "face_vertex_indices")
        weld_points, point_count = _check_faces(counts, indices, orientation, weld_points, point_count)

        used = np.zeros(point_count, dtype=bool)
        used[indices] = True

        # Welding: coincident points -> one vertex, numbered in input order.
        if weld_points is not None:
            if not np.all(np.isfinite(weld_points[used])):
                raise ValueError("weld_points contain NaN or Inf")
            diag = bounding_diagonal(weld_points, used) or 1.0
            rep = _weld_map(weld_points, used, tol.weld * diag)
        else:
            rep = np.arange(point_count, dtype=np.int64)
        reps, weld_map = np.unique(rep, return_inverse=True)
        vertex_count = len(reps)
        welded_point_count = int(used.sum()) - int(used[reps].sum())

        # Fan triangulation: face k with vertices w0..w(n-1) -> (w0, wi, wi+1), i = 1..n-2.
        tri_per_face = counts - 2
        face_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        triangle_face = np.repeat(np.arange(len(counts)), tri_per_face)
        local = np.arange(tri_per_face.sum()) - np.repeat(np.cumsum(tri_per_face) - tri_per_face, tri_per_face)
        base = face_start[triangle_face]
        corners = np.stack([base, base + local + 1, base + local + 2], axis=1)
        triangles = weld_map[indices[corners]]
        if orientation == "leftHanded":
            triangles = triangles[:, [0, 2, 1]]
        triangles = triangles.astype(np.int32)

        # Edges, their multiplicity, non-manifold and boundary edges.
        directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
        undirected = np.sort(directed, axis=1)
        key = undirected[:, 0].astype(np.int64) * vertex_count + undirected[:, 1]
        ukey, inverse, mult = np.unique(key, return_inverse=True, return_counts=True)
        edges = np.stack([ukey // vertex_count, ukey % vertex_count], axis=1).astype(np.int32)
        nonmanifold_edges = edges[mult > 2]
        is_boundary = mult[inverse] == 1
        # A collapsed (welded) triangle edge (a, a) is not a boundary.
        is_boundary &= directed[:, 0] != directed[:, 1]
        boundary_directed = directed[is_boundary]

        shell_of_vertex, shell_count = _shells(vertex_count, directed, triangles)
        shell_of_triangle = shell_of_vertex[triangles[:, 0]].astype(np.int32)

        boundary_loops = _boundary_loops(boundary_directed)
        loop_shell = np.array([shell_of_vertex[loop[0]] for loop in boundary_loops], dtype=np.int32)
        shell_closed = np.ones(shell_count, dtype=bool)
        shell_closed[loop_shell] = False

        order_vt = np.argsort(triangles.ravel(), kind="stable")
        vertex_triangle_indices = (order_vt // 3).astype(np.int32)
        vertex_triangle_offsets = np.concatenate(
            [[0], np.cumsum(np.bincount(triangles.ravel(), minlength=vertex_count))]
        ).astype(np.int32)

        return cls(
            point_count=int(point_count),
            vertex_count=int(vertex_count),
            weld_map=weld_map.astype(np.int32),
            weld_representative=reps.astype(np.int32),
            welded_point_count=welded_point_count,
            face_count=len(counts),
            face_vertex_counts=counts.astype(np.int32),
            face_vertex_indices=indices.astype(np.int32),
            orientation=orientation,
            triangles=triangles,
            triangle_face=triangle_face.astype(np.int32),
            edges=edges,
            nonmanifold_edges=nonmanifold_edges,
            shell_count=shell_count,
            shell_of_vertex=shell_of_vertex,
            shell_of_triangle=shell_of_triangle,
            shell_closed=shell_closed,
            boundary_loops=boundary_loops,
            loop_shell=loop_shell,
            vertex_triangle_offsets=vertex_triangle_offsets,
            vertex_triangle_indices=vertex_triangle_indices,
        )


@dataclass(frozen=True, eq=False)
class Winding:
    """How the faces of a topology are wound, shell by shell (see :func:`consistent_winding`).

    Attributes:
        face_vertex_indices: int32, the input indices with every face of ``flipped_faces`` reversed
            (``v0 v1 .. vn-1`` -> ``v0 vn-1 .. v1``), so that every shell is wound consistently.
        flipped_faces: int32 face ids reversed; in each shell the minority orientation is the one reversed.
        reoriented_shells: shells that had faces wound against their neighbours.
        nonorientable_shells: shells that cannot be wound consistently (a Möbius strip, a Klein bottle).
    """

    face_vertex_indices: np.ndarray
    flipped_faces: np.ndarray
    reoriented_shells: list
    nonorientable_shells: list

    @property
    def consistent(self) -> bool:
        """True when no face needed reversing and every shell is orientable."""
        return not self.reoriented_shells and not self.nonorientable_shells


def consistent_winding(topo: Topology) -> Winding:
    """Check that neighbouring faces are wound consistently, shell by shell, and say how to fix it.

    Two triangles sharing a manifold edge (exactly two incident triangles, ends not welded together) are
    consistent when they run along it in opposite directions. Triangles are given a flip bit by a
    breadth-first walk over such edges (bit of a neighbour = own bit XOR "same direction"); in every shell
    the larger set of faces keeps its winding. A shell where the bits contradict each other is
    non-orientable. Whether a consistent shell is inside out (negative volume) is a question about points
    and is answered by its signed volume, not here.
    """
    tri = topo.triangles.astype(np.int64)
    T = len(tri)
    indices = topo.face_vertex_indices.astype(np.int32)
    empty = Winding(indices, np.zeros(0, np.int32), [], [])
    if T == 0:
        return empty
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    owner = np.tile(np.arange(T), 3)
    real = directed[:, 0] != directed[:, 1]
    directed, owner = directed[real], owner[real]
    lo, hi = directed.min(axis=1), directed.max(axis=1)
    key = lo * topo.vertex_count + hi
    order = np.argsort(key, kind="stable")
    key, owner, forward = key[order], owner[order], (directed[:, 0] < directed[:, 1])[order]
    _, start, count = np.unique(key, return_index=True, return_counts=True)
    pair = start[count == 2]
    t1, t2 = owner[pair], owner[pair + 1]
    same = forward[pair] == forward[pair + 1]  # both run the edge the same way: inconsistent
    if not same.any():
        return empty
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    graph = coo_matrix((np.ones(len(t1)), (t1, t2)), shape=(T, T)).tocsr()
    parity = {}
    for a, b, s in zip(t1.tolist(), t2.tolist(), same.tolist()):
        parity[(a, b)] = parity[(b, a)] = s
    flip = np.zeros(T, dtype=bool)
    _, comp = connected_components(graph, directed=False)
    seeds = np.unique(comp, return_index=True)[1]
    for seed in seeds:
        visit, pred = breadth_first_order(graph, int(seed), directed=False, return_predecessors=True)
        for node in visit[1:].tolist():
            p = int(pred[node])
            flip[node] = flip[p] ^ parity[(node, p)]
    bad = same ^ flip[t1] ^ flip[t2]
    nonorientable = sorted({int(s) for s in topo.shell_of_triangle[t1[bad]]})
    face_flip = np.zeros(topo.face_count, dtype=bool)
    face_flip[topo.triangle_face] = flip
    # keep the majority of each shell's faces as they are
    face_shell = np.full(topo.face_count, -1, dtype=np.int64)
    face_shell[topo.triangle_face] = topo.shell_of_triangle
    for shell in range(topo.shell_count):
        in_shell = face_shell == shell
        if 2 * np.count_nonzero(face_flip & in_shell) > np.count_nonzero(in_shell):
            face_flip[in_shell] = ~face_flip[in_shell]
    flipped = np.flatnonzero(face_flip).astype(np.int32)
    fixed = indices.copy()
    starts = np.concatenate([[0], np.cumsum(topo.face_vertex_counts)[:-1]])
    for f in flipped.tolist():
        a, n = int(starts[f]), int(topo.face_vertex_counts[f])
        fixed[a + 1 : a + n] = fixed[a + 1 : a + n][::-1].copy()
    reoriented = sorted({int(s) for s in face_shell[flipped]} - set(nonorientable))
    return Winding(fixed, flipped, reoriented, nonorientable)


#: Without ``point_count`` (or ``weld_points``) the point count is inferred as ``max index + 1``; an index
#: beyond ``MAX_INFERRED_POINTS_PER_INDEX × len(indices) + MAX_INFERRED_POINTS_SLACK`` is refused instead of
#: allocating per-point arrays for points no face can reach (an index of 2**40 would ask for 1 TiB).
MAX_INFERRED_POINTS_PER_INDEX = 64


MAX_INFERRED_POINTS_SLACK = 1 << 20


#: USD point indices are int32.
MAX_POINT_INDEX = (1 << 31) - 1


def _face_of_index(counts: np.ndarray, position: int) -> int:
    """The polygon that faceVertexIndices[position] belongs to."""
    return int(np.searchsorted(np.cumsum(counts), position, side="right"))


def _check_index_bound(counts: np.ndarray, indices: np.ndarray, point_count: int | None) -> None:
    """Raise ValueError, before anything is allocated per point, for an index beyond int32 or, when the
    point count is to be inferred, one far beyond what the faces can use (see MAX_INFERRED_POINTS_PER_INDEX)."""
    pos = int(np.argmax(indices))
    top = int(indices[pos])
    limit = MAX_POINT_INDEX
    if point_count is None:
        limit = min(limit, MAX_INFERRED_POINTS_PER_INDEX * indices.size + MAX_INFERRED_POINTS_SLACK)
    if top > limit:
        raise ValueError(
            f"face {_face_of_index(counts, pos)}: point index {top} at faceVertexIndices[{pos}] is absurd "
            f"(above {limit}; pass point_count if the mesh really has that many points)"
        )


def _check_faces(counts: np.ndarray, indices: np.ndarray, orientation: str, weld_points, point_count):
    """Validate :meth:`Topology.from_faces`'s arrays (ValueError naming the face or index at fault); returns
    ``(weld_points as float64 or None, point_count)``."""
    if orientation not in ("rightHanded", "leftHanded"):
        raise ValueError(f"orientation must be 'rightHanded' or 'leftHanded', got {orientation!r}")
    if counts.size == 0 or indices.size == 0:
        raise ValueError("empty mesh: no faces")
    bad = np.flatnonzero(counts < 3)
    if bad.size:
        raise ValueError(f"face {bad[0]} has {counts[bad[0]]} vertices (a face needs at least 3)")
    if counts.sum() != indices.size:
        raise ValueError(f"faceVertexCounts add up to {counts.sum()} but faceVertexIndices has {indices.size} entries")
    if indices.min() < 0:
        pos = int(np.argmin(indices))
        raise ValueError(
            f"face {_face_of_index(counts, pos)}: negative point index {indices[pos]} at faceVertexIndices[{pos}]"
        )
    _check_index_bound(counts, indices, point_count if weld_points is None else len(weld_points))
    if weld_points is not None:
        weld_points = np.asarray(weld_points, dtype=np.float64)
        if weld_points.ndim != 2 or weld_points.shape[1] != 3:
            raise ValueError(f"weld_points must have shape [points, 3], got {weld_points.shape}")
        if point_count is not None and point_count != len(weld_points):
            raise ValueError(f"point_count {point_count} != len(weld_points) {len(weld_points)}")
        point_count = len(weld_points)
    if point_count is None:
        point_count = int(indices.max()) + 1
    if indices.max() >= point_count:
        pos = int(np.argmax(indices))
        raise ValueError(
            f"face {_face_of_index(counts, pos)}: point index {indices[pos]} at faceVertexIndices[{pos}] "
            f"is beyond the {point_count} points given"
        )
    return weld_points, point_count


def _shells(vertex_count: int, directed: np.ndarray, triangles: np.ndarray):
    """``(shell_of_vertex int32 [vertex_count], shell_count)``: connected components over the triangles'
    edges, numbered by their lowest vertex; vertices in no triangle get -1."""
    labels = _components(vertex_count, directed[:, 0], directed[:, 1])
    vertex_used = np.zeros(vertex_count, dtype=bool)
    vertex_used[triangles.ravel()] = True
    # Renumber shells by their lowest vertex; unused vertices get -1.
    used_labels = labels[vertex_used]
    order = np.unique(used_labels, return_index=True)
    first_vertex = np.flatnonzero(vertex_used)[order[1]]
    shell_rank = np.argsort(np.argsort(first_vertex))
    relabel = np.full(labels.max() + 1, -1, dtype=np.int64)
    relabel[order[0]] = shell_rank
    return np.where(vertex_used, relabel[labels], -1).astype(np.int32), len(order[0])


def _boundary_loops(boundary_directed: np.ndarray) -> list:
    """Chain directed boundary edges (a -> b, as they run in their triangles) into closed loops."""
    if len(boundary_directed) == 0:
        return []
    outgoing: dict[int, list[int]] = {}
    for a, b in boundary_directed.tolist():
        outgoing.setdefault(a, []).append(b)
    loops = []
    for start in sorted(outgoing):
        while outgoing.get(start):
            loop = [start]
            cur = outgoing[start].pop()
            while cur != start:
                loop.append(cur)
                nxt = outgoing.get(cur)
                if not nxt:  # an open chain (non-manifold boundary): close it where it ends
                    break
                cur = nxt.pop()
            if len(loop) >= 3:
                loops.append(np.asarray(loop, dtype=np.int32))
    return loops
