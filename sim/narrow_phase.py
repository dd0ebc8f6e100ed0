"""Narrow phase: discrete and continuous (speculative) contacts into the ``Contacts`` buffer.

For every candidate pair from the grid (``sim.broad_phase``) and every particle–collider
pair, with step length ``h``, positions ``x`` and velocities ``v`` at step start:

    gap = |x_a - x_b| - r_a - r_b,   n = (x_a - x_b) / |x_a - x_b|   (b -> a)
    contact  <=>  gap + h min(0, (v_a - v_b) . n) - reach_ab <= margin     (speculative test)
    reach_ab = max(shell min(r_a, r_b), f h (|S_a . n| + |S_b . n|))

Galilean invariant: the test reads relative velocities and geometry only, except through
``S_i``, the velocity with which particle i approaches a static collider it is near (below).

*Why a reach at all.*  The solver changes velocities: a block falling rigidly onto the floor
has no relative velocity between its layers, the bottom layer stops, and the next one would
crash into it unseen (measured: 18 % r per layer per step, a 24-layer block crushed to 1.9 r
overlaps).  Two terms catch such pairs, each bounded by geometry, neither growing with the
scene's absolute speed:

* the **first shell**, ``shell min(r_a, r_b)`` (World: ``physics.speculative_shell`` = 0.5):
  a pair closer than half a radius is a (speculative) contact whatever the speeds.  In a
  dense packing that is exactly the touching neighbours (cubic lattice at 2.06 r: 6, next at
  2.91 r; FCC: 12, next at 2.83 r), and a pair farther apart has a particle between them
  that carries the push.  The velocity constraint of a speculative contact only lets its gap
  close by the step's end, so a stopped layer stops the one above it in the same solve.
* the **collider approach**, ``f h (|S_a . n| + |S_b . n|)`` (``physics.speculative_reach`` =
  f): ``S_i = -s n_c`` for the static collider c (domain walls included) that particle i
  approaches fastest, ``s = max(0, -v_i . n_c)``, among those whose surface is within
  ``2 r_i + SPECULATIVE_DEPTH h s`` of it; else 0.  Only a static collider can stop a particle
  whose neighbours all move with it; the frictionless collider changes its velocity along
  n_c only, so a pair's gap can close by ``h |S . n|``: lateral neighbours get no reach, only
  those lined up along the approach.  A stop propagates
  through sparse layers (gaps over the shell) by at most ``h s / (shell r)`` layers of pitch
  <= 2.5 r in one step, i.e. ``5 h s``: ``SPECULATIVE_DEPTH`` = 6 covers it with one step's
  approach on top.  Far from every collider s = 0: a block in free fall or translating at any
  speed has the contacts of the same block at rest (bench/bench_galilean.py).
  Particle–collider contacts get the first shell only: the collider is static, so the
  closing test ``gap + h min(0, v . n)`` already covers the particle's own approach.

Before this (up to main 2c2b21c) the reach was ``f h (|v_a| + |v_b|)``: every pair the
*absolute* speeds could sweep was a contact, so the contact count grew with the cube of the
scene's speed (a block translating at 5 m/s had 13.6x the contacts of the same block at
rest, docs/benchmarks.md).

The test is conservative: |p + t d| >= (p + t d) . n = |p| + t d . n, so two spheres that
touch at some t in [0, 1] pass it (for convex colliders by the convexity of phi, see
``sim.colliders``).  Each contact carries ``contact_toi``:

* 0 when the pair already touches or penetrates (``gap <= 0``);
* the closed-form TOI (``sim.ccd``; colliders: closed form or conservative advancement)
  when the gap can close within the step;
* 1 when it passes the speculative test but does not touch within the step under the step's
  velocities (a speculative contact: the solver may only limit its approach speed).

``ccd_mode``:

* ``"auto"`` (default): the TOI is computed only for pairs whose motion in the step can close
  their gap (they pass the test with ``gap > 0``); pairs already in contact get DCD (toi 0).
* ``"on"``: the TOI is computed for *every* candidate pair, also those the test rejects (a
  pair the TOI finds is kept even then); in exact arithmetic it finds the same contacts as
  "auto" — the test that proves "auto" loses nothing.
* ``"off"``: discrete only, at the step's *end*: a pair is a contact when it overlaps (within
  the margin) at step start or at ``x + h v``; toi = 0, the normal is taken at the end
  positions for pairs that only overlap there.  A particle that passes through another or
  through a thin collider inside one step is missed (tunnelling; tested).

Departures from the paper (§5).  The paper keeps one forward link per particle
(``sim.reference_pairs.swap_nstack_2000``) and loses contacts where a particle touches two
others that do not touch each other; here every pair is a contact in the buffer (each
unordered pair once, a < b).  The paper finds sphere–sphere TOIs by conservative
advancement; the closed form replaces it here.  Contacts are found only where the grid says
the displacement-inflated spheres overlap, which is exact, not a pruning heuristic.

No atomics (``sim.broad_phase.OwnerScan``): each contact has an owner (the particle whose
thread finds it); a counting pass, a prefix sum of the counts and a writing pass that runs the
same tests and stores owner o's contacts at its offset.  An atomic counter inside the grid's
nested loops is miscompiled on Vulkan/lavapipe (docs/detection.md 'Vulkan'), and this makes
the buffer order deterministic: particle-particle contacts by owner, then particle-collider
contacts by particle (identical across runs and thread counts).  The price is running the
tests twice (docs/benchmarks.md).

Overflow: ``contact_count`` is the number of contacts found even past the capacity (only
the first ``capacity`` are stored); the caller checks ``contacts.overflowed()`` after
``detect`` and grows the buffer (a new ``Contacts``, e.g. ``2 * contacts.pushed()``) and
redoes the step.  Nothing is dropped silently.
"""
import numpy as np
import taichi as ti

