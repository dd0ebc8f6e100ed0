"""The window's mouse push / attract (sim.interaction): dv = s (1 - rho / R)^2 u, u the unit vector
from the cursor ray to the particle; nothing beyond R or behind the ray's origin."""
import numpy as np

from tests.conftest import runtime_for


def test_push_and_attract_follow_the_falloff():
    runtime_for("cpu", "f64")
    from sim.interaction import push_particles
    from sim.model import State
    import taichi as ti
    x = np.array([[0.0, 0.5, -2.0],     # rho = 0.5 of R = 1: weight 0.25, pushed +y
                  [0.0, 0.0, -3.0],     # on the ray: no direction, no change
                  [2.0, 0.0, -2.0],     # beyond R
                  [0.0, 0.5, 2.0]])     # behind the origin
    state = State(4, ti.f64)
    state.load(x, np.zeros((4, 3)), 4)
    push_particles(state, (0, 0, 0), (0, 0, -1), reach=1.0, speed=2.0)
    v = state.particle_v.to_numpy()
    np.testing.assert_allclose(v, [[0, 0.5, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]], atol=1e-6)
    push_particles(state, (0, 0, 0), (0, 0, -1), reach=1.0, speed=-2.0)     # attract: back to rest
    np.testing.assert_allclose(state.particle_v.to_numpy(), 0.0, atol=1e-6)
