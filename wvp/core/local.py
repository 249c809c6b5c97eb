"""The local method's schedule (thesis Ch. 4, method §7): per-cluster volumes restored, behind the one loop.

:class:`Local` is the :class:`wvp.core.schedules.Schedule` of ``method="local"``. The clusters
(:class:`wvp.cluster.Clusters`) are computed once per mesh and given to the corrector; this schedule turns
them into device arrays once, and every chunk reuses them. A pass (kernels in :mod:`wvp.kernels.cluster`):

1. (after the first) the step the previous pass solved for, ``p_v += t_c w_v g_v``;
2. the shell gradient ``g_v``, the additive cluster volumes (wvp: cones to the shell's origin; paper:
   prisms) and the shell volumes, and (wvp) the Jacobian ``J`` of the cluster volumes with respect to the
   clusters' steps;
3. on the first pass, the frame's cluster targets: ``ΔV_c`` of the input (wvp: of each cluster closed by the
   virtual caps of its boundary loops; paper: of the prisms) smoothed by Eq. 4.3 (shell totals
   restored) added to the input's cluster volumes, and the clusters' shares of the shell-level term; and
   which cluster steps each vertex (wvp: the least-changed cluster among those of its triangles, so a
   cluster that did not change never moves, not even on its border; paper: its owner, the cluster holding
   most of its triangles);
4. the stop test and the next steps (per frame, on the device: ``diag(J)`` or the joint ``k×k`` solve, then
   the shell-level term, then each cluster's own cubic, ``curvature``, summed with ``J``; see
   :mod:`wvp.kernels.cluster_solve`).

The step weights ``w_v`` are the deformation weights of the settings (measure, weighting, mask), then per
``influence``: ``"none"`` as they are (Eq. 4.2's ``DGV_v``), ``"cluster"`` the cluster's mean (Eq. 4.4),
``"paper"`` / ``"falloff"`` the §4.4 blend of the cluster means over each vertex's influence spheres
(Eq. 4.5, normalised by the frame's largest value), times the mask again.

Errors: a cluster's volume error is measured against its shell's rest volume (``|ΔV_c| / |V⁰_s|``), so a
small or flat cluster does not dominate; the frame's stop test is that of :func:`kernels.cluster.solve_frames`.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import cluster as cl
from ..kernels import cluster as clk
from ..kernels import cluster_blocks as cbk
from ..kernels import cluster_solve as csk
from ..mesh import mean_edge_length
from ..tolerances import BLOCK_DIM, tol
from .schedules import Schedule, _contiguous

#: No vertex moves more than this many mean rest edge lengths in one pass of a cluster step (the trust region:
#: each vertex's move clipped to it, ``clk.apply_step``; in wvp mode, once a clipped step raised a frame's
#: error, its whole step scaled down to a trust radius that starts there, ``clk.trust_region``). The
#: shell-level fallback's step is not clipped.
STEP_CAP_EDGES = 2.0

#: CUDA: once no more than ``COMPACT_FRAMES[0]`` frames of a chunk step again, the passes left launch over a
#: list of those frames (``clk.list_frames``) instead of every frame of the chunk, and over a shorter list again
#: at each smaller capacity: a stopped frame's blocks return at once but each still has to be scheduled, and the
#: late passes keep a few dozen of 512 frames live.
COMPACT_FRAMES = (256, 128, 64, 32)

__all__ = ["Local", "cluster_blocks", "grouped_threads", "tile_threads"]


def grouped_threads(entries: int) -> int:
    """Threads per frame of a launch over ``entries`` (a multiple of ``BLOCK_DIM``) entries whose threads take
    ``clk.grouped_entry``: one CUDA block of ``BLOCK_DIM`` threads per ``clk.GROUP`` entry blocks."""
    blocks = entries // BLOCK_DIM
    return -(-blocks // int(clk.GROUP)) * BLOCK_DIM


def tile_threads(name: str, entries: int) -> int:
    """Threads per frame of the launch of ``cluster_blocks.tile_<name>`` over ``entries`` padded entries: the
    triangle sums take one entry block a CUDA block, the others ``clk.GROUP`` (that module's docstring)."""
    return entries if name == "triangle_terms" else grouped_threads(entries)


def cluster_blocks(cluster: np.ndarray, k: int, block: int = BLOCK_DIM) -> tuple[np.ndarray, np.ndarray]:
    """The block layout of :mod:`wvp.kernels.cluster_blocks` for entries whose clusters are ``cluster``
    (int [n], each in [0, k)): ``(entry, entry_cluster)``, int64 [m] each, ``m`` a multiple of ``block``: the
    entries sorted by cluster (stable), each cluster's run padded to a multiple of ``block`` with entry -1
    (a cluster without entries takes no block), so every block of ``block`` holds one cluster."""
    cluster = np.asarray(cluster, dtype=np.int64)
    order = np.argsort(cluster, kind="stable")
    counts = np.bincount(cluster, minlength=k)
    padded = -(-counts // block) * block
    entry = np.full(int(padded.sum()), -1, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(padded)[:-1]])
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(cluster)) - np.repeat(first, counts)  # position within its cluster's run
    entry[np.repeat(starts, counts) + rank] = order
    return entry, np.repeat(np.arange(k), padded)