from sim import ccd
from sim.colliders import SHAPE_DOMAIN, tested as colliders_tested
from sim.runtime import data_oriented, serial_loops

CCD_MODES = {"auto": 0, "on": 1, "off": 2}
OWNER_LIST = 8   # partners kept per owner in pass 1 (owners with more scan the grid again)
SPECULATIVE_DEPTH = 6.0   # [-] collider approach: colliders within 2 r + DEPTH h s count (docstring)
_AUTO, _ON, _OFF = 0, 1, 2


@ti.func
def _unit(p, fallback):
    dist = p.norm()
    n = fallback
    if dist > 0:
        n = p / dist
    return n, dist


@ti.func
def _emit(contacts, owners, o, write: ti.template(), a, b, normal, gap, toi):
    """One contact of owner o: pass 1 counts it, pass 2 stores it at its slot (no atomics)."""
    k = owners.take(o)
    if ti.static(write):
        _store(contacts, k, a, b, normal, gap, toi)


@data_oriented
class _PairVisitor:
    """Speculative sphere–sphere contact test, called by the grid for each candidate pair.

    ``write=False`` counts the contacts of owner i, ``write=True`` stores them (``OwnerScan``)."""

    def __init__(self, state, model, contacts, narrow, mode: int, write: bool):
        self.x = state.particle_x
        self.v = state.particle_v
        self.radius = model.particle_radius
        self.contacts = contacts
        self.narrow = narrow
        self.mode = mode
        self.write = bool(write)

    @ti.func
    def test(self, i, j):
        """The pair test of (i, j): hit, a, b, normal, gap, toi (a < b)."""
        a = ti.min(i, j)
        b = ti.max(i, j)
        h = self.narrow.step_h[None]
        margin = self.narrow.step_margin[None]
        p = self.x[a] - self.x[b]
        R = self.radius[a] + self.radius[b]
        n, dist = _unit(p, ti.Vector([0.0, 1.0, 0.0]))   # coincident centres: any unit normal
        gap = dist - R
        d = h * (self.v[a] - self.v[b])                   # relative displacement in the step
        # A recheck pass (``particle_start`` > 0, x the effective start): a particle's path is
        # true from its impact time on.  Two particles of one cluster share it, t: they are
        # tested from t over the rest of the step (before t their effective paths are
        # fictitious: two that bounced off each other would pass through each other there),
        # with the gap stored carried back to t = 0 along the normal, so that ``gap + h v_ab.n``
        # is the gap at the step's end.  Other pairs are tested over the whole step from the
        # effective starts (measured against testing from the earlier or the later of two
        # different impact times: docs/benchmarks.md).  t = 0 leaves every value as it was.
        ta = self.narrow.particle_start[a]
        t = ta * 0.0
        if ta == self.narrow.particle_start[b]:
            t = ta
        back = t * d
        if t > 0:
            d = (1.0 - t) * d
            p = p + back
            n, dist = _unit(p, n)
            gap = dist - R
        sa = self.narrow.particle_approach[a]
        sb = self.narrow.particle_approach[b]
        reach = ti.max(self.narrow.step_shell[None] * ti.min(self.radius[a], self.radius[b]),
                       self.narrow.step_reach[None] * h * (ti.abs(sa.dot(n)) + ti.abs(sb.dot(n))))
        hit = False
        normal = n
        toi = gap * 0.0
        if ti.static(self.mode == _OFF):
            pe = p + d
            ne, dist_e = _unit(pe, n)
            if gap <= margin:
                hit = True
            elif dist_e - R <= margin:
                hit = True
                normal = ne                               # overlapping only at the step's end
        else:
            if gap + ti.min(0.0, d.dot(n)) - reach <= margin:    # speculative test
                hit = True
                if gap > 0:                               # motion can close the gap: CCD
                    toi = ti.min(ccd.sphere_sphere_toi(p, d, R, gap), 1.0)   # 1: speculative only
            elif ti.static(self.mode == _ON):
                toi = ccd.sphere_sphere_toi(p, d, R, gap)
                hit = toi <= 1.0
        if t > 0:
            gap -= back.dot(normal)                       # carried back to t = 0
        return hit, a, b, normal, gap, toi

    # the grid's filter (``Grid._owner_wanted``, ``Grid._cells_wanted``): pairs with a changed
    # particle only.  A full detection marks every particle changed (``NarrowPhase._mark_pass``),
    # so it visits every pair
    filtered = True

    @ti.func
    def changed(self, i):
        return self.narrow.particle_changed[i] != 0

    @ti.func
    def stamp(self):
        return self.narrow.changed_stamp[None]

    @ti.func
    def visit(self, i, j):
        take = self.changed(i)
        if not take:
            take = self.changed(j)
        if take:
            self._visit(i, j)

    @ti.func
    def _visit(self, i, j):
        hit, a, b, normal, gap, toi = self.test(i, j)
        if hit:
            narrow = self.narrow
            k = narrow.owners.take(i)
            if ti.static(not self.write):
                if k < OWNER_LIST:                        # remember j: pass 2 needs no grid scan
                    narrow.owner_list[i, k] = j
            elif k < narrow.owner_end[i]:                 # never into the next owner's range
                _store(self.contacts, k, a, b, normal, gap, toi)


