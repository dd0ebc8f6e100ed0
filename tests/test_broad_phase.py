"""Broad phase: the grid reports exactly the brute-force pairs (oracle tests).

Reference: a pair (a < b) is a candidate iff |x_a - x_b| <= e_a + e_b with
e = r + h |v| + margin / 2, and a contact iff gap + h min(0, (v_a - v_b) . n) <= margin
(``sim.reference_pairs``, numpy float64, O(n^2)).  Both sets must be *equal* (no tolerance:
f64 inputs, and the configurations either avoid borderline pairs by measure zero or are
exactly representable, e.g. the touching lattice).
"""
import numpy as np
import pytest

from tests.conftest import runtime_for

H = 1.0e-3
MARGIN = 1.0e-3


def _config(name: str, rng):
    n = 600
    v = rng.normal(0.0, 2.0, (n, 3))
    if name == "uniform":
        x = rng.uniform(0.0, 1.0, (n, 3)); r = np.full(n, 0.01)
    elif name == "clustered":
        centres = rng.uniform(0.0, 1.0, (5, 3))
        x = centres[rng.integers(0, 5, n)] + rng.normal(0.0, 0.03, (n, 3)); r = np.full(n, 0.008)
    elif name == "mixed_1_10":
        x = rng.uniform(0.0, 1.0, (n, 3)); r = np.where(rng.random(n) < 0.15, 0.05, 0.005)
    elif name == "negative":
        x = rng.uniform(-3.0, -1.0, (n, 3)); r = np.full(n, 0.03)
    elif name == "touching":
        # 8 x 8 x 8 lattice with spacing exactly 2 r (dyadic values: gaps are exactly 0)
        g = np.arange(8, dtype=np.float64) * 0.25
        x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) - 0.5
        n = len(x); r = np.full(n, 0.125); v = np.zeros((n, 3))
    elif name == "one_cell":
        n = 120
        x = rng.uniform(0.0, 0.01, (n, 3)); r = np.full(n, 0.05); v = np.zeros((n, 3))
    else:
        raise ValueError(name)
    return x, r, v


def _load(rt, x, r, v, capacity=None, into=(None, None)):
    from sim.model import Model, State
    n = len(x)
    cap = capacity or n
    model, state = into
    if model is None:
        model, state = Model(cap, rt.real), State(cap, rt.real)
    pad = lambda a, k: np.concatenate([a, np.zeros((cap - n,) + a.shape[1:])])  # noqa: E731
    model.load(pad(r, 1) + (np.arange(cap) >= n) * 1.0, np.ones(cap))
    state.load(pad(x, 3), pad(v, 3), n)
    return model, state


CONFIGS = ["uniform", "clustered", "mixed_1_10", "negative", "touching", "one_cell"]


# dense: the domain box's cells; hashed: hashed cells only (no box fits 0 cells); box: a
# hashed grid whose levels are dense over the occupied box when it fits 2^20 cells
GRID_KINDS = {"dense": dict(hashed=False), "hashed": dict(hashed=True, box_budget=0),
              "box": dict(hashed=True, box_budget=1 << 20)}


@pytest.mark.parametrize("kind", list(GRID_KINDS))
def test_grid_pairs_equal_brute_force(kind):
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid, sort_pairs
    from sim.contacts import Contacts
    from sim.narrow_phase import detect_pairs
    from sim.reference_pairs import brute_force_candidate_pairs, brute_force_contact_pairs
    rng = np.random.default_rng(1234)
    cap = 600
    # one grid / state for all configurations (each new object would recompile the kernels);
    # the dense box covers every configuration, the cell size adapts per build
    grid = Grid(cap, rt.real, (-3.2,) * 3, (1.2,) * 3, cell_size_hint=0.01, cell_budget=1 << 20,
                **GRID_KINDS[kind])
    contacts = Contacts(200_000, rt.real)
    model = state = None
    for name in CONFIGS:
        x, r, v = _config(name, rng)
        model, state = _load(rt, x, r, v, capacity=cap, into=(model, state))
        got_contacts = detect_pairs(state, model, grid, contacts, H, "auto", MARGIN)
        got_candidates = grid.candidate_pairs(state)
        ref_candidates = sort_pairs(brute_force_candidate_pairs(x, r, v, H, MARGIN))
        ref_contacts = sort_pairs(brute_force_contact_pairs(x, r, v, H, MARGIN))
        assert len(ref_contacts) > 0, name
        np.testing.assert_array_equal(got_candidates, ref_candidates, err_msg=name)
        np.testing.assert_array_equal(got_contacts, ref_contacts, err_msg=name)
        stats = grid.stats()
        if name == "mixed_1_10":
            assert stats["level_count"][1] > 0             # the large level is exercised
        assert stats["dense"] == [kind != "hashed"] * 2, name    # each kind scans as it says
        if name == "touching":                             # each interior site: 6 neighbours
            assert len(ref_contacts) == 3 * 8 * 8 * 7


