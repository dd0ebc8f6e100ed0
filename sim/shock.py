"""Shock propagation for resting contact under gravity: the last pass of the contact stage.

Why.  Projected Gauss-Seidel (warm-started, ``sim.impulses``) removes the high-frequency
part of a pile's velocity error quickly but its lowest mode -- the whole pile sinking into
its floor -- only over ~L^2 sweeps for L layers.  Measured on ``scenes/pile.toml``
(22,736 particles, ~20 layers): after 16 sweeps every particle still sinks at ~0.3 g h a
step, the position push-out lifts it back, and the pile jitters for ever (kinetic energy
flat at ~1e-2 of its peak, particles wandering 0.1 r per 80 steps); 64 sweeps only halve it.

What.  Guendelman et al. (2003)'s shock propagation, made parallel and exact for spheres.
After the Gauss-Seidel sweeps, particles are processed from the bottom up; each particle
is projected onto its *support* constraints with the supporting bodies held fixed
(infinite mass):

    (v_p - v_s) . n_sp >= -max(gap, 0) / h     for every support s of p

where n_sp points from s to p (the velocity constraint of the contact solver).  A support
is a static collider, or a particle whose centre is at least ``w`` lower along ``up``
(World: ``w`` = r_min / 4, a touching equal sphere within ~83 degrees of vertical; with
w = r_min half the contacts of a random pile, at 60-90 degrees, were left out).  A support's
upward velocity is not passed on (only its sinking is): an over-pushed particle must not
lift the whole column above it (measured: with it passed on, the top layers were thrown up).  The
small projection of one particle (its few supports) is a local Gauss-Seidel of
``LOCAL_SWEEPS`` sweeps; it only ever pushes p away from a support (never pulls).

Parallel and deterministic.  Heights are cut into bands of width ``w``: a support of p is
lower by >= w, so it lies in a strictly lower band.  Bands run one after another; inside a
band every particle reads only final velocities of lower bands and writes only its own,
so the particles of a band run in parallel, without atomics, and the result does not depend
on the order inside a band or on the thread count.  Bands are found by a counting sort.

Only grounded clusters.  The support does not feel the reaction, so the pass does not conserve
momentum between the particles it touches.  That is right only where the reaction ends in
static geometry: it runs on the particles of clusters that touch a static collider (a wall,
the floor), whose supports are held, through the chain below them, by that collider.  A
cluster in mid-air (two blocks meeting, a gas) is left to the impulses, which conserve
momentum exactly (measured before this rule: 0.36 % horizontal momentum drift in 0.65 s in a
mid-air collision of two blocks).  It runs after the Gauss-Seidel sweeps, under gravity only;
the Gauss-Seidel impulses, not this pass, are stored for the warm start.
"""

import taichi as ti

from .runtime import data_oriented
from .scan import Counts, PrefixScan

MAX_BANDS = 1 << 14      # heights above the lowest particle + MAX_BANDS * w are not shocked
LOCAL_SWEEPS = 4         # Gauss-Seidel sweeps of one particle's support projection