@ti.func
def _store(contacts, k, a, b, normal, gap, toi):
    if k < contacts.capacity:                # past the capacity only the total rises (overflow)
        contacts.contact_a[k] = a
        contacts.contact_b[k] = b
        contacts.contact_normal[k] = normal
        contacts.contact_gap[k] = gap
        contacts.contact_toi[k] = toi


@ti.kernel
def _pair_count_kernel(grid: ti.template(), visitor: ti.template()):
    _pair_count_pass(grid, visitor)


@ti.func
def _pair_count_pass(grid: ti.template(), visitor: ti.template()):
    # pass 1: count owner i's contacts, keep the first OWNER_LIST partners
    narrow = visitor.narrow
    for i in range(grid.particle_total[None]):
        narrow.owners.slot[i] = 0
        grid.for_each_candidate(i, visitor)
        narrow.owner_end[i] = narrow.owners.slot[i]          # the count, until pass 2


@ti.func
def _pair_write_pass(grid: ti.template(), visitor: ti.template()):
    # pass 2 (after the scan: slot[i] = first index of owner i): from the list, or for owners
    # with more than OWNER_LIST contacts by scanning the grid again
    narrow = visitor.narrow
    for i in range(grid.particle_total[None]):
        m = narrow.owner_end[i]
        k0 = narrow.owners.slot[i]
        if m <= OWNER_LIST:
            for k in range(m):
                _, a, b, normal, gap, toi = visitor.test(i, narrow.owner_list[i, k])
                _store(visitor.contacts, k0 + k, a, b, normal, gap, toi)
        else:
            narrow.owner_end[i] = k0 + m
            grid.for_each_candidate(i, visitor)


