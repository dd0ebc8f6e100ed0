"""Dynamics stage (Eq. 3-4) and the domain walls, against exact references."""
import numpy as np
import pytest

from sim.dynamics import free_fall_reference
from sim.world import World, WorldConfig
from tests.conftest import runtime_for


def _world(cfg, x, v, r=0.01, m=1.0):
    x = np.asarray(x, float).reshape(-1, 3)
    n = len(x)
    return World(cfg, x, np.asarray(v, float).reshape(-1, 3), np.full(n, r), np.full(n, m))


@pytest.mark.parametrize("precision", ["f64", "f32"])
def test_free_fall_matches_exact_discrete_solution(precision):
    # Reference: x_n = x0 + n h v0 + h^2 g n (n+1)/2 (exact for semi-implicit Euler, Eq. 3-4).
    rt = runtime_for("cpu", precision)
    h, n = 1.0 / 240.0, 200
    g = (0.3, -9.81, 0.1)
    x0 = np.array([[0.0, 100.0, 0.0], [1.0, 50.0, -2.0]])
    v0 = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
    w = _world(WorldConfig(dt=h, gravity=g), x0, v0)
    for _ in range(n):
        w.step()
    a = w.arrays()
    xr, vr = free_fall_reference(x0, v0, g, h, n)
    # rounding: each step adds <= ~2 ulps of |x| (two adds), so n * 2 * eps * max|x|
    scale = np.abs(xr).max() + 1.0
    tol = 2 * n * rt.eps * scale
    np.testing.assert_allclose(a["x"], xr, rtol=0, atol=tol)
    np.testing.assert_allclose(a["v"], vr, rtol=0, atol=2 * n * rt.eps * (np.abs(vr).max() + 1.0))


@pytest.mark.parametrize("e", [0.0, 0.5, 1.0])
def test_wall_bounce_keeps_e_times_speed_at_50_radii_per_step(e):
    # Reference: Newton's restitution at the wall, v_n' = -e v_n, resolved at the time of
    # impact inside the step, so the particle never leaves [min + r, max - r].
    runtime_for("cpu", "f64")
    r, h = 0.01, 1.0 / 100.0
    speed = 50 * r / h                       # 50 radii per step
    cfg = WorldConfig(dt=h, gravity=(0.0, 0.0, 0.0), restitution=e, restitution_threshold=0.0,
                      domain_min=(-1.0, -1.0, -1.0), domain_max=(1.0, 1.0, 1.0))
    # three particles heading at the -x, +y and -z walls from different offsets, on lines
    # 0.5 m apart so they never meet each other
    x0 = np.array([[0.013, -0.5, 0.5], [0.5, 0.37, 0.0], [-0.5, 0.5, -0.21]])
    v0 = np.array([[-speed, 0, 0], [0, speed, 0], [0, 0, -speed]])
    w = _world(cfg, x0, v0, r=r)
    lo, hi = -1.0 + r, 1.0 - r
    for _ in range(4):                        # 2 m of travel: one wall hit each, not the far wall
        w.step()
        x = w.arrays()["x"]
        assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
    v = w.arrays()["v"]
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), e * speed, rtol=1e-12, atol=1e-12)
    # direction reversed on the hit axis (when e > 0)
    if e > 0:
        assert v[0, 0] > 0 and v[1, 1] < 0 and v[2, 2] > 0
    # position: exact reflection.  The -x particle reaches the wall (distance d = x0 - lo) at
    # t* = d / speed, then travels e * speed * (T - t*)
    T = 4 * h
    d = x0[0, 0] - lo
    expected = lo + e * speed * (T - d / speed)
    x = w.arrays()["x"]
    assert x[0, 0] == pytest.approx(expected, abs=1e-12)


def test_no_escape_at_any_speed_with_gravity():
    # Reference: the box is closed, so every centre stays in [min + r, max - r] for any speed.
    runtime_for("cpu", "f32")
    rng = np.random.default_rng(3)
    n, r = 500, 0.02
    # the walls alone (stages.collisions = false): a gas this fast makes every pair speculative
    cfg = WorldConfig(dt=1.0 / 60.0, restitution=0.9, domain_min=(0, 0, 0), domain_max=(1, 1, 1),
                      stages={"collisions": False})
    x = rng.uniform(r, 1 - r, (n, 3))
    v = rng.normal(0, 1, (n, 3)) * 10.0 ** rng.uniform(0, 4, (n, 1))   # up to 10^4 m/s
    w = _world(cfg, x, v, r=r)
    for _ in range(30):
        w.step()
    x = w.arrays()["x"]
    slack = 4 * 2.0 ** -23                     # f32 rounding of the wall position
    assert np.all(x >= r - slack) and np.all(x <= 1 - r + slack)
    assert w.health()["outside_domain"] == 0
