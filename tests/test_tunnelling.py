"""No tunnelling through the whole pipeline: a particle moving 50 radii per step hits a
thin static box and another particle (ccd = "auto"), and with ccd = "off" it passes
through both (the discrete test only sees the step's end points).

References: a wall with restitution e reflects the normal velocity, v' = -e v; a head-on
collision of equal masses with e = 1 exchanges the velocities (Eq. 9-10).
"""
import numpy as np
import pytest

from sim.world import World, WorldConfig
from tests.conftest import runtime_for

R, H = 0.01, 0.01
SPEED = 50 * R / H            # 50 radii per step


def _world(ccd, x, v, colliders=()):
    cfg = WorldConfig(dt=H, gravity=(0.0, 0.0, 0.0), restitution=1.0, restitution_threshold=0.0, ccd=ccd,
                      domain_min=(-2, -2, -2), domain_max=(2, 2, 2), colliders=tuple(colliders))
    x = np.asarray(x, float)
    return World(cfg, x, np.asarray(v, float), np.full(len(x), R), np.ones(len(x)))


THIN_BOX = {"shape": "box", "center": (0.0, 0.0, 0.0), "half_extents": (0.5, 0.5, 0.005),
            "rotation": (0.0, 0.0, 0.0), "restitution": 1.0}


@pytest.mark.parametrize("ccd", ["auto", "on"])
def test_fast_particle_bounces_off_a_thin_box(ccd):
    runtime_for("cpu", "f64")
    # two far-apart particles so detection runs; the first flies at the box along +z
    w = _world(ccd, [[0.0, 0.0, -0.23], [1.5, 1.5, 1.5]], [[0.0, 0.0, SPEED], [0, 0, 0]], [THIN_BOX])
    for _ in range(3):
        w.step()
        z = w.arrays()["x"][0, 2]
        assert z <= -0.005 - R + 1e-9          # never inside or past the box's -z face
    v = w.arrays()["v"][0]
    assert v[2] == pytest.approx(-SPEED, rel=1e-9)   # e = 1: reflected
    # it bounced from where it hit: 0.23 - 0.015 to the face at 50 m/s, then back
    t_hit = (0.23 - 0.015) / SPEED
    assert w.arrays()["x"][0, 2] == pytest.approx(-0.015 - SPEED * (3 * H - t_hit), abs=1e-9)


def test_thin_box_is_tunnelled_with_ccd_off():
    runtime_for("cpu", "f64")
    w = _world("off", [[0.0, 0.0, -0.23], [1.5, 1.5, 1.5]], [[0.0, 0.0, SPEED], [0, 0, 0]], [THIN_BOX])
    for _ in range(3):
        w.step()
    x, v = w.arrays()["x"][0], w.arrays()["v"][0]
    assert x[2] > 0.005 + R and v[2] == pytest.approx(SPEED)   # straight through


@pytest.mark.parametrize("ccd,hits", [("auto", True), ("off", False)])
def test_fast_particle_hits_a_resting_particle(ccd, hits):
    runtime_for("cpu", "f64")
    # the gap (0.25 m) is crossed in half a step: only the time of impact sees the contact
    w = _world(ccd, [[0.0, 0.0, -0.27], [0.0, 0.0, 0.0]], [[0.0, 0.0, SPEED], [0, 0, 0]])
    for _ in range(2):
        w.step()
    v = w.arrays()["v"]
    if hits:
        np.testing.assert_allclose(v[:, 2], [0.0, SPEED], atol=1e-9 * SPEED)   # velocities exchanged
        x = w.arrays()["x"]
        assert x[1, 2] - x[0, 2] >= 2 * R - 1e-9                              # no overlap
    else:
        np.testing.assert_allclose(v[:, 2], [SPEED, 0.0])
        assert w.arrays()["x"][0, 2] > 0.0                                     # passed through