@ti.func
def _collider_contact(contacts, owners, o, write: ti.template(), colliders, c, i, x, radius, n, gap, d,
                      margin, reach, tol, mode: ti.template(), is_wall: ti.template(), back):
    """Speculative particle–collider test for one (possibly wall) surface with normal n.
    ``back``: the displacement from the effective start to x in a recheck pass (0 else); the
    stored gap is carried back by it along the normal, as a pair's."""
    b = -(c + 1)
    if ti.static(mode == _OFF):
        if gap <= margin:
            _emit(contacts, owners, o, write, i, b, n, gap - back.dot(n), 0.0)
        else:
            gap_e = gap + d.dot(n)
            ne = n
            if ti.static(not is_wall):
                phi_e, ne = colliders.distance(c, x + d)
                gap_e = phi_e - radius
            if gap_e <= margin:
                _emit(contacts, owners, o, write, i, b, ne, gap - back.dot(ne), 0.0)
    else:
        rate = d.dot(n)
        passes = gap + ti.min(0.0, rate) - reach <= margin
        if passes or ti.static(mode == _ON):
            toi = 0.0
            if gap > 0:
                toi = gap * 0.0 + ccd.TOI_NONE
                if ti.static(is_wall):
                    if rate < 0 and gap <= -rate:
                        toi = gap / (-rate)               # plane: linear closed form
                else:
                    toi = colliders.sphere_toi(c, x, radius, d, gap, tol)
            if passes:
                _emit(contacts, owners, o, write, i, b, n, gap - back.dot(n), ti.min(toi, 1.0))
            elif toi <= 1.0:
                _emit(contacts, owners, o, write, i, b, n, gap - back.dot(n), toi)


@ti.func
def _approach_one(S, rate, n, gap, radius, h):
    """Fold one surface (normal n, approached at ``rate``) into the approach velocity S."""
    out = S
    if rate > 0 and gap <= 2.0 * radius + SPECULATIVE_DEPTH * h * rate and rate * rate > S.norm_sqr():
        out = -rate * n
    return out


@ti.kernel
def _approach_kernel(x: ti.template(), v: ti.template(), radius: ti.template(), count: ti.template(),
                     colliders: ti.template(), approach: ti.template(), extent: ti.template(),
                     h: ti.f64, reach_factor: ti.f64, shell: ti.f64, with_colliders: ti.template(),
                     serial: ti.template()):
    """S_i (approach velocity towards a near static collider) and the grid's extra extent
    ``shell r_i / 2 + f h |S_i|`` (so that e_a + e_b covers reach_ab, sim.broad_phase).
    ``serial``: one thread (``sim.runtime.serial_loops``)."""
    ti.loop_config(serialize=serial)
    for i in range(count[None]):
        xi = x[i]
        vi = v[i]
        ri = radius[i]
        hh = ti.cast(h, extent.dtype)
        S = vi * 0.0
        if ti.static(with_colliders):
            for c in range(colliders.number()):
                if colliders.collider_shape[c] == SHAPE_DOMAIN:
                    for w in ti.static(range(6)):
                        phi, nw = colliders.wall_distance(c, w, xi)
                        S = _approach_one(S, -vi.dot(nw), nw, phi - ri, ri, hh)
                else:
                    phi, nc = colliders.distance(c, xi)
                    S = _approach_one(S, -vi.dot(nc), nc, phi - ri, ri, hh)
        approach[i] = S
        extent[i] = ti.cast(0.5 * shell, extent.dtype) * ri + ti.cast(reach_factor, extent.dtype) * hh * S.norm()