def test_hashed_grid_is_dense_over_the_occupied_box_until_an_outlier_makes_it_too_big():
    # A hashed grid (no domain) scans dense rows of the midpoints' box where that box has at
    # most box_budget cells (default: the hash table's slots, 2 * next_pow2(capacity)); one
    # particle 1 km away makes the box ~1e15 cells (counted in floats, no i32 overflow), and
    # the level goes back to hashed cells.  Either way the pairs are the brute-force ones.
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid, sort_pairs
    from sim.contacts import Contacts
    from sim.narrow_phase import detect_pairs
    from sim.reference_pairs import brute_force_contact_pairs
    rng = np.random.default_rng(5)
    x, r, v = _config("clustered", rng)
    x = (x - x.mean(0)) * 0.3                       # ~6 cells a side at 2.5 r: fits 2048 slots
    grid = Grid(len(x), rt.real)
    contacts = Contacts(50_000, rt.real)
    model = state = None
    for far in (False, True):
        xx = x.copy()
        if far:
            xx[17] = (1000.0, -1000.0, 1000.0)
        model, state = _load(rt, xx, r, v, into=(model, state))
        got = detect_pairs(state, model, grid, contacts, H, "auto", MARGIN)
        ref = sort_pairs(brute_force_contact_pairs(xx, r, v, H, MARGIN))
        assert len(ref) > 100
        np.testing.assert_array_equal(got, ref)
        assert grid.stats()["dense"][0] is (not far), far


def test_taichi_brute_force_matches_numpy():
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import sort_pairs
    from sim.reference_pairs import BruteForcePairs, brute_force_contact_pairs
    rng = np.random.default_rng(7)
    x, r, v = _config("clustered", rng)
    model, state = _load(rt, x, r, v)
    bf = BruteForcePairs(len(x), 100_000, rt.real)
    bf.contact_pairs(state, model, H, MARGIN)
    np.testing.assert_array_equal(sort_pairs(bf.pairs()), sort_pairs(brute_force_contact_pairs(x, r, v, H, MARGIN)))


def _frame_reference(v):
    """The grid's frame (module docstring): c = 0 or the per-axis mid-range of v, whichever
    gives the smaller sum of |v - c|."""
    from sim.reference_pairs import grid_frame
    return grid_frame(v)


@pytest.mark.parametrize("drift", [(0.0, 0.0, 0.0), (40.0, -3.0, 7.0)])
def test_cell_size_follows_relative_displacement_each_step(drift):
    # level-0 cell = 2 (r + h max|v - c| / 2 + margin/2) for uniform radius and relative speed
    # (recomputed per build), c the grid's frame velocity (_frame_reference).  A uniform drift
    # of the whole set leaves the cell size as it is (Galilean invariance of the cost):
    # reference cell_size_for(r, speed, h, margin), up to the rounding of v - c.
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid, cell_size_for
    n = 64
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 1, (n, 3))
    dirs = rng.normal(size=(n, 3)); dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    grid = Grid(n, rt.real, hashed=True)
    for speed in (0.0, 5.0, 50.0):
        v = dirs * speed + np.asarray(drift)
        model, state = _load(rt, x, np.full(n, 0.01), v)
        grid.build(state, model, H, MARGIN)
        c = _frame_reference(v)
        want = cell_size_for(0.01, float(np.linalg.norm(v - c, axis=1).max()), H, MARGIN)
        assert grid.stats()["cell_size"][0] == pytest.approx(want, rel=1e-12)
        assert grid.stats()["level_count"] == [n, 0]
        if drift != (0.0, 0.0, 0.0):   # the drift is far faster than the spread: the mid-range frame
            u = dirs * speed
            rel = float(np.linalg.norm(u - 0.5 * (u.min(axis=0) + u.max(axis=0)), axis=1).max())
            assert grid.stats()["cell_size"][0] == pytest.approx(cell_size_for(0.01, rel, H, MARGIN), rel=1e-9)