@data_oriented
class ShockPass:
    """Band sort + bottom-up support projection (see the module docstring)."""

    def __init__(self, particle_capacity: int, real, serial: bool = True):
        P = int(particle_capacity)
        self.real = real
        self.serial = bool(serial)     # one serialized kernel (cpu) or a launch per band (GPU)
        self.stop_early = True         # a particle's projection ends at a sweep that moves nothing
                                       # (same bits; False: all LOCAL_SWEEPS, for bench/ab_shock_stop.py)
        self.particle_band = ti.field(ti.i32, P)            # band of particle i, -1: not shocked
        self.band_start = ti.field(ti.i32, MAX_BANDS + 1)   # first position of band b in band_order
        self.band_fill = ti.field(ti.i32, MAX_BANDS)        # scatter cursor, then count
        self.band_order = ti.field(ti.i32, P)               # particles grouped by band
        self.band_low = ti.field(ti.i32, ())                # lowest band index (before offset)
        self.band_count = ti.field(ti.i32, ())              # bands in use
        self.parameter = ti.field(real, 5)                  # h, w, up (3)
        self.changed = ti.field(ti.i32, ())                 # particles the last pass moved
        self.label_grounded = ti.field(ti.i32, P)           # 1: cluster label touches a static collider
        self.scan = PrefixScan(MAX_BANDS)
        self._band_counts = Counts(self.band_fill, self.band_start, self.band_fill)

    @ti.func
    def _height(self, x):
        return x.dot(ti.Vector([self.parameter[2], self.parameter[3], self.parameter[4]]))

    @ti.func
    def _band_low(self, state: ti.template()):
        self.band_low[None] = 2147483647
        for i in range(state.particle_count[None]):
            ti.atomic_min(self.band_low[None], ti.cast(ti.floor(self._height(state.particle_x[i]) / self.parameter[1]),
                                                       ti.i32))

    @ti.func
    def _band_count(self, state: ti.template()):
        for b in range(MAX_BANDS):
            self.band_fill[b] = 0
        for i in range(state.particle_count[None]):
            b = ti.cast(ti.floor(self._height(state.particle_x[i]) / self.parameter[1]), ti.i32) - self.band_low[None]
            if b >= MAX_BANDS:
                b = -1
            self.particle_band[i] = b
            if b >= 0:
                ti.atomic_add(self.band_fill[b], 1)

    @ti.func
    def _band_scan(self):
        # band_start = band_fill = exclusive prefix sum of the band counts (sim.scan)
        self.scan.exclusive_in_kernel(self._band_counts, 0, MAX_BANDS, 0)
        self.band_start[MAX_BANDS] = self.scan.total[0]
        self.band_count[None] = self.scan.used[0]

    @ti.func
    def _band_scatter(self, state: ti.template()):
        for i in range(state.particle_count[None]):
            b = self.particle_band[i]
            if b >= 0:
                self.band_order[ti.atomic_add(self.band_fill[b], 1)] = i

    @ti.func
    def _ground(self, state: ti.template(), contacts: ti.template(), clusters: ti.template(), m):
        for i in range(state.particle_count[None]):
            self.label_grounded[i] = 0
        for k in range(m):            # every writer stores the same 1: no race on the value
            if contacts.contact_b[k] < 0:
                self.label_grounded[clusters.particle_cluster[contacts.contact_a[k]]] = 1

    @ti.func
    def _project(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template(), i):
        """Project v_i onto its support constraints, supports held fixed; writes v_i only."""
        if model.particle_inv_mass[i] > 0 and self.label_grounded[clusters.particle_cluster[i]] == 1:
            h = self.parameter[0]
            w = self.parameter[1]
            yi = self._height(state.particle_x[i])
            up = ti.Vector([self.parameter[2], self.parameter[3], self.parameter[4]])
            v = state.particle_v[i]
            v0 = v
            lo = clusters.particle_contact_start[i]
            hi = clusters.particle_contact_start[i + 1]
            for _ in range(LOCAL_SWEEPS):
                moved = 0
                for j in range(lo, hi):
                    k = clusters.particle_contact_list[j]
                    a = contacts.contact_a[k]
                    b = contacts.contact_b[k]
                    n = contacts.contact_normal[k]      # b -> a
                    other = b if a == i else a
                    if a != i:
                        n = -n                          # now: other -> i
                    support = other < 0                 # static collider (only as b)
                    vs = ti.Vector.zero(self.real, 3)
                    if other >= 0:
                        support = yi - self._height(state.particle_x[other]) >= w
                        vs = state.particle_v[other]
                        # a support never lifts: only its sinking is passed on (an
                        # over-pushed particle must not lift the whole column above it)
                        vs -= ti.max(vs.dot(up), 0.0) * up
                    if support:
                        target = -ti.max(contacts.contact_gap[k], 0.0) / h
                        vn = (v - vs).dot(n)
                        if vn < target:
                            v += (target - vn) * n
                            moved = 1
                # a sweep that moved nothing ends the projection: the next would read the
                # same v and the same supports (lower bands, final), so it would move nothing
                # either (the same bits as LOCAL_SWEEPS sweeps; most of a resting pile's
                # particles stop after the first)
                if ti.static(self.stop_early):
                    if moved == 0:
                        break
            if (v - v0).norm_sqr() > 0:
                state.particle_v[i] = v
                ti.atomic_add(self.changed[None], 1)

    @ti.func
    def _solve_serial(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template()):
        ti.loop_config(serialize=True)
        for j in range(self.band_start[self.band_count[None]]):
            self._project(state, model, contacts, clusters, self.band_order[j])

    @ti.kernel
    def _bands(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template(),
               m: ti.i32, h: ti.f64, w: ti.f64, up0: ti.f64, up1: ti.f64, up2: ti.f64, serial: ti.template()):
        # the parameters (kernel arguments: no host write), the grounded clusters, the band
        # sort and (``serial``: one thread) the projection, in one launch (top-level loops in
        # this order, as six launches did)
        self.parameter[0] = h
        self.parameter[1] = w
        self.parameter[2] = up0
        self.parameter[3] = up1
        self.parameter[4] = up2
        self.changed[None] = 0
        self._ground(state, contacts, clusters, m)
        self._band_low(state)
        self._band_count(state)
        self._band_scan()
        self._band_scatter(state)
        if ti.static(serial):
            self._solve_serial(state, model, contacts, clusters)

    @ti.kernel
    def _solve_band(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template(),
                    lo: ti.i32, hi: ti.i32):
        for j in range(lo, hi):
            self._project(state, model, contacts, clusters, self.band_order[j])

    def velocities(self, state, model, contacts, clusters, *, h: float, up, band_width: float) -> None:
        """Sort the particles into bands and project their velocities onto their supports,
        bottom band first (``changed_count()`` says how many it changed)."""
        self._bands(state, model, contacts, clusters, clusters.contact_stored, float(h), float(band_width),
                    float(up[0]), float(up[1]), float(up[2]), self.serial)
        if not self.serial:
            starts = self.band_start.to_numpy()[: int(self.band_count[None]) + 1]
            for b in range(len(starts) - 1):
                if starts[b + 1] > starts[b]:
                    self._solve_band(state, model, contacts, clusters, int(starts[b]), int(starts[b + 1]))

    def changed_count(self) -> int:
        """Particles the last pass moved (a host read: for tests and reports, not the step)."""
        return int(self.changed[None])