class _Loops:
    """Closed boundary loops on the device, each capped by the fan to its centroid (the virtual caps): the
    open shells' loops, whose caps close the shell volume, and (wvp) every cluster's loops, whose caps close
    the cluster (§4.3's per-cluster volume)."""

    def __init__(self, loops: list, owner, origins: wp.array, frames: int, device: str):
        """``loops``: slot arrays, each running as its owner's triangles do; ``owner`` [len(loops)]: the index
        of each loop's owner (shell or cluster) into ``origins`` and into the volumes it adds to."""
        self.loop_count = len(loops)
        self.member_count = int(sum(len(loop) for loop in loops))
        cat = lambda parts: np.concatenate(parts).astype(np.int32) if parts else np.zeros(1, np.int32)
        a = lambda x: wp.array(x, dtype=wp.int32, device=device)
        self.slot = a(cat(loops))
        self.next = a(cat([np.roll(loop, -1) for loop in loops]))
        self.loop = a(cat([np.full(len(loop), i) for i, loop in enumerate(loops)]))
        self.offsets = a(np.concatenate([[0], np.cumsum([len(loop) for loop in loops])]).astype(np.int32))
        self.owner = a(np.asarray(owner, dtype=np.int32) if loops else np.zeros(1, np.int32))
        self.origin = origins
        n = max(self.loop_count, 1)
        self.sum = wp.zeros((frames, n), dtype=wp.vec3d, device=device)
        self.cross = wp.zeros((frames, n), dtype=wp.vec3d, device=device)

    def volumes(self, points: wp.array, L: int, owners: int, volume: wp.array, live: tuple, device: str) -> None:
        """Add the caps of ``points`` to ``volume`` [frame * owners + owner] for the frames of ``clk.live_frame``
        (``live``: its (frames, stepping, pass index); ``L`` the launch's frame entries)."""
        if not self.loop_count:
            return
        self.sum.zero_()
        self.cross.zero_()
        wp.launch(clk.loop_sums, dim=(L, self.member_count),
                  inputs=[points, self.slot, self.next, self.loop, self.owner, self.origin, *live],
                  outputs=[self.sum, self.cross], device=device)
        wp.launch(clk.cap_volumes, dim=(L, self.loop_count),
                  inputs=[self.sum, self.cross, self.offsets, self.owner, owners, *live],
                  outputs=[volume], device=device)