@ti.func
def _collider_pass(x: ti.template(), v: ti.template(), radius: ti.template(), count: ti.template(),
                   colliders: ti.template(), contacts: ti.template(), owners: ti.template(),
                   h, margin, shell, mode: ti.template(), start: ti.template(),
                   changed: ti.template(), write: ti.template(), serial: ti.template()):
    # the particle-collider contacts of owners [n, 2n) (count or write), one top-level loop
    hh = ti.cast(h, colliders.real)
    mm = ti.cast(margin, colliders.real)
    sh = ti.cast(shell, colliders.real)
    eps = ti.static(2.0 ** -52 if colliders.real == ti.f64 else 2.0 ** -23)
    n = count[None]
    ti.loop_config(serialize=serial)
    for i in range(n):
        o = n + i                                        # owners [n, 2n): after all pair contacts
        if ti.static(not write):
            owners.slot[o] = 0
        if changed[i] != 0:               # an incremental detection: changed particles only
            xi = x[i]
            ri = radius[i]
            d = hh * v[i]
            # a recheck pass: tested from the particle's impact time t on (see _PairVisitor.test)
            t = start[i]
            back = t * d
            if t > 0:
                xi = xi + back
                d = (1.0 - t) * d
            reach = sh * ri                                  # first shell (module docstring)
            tol = 16.0 * eps * (xi.norm() + ri + d.norm())   # distance accuracy of phi
            for c in range(colliders.number()):
                if colliders.collider_shape[c] == SHAPE_DOMAIN:
                    for w in ti.static(range(6)):
                        phi, nw = colliders.wall_distance(c, w, xi)
                        _collider_contact(contacts, owners, o, write, colliders, c, i, xi, ri, nw, phi - ri, d,
                                          mm, reach, tol, mode, True, back)
                else:
                    phi, nc = colliders.distance(c, xi)
                    _collider_contact(contacts, owners, o, write, colliders, c, i, xi, ri, nc, phi - ri, d,
                                      mm, reach, tol, mode, False, back)


