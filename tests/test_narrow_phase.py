"""Narrow phase: contacts equal the brute-force predicate, carry the reference gap, normal
and TOI, and overflow is reported, never silent.

Reference (numpy float64, ``sim.reference_pairs`` / ``sim.ccd``):
  contact iff gap + h min(0, (v_a - v_b) . n) <= margin, gap = |x_a - x_b| - r_a - r_b,
  n = (x_a - x_b) / |x_a - x_b|, toi = first root of |p + t d|^2 = R^2 (0 if gap <= 0,
  1 if no root in [0, 1]).  ccd "off": overlap within the margin at x or at x + h v.
Tolerances: gap and n are a few roundings of coordinates of size S: 16 eps S; the TOI as in
test_ccd (k eps (S / |d| + 1)).
"""
import numpy as np
import pytest

from tests.conftest import runtime_for

H = 2.0e-3
MARGIN = 2.0e-3


def _gas(rt, n=800, seed=0):
    from sim.model import Model, State
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n, 3))
    r = np.where(rng.random(n) < 0.1, 0.08, 0.02)
    v = rng.normal(0.0, 5.0, (n, 3))
    v[: n // 20] *= 20.0                                    # a few fast particles (CCD matters)
    model, state = Model(n, rt.real), State(n, rt.real)
    model.load(r, np.ones(n))
    state.load(x, v, n)
    return model, state, x, r, v


def _reference_off(x, r, v, h, margin):
    from sim.broad_phase import sort_pairs
    from sim.reference_pairs import brute_force_contact_pairs
    start = brute_force_contact_pairs(x, r, None, 0.0, margin)
    end = brute_force_contact_pairs(x + h * v, r, None, 0.0, margin)
    return sort_pairs(np.unique(np.concatenate([start, end]), axis=0))


def test_contacts_equal_brute_force_all_modes():
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid, sort_pairs
    from sim.contacts import Contacts
    from sim.narrow_phase import detect_pairs
    from sim.reference_pairs import brute_force_contact_pairs
    model, state, x, r, v = _gas(rt)
    grid = Grid(len(x), rt.real, hashed=True)
    contacts = Contacts(50_000, rt.real)
    ref = sort_pairs(brute_force_contact_pairs(x, r, v, H, MARGIN))
    auto = detect_pairs(state, model, grid, contacts, H, "auto", MARGIN)
    on = detect_pairs(state, model, grid, contacts, H, "on", MARGIN)
    off = detect_pairs(state, model, grid, contacts, H, "off", MARGIN)
    assert len(ref) > 100
    np.testing.assert_array_equal(auto, ref)
    np.testing.assert_array_equal(on, ref)             # "auto" loses nothing that "on" finds
    np.testing.assert_array_equal(off, _reference_off(x, r, v, H, MARGIN))
    assert len(off) < len(ref)                          # DCD misses the speculative ones


def test_contact_fields_match_reference():
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.ccd import sphere_sphere_toi_reference
    from sim.contacts import Contacts
    from sim.narrow_phase import contact_arrays, detect
    model, state, x, r, v = _gas(rt, seed=3)
    grid = Grid(len(x), rt.real, hashed=True)
    contacts = Contacts(50_000, rt.real)
    grid.build(state, model, H, MARGIN)
    detect(state, model, grid, None, contacts, H, "auto", MARGIN)
    c = contact_arrays(contacts)
    a, b = c["a"], c["b"]
    assert np.all(a < b)
    p = x[a] - x[b]
    dist = np.linalg.norm(p, axis=1)
    R = r[a] + r[b]
    S = 4.0
    np.testing.assert_allclose(c["gap"], dist - R, atol=16 * rt.eps * S)
    np.testing.assert_allclose(c["normal"], p / dist[:, None], atol=16 * rt.eps * S / dist.min())
    d = H * (v[a] - v[b])
    ref = sphere_sphere_toi_reference(p, d, R)
    ref = np.minimum(ref, 1.0)                          # speculative only -> 1
    tol = 1e3 * rt.eps * (S / np.maximum(np.linalg.norm(d, axis=1), 1e-300) + 1.0)
    assert ((ref > 0) & (ref < 1)).sum() > 5            # real TOIs inside the step occur
    assert (ref == 0).sum() > 5
    assert np.all(np.abs(c["toi"] - ref) <= tol)


def test_overflow_counts_every_contact():
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.contacts import Contacts
    from sim.narrow_phase import detect
    from sim.reference_pairs import brute_force_contact_pairs
    model, state, x, r, v = _gas(rt, seed=4)
    grid = Grid(len(x), rt.real, hashed=True)
    small = Contacts(16, rt.real)
    grid.build(state, model, H, MARGIN)
    detect(state, model, grid, None, small, H, "auto", MARGIN)
    want = len(brute_force_contact_pairs(x, r, v, H, MARGIN))
    assert small.overflowed() and small.pushed() == want and small.count() == 16
    bigger = Contacts(2 * small.pushed(), rt.real)       # the caller grows and redoes the step
    detect(state, model, grid, None, bigger, H, "auto", MARGIN)
    assert not bigger.overflowed() and bigger.count() == want


def test_collider_contacts_match_reference():
    # plane y = 0 and a sphere collider: analytic normals, so the numpy predicate is exact
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.colliders import Colliders
    from sim.contacts import Contacts
    from sim.narrow_phase import contact_arrays, detect
    model, state, x, r, v = _gas(rt, seed=5)
    col = Colliders([dict(shape="plane", point=[0, -0.8, 0], normal=[0, 1, 0]),
                     dict(shape="sphere", center=[0.2, 0.1, 0.0], radius=0.4)], rt.real)
    grid = Grid(len(x), rt.real, hashed=True)
    contacts = Contacts(50_000, rt.real)
    grid.build(state, model, H, MARGIN)
    detect(state, model, grid, col, contacts, H, "auto", MARGIN)
    c = contact_arrays(contacts)
    d = H * v
    want = set()
    gap_p = x[:, 1] + 0.8 - r
    for i in np.nonzero(gap_p + np.minimum(0, d[:, 1]) <= MARGIN)[0]:
        want.add((i, -1))
    q = x - np.array([0.2, 0.1, 0.0])
    nq = q / np.linalg.norm(q, axis=1)[:, None]
    gap_s = np.linalg.norm(q, axis=1) - 0.4 - r
    for i in np.nonzero(gap_s + np.minimum(0, np.einsum("ij,ij->i", d, nq)) <= MARGIN)[0]:
        want.add((i, -2))
    got = {(int(a), int(b)) for a, b in zip(c["a"], c["b"]) if b < 0}
    assert len(want) > 20
    assert got == want


def test_narrow_phase_on_arch(arch):
    # the auto-mode pair set on each arch (f32: pairs within the rounding slack may flip);
    # on vulkan this lost contacts while Contacts.push (an atomic) ran inside the grid loops
    rt = runtime_for(arch, "f32")
    from sim.broad_phase import Grid
    from sim.contacts import Contacts
    from sim.narrow_phase import detect_pairs
    from sim.reference_pairs import brute_force_contact_pairs
    model, state, x, r, v = _gas(rt, n=300, seed=6)
    x = state.particle_x.to_numpy().astype(np.float64)
    v = state.particle_v.to_numpy().astype(np.float64)
    grid = Grid(len(x), rt.real, hashed=True)
    got = set(map(tuple, detect_pairs(state, model, grid, Contacts(10_000, rt.real), H, "auto", MARGIN)))
    slack = 64 * rt.eps * 4.0
    strict = set(map(tuple, brute_force_contact_pairs(x, r, v, H, MARGIN - slack)))
    loose = set(map(tuple, brute_force_contact_pairs(x, r, v, H, MARGIN + slack)))
    assert strict <= got <= loose and len(strict) > 10


def test_collider_and_overflow_on_arch(arch):
    # particle-collider contacts on each arch, f32 (the contact writes run without atomics,
    # which is what makes them complete on vulkan).  Reference: plane y = -0.8 (n = +y),
    # gap = y + 0.8 - r, contact iff gap + min(0, h v_y) <= margin; pairs from the numpy
    # predicate.  f32 slack: 64 eps |x| (|x| <= 2) on the gap, as for the pairs.
    rt = runtime_for(arch, "f32")
    from sim.broad_phase import Grid
    from sim.colliders import Colliders
    from sim.contacts import Contacts
    from sim.narrow_phase import contact_arrays, detect
    from sim.reference_pairs import brute_force_contact_pairs
    model, state, x, r, v = _gas(rt, n=300, seed=8)
    x = state.particle_x.to_numpy().astype(np.float64)
    v = state.particle_v.to_numpy().astype(np.float64)
    col = Colliders([dict(shape="plane", point=[0, -0.8, 0], normal=[0, 1, 0])], rt.real)
    grid = Grid(len(x), rt.real, hashed=True)
    contacts = Contacts(10_000, rt.real)
    grid.build(state, model, H, MARGIN)
    detect(state, model, grid, col, contacts, H, "auto", MARGIN)
    c = contact_arrays(contacts)
    slack = 64 * rt.eps * 4.0
    plane = x[:, 1] + 0.8 - r + np.minimum(0, H * v[:, 1])
    got_c = {int(a) for a, b in zip(c["a"], c["b"]) if b == -1}
    assert set(np.nonzero(plane <= MARGIN - slack)[0]) <= got_c <= set(np.nonzero(plane <= MARGIN + slack)[0])
    got_p = {(int(a), int(b)) for a, b in zip(c["a"], c["b"]) if b >= 0}
    strict = set(map(tuple, brute_force_contact_pairs(x, r, v, H, MARGIN - slack)))
    loose = set(map(tuple, brute_force_contact_pairs(x, r, v, H, MARGIN + slack)))
    assert strict <= got_p <= loose and len(strict) > 10 and len(got_c) > 10
    # buffer layout: all particle-particle contacts first, then the collider ones by particle
    first_collider = int(np.argmax(c["b"] < 0))
    assert (c["b"][:first_collider] >= 0).all() and (c["b"][first_collider:] < 0).all()
    assert (np.diff(c["a"][first_collider:]) > 0).all()
    # overflow: the count is the number found, nothing is written past the capacity
    total = contacts.pushed()
    small = Contacts(8, rt.real)
    detect(state, model, grid, col, small, H, "auto", MARGIN)
    assert small.pushed() == total and small.overflowed() and small.count() == 8
    np.testing.assert_array_equal(contact_arrays(small)["a"], c["a"][:8])   # the same first 8


_ORDER_CHILD = r"""
import hashlib, sys
import numpy as np
from sim import runtime
rt = runtime.init("cpu", "f64", threads=int(sys.argv[1]))
from sim.broad_phase import Grid
from sim.colliders import Colliders
from sim.contacts import Contacts
from sim.model import Model, State
from sim.narrow_phase import NarrowPhase, contact_arrays
rng = np.random.default_rng(3)
n = 6000
x = rng.uniform(-1, 1, (n, 3)); v = rng.normal(0, 3, (n, 3)); r = np.where(rng.random(n) < 0.1, 0.06, 0.02)
model, state = Model(n, rt.real), State(n, rt.real)
model.load(r, np.ones(n)); state.load(x, v, n)
walls = Colliders([dict(shape="domain", min=[-1] * 3, max=[1] * 3),
                   dict(shape="sphere", center=[0, 0, 0], radius=0.3)], rt.real)
digests = []
for grid in (Grid(n, rt.real, (-1,) * 3, (1,) * 3, hashed=False), Grid(n, rt.real, hashed=True)):
    narrow, contacts = NarrowPhase(rt.real), Contacts(100_000, rt.real)
    for _ in range(2):
        grid.build(state, model, 2e-3, 2e-3)
        narrow.detect(state, model, grid, walls, contacts, 2e-3, "auto", 2e-3)
        c = contact_arrays(contacts)
        digests.append(hashlib.sha256(b"".join(np.ascontiguousarray(c[k]).tobytes()
                                                for k in ("a", "b", "normal", "gap", "toi"))).hexdigest()
                       + f":{len(c['a'])}")
print(" ".join(digests))
"""


@pytest.mark.slow  # the default suite checks determinism end to end: tests/test_world_solver.py
def test_contact_order_is_deterministic_across_runs_and_threads():
    # Reference: the buffer is a function of the particle order only (owner order, then the
    # grid's visit order over cells sorted by particle index; no atomics), so the bytes of
    # (a, b, normal, gap, toi) are identical run to run and for 1 vs 2 threads (cpu, f64,
    # dense and hashed grid, pairs + walls + a sphere collider).  Subprocesses: the thread
    # count is fixed per ti.init.
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT
    out = {}
    for threads in (1, 2):
        res = subprocess.run([sys.executable, "-c", _ORDER_CHILD, str(threads)], cwd=ROOT, text=True,
                             capture_output=True, timeout=300, check=False,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert res.returncode == 0, res.stderr[-2000:]
        out[threads] = res.stdout.split()[-4:]
    dense1, dense2, hashed1, hashed2 = out[1]
    assert dense1 == dense2 and hashed1 == hashed2            # two runs, same process
    assert int(dense1.split(":")[1]) > 1000
    assert out[1] == out[2]                                   # 1 vs 2 threads


def test_crowded_owners_take_the_grid_path():
    # pass 2 writes owners with <= OWNER_LIST contacts from the list kept in pass 1 and scans
    # the grid again for the others; both paths must give the brute-force contact set
    # (reference: the speculative predicate in the module docstring, numpy f64) with the
    # same gap as the reference (|x| <= 1/6: 16 eps rounding, test_contacts_... tolerance).
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.contacts import Contacts
    from sim.narrow_phase import OWNER_LIST, NarrowPhase, _pair_count_kernel, contact_arrays
    from sim.reference_pairs import brute_force_contact_pairs
    model, state, x, r, v = _gas(rt, seed=4)
    x = x / 6.0                                         # crowded: many owners exceed the list
    state.load(x, v, len(x))
    grid, narrow, contacts = Grid(len(x), rt.real, hashed=True), NarrowPhase(rt.real), Contacts(50_000, rt.real)
    grid.build(state, model, H, MARGIN)
    narrow.detect(state, model, grid, None, contacts, H, "auto", MARGIN)
    c = contact_arrays(contacts)
    got = sorted(zip(c["a"].tolist(), c["b"].tolist()))
    want = sorted(map(tuple, brute_force_contact_pairs(x, r, v, H, MARGIN).tolist()))
    assert got == want and len(got) == contacts.pushed()
    gap_ref = np.linalg.norm(x[c["a"]] - x[c["b"]], axis=1) - r[c["a"]] - r[c["b"]]
    np.testing.assert_allclose(c["gap"], gap_ref, rtol=0, atol=16 * rt.eps)
    _pair_count_kernel(grid, narrow._visitor(state, model, contacts, 0, False))
    owned = narrow.owner_end.to_numpy()[: len(x)]
    assert (owned > OWNER_LIST).sum() > 50 and (0 < owned).sum() > 100 and owned.sum() == len(got)
