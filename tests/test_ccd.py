"""Closed-form sphere–sphere time of impact, and tunnelling with ccd on/off.

Reference equation: |p + t d|^2 = (r_a + r_b)^2, first root in [0, 1] (``sim.ccd``).
Analytic head-on case: t = (|p| - R) / |d|.  Tolerances: the gap |p| - R carries an
absolute rounding error of ~ eps (|p| + R); dividing by the closing displacement, and
adding the rounding of t itself and of the inputs, gives |dt| <= k eps ((|p| + R) / |d| + 1)
with k = 16 (a few roundings in norm, products and sqrt).
"""
import numpy as np
import pytest

from tests.conftest import runtime_for


def test_head_on_matches_analytic(arch):
    rt = runtime_for(arch, "f64" if arch == "cpu" else "f32")
    from sim.ccd import sphere_sphere_toi_batch
    rng = np.random.default_rng(42)
    m = 256
    dist = rng.uniform(0.3, 2.0, m)
    R = rng.uniform(0.05, 0.25, m)
    L = rng.uniform(0.5, 5.0, m)                       # closing displacement in the step
    u = rng.normal(size=(m, 3)); u /= np.linalg.norm(u, axis=1)[:, None]
    p = u * dist[:, None]
    d = -u * L[:, None]
    toi = sphere_sphere_toi_batch(p, d, R)
    want = (dist - R) / L
    hit = want <= 1.0
    tol = 16 * rt.eps * ((dist + R) / L + 1.0)        # + 1: rounding of t itself and of u
    assert hit.sum() > 50 and (~hit).sum() > 10
    assert np.all(np.abs(toi[hit] - want[hit]) <= tol[hit])
    assert np.all(toi[~hit] == 2.0)


def test_random_matches_numpy_reference():
    rt = runtime_for("cpu", "f64")
    from sim.ccd import sphere_sphere_toi_batch, sphere_sphere_toi_reference
    rng = np.random.default_rng(9)
    m = 4000
    p = rng.normal(size=(m, 3))
    d = rng.normal(size=(m, 3)) * 2.0
    R = rng.uniform(0.1, 0.8, m)
    got = sphere_sphere_toi_batch(p, d, R)
    ref = sphere_sphere_toi_reference(p, d, R)
    hit = ref <= 1.0
    # the two formulas are algebraically equal; the textbook one loses accuracy when the
    # discriminant is small (grazing): |dt| <= eps (|p| + R)^2 / (|d| sqrt(disc)) bound,
    # so compare away from grazing (disc > 1e-6 |b|^2) with the k eps (|p|+R)/|d| bound.
    b = np.einsum("ij,ij->i", p, d); a = np.einsum("ij,ij->i", d, d)
    disc = b * b - a * (np.einsum("ij,ij->i", p, p) - R * R)
    clean = disc > 1e-6 * b * b
    np.testing.assert_array_equal(got[~hit & clean], ref[~hit & clean])
    sel = hit & clean
    tol = 1e3 * rt.eps * (np.linalg.norm(p, axis=1) + R) / np.linalg.norm(d, axis=1)
    assert sel.sum() > 200
    assert np.all(np.abs(got[sel] - ref[sel]) <= tol[sel])


def test_robust_cases():
    runtime_for("cpu", "f64")
    from sim.ccd import TOI_NONE, sphere_sphere_toi_batch
    R = np.array([2.0, 2.0, 2.0, 4.0, 2.0, 2.0, 2.0])
    p = np.array([[2.0, 0, 0],      # exactly touching, approaching      -> 0
                  [1.0, 0, 0],      # penetrating, separating            -> 0
                  [0.0, 0, 0],      # coincident centres, zero velocity  -> 0
                  [3.0, 4.0, 0],    # grazing: tangent at x=0, |p|=5, R=4 -> 0.5 exactly
                  [5.0, 0, 0],      # zero relative velocity             -> none
                  [5.0, 0, 0],      # separating                         -> none
                  [5.0, 0, 0]])     # approaching, reaches after the step -> none
    d = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0], [-6.0, 0, 0], [0.0, 0, 0],
                  [1.0, 0, 0], [-2.9, 0, 0]])
    toi = sphere_sphere_toi_batch(p, d, R)
    np.testing.assert_array_equal(toi, [0.0, 0.0, 0.0, 0.5, TOI_NONE, TOI_NONE, TOI_NONE])


def _tunnel_scene(rt):
    """A particle (r = 0.1) moving 50 radii per step through a thin box into particle 1."""
    from sim.colliders import Colliders
    from sim.model import Model, State
    h = 1.0e-2
    x = np.array([[-2.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = np.array([[5.0 / h, 0.0, 0.0], [0.0, 0.0, 0.0]])     # 5 m per step = 50 radii
    model, state = Model(2, rt.real), State(2, rt.real)
    model.load(np.full(2, 0.1), np.ones(2))
    state.load(x, v, 2)
    box = Colliders([dict(shape="box", center=[0, 0, 0], half_extents=[0.01, 1.0, 1.0])], rt.real)
    return model, state, box, h


@pytest.mark.parametrize("mode", ["auto", "on", "off"])
def test_fast_particle_through_thin_box(mode):
    # Reference: wall at x = -0.01, sphere front at -2.5 + 0.1 -> toi = (2.5 - 0.11) / 5;
    # particle 1 touched when the centres are 0.2 apart -> toi = (3.5 - 0.2) / 5.
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.contacts import Contacts
    from sim.narrow_phase import contact_arrays, detect
    model, state, box, h = _tunnel_scene(rt)
    grid = Grid(2, rt.real, hashed=True)
    contacts = Contacts(16, rt.real)
    grid.build(state, model, h, 0.0)
    detect(state, model, grid, box, contacts, h, mode, 0.0)
    c = contact_arrays(contacts)
    if mode == "off":
        assert len(c["a"]) == 0                          # tunnels: no overlap at start or end
        return
    got = {(int(a), int(b)): t for a, b, t in zip(c["a"], c["b"], c["toi"])}
    assert set(got) == {(0, 1), (0, -1)}
    tol = 64 * rt.eps * 3.5 / 5.0
    assert got[(0, -1)] == pytest.approx((2.5 - 0.11) / 5.0, abs=tol)
    assert got[(0, 1)] == pytest.approx((3.5 - 0.2) / 5.0, abs=tol)
    k = list(zip(c["a"], c["b"])).index((0, -1))
    np.testing.assert_allclose(c["normal"][k], [-1.0, 0.0, 0.0], atol=1e-12)   # collider -> particle