@data_oriented
class NarrowPhase:
    """Per-step scalars of the pair test and the contact slots (one per World).

    Contacts are written without atomics (``sim.broad_phase.OwnerScan``): a counting pass,
    a prefix sum, a writing pass.  Buffer order: particle-particle contacts by owner particle
    (the one that finds the pair in the grid) in the grid's visit order, then particle-collider
    contacts by particle, collider, wall — identical across runs, threads and archs for the
    same particle order (an incremental detection: the contacts it kept first, ``detect``).
    The slots are sized from the grid's capacity (``capacity`` here, or on the first
    ``detect``) and allocated once.
    """

    def __init__(self, real, capacity: int | None = None):
        self.real = real
        self.step_h = ti.field(real, ())         # [s] step length of the last detect
        self.step_margin = ti.field(real, ())    # [m] contact margin of the last detect
        self.step_reach = ti.field(real, ())     # [-] reach factor f of the last detect
        self.step_shell = ti.field(real, ())     # [-] first-shell factor of the last detect
        self.owners = None                       # OwnerScan over 2 * capacity owners
        self._visitors = {}
        if capacity is not None:
            self._allocate(int(capacity))

    def _allocate(self, capacity: int) -> None:
        from sim.broad_phase import OwnerScan
        self.capacity = capacity
        self.serial = serial_loops(capacity)     # light loops on one thread (sim.runtime)
        self.owners = OwnerScan(2 * capacity, serial=self.serial)   # pair owners [0, n), collider owners [n, 2n)
        self.owner_list = ti.field(ti.i32, (capacity, OWNER_LIST))   # pass-1 partners j of owner i
        self.owner_end = ti.field(ti.i32, capacity)  # pass 1: count of owner i; pass 2: end index
        self.particle_approach = ti.Vector.field(3, self.real, capacity)   # [m/s] S_i (module docstring)
        self.particle_reach = ti.field(self.real, capacity)      # [m] extra grid extent shell r/2 + f h s
        self.particle_start = ti.field(self.real, capacity)      # [-] recheck: impact time t, paths true from t on (0: whole step)
        # what the last detection saw of each particle; changed since then (``mark``)
        self.particle_changed = ti.field(ti.i32, capacity)        # 1: x, v or start differ (a full detection: all)
        self.seen_x = ti.Vector.field(3, self.real, capacity)     # [m]
        self.seen_v = ti.Vector.field(3, self.real, capacity)     # [m/s]
        self.seen_start = ti.field(self.real, capacity)           # [-]
        self.changed_stamp = ti.field(ti.i32, ())                 # incremental detections so far (Grid.cell_stamp)
        self.particle_changed.fill(1)
        self._all_changed = True                                  # host: particle_changed is 1 everywhere
        self._last = None                                         # host: (contacts, grid) of the last detection

    def _visitor(self, state, model, contacts, mode: int, write: bool):
        key = (id(state), id(model), id(contacts), mode, write)
        vis = self._visitors.get(key)
        if vis is None:
            vis = _PairVisitor(state, model, contacts, self, mode, write)
            self._visitors[key] = vis
        return vis

    def prepare(self, state, model, colliders, h: float, reach: float = 0.0, shell: float = 0.0) -> None:
        """Before ``grid.build``: each particle's collider approach s_i and the grid's extra
        extent ``particle_reach`` (pass it as ``grid.build(..., reach=narrow.particle_reach)``).
        Needed when ``detect`` is called with ``reach > 0`` or ``shell > 0``."""
        if self.owners is None or self.capacity < state.capacity:
            self._allocate(state.capacity)
        with_colliders = colliders_tested(colliders)
        _approach_kernel(state.particle_x, state.particle_v, model.particle_radius, state.particle_count,
                         colliders if with_colliders else self, self.particle_approach, self.particle_reach,
                         float(h), float(reach), float(shell), with_colliders, self.serial)

    @ti.func
    def _mark_pass(self, x: ti.template(), v: ti.template(), count: ti.template(), grid: ti.template(),
                   on, incremental):
        """Where ``on``: ``particle_changed`` = 1 for every particle (a full detection), or
        (``incremental``) where x, v or ``particle_start`` differ from what the last detection
        saw, with the grid cells around such a particle stamped; then what this detection
        sees is kept.  Runtime flags: one compiled count pass serves every detection."""
        if incremental != 0:
            self.changed_stamp[None] += 1
        stamp = self.changed_stamp[None]
        ti.loop_config(serialize=self.serial)
        for i in range(count[None] * on):
            xi = x[i]
            vi = v[i]
            si = self.particle_start[i]
            changed = 1
            if incremental != 0:
                changed = 0
                if (xi != self.seen_x[i]).any() or (vi != self.seen_v[i]).any() or si != self.seen_start[i]:
                    changed = 1
                    grid.stamp_neighbourhood(i, stamp)
            self.particle_changed[i] = changed
            self.seen_x[i] = xi
            self.seen_v[i] = vi
            self.seen_start[i] = si

    @ti.kernel
    def _count_kernel(self, grid: ti.template(), visitor: ti.template(), colliders: ti.template(),
                      count: ti.template(), h: ti.f64, margin: ti.f64, shell: ti.f64, mode: ti.template(),
                      with_colliders: ti.template(), keeps: ti.template(), mark: ti.i32, incremental: ti.i32):
        # pass 1 in one launch: the change mark, the kept contacts (``keeps``: a buffer with
        # keep_pass's fields), the pair counts, the collider counts (top-level loops, in order)
        self._mark_pass(visitor.x, visitor.v, count, grid, mark, incremental)
        if ti.static(keeps):
            visitor.contacts.keep_pass(self.particle_changed, incremental)
        _pair_count_pass(grid, visitor)
        if ti.static(with_colliders):
            _collider_pass(visitor.x, visitor.v, visitor.radius, count, colliders, visitor.contacts, self.owners,
                           h, margin, shell, mode, self.particle_start, self.particle_changed, False, self.serial)

    @ti.kernel
    def _write_kernel(self, grid: ti.template(), visitor: ti.template(), colliders: ti.template(),
                      count: ti.template(), h: ti.f64, margin: ti.f64, shell: ti.f64, mode: ti.template(),
                      with_colliders: ti.template()):
        # pass 2 in one launch: pair contacts, then collider contacts
        _pair_write_pass(grid, visitor)
        if ti.static(with_colliders):
            _collider_pass(visitor.x, visitor.v, visitor.radius, count, colliders, visitor.contacts, self.owners,
                           h, margin, shell, mode, self.particle_start, self.particle_changed, True, self.serial)

    def detect(self, state, model, grid, colliders, contacts, h: float, ccd_mode: str = "auto",
               margin: float = 0.0, clear: bool = True, reach: float = 0.0, shell: float = 0.0,
               incremental: bool = False, remember: bool = False) -> None:
        """Fill ``contacts`` with particle–particle and particle–collider contacts.

        ``incremental``: ``contacts`` holds this detector's last detection, of the same
        particles in the same step (h, margin, reach, shell, colliders), and only some
        particles' x, v or ``particle_start`` have changed since (a recheck pass,
        ``sim.world``).  A pair test reads only its two particles, so a contact of two
        unchanged particles is what a new detection would find, bit for bit: those are kept
        (``Contacts.keep_pass``), and only pairs with a changed particle are tested,
        the grid skipping cells without one (``Grid._wanted``).  The same contact set as a
        full detection (tests/test_recheck.py), in another order: the kept contacts first.
        ``remember``: a full detection keeps what it saw, so that the next may be incremental
        (an incremental one always does).

        ``grid`` must have been built this step from the same state (``grid.build(state,
        model, h, margin)``; with ``reach`` or ``shell`` > 0, after ``prepare`` and with
        ``reach=self.particle_reach``: module docstring).  ``colliders`` may be None.  Check ``contacts.overflowed()``:
        ``contact_count`` is the number found, also when it exceeds the capacity (then only
        the first ``capacity`` in buffer order are stored).  ``clear=False`` appends.
        """
        if ccd_mode not in CCD_MODES:
            raise ValueError(f"ccd must be one of {', '.join(CCD_MODES)} (got {ccd_mode!r})")
        mode = CCD_MODES[ccd_mode]
        if self.owners is None or self.capacity < grid.capacity:
            self._allocate(grid.capacity)
        base = 0 if clear else contacts.pushed()
        self.step_h[None] = h
        self.step_margin[None] = margin
        self.step_reach[None] = reach
        self.step_shell[None] = shell
        with_colliders = colliders_tested(colliders)
        # incremental only over this detector's last detection into the same buffer and grid,
        # if it remembered what it saw
        incremental = incremental and clear and self._last == (id(contacts), id(grid))
        self._last = (id(contacts), id(grid)) if remember or incremental else None
        mark = incremental or remember or not self._all_changed
        if mark:
            self._all_changed = not incremental
        if remember or incremental:
            contacts.allocate_keep()
        scalars = (state.particle_count, float(h), float(margin), float(shell), mode, with_colliders)
        # pass 1: the change mark, the kept contacts (incremental: the unchanged particles'
        # contacts stay, in buffer order), contacts per owner
        self._count_kernel(grid, self._visitor(state, model, contacts, mode, False), colliders if with_colliders else self,
                           *scalars, contacts.keeps, int(mark), int(incremental))
        # offsets; contact_count <- base + total (may exceed the capacity: overflow)
        if incremental:
            self.owners.exclusive_after(state.particle_count, 2 if with_colliders else 1, contacts.contact_count)
        else:
            self.owners.exclusive(state.particle_count, 2 if with_colliders else 1, contacts.contact_count, base)
        # pass 2: the same tests, each contact written at its owner's next slot
        self._write_kernel(grid, self._visitor(state, model, contacts, mode, True), colliders if with_colliders else self,
                           *scalars)