class _FrameList:
    """The frame list of the per-pass launches (``clk.live_frame``): every frame of the chunk in order, or, once
    no more than ``capacity`` of ``capacities`` (descending; CUDA; empty: never) frames step again, those
    frames, and ``entries = capacity`` frame entries a launch instead of the chunk's frames."""

    def __init__(self, frames: int, capacities: tuple, device: str):
        self.every = wp.array(np.arange(frames, dtype=np.int32), dtype=wp.int32, device=device)
        self.frames = wp.clone(self.every)
        self.count, self.many = (wp.zeros(1, dtype=wp.int32, device=device) for _ in range(2))
        self.capacities, self.entries, self.device = tuple(capacities), frames, device

    def begin(self, F: int) -> None:
        """A chunk of ``F`` frames starts on every frame (the list is every frame but inside :meth:`passes`)."""
        self.entries = F

    def passes(self, stepping: wp.array, any_active: wp.array, F: int, next_pass) -> None:
        """The passes after the first until no frame steps again (``any_active``), in one loop per capacity
        below ``F`` and a last one: passes over the current list while more than the next capacity ``C`` frames
        step again (``stepping``), then (``clk.list_frames``) a list of the frames still stepping, ``C`` frame
        entries a launch. The frames' results are those of one loop: a frame's work does not depend on where
        in a launch it runs."""
        dev = self.device
        try:
            for C in (C for C in self.capacities if 0 < C < F):

                def count(C=C):
                    wp.launch(clk.count_frames, dim=F, inputs=[stepping], outputs=[self.count], device=dev)
                    wp.launch(clk.fewer_frames, dim=1, inputs=[any_active, C], outputs=[self.count, self.many],
                              device=dev)

                def counted_pass(count=count):
                    next_pass()
                    count()

                self.count.zero_()
                count()
                wp.capture_while(self.many, counted_pass)
                self.frames.fill_(-1)
                wp.launch(clk.list_frames, dim=F, inputs=[stepping], outputs=[self.count, self.frames], device=dev)
                self.entries = C
            wp.capture_while(any_active, next_pass)
        finally:
            self.entries = F
            wp.copy(self.frames, self.every)  # every frame again: the next chunk, and what reads it between


