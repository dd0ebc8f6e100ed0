"""Broad phase: a two-level uniform grid rebuilt every step by counting sort.

Each particle is placed at the *midpoint of its step* relative to a frame velocity c,
``m_i = x_i + h (v_i - c) / 2``, with an *extent*
``e_i = r_i + h |v_i - c| / 2 + margin / 2 + rho_i + tol_i``: the radius, half the distance it
moves in the step relative to c, half the contact margin, the narrow phase's speculative
extent ``rho_i`` (``build(reach=...)``, default 0) and a rounding allowance
``tol_i = 16 eps (|x_i| + h |v_i - c|)``.  The candidate test is

    |m_i - m_j| <= e_i + e_j                                                 (candidate test)

and every pair the narrow phase can accept passes it.  With p = x_a - x_b, n = p / |p|,
d = h (v_a - v_b) and A = r_a + r_b + reach_ab + margin (reach_ab <= rho_a + rho_b), the
narrow phase's test is ``|p| + min(0, d . n) <= A``, and m_a - m_b = p + d / 2 (c cancels).
Split d / 2 into u n along n and w across it (u^2 + w^2 = |d|^2 / 4): the test gives
``-|u| <= |p| + u <= A + |u|``, so ``|p + d/2|^2 = (|p| + u)^2 + w^2 <= (A + |u|)^2 + w^2 <=
(A + |d| / 2)^2`` (as ``|u| <= |d| / 2``), and ``|d| <= h |v_a - c| + h |v_b - c|``.  The
pairs "off" accepts (overlapping at the step's start or end, within the margin) and the TOIs
"on" finds (touching inside the step) pass it alike: every point of a particle's sweep lies
within ``r + h |v - c| / 2`` of m.  Centring the sweep halves the displacement term of the
extents (the grid had ``e = r + h |v - c| + ...`` around x_i until 2026-12-21), so the cells
of fast particles hold an eighth of the volume.  The grid reports every pair that passes the
test, exactly once, and no other (tests compare with the brute-force references in
``sim.reference_pairs``).

Frame (Galilean invariance of the cost).  The paper's displacement pruning (§5) uses the
absolute displacement ``h |v_i|`` (c = 0): a block translating at 5 m/s then gets cells sized
for 5 m/s although nothing in it moves relative to anything else.  Each build takes the
cheaper of two frames, measured on the device: c = 0 (the colliders' frame) and c = the
mid-range of the velocities per axis, ``(min v + max v) / 2``; it keeps the one with the
smaller sum of relative speeds.  The choice changes which pairs are *candidates*, never which
are contacts (the narrow phase's test is exact).  It may change which particle of a pair owns
it, and with that which of the narrow phase's two inlined copies of the pair test (an owner's
list, or a grid scan again for owners of more than ``OWNER_LIST``) writes the contact: the same
values up to the last bit, since Taichi's fast math rounds the two copies differently (an
impact time 1 ulp apart in f32 under another split ratio; docs/benchmarks.md, "The fountain's
pool step").  Each configuration is deterministic.

Levels (mixed radii stay exact and bounded in memory).  The cell size of level 0 is
``c0 = 2 min(e_max, split_ratio * e_min)`` (never below ``cell_size_hint``); particles with
``e_i <= c0 / 2`` are *small* and live in level 0, the others are *large* and live in level
1, whose cell size is ``c1 = max(2 e_max, c0)``.  Every particle is in exactly one cell of
one level, so ``cell_entries`` never needs more than ``capacity`` slots.  Pairs:

* small–small: found in the level-0 half shell (own cell with the lower index as owner, and
  the 13 lexicographically forward neighbour cells);
* small–large: the small particle scans the 27 level-1 cells around it
  (``e_small + e_large <= c1``);
* large–large: the level-1 half shell, as for small–small.

With uniform radii and speeds every particle is small and level 1 is empty (and skipped).
The cell sizes are recomputed **every step** on the device (from reductions of the extents;
no host round trip), so a grid sized once serves a calm pile and a fast gas alike.

Cells.  ``dense`` cells index a bounded domain box (``(cx * ny + cy) * nz + cz``; particles
outside the box are clamped into the border cells, which only merges cells and so keeps the
search exact); when the cell count would exceed ``cell_budget`` the cell size grows until it
fits.  ``hashed`` cells map integer cell coordinates through a hash onto a table of
``2^k >= 2 * count`` slots per level (memory follows the particles, not the box); colliding
cells are told apart by re-deriving each entry's cell coordinates.  A hashed grid's level
is *dense over the occupied box* instead whenever the box of the midpoints at that level's
cell size has at most ``box_budget`` cells (default: the table's slots): chosen on the
device per build, it scans rows as a dense grid does (no hash, no per-entry cell check).
A far outlier, or a sparse gas in a large box, sends the level back to hashing.

Entries carry a copy of their particle's midpoint and extent (``entry_sphere``, written by
the cell sort), so the scans read them in entry order rather than at random particle indices.

Counting sort per level: atomic counts per cell, a parallel blocked prefix sum (block sums in
parallel, a short serial scan over the ``cells / 1024`` block totals, offsets added in
parallel) into ``cell_start``, then an atomic scatter into ``cell_entries`` and a sort of each
cell's entries by particle index, so the entry order (and the pair visit order) is the same
in every run and for every thread count.  (Atomics in single, non-nested loops are correct on
Vulkan/lavapipe; outputs found inside the nested cell loops are written through
``OwnerScan``, never through an atomic counter.)

The paper has no grid: its §5 tests all n(n-1)/2 pairs (kept in ``sim.reference_pairs``).
"""