def _default_narrow(grid) -> NarrowPhase:
    narrow = getattr(grid, "_narrow_phase", None)
    if narrow is None:
        narrow = NarrowPhase(grid.real)
        grid._narrow_phase = narrow
    return narrow


def detect(state, model, grid, colliders, contacts, h: float, ccd_mode: str = "auto",
           margin: float = 0.0) -> None:
    """Launcher: ``NarrowPhase.detect`` with a NarrowPhase kept on the grid (made on first use)."""
    _default_narrow(grid).detect(state, model, grid, colliders, contacts, h, ccd_mode, margin)


def contact_arrays(contacts) -> dict:
    """The stored contacts as numpy arrays (tests, statistics): a, b, normal, gap, toi."""
    m = contacts.count()
    return dict(a=contacts.contact_a.to_numpy()[:m], b=contacts.contact_b.to_numpy()[:m],
                normal=contacts.contact_normal.to_numpy()[:m].astype(np.float64),
                gap=contacts.contact_gap.to_numpy()[:m].astype(np.float64),
                toi=contacts.contact_toi.to_numpy()[:m].astype(np.float64))


def detect_pairs(state, model, grid, contacts, h: float, ccd_mode: str = "auto",
                 margin: float = 0.0) -> np.ndarray:
    """Launcher for tests: grid build + detect without colliders; the sorted (a, b) pairs.

    Raises on overflow (tests size the buffer; the World grows it instead)."""
    grid.build(state, model, h, margin)
    detect(state, model, grid, None, contacts, h, ccd_mode, margin)
    if contacts.overflowed():
        raise RuntimeError(f"contact buffer overflow: {contacts.pushed()} > {contacts.capacity}")
    c = contact_arrays(contacts)
    pairs = np.stack([c["a"], c["b"]], 1).astype(np.int64)
    if len(pairs) == 0:
        return pairs.reshape(0, 2)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
