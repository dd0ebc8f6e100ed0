"""Colliders: closed-form and GJK signed distances vs numpy references, CA time of impact.

References (``sim.colliders``): closed-form SDFs in numpy float64; hulls by brute force over
the hull's triangles (independent of GJK); TOI by dense sampling + bisection of the numpy
SDF.  Tolerances: an SDF is a few roundings of coordinates of size S, so |dphi| <= k eps S
(k = 16); a TOI found to the distance tolerance tol is off by <= tol / (-n . d).
"""
import numpy as np
import pytest

from tests.conftest import runtime_for

BOX = dict(shape="box", center=[0.3, -0.2, 0.1], half_extents=[1.0, 0.5, 0.25], rotation=[20, 30, 40],
           restitution=0.3)


def _box_corners():
    from sim.colliders import euler_rotation
    R = euler_rotation(BOX["rotation"])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return signs * np.array(BOX["half_extents"]) @ R.T + np.array(BOX["center"])


def _sphere_points(rng, m=300, radius=0.7, centre=(1.0, 2.0, 3.0)):
    u = rng.normal(size=(m, 3)); u /= np.linalg.norm(u, axis=1)[:, None]
    return u * radius + np.array(centre)


def _specs(rng):
    return [BOX,
            dict(shape="box", center=[0, 0, 0], half_extents=[0.5, 0.2, 0.3],
                 rotation=np.eye(3)[[1, 2, 0]].T.tolist()),                  # matrix form
            dict(shape="sphere", center=[1, 2, 3], radius=0.7),
            dict(shape="capsule", a=[0, 0, 0], b=[1, 1, 0], radius=0.2),
            dict(shape="plane", point=[0, 1, 0], normal=[0, 2, 0]),
            dict(shape="convex", points=_box_corners()),
            dict(shape="convex", points=rng.normal(size=(40, 3)) * 0.6 - 0.5)]


def test_distances_match_numpy(arch):
    rt = runtime_for(arch, "f64" if arch == "cpu" else "f32")
    from sim.colliders import Colliders, reference_distance
    rng = np.random.default_rng(2024)
    col = Colliders(_specs(rng), rt.real)
    m = 2000 if arch == "cpu" else 200
    x = rng.uniform(-2.5, 2.5, (m, 3)).astype(np.float32).astype(np.float64)
    S = 8.0                                                        # coordinate scale
    for k, spec in enumerate(col.specs):
        phi, n = col.distance_batch(k, x)
        ref = reference_distance(spec, x)
        np.testing.assert_allclose(phi, ref, rtol=0, atol=16 * rt.eps * S, err_msg=spec.shape)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=16 * rt.eps, err_msg=spec.shape)
        # the normal points to the nearest surface point: phi(x - phi n) = 0
        back = reference_distance(spec, x - phi[:, None] * n)
        np.testing.assert_allclose(back, 0.0, atol=64 * rt.eps * S, err_msg=spec.shape)


def test_gjk_hull_of_box_equals_box_closed_form():
    rt = runtime_for("cpu", "f64")
    from sim.colliders import Colliders
    rng = np.random.default_rng(5)
    col = Colliders([BOX, dict(shape="convex", points=_box_corners())], rt.real)
    x = np.array(BOX["center"]) + rng.uniform(-1.6, 1.6, (20000, 3))   # inside, near and far
    phi_box, n_box = col.distance_batch(0, x)
    phi_hull, n_hull = col.distance_batch(1, x)
    assert (phi_box < 0).sum() > 500 and (phi_box > 0).sum() > 500
    np.testing.assert_allclose(phi_hull, phi_box, rtol=0, atol=64 * rt.eps * 4)
    far = np.abs(phi_box) > 1e-6
    np.testing.assert_allclose(n_hull[far], n_box[far], atol=1e-6)


