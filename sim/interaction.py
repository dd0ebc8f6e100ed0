"""User interaction: the window's mouse pushes or attracts the particles near the cursor ray.

A particle at distance rho < R from the ray o + t d (t > 0) gets, per frame,
    dv = s (1 - rho / R)^2 u,
where u is the unit vector from the ray's nearest point to the particle (s > 0: pushed away from
the ray) or toward it (s < 0: attracted).  It is a velocity change between steps, like a user's
hand in the fluid: momentum is not conserved while the mouse acts.
"""
import taichi as ti


@ti.func
def ray_falloff(p, o, d, reach):
    """(1 - rho / R)^2 and the unit vector from the ray to p; weight 0 behind the origin or beyond R."""
    w = p - o
    t = w.dot(d)
    off = w - t * d
    rho = off.norm()
    weight = 0.0
    u = ti.Vector([0.0, 0.0, 0.0])
    if t > 0 and rho < reach:
        weight = (1.0 - rho / reach) ** 2
        if rho > 1e-9 * reach:
            u = off / rho
    return weight, u


@ti.kernel
def _push(state: ti.template(), o: ti.types.vector(3, ti.f32), d: ti.types.vector(3, ti.f32), reach: ti.f32,
          speed: ti.f32):
    for i in range(state.particle_count[None]):
        p = ti.cast(state.particle_x[i], ti.f32)
        weight, u = ray_falloff(p, o, d, reach)
        if weight > 0:
            state.particle_v[i] += ti.cast(speed * weight * u, state.particle_v.dtype)


def push_particles(state, origin, direction, reach: float, speed: float) -> None:
    """Add up to |speed| [m/s] to the particles within ``reach`` [m] of the ray (speed < 0 attracts)."""
    _push(state, tuple(map(float, origin)), tuple(map(float, direction)), float(reach), float(speed))
