"""Calm steps: proving a step inert without running the detection.

A step is *inert* (``World._found``) when no stored contact is live — none closes within the
step or overlaps, ``gap + h min(v_ab . n, 0) < 0`` for none — and the last contact impulses are
all zero: then the clusters and both solves are no-ops and the World skips them.  Deciding
that needs the contact set, i.e. the broad and narrow phases, which in free fall are nine
tenths of the step (block_100k: narrow 26.7 of 38.6 ms/step, docs/benchmarks.md).

After one inert step with a full detection (step k0), the next steps' inertness follows from
bounds that cost one pass over the particles, no pair loop:

* every pair's gap at k0 was at least ``G``: the smallest stored particle–particle gap, or,
  for a pair the detection did not store, the contact margin (the narrow phase stores every
  pair with ``gap - reach + min(0, d . n) <= margin``, reach >= 0);
* between steps a pair's separation changes by its relative displacement, ``h |v_a - v_b|``
  plus the rounding of the two position updates; ``|v_a - v_b| <= delta``, the length of the
  componentwise range of all velocities (Galilean invariant: a constant velocity of the whole
  scene does not enter it); so after steps k0 .. k-1 every gap is at least ``G - A``,
  ``A = sum_j (h delta_j + rho_j)``, ``rho_j = 8 eps (max|x| + 2 h max|v|)`` (each update's
  rounding is at most eps/2 of each component, twice, for two particles);
* step k then has no live pair when ``G - A - (h delta_k + rho_k) - tau > 0`` (``h |v_ab . n|
  <= h delta_k``, and this step's update keeps every gap positive; ``tau = 16 eps (max|x| +
  2 max r + h max|v|)`` covers the rounding of the gaps the detection would compute), and no live particle–collider contact when every particle has
  ``phi - r - h |v| > tol`` for every collider surface (the same ``phi`` the narrow phase
  tests, the same ``tol``);
* the last impulses stay zero: an inert step solves nothing.

Then the step is inert, and the World skips its broad and narrow phases too: the same bits
(tests/test_world_physics.py runs a falling block both ways and compares every step).  The
proof lapses as soon as one bound fails (the next step detects in full and, if inert, starts a
new one), and at every write of positions from outside a step (``World._end_calm``: rewind,
restore, load_state, reconfigure).  Worlds that emit get no proof (the particle count changes
inside a step).  A skipped step stores no contacts: the contact report keeps the last
detection's count, its penetration is 0 (proved: no pair overlaps) and ``detections_skipped``
counts such steps.
"""

import taichi as ti

from .runtime import data_oriented
from .colliders import SHAPE_DOMAIN, tested as colliders_tested

# out[...] of the kernels below (one f64 vector: one host read)
_VMIN, _VMAX, _XMAX, _SPEED, _NEAR, _GAP = 0, 3, 6, 7, 8, 9
_SIZE = 10
_BLOCK = 256     # particles reduced serially per parallel task


