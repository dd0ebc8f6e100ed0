"""Particle dynamics (paper §3, Eq. 1-4) and the domain walls.

Semi-implicit (symplectic) Euler, as the paper's Eq. 3-4:

    v_{n+1} = v_n + h F/m          (Eq. 3; F = m g here, so v += h g)
    x_{n+1} = x_n + h v_{n+1}      (Eq. 4)

so free fall has the exact discrete solution
    x_n = x_0 + n h v_0 + h^2 g n (n + 1) / 2.

The domain box is the first static collider.  Its walls are resolved at the time of impact
inside the step (the position update is split at each wall crossing and the normal velocity
reflected with restitution e), never by clamping afterwards, so no particle leaves the box at
any speed.  Below ``restitution_threshold`` the wall is inelastic, so resting particles do not
jitter.

The position update also honours the collision solver's time of impact: a particle whose
earliest contact impulse happened at fraction s of the step moves with its pre-impulse
velocity for s*h and with the post-impulse velocity for the rest, so it bounces from where it
hit (``State.particle_impact_toi``).
"""

import taichi as ti

# Enough wall events for a particle crossing the box several times in one step; past that
# the remaining motion is dropped (the particle stays where its last event put it).
MAX_WALL_EVENTS = 24

# Kernel vector arguments are declared f64: ``ti.types.vector(3, float)`` is resolved when the
# module is imported (before ti.init picks the precision) and would silently be f32.
VEC3 = ti.types.vector(3, ti.f64)


@ti.func
def free_fall_velocity(v, g, h):
    """Eq. 3 with F = m g."""
    return v + h * g


@ti.func
def advance_in_box(x, v, r, lo, hi, e, threshold, duration):
    """Move a sphere (centre x, radius r) with velocity v for ``duration`` inside the box
    [lo, hi], reflecting the normal velocity at each wall's time of impact:
    v_n' = -e v_n when |v_n| > threshold, else 0.  Returns (x, v)."""
    t_left = duration
    lo_c = lo + r
    hi_c = hi - r
    for _ in range(MAX_WALL_EVENTS):
        if t_left <= 0:
            break
        # earliest wall crossing within the remaining time
        t_hit = t_left
        axis = -1
        for k in ti.static(range(3)):
            if v[k] < 0 and x[k] + v[k] * t_left < lo_c[k]:
                tk = ti.max((lo_c[k] - x[k]) / v[k], 0.0)
                if tk < t_hit or axis < 0:
                    t_hit = tk
                    axis = k
            elif v[k] > 0 and x[k] + v[k] * t_left > hi_c[k]:
                tk = ti.max((hi_c[k] - x[k]) / v[k], 0.0)
                if tk < t_hit or axis < 0:
                    t_hit = tk
                    axis = k
        if axis < 0:
            x += v * t_left
            t_left = 0.0
        else:
            x += v * t_hit
            for k in ti.static(range(3)):
                if k == axis:
                    # land exactly on the wall, then reflect (Newton's law of restitution)
                    x[k] = lo_c[k] if v[k] < 0 else hi_c[k]
                    vn = v[k]
                    v[k] = -e * vn if ti.abs(vn) > threshold else 0.0
            t_left -= t_hit
    return x, v


@ti.kernel
def integrate_velocities(state: ti.template(), model: ti.template(), g: VEC3, h: float):
    """Eq. 3 for every live particle; keeps the pre-impulse velocity for the TOI split."""
    gr = ti.cast(g, float)   # vector args are f64 on the wire (see VEC3), cast to the working precision
    for i in range(state.particle_count[None]):
        v = state.particle_v[i]
        if model.particle_inv_mass[i] > 0:
            v = free_fall_velocity(v, gr, h)
        state.particle_v[i] = v
        state.particle_v_impact[i] = v
        state.particle_impact_toi[i] = 0.0


@ti.kernel
def integrate_positions_box(state: ti.template(), model: ti.template(), lo: VEC3,
                            hi: VEC3, e: float, threshold: float, h: float):
    """Eq. 4 with walls at time of impact and the solver's impact split."""
    lo_r = ti.cast(lo, float)
    hi_r = ti.cast(hi, float)
    for i in range(state.particle_count[None]):
        x = state.particle_x[i]
        v = state.particle_v[i]
        r = model.particle_radius[i]
        s = state.particle_impact_toi[i]
        if s > 0:
            # travel to the impact point with the pre-impulse velocity; the walls reflect that
            # velocity only for this leg, the post-impulse one is reflected in the second leg
            x, _ = advance_in_box(x, state.particle_v_impact[i], r, lo_r, hi_r, e, threshold, s * h)
        x, v = advance_in_box(x, v, r, lo_r, hi_r, e, threshold, (1.0 - s) * h)
        state.particle_x[i] = x
        state.particle_v[i] = v


@ti.kernel
def integrate_positions_free(state: ti.template(), h: float):
    """Eq. 4 without a domain (unbounded scenes), with the solver's impact split."""
    for i in range(state.particle_count[None]):
        s = state.particle_impact_toi[i]
        state.particle_x[i] += h * (s * state.particle_v_impact[i] + (1.0 - s) * state.particle_v[i])


def free_fall_reference(x0, v0, g, h, n):
    """Exact discrete solution of Eq. 3-4 after n steps (numpy, float64)."""
    import numpy as np
    x0, v0, g = (np.asarray(a, np.float64) for a in (x0, v0, g))
    return x0 + n * h * v0 + h * h * g * n * (n + 1) / 2.0, v0 + n * h * g
