"""Slab order: Gauss-Seidel sweeps of a giant cluster on several threads, in a fixed order.

In the "cluster" order (the CPU's default, ``sim.impulses``) each cluster is one thread: its
contacts are swept one after another in key order.  A dam break or a landed block is one
cluster that holds nearly every contact, so its sweeps ran on one core of two
(``sweep_clusters`` 91 of 203 ms of a 100k block's impact step, docs/benchmarks.md).

The slab order cuts such a cluster into slabs across the axis along which its particles
extend farthest, and sweeps the slabs in parallel without two threads ever writing the same
particle:

* particle i of a *big* cluster (more than ``BIG_CLUSTER`` contacts) gets slab
  ``s_i = floor((x_i . e - lo) / W)``, ``W >= WIDTH_RADII r_max`` (over the big clusters'
  particles; wider where ``MAX_SLABS`` slabs would not span them), along the axis e that
  the particle numbering follows most closely (so that a slab is near in memory) among the
  axes the particles span widely;
* a contact (a, b) belongs to slab ``S = min(s_a, s_b)`` when ``|s_a - s_b| <= 1`` (a
  collider contact: ``S = s_a``), so the particles it writes lie in slabs S and S + 1;
  a contact spanning more (a long speculative pair) goes to the *remainder*;
* one sweep is: every even slab in parallel, then every odd slab in parallel, then the
  remainder on one thread.  Two even slabs S < S' write slabs {S, S + 1} and {S', S' + 1},
  which are disjoint, likewise two odd ones; inside a slab the contacts keep their
  (cluster, key) order.

That is Gauss-Seidel in a fixed permutation of the contacts: every contact is updated once
a sweep with the latest velocities of its two particles, as in the cluster order, so it
converges as Gauss-Seidel does (unlike the colour order's many short parallel loops, 5.5x
slower on the same impact, docs/benchmarks.md); and the bits do not depend on the thread
count (no two tasks of one loop share a particle, no atomics on the state).  The sequential
reference keeps the paper's order (``sweep_clusters`` serial), so the cluster order equals it
bitwise on clusters up to ``BIG_CLUSTER`` contacts and converges to it on bigger ones
(tests/test_impulses.py).

The order is built once per cluster build (``GaussSeidel.sweep`` keys it by ``build_serial``)
and serves the collision, contact and push-out sweeps of that build: a counting sort by slab,
stable in (cluster, key) order, in blocks of contacts (count per block and slab, one prefix
scan over slab-major counts, each block scatters its own contacts), so it is parallel too.
No host read: a step without a big cluster runs its kernels over empty ranges.

Not on Vulkan: the counting sort's per-block cursors are read-modify-writes inside nested
loops, which lavapipe miscompiles (docs/detection.md); there the cluster order keeps one
thread per cluster (and Vulkan's default is the colour order anyway).
"""

import taichi as ti

from .runtime import data_oriented
from .scan import Counts, PrefixScan

BIG_CLUSTER = 65536   # contacts: a bigger cluster is swept in slabs (below, one thread sweeps
                      # it in about the time the slab order takes to build and launch)
MAX_SLABS = 256       # slabs of the big clusters (the remainder is task MAX_SLABS)
TASKS = MAX_SLABS + 1
WIDTH_RADII = 3.0     # slab width >= 3 r_max: touching pairs (2 r) and first-shell ones (2.5 r) fit
SORT_BLOCK = 4096     # contacts per block of the counting sort
AXIS_EXTENT = 0.25    # the slab axis spans at least this fraction of the widest extent
_MOMENTS = 12         # count, sum i, sum i^2, sum x_d, sum x_d^2, sum i x_d
_BOUNDS_BLOCK = 64    # particles per block of the bounds reduction (100k: 1,563 blocks, > 512)
# Iterations per parallel task in a loop over a few tasks: Taichi 1.7's CPU backend
# (MakeCPUMultithreadedRangeFor) gives each thread one contiguous range of at least 512
# iterations, so a loop over 17 slabs runs on one thread; over 17 * SPREAD iterations with
# the work on every SPREAD-th, each thread gets its half of the slabs (measured on the
# 2-core VM: 17 equal tasks 60 -> 31 ms).
SPREAD = 512
# Slabs a worker sweeps at once, one contact of each in turn (``sweep_tasks``).  Slabs of one
# parity share no particle, so their updates commute and the bits are those of one slab after
# another; but a slab's own updates form a chain (consecutive contacts in key order share
# particle a: each waits for the last one's store of v_a), and several slabs' chains at once
# let the CPU overlap them.  Each slab keeps its key order, which carries a stack's support
# up through it in one sweep (interleaving runs of one slab's order instead cut that chain:
# docs/benchmarks.md, "Several slabs at once").
LANES = 4