@ti.kernel
def _particle_bounds(x: ti.template(), v: ti.template(), radius: ti.template(), count: ti.template(),
                     colliders: ti.template(), with_colliders: ti.template(), h: ti.f64, out: ti.template()):
    """Componentwise min and max of v, max |x|_inf, max |v|, and out[_NEAR] = 1 where some
    particle may reach a collider surface within the step: ``phi - r - h |v| <= tol``.
    Reduced per block of ``_BLOCK`` particles, then one atomic per block and entry (atomics
    on one address from every particle cost 3.2 ms at 100k, 2 threads)."""
    for k in ti.static(range(3)):
        out[_VMIN + k] = 1e300
        out[_VMAX + k] = -1e300
    out[_XMAX] = 0.0
    out[_SPEED] = 0.0
    out[_NEAR] = 0.0
    n = count[None]
    for blk in range((n + _BLOCK - 1) // _BLOCK):
        lo = ti.Vector([1e300, 1e300, 1e300], ti.f64)
        hi = -lo
        xmax = 0.0
        speed = 0.0
        near = 0
        for i in range(blk * _BLOCK, ti.min(n, (blk + 1) * _BLOCK)):
            xi = x[i]
            vi = v[i]
            v64 = ti.cast(vi, ti.f64)
            lo = ti.min(lo, v64)
            hi = ti.max(hi, v64)
            xmax = ti.max(xmax, ti.cast(ti.max(ti.abs(xi[0]), ti.abs(xi[1]), ti.abs(xi[2])), ti.f64))
            speed = ti.max(speed, ti.cast(vi.norm(), ti.f64))
            if ti.static(with_colliders):
                ri = radius[i]
                hh = ti.cast(h, colliders.real)
                eps = ti.static(2.0 ** -52 if colliders.real == ti.f64 else 2.0 ** -23)
                step = hh * vi.norm()
                tol = 16.0 * eps * (xi.norm() + ri + step)      # as the narrow phase's collider test
                for c in range(colliders.number()):
                    if colliders.collider_shape[c] == SHAPE_DOMAIN:
                        for w in ti.static(range(6)):
                            phi, _ = colliders.wall_distance(c, w, xi)
                            if phi - ri - step <= tol:
                                near = 1
                    else:
                        phi, _ = colliders.distance(c, xi)
                        if phi - ri - step <= tol:
                            near = 1
        for k in ti.static(range(3)):
            ti.atomic_min(out[_VMIN + k], lo[k])
            ti.atomic_max(out[_VMAX + k], hi[k])
        ti.atomic_max(out[_XMAX], xmax)
        ti.atomic_max(out[_SPEED], speed)
        if near:
            out[_NEAR] = 1.0


@ti.kernel
def _smallest_gap(contacts: ti.template(), out: ti.template()):
    """out[_GAP] = the smallest gap of the stored particle–particle contacts (1e300: none)."""
    out[_GAP] = 1e300
    for k in range(ti.min(contacts.contact_count[None], contacts.capacity)):
        if contacts.contact_b[k] >= 0:
            ti.atomic_min(out[_GAP], ti.cast(contacts.contact_gap[k], ti.f64))


@data_oriented
class CalmProof:
    """The running bound of the module docstring for one World (its fields allocated once)."""

    def __init__(self, real, margin: float, radius_max: float):
        self.eps = 2.0 ** -52 if real == ti.f64 else 2.0 ** -23
        self.margin = float(margin)
        self.radius_max = float(radius_max)
        self.out = ti.field(ti.f64, _SIZE)
        self.clear()

    def clear(self) -> None:
        """No proof: the next step detects in full."""
        self.G = None          # [m] smallest gap at the proof's start
        self.A = 0.0           # [m] bound of the separation lost since

    def _bounds(self, state, model, colliders, h: float):
        with_colliders = colliders_tested(colliders)
        _particle_bounds(state.particle_x, state.particle_v, model.particle_radius, state.particle_count,
                         colliders if with_colliders else self, with_colliders, float(h), self.out)

    def _read(self, h: float):
        o = self.out.to_numpy()
        delta = float(sum((o[_VMAX + k] - o[_VMIN + k]) ** 2 for k in range(3)) ** 0.5)
        xmax, vmax = float(o[_XMAX]), float(o[_SPEED])
        rho = 8.0 * self.eps * (xmax + 2.0 * h * vmax)
        tau = 16.0 * self.eps * (xmax + 2.0 * self.radius_max + h * vmax)
        return o, h * delta + rho, tau

    def start(self, state, model, colliders, contacts, h: float) -> None:
        """After an inert step's full detection (before its positions move): the proof starts
        from its contacts and velocities (one host read)."""
        self._bounds(state, model, colliders, h)
        _smallest_gap(contacts, self.out)
        o, moved, _ = self._read(h)
        self.G = min(float(o[_GAP]), self.margin)
        self.A = moved

    def holds(self, state, model, colliders, h: float) -> bool:
        """For a step after ``start`` (velocities integrated, nothing detected yet): True when
        the step is proved inert (its position update is then added to the bound); False
        ends the proof.  One host read."""
        if self.G is None:
            return False
        self._bounds(state, model, colliders, h)
        o, moved, tau = self._read(h)
        if o[_NEAR] > 0 or self.G - self.A - moved - tau <= 0:
            self.clear()
            return False
        self.A += moved
        return True