class Local(Schedule):
    """``method="local"`` (module docstring). ``clusters``: the mesh's :class:`wvp.cluster.Clusters`."""

    name = "local"

    def __init__(self, corrector, clusters: cl.Clusters, rest: np.ndarray):
        super().__init__(corrector)
        vc, s = corrector, corrector.settings
        topo, dt, dev = vc.topo, vc.dt, vc.device
        lay = dt.layout
        if not isinstance(clusters, cl.Clusters):
            raise TypeError("method='local' needs the mesh's clusters (wvp.cluster.shot_clusters)")
        if clusters.labels.shape != (topo.triangle_count,):
            raise ValueError(f"clusters label {clusters.labels.shape[0]} triangles, the mesh has {topo.triangle_count}")
        self.clusters = clusters
        wp.load_module(cbk, device=dev)  # on the constructing thread, as the corrector loads the others
        self.paper = s.mode == "paper"
        # the effective solver: the paper step is Eq. 4.2's per cluster, so paper mode never solves jointly
        # (and allocates no Jacobian: solve_frames leaves it untouched there)
        self.joint = s.solver == "joint" and not self.paper
        k = self.k = clusters.count
        F, S, shells = vc.frame_capacity, dt.slot_count, vc.shell_count
        i32 = lambda x: wp.array(np.asarray(x, dtype=np.int32), dtype=wp.int32, device=dev)
        labels = clusters.labels.astype(np.int64)
        tos = lay.triangle_of_slot.astype(np.int64)
        real = np.flatnonzero(tos >= 0)
        # every per-cluster sum runs over blocks of one cluster's entries (module docstring of cluster_blocks)
        self.tiled = dev.startswith("cuda")
        entry, entry_cluster = cluster_blocks(labels[tos[real]], k)
        pad = entry < 0
        self.triangle_count = len(entry)
        tri = np.where(pad[:, None], -1, lay.triangle_slots[real[np.maximum(entry, 0)]])
        self.tri_slots = wp.array(tri.astype(np.int32), dtype=wp.vec3i, device=dev)
        self.tri_cluster = i32(entry_cluster)
        self.tri_slot_id = i32(np.where(pad, -1, real[np.maximum(entry, 0)]))
        self.triangle_cluster = i32(np.where(tos >= 0, labels[np.maximum(tos, 0)], -1))
        vos = lay.vertex_of_slot.astype(np.int64)
        owner = np.where(vos >= 0, clusters.vertex_cluster[np.maximum(vos, 0)], -1)
        self.slot_owner = i32(owner)
        owned = np.flatnonzero(owner >= 0)
        entry, entry_cluster = cluster_blocks(owner[owned], k)
        self.vertex_count = len(entry)
        self.vertex_slot = i32(np.where(entry < 0, -1, owned[np.maximum(entry, 0)]))
        self.vertex_cluster = i32(entry_cluster)
        self.cluster_shell = i32(clusters.shell)
        self.neighbour_offsets = i32(clusters.neighbour_offsets)
        self.neighbour_indices = i32(clusters.neighbour_indices if len(clusters.neighbour_indices) else [0])
        welded = np.asarray(rest, dtype=np.float64)[topo.weld_representative]
        slot_of_vertex = lay.slot_of_vertex.astype(np.int64)
        self.shell_loops = _Loops([slot_of_vertex[np.asarray(loop, dtype=np.int64)] for loop in topo.boundary_loops],
                                  topo.loop_shell, vc.origin, F, dev)
        # each cluster's shell's origin, which its cones (triangle sums and caps) go to
        self.cluster_origin = wp.array(vc.origin.numpy()[clusters.shell], dtype=wp.vec3d, device=dev)
        # §4.3 (wvp): every cluster closed by the caps of its boundary loops
        self.cluster_loops = None
        if not self.paper:
            per = cl.cluster_loops(topo, labels, k)
            loops = [(c, loop) for c, mine in enumerate(per) for loop in mine]
            self.cluster_loops = _Loops([slot_of_vertex[np.asarray(loop, dtype=np.int64)] for _, loop in loops],
                                        [c for c, _ in loops], self.cluster_origin, F, dev)
        self.step_cap = STEP_CAP_EDGES * mean_edge_length(topo, rest)
        self.influence = s.influence
        if s.influence in ("paper", "falloff"):
            offsets, cand, weight = cl.influence_weights(
                welded, clusters.vertex_cluster, clusters.centres, clusters.radii, clusters.neighbour_offsets,
                clusters.neighbour_indices, mode=s.influence)
            counts = np.where(vos >= 0, np.diff(offsets)[np.maximum(vos, 0)], 0)
            slot_offsets = np.concatenate([[0], np.cumsum(counts)])
            starts = np.where(vos >= 0, offsets[:-1][np.maximum(vos, 0)], 0)
            pick = np.repeat(starts - slot_offsets[:-1], counts) + np.arange(int(counts.sum()))
            self.influence_offsets = i32(slot_offsets)
            self.influence_cluster = i32(cand[pick] if len(pick) else [0])
            self.influence_weight = wp.array(weight[pick] if len(pick) else [0.0], dtype=wp.float64, device=dev)
        z = lambda shape, dtype=wp.float64: wp.zeros(shape, dtype=dtype, device=dev)
        self.p, self.base = z((F, S), wp.vec3), z((F, S), wp.vec3)
        self.retry, self.halvings, self.stepping, self.fallback, self.whole = (z(F, wp.int32) for _ in range(5))
        # the resolve works on the frames whose directions the safeguard scaled (``clk.scaled_weights``): they
        # are its "stepping" frames, with a pass index that is never 0 (``clk.live_frame``'s first-pass clause)
        self.rescaled, self.later_pass = z(F, wp.int32), wp.ones(1, dtype=wp.int32, device=dev)
        self.live_list = _FrameList(F, COMPACT_FRAMES if self.tiled else (), dev)
        self.g = z((F, S), wp.vec3)
        self.w, self.w_step = z((F, S), wp.float32), z((F, S), wp.float32)
        self.step_owner = wp.full((F, S), -1, dtype=wp.int32, device=dev)
        self.cluster_volume, self.cluster_first = z(F * k), z(F * k)
        self.measured = z(F * k)
        self.shell_volume = z(F * shells)
        self.jacobian = z(F * k * k) if not self.paper else z(1)
        # J as the triangle sums left it (a solve factors it in place): where the resolve starts from
        self.jacobian_kept = z(F * k * k) if not self.paper else None
        self.rate, self.paper_denominator = z(F * k), z(F * k)
        self.curvature = z(2 * F * k)  # per cluster: the t_c^2, t_c^3 coefficients of its volume along its own step
        self.change, self.target, self.share, self.step = z(F * k), z(F * k), z(F * k), z(F * k)
        self.rhs = z(2 * F * k)
        # CUDA's joint solve: a block per frame (csk.tile_joint_solve) between solve_frames' two stages
        self.tile_solve = (self.tiled and self.joint and not self.paper and csk.HAS_TILE_LU
                           and csk.tile_solve_fits(k, dev))
        self.solved, self.diagonal = z(F, wp.int32), z(F * k)
        self.shell_sums = z(3 * F * shells)
        self.error, self.previous_error, self.damping, self.radius = z(F), z(F), z(F), z(F)
        self.bound = wp.full((F, lay.triangle_slot_count), 1.0e300, dtype=wp.float64, device=dev)
        self.assigned = z(F * k)
        self.weight_sums, self.weight_counts = z(F * k), z(F * k)
        self.frame_max, self.longest = z(F, wp.float32), z(F, wp.float32)
        # the rest pose's volumes: the shells' targets and the clusters' own (§4.3) rest volumes
        rest_slots = vc.rest_slots
        self._triangle_terms(rest_slots, 1, self.w, volumes=True, jacobian=False)
        self.shell_target_volume = self.shell_volume.numpy()[:shells].copy()
        self.shell_target = wp.array(self.shell_target_volume, dtype=wp.float64, device=dev)
        self.rest_cluster_volume = self._measured(rest_slots, 1, self.measured).numpy()[:k].copy()
        self.rest_target = wp.array(self.rest_cluster_volume, dtype=wp.float64, device=dev)

    # -- the parts of a pass ----------------------------------------------------------------------------

    def _sum(self, name: str, F: int, count: int, inputs: list, outputs: list) -> None:
        """Launch the block-reduced sum ``name`` of :mod:`wvp.kernels.cluster_blocks` over ``F`` frames of
        ``count`` padded entries: the tiled kernel on CUDA, the block-serial one on the CPU."""
        if self.tiled:
            wp.launch(getattr(cbk, "tile_" + name), dim=(F, tile_threads(name, count)), inputs=inputs,
                      outputs=outputs, block_dim=BLOCK_DIM, device=self.vc.device)
        else:
            wp.launch(getattr(cbk, "serial_" + name), dim=(F, count // BLOCK_DIM), inputs=inputs, outputs=outputs,
                      device=self.vc.device)

    def _clear(self) -> None:
        """Zero the sums a pass accumulates (``clk.clear_sums``: the volumes, rates, denominators, ``J`` and the
        curvature) for the frames worked on this pass (``clk.live_frame``: a frame that stopped keeps its last
        sums)."""
        vc, k, shells = self.vc, self.k, self.vc.shell_count
        jacobian_on = 0 if self.paper else 1
        wp.launch(clk.clear_sums, dim=(self.live_list.entries, max(k * k * jacobian_on, k, shells)),
                  inputs=[*self._live(), k, shells, jacobian_on],
                  outputs=[self.cluster_volume, self.shell_volume, self.jacobian, self.rate, self.paper_denominator,
                           self.curvature],
                  device=vc.device)

    def _live(self, stepping: wp.array | None = None, pass_index: wp.array | None = None) -> tuple:
        """The (frames, stepping, pass index) of ``clk.live_frame`` for the frames a pass works on (or, given,
        another stepping and pass index: see ``rescaled``)."""
        return (self.live_list.frames, self.stepping if stepping is None else stepping,
                self.vc.pass_index if pass_index is None else pass_index)

    def _triangle_terms(self, points: wp.array, F: int, weight: wp.array, *, volumes: bool, jacobian: bool) -> None:
        """Add, for ``F`` frames of ``points`` (cleared before, :meth:`_clear`): with ``volumes`` the additive
        cluster volumes and the shell volumes (caps included), with ``jacobian`` the triangles' shares of ``J``
        along ``weight`` (wvp mode; after the gradients); one pass over the triangles for both."""
        vc = self.vc
        self._sum("triangle_terms", F, self.triangle_count,
                  [points, self.g, weight, self.step_owner, self.tri_slots, self.tri_cluster, self.cluster_shell,
                   self.cluster_origin, 1 if self.paper else 0, int(volumes), int(jacobian), self.k, vc.shell_count,
                   *self._live()],
                  [self.cluster_volume, self.shell_volume, self.jacobian, self.curvature])
        if volumes:
            self.shell_loops.volumes(points, F, vc.shell_count, self.shell_volume, self._live(), vc.device)

    def _measured(self, points: wp.array, F: int, volume: wp.array) -> wp.array:
        """The §4.3 per-cluster volumes of ``F`` frames of ``points``, after :meth:`_triangle_terms` summed the
        additive ones: wvp: each cluster closed by its virtual caps (the additive cones plus the caps' cones to
        the same origin: the volume of a closed surface, so a cluster that only moved keeps it), into
        ``volume``; paper: the prisms, the additive volumes themselves."""
        if self.paper:
            return self.cluster_volume
        wp.copy(volume, self.cluster_volume, count=F * self.k)
        self.cluster_loops.volumes(points, F, self.k, volume, self._live(), self.vc.device)
        return volume

    def _vertex_terms(self, weight: wp.array) -> None:
        """The gradients; add the shell rates ``G`` along ``weight``, Eq. 4.2's denominators (cleared before,
        :meth:`_clear`)."""
        dt, F = self.vc.dt, self.F
        self._sum("vertex_terms", self.live_list.entries, self.vertex_count,
                  [self.p[:F], dt.incidence_offsets, dt.incidence_pairs, weight, self.step_owner, self.vertex_slot,
                   self.vertex_cluster, 1 if self.paper else 0, 1, self.k, *self._live()],
                  [self.g, self.rate, self.paper_denominator])

    def _weights(self, weight: wp.array) -> None:
        """``self.w`` [F, slots] from the deformation weights ``weight`` (module docstring)."""
        vc, dev, F, S = self.vc, self.vc.device, self.F, self.vc.dt.slot_count
        if self.influence == "none":
            wp.copy(self.w[:F], weight)
            return
        self.weight_sums.zero_()
        self.weight_counts.zero_()
        self._sum("weight_sums", F, self.vertex_count, [weight, self.vertex_slot, self.vertex_cluster, self.k],
                  [self.weight_sums, self.weight_counts])
        blend = 0 if self.influence == "cluster" else 1
        if blend:
            inputs = [self.influence_offsets, self.influence_cluster, self.influence_weight]
        else:
            inputs = [self.slot_owner, self.slot_owner, self.weight_sums]  # unused by Eq. 4.4
        wp.launch(clk.blended_weights, dim=(F, S),
                  inputs=[self.weight_sums, self.weight_counts, self.slot_owner, *inputs, blend, self.k],
                  outputs=[self.w[:F]], device=dev)
        self.frame_max.zero_()
        if blend:  # the frame's largest value (weights are >= 0), one atomic per block
            self._sum("frame_max", F, S, [self.w[:F]], [self.frame_max])
        wp.launch(clk.normalise_weights, dim=(F, S), inputs=[self.frame_max, vc.mask, blend], outputs=[self.w[:F]],
                  device=dev)

    # -- the Schedule interface -------------------------------------------------------------------------

    def begin(self, x, frames, weight):
        self.F, self.x = frames, _contiguous(x, "[frames, slots]")
        self.live_list.begin(frames)
        wp.copy(self.p[:frames], x)
        self._weights(weight)
        wp.copy(self.w_step, self.w)
        self.previous_error.fill_(np.inf)
        self.damping.fill_(1.0)
        self.radius.fill_(self.step_cap)
        for buffer in (self.step, self.retry, self.halvings, self.stepping, self.fallback, self.whole):
            buffer.zero_()

    def passes_until_stopped(self, next_pass) -> None:
        """As :meth:`Schedule.passes_until_stopped`, the late passes on a compacted frame list
        (:meth:`_FrameList.passes`)."""
        self.live_list.passes(self.stepping, self.vc.any_active, self.F, next_pass)

    def _solve(self, resolve: int) -> None:
        """The stop test and the steps (``resolve``: the steps again, for the frames of ``rescaled``): one
        ``csk.solve_frames`` launch, or with ``tile_solve`` its two stages around ``csk.tile_joint_solve``."""
        vc, F, k = self.vc, self.F, self.k
        stepping = self.rescaled if resolve else self.stepping

        def solve_frames(stage: int) -> None:
            wp.launch(csk.solve_frames, dim=F,
                      inputs=[self.cluster_volume, self.shell_volume, self.target, self.share, self.shell_target,
                              self.cluster_shell, self.rate, self.paper_denominator, self.jacobian,
                              self.curvature, 1 if self.paper else 0, 1 if self.joint else 0, resolve,
                              float(vc.settings.tolerance),
                              vc.settings.iterations, vc.pass_index, self.damping, k, vc.shell_count],
                      outputs=[self.rhs, self.shell_sums, self.previous_error, self.step, self.error, self.assigned,
                               self.retry, self.halvings, stepping, self.fallback, vc.volume_first, vc.volume_now,
                               vc.iteration_count, vc.any_active, self.radius, self.whole, stage, self.solved,
                               self.diagonal],
                      block_dim=csk.SOLVE_BLOCK_DIM, device=vc.device)

        if not self.tile_solve:
            solve_frames(0)
            return
        n = self.rhs.shape[0] // (2 * k)
        solve_frames(1)
        threads = csk.SOLVE_TILE_THREADS
        wp.launch(csk.tile_joint_solve(k), dim=(F, threads),
                  inputs=[self.jacobian.reshape((k * k, n)), stepping, vc.pass_index, resolve],
                  outputs=[self.rhs.reshape((2 * k, n)), self.solved], block_dim=threads, device=vc.device)
        solve_frames(2)

    def _bounds(self, weight: wp.array, live: tuple = ()) -> None:
        """The no-flip bounds of every triangle along the frames' steps ``t_c weight_v g_v`` (the frames of
        ``clk.live_frame``; ``live``: another :meth:`_live`, see :meth:`run_pass`)."""
        F, L = self.F, self.live_list.entries
        kernel, dim = (clk.step_bounds, (L, grouped_threads(self.triangle_count))) if self.tiled else \
            (clk.serial_step_bounds, (L, self.triangle_count // BLOCK_DIM))
        wp.launch(kernel, dim=dim,
                  inputs=[self.x, self.p[:F], self.g, weight, self.step_owner, self.step, self.tri_slots,
                          self.tri_slot_id, self.k, *(live or self._live())],
                  outputs=[self.bound], device=self.vc.device)

    def run_pass(self, first, from_input=False):  # copies the input in begin: never from_input
        vc, dt, dev, F, L, k = self.vc, self.vc.dt, self.vc.device, self.F, self.live_list.entries, self.k
        points = self.p[:F]
        if not first:  # the step solved for last pass (or, for a frame that rose, half way back)
            if not self.paper:  # wvp: the trust region scales a frame's cluster step as a whole
                self.longest.zero_()
                self._sum("longest_steps", L, dt.slot_count,
                          [self.g, self.w_step, self.step_owner, self.step, self.retry, k, *self._live()],
                          [self.longest])
                wp.launch(clk.trust_region, dim=(F, k),
                          inputs=[self.longest, self.retry, self.whole, self.radius, self.fallback, k],
                          outputs=[self.step, self.damping, self.rescaled], device=dev)
            # wvp: the bounds of the last safeguard round stand for a frame whose step and directions have not
            # changed since (``rescaled``: resolved in that round, or scaled by the trust region just now)
            self._bounds(self.w_step, () if self.paper else self._live(self.rescaled, self.later_pass))
            wp.launch(clk.apply_step, dim=(L, grouped_threads(dt.slot_count)),
                      inputs=[self.g, self.w_step, self.step_owner, self.step, self.bound, dt.incidence_offsets,
                              dt.incidence_triangle, self.retry, tol.flip_margin,
                              self.step_cap, self.whole, self.fallback, k, *self._live()],
                      outputs=[points, self.base], device=dev)
        self._clear()
        if first:
            self._triangle_terms(points, F, self.w, volumes=True, jacobian=False)
            wp.copy(self.cluster_first, self.cluster_volume)
            measured = self._measured(points, F, self.measured)
            wp.launch(clk.frame_targets, dim=F,
                      inputs=[self.rest_target, measured, self.cluster_volume, self.shell_volume, self.shell_target,
                              self.neighbour_offsets, self.neighbour_indices, self.cluster_shell, vc.settings.smooth,
                              k, vc.shell_count],
                      outputs=[self.rhs, self.shell_sums, self.change, self.target, self.share], device=dev)
            wp.launch(clk.step_owners, dim=(F, dt.slot_count),
                      inputs=[self.slot_owner, dt.incidence_offsets, dt.incidence_triangle, self.triangle_cluster,
                              self.change, self.cluster_shell, self.shell_target, float(vc.settings.tolerance),
                              0 if self.paper else 1, k],
                      outputs=[self.step_owner], device=dev)
            self._vertex_terms(self.w)
            if not self.paper:
                self._triangle_terms(points, F, self.w, volumes=False, jacobian=True)
        else:
            self._vertex_terms(self.w)
            self._triangle_terms(points, L, self.w, volumes=True, jacobian=not self.paper)
        vc.any_active.zero_()
        if not self.paper:
            wp.copy(self.jacobian_kept, self.jacobian)
        self._solve(0)
        if self.paper:
            return
        # the no-flip safeguard: scale the directions where the step would fold a triangle, solve again
        self._bounds(self.w)
        self.rescaled.zero_()
        wp.launch(clk.scaled_weights, dim=(L, grouped_threads(dt.slot_count)),
                  inputs=[self.w, self.bound, dt.incidence_offsets, dt.incidence_triangle, tol.flip_margin,
                          *self._live()],
                  outputs=[self.w_step[:F], self.rescaled], device=dev)
        # the sums along the scaled weights from those along w and the scaled vertices' terms (the points did
        # not move since the gradients)
        wp.copy(self.jacobian, self.jacobian_kept)
        wp.launch(cbk.rescaled_terms, dim=(L, grouped_threads(dt.slot_count)),
                  inputs=[points, self.g, self.w, self.w_step, self.step_owner, dt.incidence_offsets,
                          dt.incidence_pairs, dt.incidence_triangle, dt.triangle_slots, self.triangle_cluster,
                          self.cluster_origin, k, *self._live(self.rescaled, self.later_pass)],
                  outputs=[self.jacobian, self.rate, self.curvature], device=dev)
        self._solve(1)

    def points(self):
        return self.p[: self.F]

    def step_weights(self, F: int) -> np.ndarray:
        """Host copy of the last chunk's step weights ``w_v`` (after ``influence``), float32 [F, point_count] in
        input point order (0 for a point in no triangle)."""
        slot = self.vc.dt.slot_of_point
        # np.take copies (the buffer is reused by the next chunk) and is ~6x faster than w[:, index] here
        w = np.take(self.w[:F].numpy(), np.maximum(slot, 0), axis=1)
        unused = slot < 0
        if unused.any():
            w[:, unused] = 0.0
        return w

    def cluster_results(self, F: int):
        """Host copies of the last chunk's per-cluster volumes ``(before, after, assigned target)``, float64
        [F, k] each (the target with the cluster's share of the shell-level term)."""
        k = self.k
        return tuple(a.numpy()[: F * k].reshape(F, k).copy() for a in (self.cluster_first, self.cluster_volume,
                                                                        self.assigned))