def test_gjk_hull_of_sphere_within_sagitta():
    # points on a sphere: hull inside the ball, so d_sphere <= d_hull <= d_sphere + delta
    # with delta = R - (distance from the centre to the nearest face plane)
    rt = runtime_for("cpu", "f64")
    from sim.colliders import Colliders
    rng = np.random.default_rng(8)
    pts = _sphere_points(rng)
    col = Colliders([dict(shape="sphere", center=[1, 2, 3], radius=0.7), dict(shape="convex", points=pts)],
                    rt.real)
    spec = col.specs[1]
    delta = 0.7 - np.min(-(spec.face_normal @ np.array([1.0, 2.0, 3.0]) + spec.face_offset))
    u = rng.normal(size=(3000, 3)); u /= np.linalg.norm(u, axis=1)[:, None]
    x = np.array([1.0, 2.0, 3.0]) + u * rng.uniform(0.75, 3.0, (3000, 1))   # outside the ball
    d_sphere, _ = col.distance_batch(0, x)
    d_hull, _ = col.distance_batch(1, x)
    tol = 64 * rt.eps * 4
    assert 0 < delta < 0.1
    assert np.all(d_hull >= d_sphere - tol)
    assert np.all(d_hull <= d_sphere + delta + tol)


def test_toi_matches_reference():
    rt = runtime_for("cpu", "f64")
    from sim.colliders import Colliders, reference_sphere_toi
    rng = np.random.default_rng(77)
    col = Colliders(_specs(rng), rt.real)
    m = 12
    x0 = rng.uniform(-3, 3, (m, 3))
    for k, spec in enumerate(col.specs):
        aim = spec.a if spec.shape != "plane" else spec.a + 0 * x0
        d = (aim - x0) * 1.5 + rng.normal(0, 0.1, (m, 3))          # aimed at the collider
        tol_d = 1e-10
        toi = col.toi_batch(k, x0, 0.1, d, tol_d)
        ref = reference_sphere_toi(spec, x0, 0.1, d, samples=256)
        hit = ref <= 1.0
        assert hit.sum() > 3, spec.shape
        np.testing.assert_array_equal(toi[~hit], ref[~hit], err_msg=spec.shape)
        # |dt| <= tol / (-n . d) ~ tol / (|d| cos); aimed paths: cos >= 0.05; reference exact to 1e-15
        bound = tol_d / (0.05 * np.linalg.norm(d, axis=1)) + 1e-12
        assert np.all(np.abs(toi[hit] - ref[hit]) <= bound[hit]), spec.shape


def test_domain_walls_and_restitution():
    # a particle in a corner of the domain gets one contact per wall it can reach
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.colliders import Colliders
    from sim.contacts import Contacts
    from sim.model import Model, State
    from sim.narrow_phase import contact_arrays, detect
    col = Colliders([dict(shape="domain", min=[0, 0, 0], max=[1, 1, 1], restitution=0.8), BOX], rt.real)
    np.testing.assert_allclose(col.collider_restitution.to_numpy(), [0.8, 0.3])
    model, state = Model(2, rt.real), State(2, rt.real)
    model.load(np.full(2, 0.05), np.ones(2))
    # particle 0 touches walls x=0 and y=0 (gap 0.0 and -0.01), particle 1 in the middle
    state.load(np.array([[0.05, 0.04, 0.5], [0.5, 0.5, 0.5]]), np.zeros((2, 3)), 2)
    grid = Grid(2, rt.real, hashed=True)
    contacts = Contacts(32, rt.real)
    grid.build(state, model, 1e-3, 0.0)
    detect(state, model, grid, col, contacts, 1e-3, "auto", 0.0)
    c = contact_arrays(contacts)
    walls = sorted((tuple(np.round(n, 12)), round(g, 12)) for a, b, n, g in
                   zip(c["a"], c["b"], c["normal"], c["gap"]) if b == -1)
    assert set(c["a"][c["b"] == -1]) == {0}
    assert walls == [((0.0, 1.0, 0.0), -0.01), ((1.0, 0.0, 0.0), 0.0)]


def test_bad_spec_is_rejected():
    rt = runtime_for("cpu", "f64")
    from sim.colliders import Colliders
    with pytest.raises(ValueError, match="shape"):
        Colliders([dict(shape="torus")], rt.real)
    with pytest.raises(ValueError, match="rotation"):
        Colliders([dict(shape="box", center=[0, 0, 0], half_extents=[1, 1, 1], rotation=[1, 2])], rt.real)