@data_oriented
class SlabOrder:
    """Contacts of the big clusters grouped by slab: task t (slab t, or the remainder
    ``MAX_SLABS``) owns ``slab_contact[task_start[t] : task_start[t + 1]]``; ``slabs[None]``
    slabs are in use (0 without a big cluster)."""

    def __init__(self, particle_capacity: int, contact_capacity: int, real, big_cluster: int = BIG_CLUSTER,
                 workers: int = 1):
        P, C = int(particle_capacity), int(contact_capacity)
        self.real = real
        self.big_cluster = int(big_cluster)                   # contacts (compiled in)
        # Parallel workers of a phase (the CPU threads): worker w sweeps the slabs p + 2 q of
        # parity p for q from worker_first[p, w] to worker_first[p, w + 1], about an equal
        # share of that phase's contacts each (slabs near a dam's floor hold 5x those at its top)
        self.workers = max(1, int(workers))
        self.worker_first = ti.field(ti.i32, (2, self.workers + 1))
        self.label_big = ti.field(ti.i32, P)                  # 1: label of a big cluster
        self.particle_slab = ti.field(ti.i32, P)              # slab of particle i (-1: not big)
        nb = max(1, (P + _BOUNDS_BLOCK - 1) // _BOUNDS_BLOCK)
        self.block_lo = ti.Vector.field(3, real, nb)          # [m] per-block position bounds
        self.block_hi = ti.Vector.field(3, real, nb)
        self.block_radius = ti.field(real, nb)                # [m] per-block largest radius
        self.block_moments = ti.field(ti.f64, (nb, _MOMENTS))   # per-block sums for the axis choice
        self.sort_blocks = max(1, (C + SORT_BLOCK - 1) // SORT_BLOCK)
        self.block_count = ti.field(ti.i32, TASKS * self.sort_blocks)   # (task, block) counts, task-major
        self.task_start = ti.field(ti.i32, TASKS + 1)
        self.slab_contact = ti.field(ti.i32, C)               # contacts of big clusters by task
        self.order_task = ti.field(ti.i32, C)                 # task of contact_order[j] (-1: small cluster)
        self.slabs = ti.field(ti.i32, ())                     # slabs in use
        self.frame = ti.field(real, 3)                        # axis, lo [m], width [m] of the last build
        self.live = ti.field(ti.i32, ())                      # 1: this sweep met a live contact
        self.scan = PrefixScan(TASKS * self.sort_blocks)
        self._counts = Counts(self.block_count)
        self.built = None                                     # (id(clusters), build_serial) ordered

    # ---------------------------------------------------------------- the order
    @ti.func
    def task_of(self, contacts, k):
        a = contacts.contact_a[k]
        b = contacts.contact_b[k]
        sa = self.particle_slab[a]
        task = sa
        if b >= 0:
            sb = self.particle_slab[b]
            task = ti.min(sa, sb)
            if ti.abs(sa - sb) > 1:
                task = MAX_SLABS
        return task

    @ti.kernel
    def _frame(self, state: ti.template(), model: ti.template(), clusters: ti.template()):
        n = state.particle_count[None]
        for i in range(n):
            self.label_big[i] = 0
        for c in range(clusters.cluster_count[None]):
            if clusters.cluster_contact_count[c] > self.big_cluster:
                self.label_big[clusters.cluster_root[c]] = 1
        big = ti.cast(3.0e38 if ti.static(self.real == ti.f32) else 1.0e300, self.real)
        nb = (n + _BOUNDS_BLOCK - 1) // _BOUNDS_BLOCK
        for blk in range(nb):                     # bounds and (index, position) moments of the
            lo = ti.Vector([big, big, big], self.real)   # big clusters' particles, per block
            hi = -lo
            r = ti.cast(0.0, self.real)
            acc = ti.Vector.zero(ti.f64, _MOMENTS)
            for i in range(blk * _BOUNDS_BLOCK, ti.min(n, (blk + 1) * _BOUNDS_BLOCK)):
                if self.label_big[clusters.particle_cluster[i]] == 1:
                    lo = ti.min(lo, state.particle_x[i])
                    hi = ti.max(hi, state.particle_x[i])
                    r = ti.max(r, model.particle_radius[i])
                    fi = ti.cast(i, ti.f64)
                    xi = ti.cast(state.particle_x[i], ti.f64)
                    acc[0] += 1.0
                    acc[1] += fi
                    acc[2] += fi * fi
                    for d in ti.static(range(3)):
                        acc[3 + d] += xi[d]
                        acc[6 + d] += xi[d] * xi[d]
                        acc[9 + d] += fi * xi[d]
            self.block_lo[blk] = lo
            self.block_hi[blk] = hi
            self.block_radius[blk] = r
            for e in ti.static(range(_MOMENTS)):
                self.block_moments[blk, e] = acc[e]
        ti.loop_config(serialize=True)
        for _ in range(1):                        # the slab axis and width
            lo = ti.Vector([big, big, big], self.real)
            hi = -lo
            r = ti.cast(0.0, self.real)
            acc = ti.Vector.zero(ti.f64, _MOMENTS)
            for blk in range(nb):
                lo = ti.min(lo, self.block_lo[blk])
                hi = ti.max(hi, self.block_hi[blk])
                r = ti.max(r, self.block_radius[blk])
                for e in ti.static(range(_MOMENTS)):
                    acc[e] += self.block_moments[blk, e]
            # The axis the particle order follows most closely (largest |correlation| of index
            # and coordinate), among those at least AXIS_EXTENT of the largest extent: a
            # slab's particles then lie close in memory (a dam break's column is tallest in y,
            # but its lattice is numbered x first: x slabs swept 1.5x faster than y slabs).
            widest = ti.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2])
            axis = 0
            best = -1.0
            cnt = ti.max(acc[0], 1.0)
            var_i = acc[2] / cnt - (acc[1] / cnt) ** 2
            for d in ti.static(range(3)):
                var_d = acc[6 + d] / cnt - (acc[3 + d] / cnt) ** 2
                cov = acc[9 + d] / cnt - (acc[1] / cnt) * (acc[3 + d] / cnt)
                corr = 0.0
                if var_i > 0 and var_d > 0:
                    corr = ti.abs(cov) / ti.sqrt(var_i * var_d)
                if hi[d] - lo[d] >= AXIS_EXTENT * widest and corr > best:
                    best = corr
                    axis = d
            extent = hi[axis] - lo[axis]
            slabs = 0
            width = WIDTH_RADII * r
            if extent >= 0:                       # some particle is in a big cluster
                width = ti.max(width, extent / (MAX_SLABS - 1))
                slabs = ti.min(ti.cast(ti.floor(extent / width), ti.i32) + 1, MAX_SLABS)
            self.slabs[None] = slabs
            self.frame[0] = ti.cast(axis, self.real)
            self.frame[1] = lo[axis]
            self.frame[2] = width
        for i in range(n):
            s = -1
            if self.label_big[clusters.particle_cluster[i]] == 1:
                axis = ti.cast(self.frame[0], ti.i32)
                s = ti.cast(ti.floor((state.particle_x[i][axis] - self.frame[1]) / self.frame[2]), ti.i32)
                s = ti.max(0, ti.min(s, self.slabs[None] - 1))
            self.particle_slab[i] = s

    @ti.func
    def _blocks(self, clusters: ti.template(), m, write: ti.template()):
        """The counting sort's per-block pass (a top-level loop): each block of SORT_BLOCK
        positions counts its contacts per task (``write`` False) or, after the scan, stores
        them at its cursor (True).  Entry ``task * NB + block`` is this block's alone, so a
        plain load and store (``+=`` would be an atomic)."""
        NB = ti.static(self.sort_blocks)
        for u in range((m + SORT_BLOCK - 1) // SORT_BLOCK * SPREAD):
            if u % SPREAD == 0:
                blk = u // SPREAD
                for j in range(blk * SORT_BLOCK, ti.min(m, (blk + 1) * SORT_BLOCK)):
                    task = self.order_task[j]
                    if task >= 0:
                        e = task * NB + blk
                        if ti.static(write):
                            self.slab_contact[self.block_count[e]] = clusters.contact_order[j]
                        self.block_count[e] = self.block_count[e] + 1

    @ti.kernel
    def _count(self, contacts: ti.template(), clusters: ti.template(), m: ti.i32):
        NB = ti.static(self.sort_blocks)
        for t in range(TASKS * NB):
            self.block_count[t] = 0
        for j in range(m):
            k = clusters.contact_order[j]
            task = -1
            if self.particle_slab[contacts.contact_a[k]] >= 0:
                task = self.task_of(contacts, k)
            self.order_task[j] = task
        self._blocks(clusters, m, False)

    @ti.kernel
    def _scatter(self, contacts: ti.template(), clusters: ti.template(), m: ti.i32):
        NB = ti.static(self.sort_blocks)
        for t in range(TASKS):
            self.task_start[t] = self.block_count[t * NB]
        self.task_start[TASKS] = self.scan.total[0]
        ti.loop_config(serialize=True)
        for p in range(2):                        # each worker's share of a phase's contacts
            W = ti.static(self.workers)
            slabs_p = (self.slabs[None] - p + 1) // 2     # slabs of parity p: t = p + 2 q
            total = 0
            for q in range(slabs_p):
                total += self.task_start[p + 2 * q + 1] - self.task_start[p + 2 * q]
            w = 0
            run = 0
            self.worker_first[p, 0] = 0
            for q in range(slabs_p):
                # slab q goes to the first worker whose share its first contact falls in
                while w < W - 1 and run * W >= (w + 1) * total:
                    w += 1
                    self.worker_first[p, w] = q
                run += self.task_start[p + 2 * q + 1] - self.task_start[p + 2 * q]
            while w < W - 1:
                w += 1
                self.worker_first[p, w] = slabs_p
            self.worker_first[p, W] = slabs_p
        self._blocks(clusters, m, True)

    def build(self, state, model, contacts, clusters) -> None:
        """The slab order of the last ``clusters.build`` (positions: ``state.particle_x``)."""
        m = clusters.contact_stored
        self._frame(state, model, clusters)
        self._count(contacts, clusters, m)
        self.scan.exclusive(self._counts, TASKS * self.sort_blocks)
        self._scatter(contacts, clusters, m)
        self.built = (id(clusters), clusters.build_serial)

    def ensure(self, state, model, contacts, clusters) -> None:
        if self.built != (id(clusters), clusters.build_serial):
            self.build(state, model, contacts, clusters)

    # ---------------------------------------------------------------- one sweep
    @ti.func
    def _sweep_runs(self, gs: ti.template(), op: ti.template(), state: ti.template(), model: ti.template(),
                    contacts: ti.template(), clusters: ti.template(), extra: ti.template(), lo, hi,
                    lanes: ti.template()):
        """Runs [lo[s], hi[s]) of ``slab_contact`` for s < ``lanes``, one contact of each in turn
        (runs of different slabs of one parity share no particle: their updates commute, so
        this is one run after another, bit for bit); sets ``op.hits`` (until-settled ops) and
        ``live``."""
        longest = 0
        for s in ti.static(range(lanes)):
            longest = ti.max(longest, hi[s] - lo[s])
        hits = 0
        live = 0
        for i in range(longest):
            for s in ti.static(range(lanes)):
                j = lo[s] + i
                if j < hi[s]:
                    k = self.slab_contact[j]
                    if gs.label_live[clusters.particle_cluster[contacts.contact_a[k]]] == 1:
                        live = 1
                        hits += op.apply(state, model, contacts, extra, k)
        if live == 1:
            self.live[None] = 1                    # every writer stores 1
        if ti.static(op.until_settled):
            if hits > 0:
                op.hits[None] = 1

    @ti.func
    def sweep_task(self, gs: ti.template(), op: ti.template(), state: ti.template(), model: ti.template(),
                   contacts: ti.template(), clusters: ti.template(), extra: ti.template(), t):
        """Task t's contacts in order; sets ``op.hits`` (until-settled ops) and ``live``."""
        self._sweep_runs(gs, op, state, model, contacts, clusters, extra, ti.Vector([self.task_start[t]]),
                         ti.Vector([self.task_start[t + 1]]), 1)

    @ti.func
    def sweep_tasks(self, gs: ti.template(), op: ti.template(), state: ti.template(), model: ti.template(),
                    contacts: ti.template(), clusters: ti.template(), extra: ti.template(), p, q0, q1,
                    lanes: ti.template()):
        """Slabs t = p + 2 q for q in [q0, q1), at most ``lanes`` of them, of one parity:
        each in its own order, one contact of each in turn (``LANES``: the same updates as
        ``sweep_task`` on each in turn, so the same bits); sets ``op.hits`` and ``live``."""
        lo = ti.Vector.zero(ti.i32, lanes)
        hi = ti.Vector.zero(ti.i32, lanes)
        for s in ti.static(range(lanes)):
            if q0 + s < q1:
                t = p + 2 * (q0 + s)
                lo[s] = self.task_start[t]
                hi[s] = self.task_start[t + 1]
        self._sweep_runs(gs, op, state, model, contacts, clusters, extra, lo, hi, lanes)


__all__ = ["BIG_CLUSTER", "LANES", "MAX_SLABS", "SPREAD", "SlabOrder"]