def test_prefix_sum_over_many_blocks():
    # cell_start must be the exclusive prefix sum of cell_count (several 1024-cell blocks)
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import SCAN_BLOCK, Grid
    rng = np.random.default_rng(5)
    n = 5000
    x = rng.uniform(0, 1, (n, 3))
    model, state = _load(rt, x, np.full(n, 0.004), np.zeros((n, 3)))
    grid = Grid(n, rt.real, hashed=True)
    grid.build(state, model, H, 0.0)
    total = grid.stats()["cells"][0]
    assert total > 4 * SCAN_BLOCK
    counts = grid.cell_count.to_numpy()[0, :total]
    starts = grid.cell_start.to_numpy()[0, :total]
    np.testing.assert_array_equal(starts, np.concatenate([[0], np.cumsum(counts)[:-1]]))
    entries = grid.cell_entries.to_numpy()[0, :n]
    np.testing.assert_array_equal(np.sort(entries), np.arange(n))


def test_swap_nstack_2000_loses_a_contact():
    # particle 0 touches 1 and 2; 1 and 2 do not touch: the paper's single forward link
    # keeps one of the two contacts; the narrow phase keeps both.
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import Grid
    from sim.contacts import Contacts
    from sim.narrow_phase import detect_pairs
    from sim.reference_pairs import BruteForcePairs, forward_link_pairs, swap_nstack_2000
    x = np.array([[0.0, 0.0, 0.0], [-0.19, 0.0, 0.0], [0.19, 0.0, 0.0]])
    r = np.full(3, 0.1)
    links = swap_nstack_2000(x, r)
    np.testing.assert_array_equal(links, [2, -1, -1])
    np.testing.assert_array_equal(forward_link_pairs(links), [[0, 2]])     # (0, 1) is lost
    model, state = _load(rt, x, r, np.zeros((3, 3)))
    bf = BruteForcePairs(3, 16, rt.real)
    bf.forward_links(state, model)
    np.testing.assert_array_equal(bf.particle_collide.to_numpy(), links)   # parallel = sequential
    grid = Grid(3, rt.real, hashed=True)
    pairs = detect_pairs(state, model, grid, Contacts(16, rt.real), H, "auto", 0.0)
    np.testing.assert_array_equal(pairs, [[0, 1], [0, 2]])


def test_grid_on_arch(arch):
    # small f32 case on each arch; f32 rounding can flip pairs within ~8 eps of the
    # threshold, so the grid's set must lie between the strict and the loose reference.
    # (On vulkan this failed while the collector used an atomic counter in the grid loops.)
    rt = runtime_for(arch, "f32")
    from sim.broad_phase import Grid, sort_pairs
    from sim.reference_pairs import brute_force_candidate_pairs
    rng = np.random.default_rng(11)
    n = 200
    x = rng.uniform(-1, 1, (n, 3)).astype(np.float32).astype(np.float64)
    r = np.full(n, 0.08)
    model, state = _load(rt, x, r, np.zeros((n, 3)))
    grid = Grid(n, rt.real, (-1.1,) * 3, (1.1,) * 3, hashed=False)
    grid.build(state, model, H, 0.0)
    got = set(map(tuple, grid.candidate_pairs(state)))
    slack = 8 * rt.eps * 4.0        # |x| <= 2: rounding of |x_a - x_b| and of the extents
    strict = set(map(tuple, sort_pairs(brute_force_candidate_pairs(x, r - slack, None, 0, 0))))
    loose = set(map(tuple, sort_pairs(brute_force_candidate_pairs(x, r + slack, None, 0, 0))))
    assert strict <= got <= loose
    assert len(strict) > 20


def test_cell_order_permutes_all_fields_consistently():
    # after CellOrder.apply, particle k holds old particle order[k] in every field, the
    # order is a permutation, and the pair set maps onto the old one through it
    rt = runtime_for("cpu", "f64")
    from sim.broad_phase import CellOrder, Grid, sort_pairs
    rng = np.random.default_rng(21)
    x, r, v = _config("mixed_1_10", rng)
    model, state = _load(rt, x, r, v)
    grid = Grid(len(x), rt.real, hashed=True)
    grid.build(state, model, H, MARGIN)
    before = grid.candidate_pairs(state)
    order = CellOrder(len(x), rt.real)
    order.apply(grid, [model.particle_radius, state.particle_x, state.particle_v])
    perm = order.particle_order.to_numpy()
    np.testing.assert_array_equal(np.sort(perm), np.arange(len(x)))
    np.testing.assert_array_equal(state.particle_x.to_numpy(), x[perm])
    np.testing.assert_array_equal(model.particle_radius.to_numpy(), r[perm])
    grid.build(state, model, H, MARGIN)
    after = perm[grid.candidate_pairs(state)]
    np.testing.assert_array_equal(sort_pairs(np.sort(after, axis=1)), before)