import numpy as np
import taichi as ti

from .runtime import data_oriented, serial_loops
from .scan import Counts, PrefixScan

SCAN_BLOCK = 1024  # cells per block of the parallel prefix sum
REDUCE_BLOCK = 1024  # particles per block of the extent kernel's reductions

def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


@data_oriented
class Grid:
    """Two-level uniform grid (dense or hashed cells), allocated once from capacities."""

    def __init__(self, capacity: int, real, domain_min=None, domain_max=None,
                 cell_size_hint: float | None = None, hashed: bool | None = None,
                 cell_budget: int | None = None, split_ratio: float = 2.0, box_budget: int | None = None):
        self.capacity = int(capacity)
        self.real = real
        self.serial = serial_loops(self.capacity)   # light loops on one thread (sim.runtime)
        bounded = domain_min is not None and domain_max is not None
        self.cell_budget = int(cell_budget or self.default_budget(self.capacity))
        if hashed is None:
            hashed = self.chooses_hashed(self.capacity, domain_min, domain_max, cell_size_hint, self.cell_budget)
        if not hashed and not bounded:
            raise ValueError("a dense grid needs domain_min and domain_max")
        self.hashed = bool(hashed)
        self.split_ratio = float(split_ratio)
        self.cell_size_min = float(cell_size_hint or 0.0)
        self.box_lo = ti.Vector.field(3, real, ())          # [m] a dense grid's box (``set_domain``)
        self.box_hi = ti.Vector.field(3, real, ())
        self.set_domain(domain_min, domain_max)
        self.slot_count = self.cell_budget if not self.hashed else max(64, 2 * _next_pow2(self.capacity))
        if self.hashed and box_budget is not None:   # room for the dense box asked for
            self.slot_count = max(self.slot_count, _next_pow2(int(box_budget)))
        self.block_count = (self.slot_count + SCAN_BLOCK - 1) // SCAN_BLOCK
        # hashed grids: a level is dense over the box its particles occupy when that box
        # fits this many cells (the slots the hash table has anyway; module docstring)
        self.box_budget = int(self.slot_count if box_budget is None else min(box_budget, self.slot_count)) \
            if self.hashed else 0
        n, s = self.capacity, self.slot_count
        # per particle
        self.particle_extent = ti.field(real, n)            # [m] r + h|v - c|/2 + margin/2 + rho + tol, (capacity,)
        self.particle_mid = ti.Vector.field(3, real, n)     # [m] x + h (v - c) / 2: where the grid holds i, (capacity, 3)
        self.particle_level = ti.field(ti.i32, n)           # 0 small, 1 large, (capacity,)
        self.particle_cell = ti.field(ti.i32, n)            # cell id in its level, (capacity,)
        # integer cell coordinates in both levels, stored once per build so that every kernel
        # sees the same cell for a particle (fast-math may round x / c differently per kernel)
        self.particle_cell_q = ti.Vector.field(3, ti.i32, (2, n))   # (2, capacity, 3)
        # per level (2 levels)
        self.cell_count = ti.field(ti.i32, (2, s))          # particles per cell, (2, slot_count)
        self.cell_start = ti.field(ti.i32, (2, s))          # first entry of the cell, (2, slot_count)
        self.cell_cursor = ti.field(ti.i32, (2, s))         # scatter cursor, (2, slot_count)
        # the stamp of the last incremental detection with a changed particle in the cell or
        # next to it (stamp_neighbourhood; a filtered visitor skips the owners elsewhere)
        self.cell_stamp = ti.field(ti.i32, (2, s))          # (2, slot_count)
        self.cell_held_stamp = ti.field(ti.i32, (2, s))     # the same, changed particle in the cell itself
        self.cell_entries = ti.field(ti.i32, (2, n))        # particle ids sorted by cell, (2, capacity)
        # (mid, extent) of each entry, level 0's entries then level 1's (_sort_cells_pass)
        self.entry_sphere = ti.Vector.field(4, real, n)     # [m] (capacity, 4)
        self.cell_scan = PrefixScan(s, rows=2, block=SCAN_BLOCK, serial=self.serial)   # cell_count -> cell_start
        self._cell_counts = Counts(self.cell_count, self.cell_start, self.cell_cursor)
        self.level_cell_size = ti.field(real, 2)            # [m] c0, c1
        self.level_dense = ti.field(ti.i32, 2)              # 1: dense cells (domain or occupied box), 0: hashed
        self.level_origin = ti.Vector.field(3, real, 2)     # [m] corner of a dense level's box
        self.mid_lo = [ti.field(real, ()) for _ in range(3)]   # [m] box of the midpoints, per axis
        self.mid_hi = [ti.field(real, ()) for _ in range(3)]   #     (0-d: Taichi reduces per thread)
        self.level_dims = ti.Vector.field(3, ti.i32, 2)     # dense cells per axis
        self.level_cell_total = ti.field(ti.i32, 2)         # cells in use per level (<= slot_count)
        self.level_count = ti.field(ti.i32, 2)              # particles per level
        self.extent_max = ti.field(real, ())                # [m]
        self.extent_min = ti.field(real, ())                # [m]
        self.particle_total = ti.field(ti.i32, ())          # particles in the last build
        self.velocity_lo = ti.field(real, 3)                # [m/s] per-axis velocity range
        self.velocity_hi = ti.field(real, 3)
        self.frame_sum = ti.field(real, 2)                  # [m/s] sum |v| (c = 0), sum |v - mid|
        self.frame_velocity = ti.Vector.field(3, real, ())  # [m/s] c of the last build
        blocks = max(1, (n + REDUCE_BLOCK - 1) // REDUCE_BLOCK)
        self.block_lo = ti.Vector.field(3, real, blocks)    # [m/s] per-block velocity range
        self.block_hi = ti.Vector.field(3, real, blocks)
        self.block_sum = ti.field(real, (blocks, 2))        # [m/s] per-block sums of both frames
        self.no_reach = ti.field(real, n)                   # zero speculative extent (build default)

    def set_domain(self, domain_min, domain_max) -> None:
        """The box a dense grid covers (a field: another domain of the same kind needs no new
        kernel; ``chooses_hashed`` says whether it is)."""
        bounded = domain_min is not None and domain_max is not None
        self.box_lo[None] = tuple(float(v) for v in (domain_min if bounded else (0.0, 0.0, 0.0)))
        self.box_hi[None] = tuple(float(v) for v in (domain_max if bounded else (1.0, 1.0, 1.0)))

    @staticmethod
    def default_budget(capacity: int) -> int:
        return max(4096, 4 * _next_pow2(capacity))

    @staticmethod
    def chooses_hashed(capacity: int, domain_min, domain_max, cell_size_hint, cell_budget: int | None = None) -> bool:
        """The grid's default kind (compiled in): dense only where a bounded box at the hinted
        cell size fits the cell budget, else hashed."""
        if domain_min is None or domain_max is None or not cell_size_hint:
            return True
        span = np.asarray(domain_max, float) - np.asarray(domain_min, float)
        cells = np.prod(np.maximum(1, np.ceil(span / float(cell_size_hint))))
        return bool(cells > (cell_budget or Grid.default_budget(capacity)))

    # ------------------------------------------------------------------ cell maths (funcs)
    @ti.func
    def _dense(self, lvl):
        """1 where level lvl has dense cells: every level of a dense grid (known at compile
        time), a hashed grid's where its occupied box fitted (``level_dense``)."""
        d = 1
        if ti.static(self.hashed):
            d = self.level_dense[lvl]
        return d

    @ti.func
    def cell_coord(self, lvl, x):
        """Integer cell coordinates of point x in level lvl (dense: clamped into the box)."""
        c = self.level_cell_size[lvl]
        q = ti.Vector([0, 0, 0])
        if self._dense(lvl):
            q = ti.floor((x - self.level_origin[lvl]) / c).cast(ti.i32)
            q = ti.max(0, ti.min(q, self.level_dims[lvl] - 1))
        else:
            q = ti.floor(x / c).cast(ti.i32)
        return q

    @ti.func
    def cell_id(self, lvl, q):
        """Slot of cell q in level lvl: dense linear index, or hash modulo the level's table."""
        dims = self.level_dims[lvl]
        cid = (q[0] * dims[1] + q[1]) * dims[2] + q[2]
        if ti.static(self.hashed):
            if not self.level_dense[lvl]:
                # unsigned arithmetic: wrapping is defined (signed overflow let the Vulkan
                # driver's optimiser assume no wrap, and it then mis-hashed inside loops); the
                # table has 2^k slots, so the modulo is a mask (a division cost ~1/3 of a lookup)
                qu = ti.cast(q, ti.u32)
                hsh = (qu[0] * ti.u32(73856093)) ^ (qu[1] * ti.u32(19349663)) ^ (qu[2] * ti.u32(83492791))
                cid = ti.cast(hsh & ti.cast(self.level_cell_total[lvl] - 1, ti.u32), ti.i32)
        return cid

    @ti.func
    def _neighbour(self, o):
        """Offset of neighbour o in 0..26 of a cell (o = 13: the cell itself; 14..26 the
        lexicographically forward ones)."""
        return ti.Vector([o // 9 - 1, (o // 3) % 3 - 1, o % 3 - 1])

    @ti.func
    def cell_valid(self, lvl, q):
        ok = True
        if ti.static(not self.hashed):
            dims = self.level_dims[lvl]
            ok = (q >= 0).all() and (q < dims).all()
        return ok

    @ti.func
    def _cells_wanted(self, lvl, i, c0, c1, visitor: ti.template()):
        """Whether owner i scans cells [c0, c1] of level lvl: a filtered visitor's unchanged
        owner only those that hold a changed particle (``cell_held_stamp``)."""
        want = True
        if ti.static(getattr(visitor, "filtered", False)):
            if not visitor.changed(i):
                want = False
                stamp = visitor.stamp()
                for c in range(c0, c1 + 1):
                    if self.cell_held_stamp[lvl, c] == stamp:
                        want = True
        return want

    @ti.func
    def _scan_cell(self, lvl, i, q, owner_only, visitor: ti.template()):
        """Visit candidates j in cell q of level lvl (only j > i when owner_only)."""
        if self.cell_valid(lvl, q):
            cid = self.cell_id(lvl, q)
            if self._cells_wanted(lvl, i, cid, cid, visitor):
                start = self.cell_start[lvl, cid]
                xi = self.particle_mid[i]
                ei = self.particle_extent[i]
                base = lvl * self.level_count[0]
                for k in range(start, start + self.cell_count[lvl, cid]):
                    j = self.cell_entries[lvl, k]
                    take = j != i                     # all of a forward cell / other level
                    if owner_only:
                        take = j > i                  # own cell: the lower index owns the pair
                    if take and self._near(xi, ei, base + k):
                        # a hashed slot may be shared by another cell: not ours (only hashed
                        # levels come here, dense ones scan rows); tested second, as it reads
                        # particle j's own row
                        if (self.particle_cell_q[lvl, j] == q).all():
                            visitor.visit(i, j)

    @ti.func
    def _near(self, xi, ei, e):
        """The candidate test of i (midpoint xi, extent ei) and flat entry e (entry k of level
        lvl: e = k + lvl * level_count[0]), read from the entry's copy of its midpoint and
        extent (``entry_sphere``, in entry order rather than at random particle indices: the
        100k dam's pair count took 0.85x the time) and squared (no square root per entry; the
        same test up to rounding, which the extents' tol covers)."""
        p = self.entry_sphere[e]
        d = xi - ti.Vector([p[0], p[1], p[2]])
        s = ei + p[3]
        return d.dot(d) <= s * s

    @ti.func
    def _scan_entries(self, lvl, i, k0, k1, owner_only, visitor: ti.template()):
        """Visit candidates j in entries [k0, k1) of level lvl (dense rows: no cell check)."""
        xi = self.particle_mid[i]
        ei = self.particle_extent[i]
        base = lvl * self.level_count[0]
        for k in range(k0, k1):
            j = self.cell_entries[lvl, k]
            take = j != i
            if owner_only:
                take = j > i
            if take and self._near(xi, ei, base + k):
                visitor.visit(i, j)

    @ti.func
    def _scan_rows(self, lvl, i, q, owner_only, visitor: ti.template()):
        """Dense grid: cells are contiguous along z, so each (dx, dy) row of up to 3 cells is
        one contiguous entry range.  Half shell: rows (dx, dy) after (0, 0) in full, and in
        the own row the own cell (j > i) and the cell at dz = +1; all 9 rows otherwise."""
        dims = self.level_dims[lvl]
        r_first = 0
        if owner_only:
            r_first = 4
        for rr in range(r_first, 9):
            cx = q[0] + rr // 3 - 1
            cy = q[1] + rr % 3 - 1
            if 0 <= cx < dims[0] and 0 <= cy < dims[1]:
                zlo = ti.max(q[2] - 1, 0)
                zhi = ti.min(q[2] + 1, dims[2] - 1)
                if owner_only and rr == 4:
                    own = self.cell_id(lvl, q)
                    if self._cells_wanted(lvl, i, own, own, visitor):
                        st = self.cell_start[lvl, own]
                        self._scan_entries(lvl, i, st, st + self.cell_count[lvl, own], True, visitor)
                    zlo = q[2] + 1
                if zlo <= zhi:
                    c0 = self.cell_id(lvl, ti.Vector([cx, cy, zlo]))
                    c1 = self.cell_id(lvl, ti.Vector([cx, cy, zhi]))
                    if self._cells_wanted(lvl, i, c0, c1, visitor):
                        self._scan_entries(lvl, i, self.cell_start[lvl, c0],
                                           self.cell_start[lvl, c1] + self.cell_count[lvl, c1], False, visitor)

    @ti.func
    def for_each_candidate(self, i, visitor: ti.template()):
        """Call ``visitor.visit(i, j)`` for every candidate pair owned by particle i.

        Every unordered pair {i, j} passing the candidate test is visited exactly once, from
        one of its two particles (which one depends on the levels; callers sort a, b).
        Candidates are tested at the grid's own midpoints (``particle_mid``); the visitor
        reads the positions it needs.  The loops are runtime loops
        (not unrolled) so the visitor is inlined once: unrolling 2 x 27 copies of a narrow
        phase test makes LLVM compile for minutes.  The visitor must not use atomics: on
        Vulkan/lavapipe an atomic in these nested loops drops iterations (use ``OwnerScan``).
        """
        li = self.particle_level[i]
        if self._owner_wanted(i, li, visitor):
            self._owner_scan(i, li, visitor)

    @ti.func
    def _owner_wanted(self, i, li, visitor: ti.template()):
        """Whether owner i scans.  A *filtered* visitor (an incremental detection,
        ``NarrowPhase``) wants only pairs with a changed particle: an unchanged owner scans
        only where ``stamp_neighbourhood`` stamped one of the cells it scans from (its own
        level-0 cell, if small, and its level-1 cell)."""
        want = True
        if ti.static(getattr(visitor, "filtered", False)):
            if not visitor.changed(i):
                stamp = visitor.stamp()
                want = self.cell_stamp[1, self.cell_id(1, self.particle_cell_q[1, i])] == stamp
                if li == 0 and not want:
                    want = self.cell_stamp[0, self.cell_id(0, self.particle_cell_q[0, i])] == stamp
        return want

    @ti.func
    def stamp_neighbourhood(self, i, stamp):
        """Stamp the 27 cells around particle i's cell in its own level: an owner whose scan
        can meet i as a candidate scans from one of them (a small owner scans level 0 and 1
        around its own cells, a large one level 1; each within one cell)."""
        lvl = self.particle_level[i]
        q = self.particle_cell_q[lvl, i]
        self.cell_held_stamp[lvl, self.particle_cell[i]] = stamp
        for o in range(27):
            qq = q + self._neighbour(o)
            ok = True
            if self._dense(lvl):                 # no neighbour past a dense box's faces
                ok = (qq >= 0).all() and (qq < self.level_dims[lvl]).all()
            if ok:
                self.cell_stamp[lvl, self.cell_id(lvl, qq)] = stamp

    @ti.func
    def _owner_scan(self, i, li, visitor: ti.template()):
        for lvl in ti.static(range(2)):
            # level 0 holds small particles only: a large i finds smalls from their side
            scan = li == 0
            owner_only = True
            if ti.static(lvl == 1):
                scan = self.level_count[1] > 0
                owner_only = li == 1
            if scan:
                if self._dense(lvl):
                    self._scan_rows(lvl, i, self.particle_cell_q[lvl, i], owner_only, visitor)
                elif ti.static(self.hashed):
                    q = self.particle_cell_q[lvl, i]
                    # same-level pairs: half shell. The own cell (o = 13, offset 0) with j > i,
                    # and the 13 lexicographically forward neighbours (o = 14..26) with every j:
                    # a pair in cells A != B is seen only from the cell that has the other one
                    # forward.  Small i vs large j (other level): all 27 cells.
                    o_first = 13
                    if not owner_only:
                        o_first = 0
                    for o in range(o_first, 27):
                        self._scan_cell(lvl, i, q + self._neighbour(o), owner_only and o == 13, visitor)

    # ------------------------------------------------------------------ build passes (one kernel: _build_kernel)
    @ti.func
    def _extent_pass(self, x: ti.template(), v: ti.template(), radius: ti.template(),
                       count: ti.template(), reach: ti.template(), h: ti.f64, margin: ti.f64):
        # The reductions run in fixed blocks of REDUCE_BLOCK particles (one thread each, then
        # one thread over the blocks): float atomics on a few shared addresses serialise the
        # threads (measured on 108k particles: ~5 ms a build with atomics, ~0.5 ms blocked),
        # and the fixed order makes the sums the same in every run and for every thread count.
        hh = ti.cast(h, self.real)
        half_margin = ti.cast(0.5 * margin, self.real)
        n = count[None]
        nb = (n + REDUCE_BLOCK - 1) // REDUCE_BLOCK
        big = 3.0e38 if ti.static(self.real == ti.f32) else 1.0e300
        ti.loop_config(serialize=self.serial)
        for b in range(nb):                      # per block: velocity range and sum |v|
            lo = ti.Vector([big, big, big], self.real)
            hi = -lo
            total = ti.cast(0.0, self.real)
            for i in range(b * REDUCE_BLOCK, ti.min(n, (b + 1) * REDUCE_BLOCK)):
                lo = ti.min(lo, v[i])
                hi = ti.max(hi, v[i])
                total += v[i].norm()
            self.block_lo[b] = lo
            self.block_hi[b] = hi
            self.block_sum[b, 0] = total
        ti.loop_config(serialize=True)
        for _ in range(1):                       # candidate frame: the per-axis mid-range
            lo = ti.Vector([big, big, big], self.real)
            hi = -lo
            total = ti.cast(0.0, self.real)
            for b in range(nb):
                lo = ti.min(lo, self.block_lo[b])
                hi = ti.max(hi, self.block_hi[b])
                total += self.block_sum[b, 0]
            for d in ti.static(range(3)):
                self.velocity_lo[d] = lo[d]
                self.velocity_hi[d] = hi[d]
            self.frame_sum[0] = total
            self.frame_velocity[None] = 0.5 * (lo + hi)
        ti.loop_config(serialize=self.serial)
        for b in range(nb):                      # cost of the mid-range frame: sum |v - mid|
            mid = self.frame_velocity[None]
            total = ti.cast(0.0, self.real)
            for i in range(b * REDUCE_BLOCK, ti.min(n, (b + 1) * REDUCE_BLOCK)):
                total += (v[i] - mid).norm()
            self.block_sum[b, 1] = total
        ti.loop_config(serialize=True)
        for _ in range(1):                       # keep the mid-range only where it is cheaper
            total = ti.cast(0.0, self.real)
            for b in range(nb):
                total += self.block_sum[b, 1]
            self.frame_sum[1] = total
            if self.frame_sum[1] >= self.frame_sum[0]:
                self.frame_velocity[None] = ti.Vector.zero(self.real, 3)
        eps = ti.static(2.0 ** -52 if self.real == ti.f64 else 2.0 ** -23)
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            u = hh * (v[i] - self.frame_velocity[None])     # the step's displacement relative to c
            mid = x[i] + 0.5 * u
            self.particle_mid[i] = mid
            if ti.static(self.hashed):                      # the occupied box (a dense level's)
                for d in ti.static(range(3)):
                    ti.atomic_min(self.mid_lo[d][None], mid[d])
                    ti.atomic_max(self.mid_hi[d][None], mid[d])
            s = u.norm()
            e = radius[i] + 0.5 * s + half_margin + reach[i] + 16.0 * eps * (x[i].norm() + s)
            self.particle_extent[i] = e
            ti.atomic_max(self.extent_max[None], e)   # 0-d targets: Taichi reduces per thread
            ti.atomic_min(self.extent_min[None], e)

    @ti.func
    def _reset_pass(self, count: ti.template()):
        self.extent_max[None] = 0.0
        big = 3.0e38 if ti.static(self.real == ti.f32) else 1.0e300
        self.extent_min[None] = big
        for d in ti.static(range(3)):
            self.velocity_lo[d] = big
            self.velocity_hi[d] = -big
            self.mid_lo[d][None] = big
            self.mid_hi[d][None] = -big
        for f in ti.static(range(2)):
            self.frame_sum[f] = 0.0
        self.particle_total[None] = count[None]
        for lvl in ti.static(range(2)):
            self.level_count[lvl] = 0

    @ti.func
    def _plan_pass(self, cell_size_min: ti.f64):
        # one thread: choose the cell sizes of both levels (and dense dims under the budget)
        ti.loop_config(serialize=True)
        for _ in range(1):
            e_max = ti.max(self.extent_max[None], 1e-30)
            e_min = ti.min(self.extent_min[None], e_max)
            c0 = ti.max(2.0 * ti.min(e_max, self.split_ratio * e_min), ti.cast(cell_size_min, self.real))
            c1 = ti.max(2.0 * e_max, c0)
            cs = ti.Vector([c0, c1])
            for lvl in ti.static(range(2)):
                c = cs[lvl]
                if ti.static(not self.hashed):
                    span = self.box_hi[None] - self.box_lo[None]
                    dims = ti.max(1, ti.ceil(span / c).cast(ti.i32))
                    while dims[0] * dims[1] * dims[2] > self.cell_budget:
                        c *= 1.25
                        dims = ti.max(1, ti.ceil(span / c).cast(ti.i32))
                    self.level_dims[lvl] = dims
                    self.level_cell_total[lvl] = dims[0] * dims[1] * dims[2]
                    self.level_dense[lvl] = 1
                    self.level_origin[lvl] = self.box_lo[None]
                else:
                    # dense over the midpoints' box where it fits box_budget cells at c (its
                    # cells counted in floats first: a far outlier must not overflow i32),
                    # hashed otherwise (_table_pass sizes the table)
                    lo = ti.Vector([self.mid_lo[0][None], self.mid_lo[1][None], self.mid_lo[2][None]])
                    hi = ti.Vector([self.mid_hi[0][None], self.mid_hi[1][None], self.mid_hi[2][None]])
                    span = ti.max(hi - lo, 0.0)
                    per_axis = ti.floor(span / c) + 1.0
                    self.level_dense[lvl] = 0
                    if per_axis[0] * per_axis[1] * per_axis[2] <= ti.cast(self.box_budget, self.real):
                        dims = per_axis.cast(ti.i32)
                        self.level_dense[lvl] = 1
                        self.level_origin[lvl] = lo
                        self.level_dims[lvl] = dims
                        self.level_cell_total[lvl] = dims[0] * dims[1] * dims[2]
                if ti.static(lvl == 0):
                    c0 = c
                    c1 = ti.max(c1, c0)
                    cs[1] = c1
                self.level_cell_size[lvl] = c

    @ti.func
    def _classify_pass(self):
        half = 0.5 * self.level_cell_size[0]
        ti.loop_config(serialize=self.serial)
        for i in range(self.particle_total[None]):
            lvl = 0
            if self.particle_extent[i] > half:
                lvl = 1
            self.particle_level[i] = lvl
            ti.atomic_add(self.level_count[lvl], 1)

    @ti.func
    def _table_pass(self):
        # hashed: a table of 2^k >= 2 * count slots per level (memory follows the particles)
        ti.loop_config(serialize=True)
        for _ in range(1):
            if ti.static(self.hashed):
                for lvl in ti.static(range(2)):
                    if not self.level_dense[lvl]:
                        want = 64
                        while want < 2 * self.level_count[lvl] and want < self.slot_count:
                            want *= 2
                        self.level_cell_total[lvl] = ti.min(want, self.slot_count)

    @ti.func
    def _clear_pass(self):
        ti.loop_config(serialize=self.serial)
        for lvl, c in ti.ndrange(2, self.slot_count):
            if c < self.level_cell_total[lvl]:
                self.cell_count[lvl, c] = 0

    @ti.func
    def _count_pass(self):
        ti.loop_config(serialize=self.serial)
        for i in range(self.particle_total[None]):
            lvl = self.particle_level[i]
            m = self.particle_mid[i]
            q0 = self.cell_coord(0, m)
            q1 = self.cell_coord(1, m)
            self.particle_cell_q[0, i] = q0
            self.particle_cell_q[1, i] = q1
            q = q0
            if lvl == 1:
                q = q1
            cid = self.cell_id(lvl, q)
            self.particle_cell[i] = cid
            ti.atomic_add(self.cell_count[lvl, cid], 1)

    @ti.func
    def _cell_start_pass(self):
        # cell_start (and the scatter cursor) = exclusive prefix sum of cell_count, per level
        for lvl in ti.static(range(2)):
            self.cell_scan.exclusive_in_kernel(self._cell_counts, lvl, self.level_cell_total[lvl], 0)

    @ti.func
    def _scatter_pass(self):
        ti.loop_config(serialize=self.serial)
        for i in range(self.particle_total[None]):
            lvl = self.particle_level[i]
            k = ti.atomic_add(self.cell_cursor[lvl, self.particle_cell[i]], 1)
            self.cell_entries[lvl, k] = i

    @ti.func
    def _sort_cells_pass(self):
        # the atomic scatter leaves each cell's entries in a run-dependent order: sort them
        # by particle index (insertion sort, a cell holds a few particles) so that the pair
        # visit order, hence the contact order, is a function of the particle order only.
        # One thread per entry; the entry at its cell's start sorts the cell (loops over the
        # particles, not over the far larger cell table)
        n0 = self.level_count[0]
        ti.loop_config(serialize=self.serial)
        for e in range(self.particle_total[None]):
            lvl = 0
            k = e
            if e >= n0:
                lvl = 1
                k = e - n0
            s = self.cell_start[lvl, self.particle_cell[self.cell_entries[lvl, k]]]
            if s == k:
                c = self.particle_cell[self.cell_entries[lvl, k]]
                for p in range(s + 1, s + self.cell_count[lvl, c]):
                    v = self.cell_entries[lvl, p]
                    q = p
                    while q > s and self.cell_entries[lvl, ti.max(q - 1, 0)] > v:
                        self.cell_entries[lvl, q] = self.cell_entries[lvl, q - 1]
                        q -= 1
                    self.cell_entries[lvl, q] = v
                for p in range(s, s + self.cell_count[lvl, c]):     # the scans' copy, in entry order
                    j = self.cell_entries[lvl, p]
                    m = self.particle_mid[j]
                    self.entry_sphere[p + lvl * n0] = ti.Vector([m[0], m[1], m[2], self.particle_extent[j]])

    # ------------------------------------------------------------------ launcher
    def build(self, state, model, h: float, margin: float = 0.0, reach=None) -> None:
        """Rebuild the grid from positions at step start and the step's relative displacement
        h (v - c); ``reach``: a per-particle field of extra extent (the narrow phase's
        ``particle_reach``), or None for none."""
        self._build_kernel(state.particle_x, state.particle_v, model.particle_radius, state.particle_count,
                           self.no_reach if reach is None else reach, float(h), float(margin), self.cell_size_min)

    @ti.kernel
    def _build_kernel(self, x: ti.template(), v: ti.template(), radius: ti.template(), count: ti.template(),
                      reach: ti.template(), h: ti.f64, margin: ti.f64, cell_size_min: ti.f64):
        # The build's ten passes in one launch (their top-level loops run in this order, each
        # after the one before it, as ten launches did): a launch costs ~25 us of Taichi's
        # front end and the World builds the grid once per collision pass.
        self._reset_pass(count)
        self._extent_pass(x, v, radius, count, reach, h, margin)
        self._plan_pass(cell_size_min)
        self._classify_pass()
        self._table_pass()
        self._clear_pass()
        self._count_pass()
        self._cell_start_pass()
        self._scatter_pass()
        self._sort_cells_pass()

    # ------------------------------------------------------------------ inspection (tests)
    def stats(self) -> dict:
        return dict(cell_size=self.level_cell_size.to_numpy().tolist(),
                    level_count=self.level_count.to_numpy().tolist(),
                    cells=self.level_cell_total.to_numpy().tolist(),
                    hashed=self.hashed,
                    dense=[bool(d) for d in self.level_dense.to_numpy()])

    def candidate_pairs(self, state, pair_capacity: int | None = None) -> np.ndarray:
        """Candidate pairs (a < b) of the last build as an (m, 2) int array, sorted (tests)."""
        cap = int(pair_capacity or max(1024, 64 * self.capacity))
        col = getattr(self, "_collector", None)
        if col is None or col.capacity != cap:       # kept: a new collector recompiles
            col = _PairCollector(cap, self.capacity)
            self._collector = col
        col.collect(self)
        return col.pairs()


@data_oriented
class OwnerScan:
    """Slots for outputs written without atomics: count per owner, prefix sum, write.

    An atomic counter inside the grid's nested cell/entry loops is miscompiled on Vulkan
    (Taichi 1.7.4 SPIR-V on Mesa lavapipe, docs/detection.md 'Vulkan'), and it makes the
    output order depend on thread timing on every arch.  Instead each output has an *owner*
    (the thread that finds it, e.g. particle i) and two passes run the same code:

    1. ``slot[o] = 0`` at the thread's start, then ``take(o)`` per output: a count per owner
       (only owner o's thread touches ``slot[o]``: plain load and store, no atomic);
    2. ``exclusive(...)``: parallel exclusive prefix sum of the counts (blocks of
       ``SCAN_BLOCK``), so ``slot[o]`` = first output index of owner o; the grand total goes
       to ``total[None]`` (it may exceed the output capacity: overflow is reported by it);
    3. the second pass calls ``take(o)`` again and writes output ``k`` where ``k < capacity``.

    The output order is owner order, then the owner's own (sequential) order: a function of
    the inputs, identical across runs and thread counts.  Owners are ``[0, slots * count)``:
    ``slots`` owner ranges of ``count[None]`` each (e.g. particle pairs, then colliders).
    """

    def __init__(self, capacity: int, serial: bool = False):
        self.capacity = int(capacity)                          # owners
        self.slot = ti.field(ti.i32, self.capacity)            # count, then next index, (capacity,)
        self.scan = PrefixScan(self.capacity, block=SCAN_BLOCK, serial=serial)
        self._slots = Counts(self.slot)

    @ti.func
    def take(self, o):
        """Next output index of owner o (pass 1: counts; pass 2: the index to write)."""
        k = self.slot[o]
        self.slot[o] = k + 1
        return k

    @ti.kernel
    def _exclusive(self, count: ti.template(), slots: ti.template(), base: ti.i32, total: ti.template()):
        n = slots * count[None]
        self.scan.exclusive_in_kernel(self._slots, 0, n, base)
        total[None] = self.scan.total[0]

    def exclusive(self, count, slots: int, total, base: int = 0) -> None:
        """slot[o] <- base + sum(slot[:o]) over owners [0, slots * count[None]); total[None] <-
        base + the sum.  ``count`` is a 0-d i32 field (read on the device: no host sync)."""
        self._exclusive(count, slots, int(base), total)

    @ti.kernel
    def _exclusive_after(self, count: ti.template(), slots: ti.template(), total: ti.template()):
        n = slots * count[None]
        self.scan.exclusive_in_kernel(self._slots, 0, n, total[None])
        total[None] = self.scan.total[0]

    def exclusive_after(self, count, slots: int, total) -> None:
        """``exclusive`` from base = ``total[None]`` (read on the device): append after the
        outputs already there."""
        self._exclusive_after(count, slots, total)


@data_oriented
class _PairCollector:
    """Collects the pairs a grid visits (a test / tool helper, not a step stage).

    Count + scan + write (``OwnerScan``), no atomics: correct on Vulkan, pairs in owner order."""

    def __init__(self, capacity: int, particle_capacity: int):
        self.capacity = int(capacity)
        self.pair_a = ti.field(ti.i32, self.capacity)
        self.pair_b = ti.field(ti.i32, self.capacity)
        self.pair_count = ti.field(ti.i32, ())
        self.owners = OwnerScan(particle_capacity)
        self._count = _CollectPass(self, False)
        self._write = _CollectPass(self, True)

    @ti.kernel
    def _collect_kernel(self, grid: ti.template(), visitor: ti.template()):
        for i in range(grid.particle_total[None]):
            if ti.static(not visitor.write):
                self.owners.slot[i] = 0
            grid.for_each_candidate(i, visitor)

    def collect(self, grid) -> None:
        self._collect_kernel(grid, self._count)
        self.owners.exclusive(grid.particle_total, 1, self.pair_count)
        self._collect_kernel(grid, self._write)
        if self.pair_count[None] > self.capacity:
            raise RuntimeError(f"pair buffer overflow: {self.pair_count[None]} > {self.capacity}")

    def pairs(self) -> np.ndarray:
        return sort_pairs(self.raw_pairs())

    def raw_pairs(self) -> np.ndarray:
        """The pairs in buffer order (owner order), (m, 2)."""
        m = min(int(self.pair_count[None]), self.capacity)
        return np.stack([self.pair_a.to_numpy()[:m], self.pair_b.to_numpy()[:m]], 1).astype(np.int64)


@data_oriented
class _CollectPass:
    """Visitor of one collector pass (write=False counts, write=True stores)."""

    def __init__(self, collector, write: bool):
        self.collector = collector
        self.write = bool(write)

    @ti.func
    def visit(self, i, j):
        col = self.collector
        k = col.owners.take(i)
        if ti.static(self.write):
            if k < col.capacity:
                col.pair_a[k] = ti.min(i, j)
                col.pair_b[k] = ti.max(i, j)


@data_oriented
class CellOrder:
    """Optional reordering of particle data by grid cell (memory locality for the narrow phase).

    Measured (docs/benchmarks.md): a pile in random (emission) order runs the detection
    1.8x (100k) to 7.9x (1M) slower than the same pile sorted by cell (cache misses).
    The World does not apply it yet (it needs a particle-id map so that state.npz, run.json,
    renders and the warm start keep the scene's identities).  A caller applies it *between*
    steps (before the broad phase; the order from the last grid build is good enough for
    locality), permuting **every** per-particle field of Model and State together over the
    live range [0, particle_count):
    ``order.apply(grid, [model.particle_radius, model.particle_mass, ...,
    state.particle_x, state.particle_v, ...])``.  Indices held elsewhere (contacts, clusters)
    are invalid after it; emitted-but-not-live particles (>= count) are untouched.
    ``particle_order[k]`` is the old index of the particle now at k.
    """

    def __init__(self, capacity: int, real):
        self.capacity = int(capacity)
        self.real = real
        self.particle_order = ti.field(ti.i32, self.capacity)     # old index at new slot k
        self._scratch = {}
        for key, make in (("s", lambda: ti.field(real, self.capacity)),
                          ("v", lambda: ti.Vector.field(3, real, self.capacity)),
                          ("f32", lambda: ti.field(ti.f32, self.capacity)),
                          ("i32", lambda: ti.field(ti.i32, self.capacity))):
            self._scratch[key] = make()

    @ti.kernel
    def _order_kernel(self, grid: ti.template()):
        n0 = grid.level_count[0]
        for k in range(grid.particle_total[None]):
            if k < n0:
                self.particle_order[k] = grid.cell_entries[0, k]
            else:
                self.particle_order[k] = grid.cell_entries[1, k - n0]

    @ti.kernel
    def _gather_kernel(self, field: ti.template(), scratch: ti.template(), count: ti.i32):
        for k in range(count):
            scratch[k] = field[self.particle_order[k]]

    @ti.kernel
    def _copy_kernel(self, field: ti.template(), scratch: ti.template(), count: ti.i32):
        for k in range(count):
            field[k] = scratch[k]

    def _scratch_for(self, field):
        if hasattr(field, "n"):                      # Vector field
            return self._scratch["v"]
        if field.dtype == ti.i32:
            return self._scratch["i32"]
        if field.dtype == ti.f32 and self.real != ti.f32:
            return self._scratch["f32"]
        return self._scratch["s"]

    def apply(self, grid, fields) -> None:
        """Permute each field in ``fields`` by the cell order of the grid's last build."""
        self._order_kernel(grid)
        count = int(grid.particle_total[None])
        for f in fields:
            scratch = self._scratch_for(f)
            self._gather_kernel(f, scratch, count)
            self._copy_kernel(f, scratch, count)


def sort_pairs(pairs: np.ndarray) -> np.ndarray:
    """(m, 2) int pairs in lexicographic order (a, b)."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return pairs
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]


def cell_size_for(radius: float, speed: float, h: float, margin: float = 0.0) -> float:
    """The level-0 cell size a uniform system gets: 2 (r + h |v| / 2 + margin / 2), the
    rounding allowance of the extents aside."""
    return 2.0 * (radius + 0.5 * h * speed + 0.5 * margin)


__all__ = ["SCAN_BLOCK", "CellOrder", "Grid", "OwnerScan", "cell_size_for", "sort_pairs"]
