"""Health figures of a state: energies, momentum, non-finite values, escapes, blow-ups.

One reduction kernel per figure group; they run once per frame (or on demand), never on
the per-step hot path except ``first_bad_particle``, which is a single cheap pass.
"""

import taichi as ti

from .runtime import data_oriented


@data_oriented
class HealthProbe:
    """Preallocated reduction targets (0-d fields)."""

    def __init__(self, real):
        self.kinetic = ti.field(ti.f64, ())
        self.potential = ti.field(ti.f64, ())
        self.momentum = ti.Vector.field(3, ti.f64, ())
        self.nonfinite = ti.field(ti.i32, ())
        self.outside = ti.field(ti.i32, ())
        self.max_speed = ti.field(ti.f64, ())
        self.bad_index = ti.field(ti.i32, ())

    @ti.kernel
    def _reduce(self, state: ti.template(), model: ti.template(), g: ti.types.vector(3, ti.f64),
                lo: ti.types.vector(3, ti.f64), hi: ti.types.vector(3, ti.f64), has_domain: ti.i32,
                slack: ti.f64):
        for i in range(state.particle_count[None]):
            m = ti.cast(model.particle_mass[i], ti.f64)
            x = ti.cast(state.particle_x[i], ti.f64)
            v = ti.cast(state.particle_v[i], ti.f64)
            ok = True
            for k in ti.static(range(3)):
                if not (ti.abs(x[k]) < 1e300 and ti.abs(v[k]) < 1e300):  # NaN fails every compare
                    ok = False
            if not ok:
                ti.atomic_add(self.nonfinite[None], 1)
            else:
                ti.atomic_add(self.kinetic[None], 0.5 * m * v.dot(v))
                ti.atomic_add(self.potential[None], -m * x.dot(ti.cast(g, ti.f64)))
                ti.atomic_add(self.momentum[None], m * v)
                ti.atomic_max(self.max_speed[None], v.norm())
                if has_domain:
                    r = ti.cast(model.particle_radius[i], ti.f64)
                    out = False
                    for k in ti.static(range(3)):
                        if x[k] < lo[k] + r - slack or x[k] > hi[k] - r + slack:
                            out = True
                    if out:
                        ti.atomic_add(self.outside[None], 1)

    def measure(self, state, model, gravity, domain_min, domain_max, slack: float = 0.0) -> dict:
        """Figures of the live particles.  ``outside_domain`` counts particles whose surface
        is beyond a wall by more than ``slack`` [m] (the World passes its contact slop: a
        resting particle sits up to the slop inside the floor by design)."""
        for f in (self.kinetic, self.potential, self.nonfinite, self.outside, self.max_speed):
            f[None] = 0
        self.momentum[None] = [0.0, 0.0, 0.0]
        has = domain_min is not None
        self._reduce(state, model, gravity, domain_min if has else (0.0, 0.0, 0.0),
                     domain_max if has else (0.0, 0.0, 0.0), int(has), float(slack))
        ke, pe = float(self.kinetic[None]), float(self.potential[None])
        return {
            "kinetic_energy": ke,
            "potential_energy": pe,
            "total_energy": ke + pe,
            "linear_momentum": [float(c) for c in self.momentum[None].to_numpy()],
            "nonfinite_count": int(self.nonfinite[None]),
            "outside_domain": int(self.outside[None]),
            "max_speed": float(self.max_speed[None]),
        }

    @ti.kernel
    def _first_bad(self, state: ti.template(), limit_x: float, limit_v: float):
        for i in range(state.particle_count[None]):
            x = state.particle_x[i]
            v = state.particle_v[i]
            ok = True
            for k in ti.static(range(3)):
                if not (ti.abs(x[k]) <= limit_x and ti.abs(v[k]) <= limit_v):
                    ok = False
            if not ok:
                ti.atomic_min(self.bad_index[None], i)

    def first_bad_particle(self, state, limit_x: float, limit_v: float) -> int:
        """Lowest index whose position or velocity is non-finite or past the limits, else -1."""
        big = 2 ** 31 - 1
        self.bad_index[None] = big
        self._first_bad(state, limit_x, limit_v)
        i = int(self.bad_index[None])
        return -1 if i == big else i
