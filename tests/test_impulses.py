"""Collision (Eq. 9-10) and contact (Eq. 11) impulse solvers, through the test harness.

Each test names its reference equation.  Tolerances come from the working precision's unit
round-off ``eps`` (``sim.runtime.current().eps``) and the step size h.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import runtime_for
from tests.contact_harness import ContactHarness

ROOT = Path(__file__).resolve().parents[1]
G = 9.81


def head_on(e, ratio, mode):
    """Two spheres touching along x, approaching: one collision solve, no gravity."""
    r = 0.05
    x = np.array([[0.0, 0.0, 0.0], [2 * r, 0.0, 0.0]])
    v = np.array([[1.0, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    m = np.array([1.0, ratio])
    hn = ContactHarness(x, v, r, m, h=1e-3, gravity=(0, 0, 0), restitution=e, threshold=0.0, mode=mode)
    hn.generate_contacts()
    hn.solve()
    return hn.v(), v, m


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_two_body_head_on_matches_analytic(precision):
    rt = runtime_for("cpu", precision)
    for mode, e in [(mode, e) for mode in ("parallel", "sequential") for e in (0.0, 0.5, 1.0)]:
        for ratio in (1.0, 10.0, 1000.0):
            got, v, m = head_on(e, ratio, mode)
            # Reference (1-D impact with restitution e, from Eq. 9-10):
            #   v1' = (m1 v1 + m2 v2 + m2 e (v2 - v1)) / (m1 + m2)
            #   v2' = (m1 v1 + m2 v2 + m1 e (v1 - v2)) / (m1 + m2)
            (v1, v2), (m1, m2) = v[:, 0], m
            ref1 = (m1 * v1 + m2 * v2 + m2 * e * (v2 - v1)) / (m1 + m2)
            ref2 = (m1 * v1 + m2 * v2 + m1 * e * (v1 - v2)) / (m1 + m2)
            # ~10 rounded operations on speeds of order |v1 - v2| = 1.5.
            tol = 16 * rt.eps * 1.5
            assert abs(got[0, 0] - ref1) <= tol, (e, ratio, got[0, 0], ref1)
            assert abs(got[1, 0] - ref2) <= tol, (e, ratio, got[1, 0], ref2)
            assert np.all(np.abs(got[:, 1:]) <= tol)


def random_gas(seed, n, box=1.0, r=0.03, speed=1.0):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    spacing = (box - 4 * r) / side
    x = 2 * r + (grid + 0.5) * spacing + rng.uniform(-0.2, 0.2, (n, 3)) * (spacing - 2 * r)
    v = rng.normal(size=(n, 3)) * speed
    return x, v


@pytest.mark.parametrize("precision,rel_tol", [("f32", 1e-6), ("f64", 1e-12)])
def test_linear_momentum_conserved(precision, rel_tol):
    # Reference: sum_i m_i v_i is invariant under Eq. 9 (J n/m_a m_a - J n/m_b m_b = 0) and
    # under the pair contact impulses; no gravity, particle-particle contacts only (the walls
    # of the closed box are never reached in these 60 steps: checked below).
    runtime_for("cpu", precision)
    n, r = 300, 0.02
    x, v = random_gas(4, n, box=0.5, r=r, speed=1.0)
    x += 0.75                                  # a 0.5 m gas in the middle of a 2 m box
    m = np.random.default_rng(5).uniform(0.5, 2.0, n)
    hn = ContactHarness(x, v, r, m, h=2e-3, gravity=(0, 0, 0), box_min=(0, 0, 0), box_max=(2, 2, 2),
                        restitution=0.7, threshold=0.0)
    p0 = hn.momentum()
    scale = float(np.sum(m * np.linalg.norm(v, axis=1)))
    impulses = 0
    for _ in range(60):
        hn.step()
        impulses += hn.solver.sweeps_used() > 0
        assert np.all(hn.contacts.contact_b.to_numpy()[: hn.contacts.count()] >= 0), "reached a wall"
    assert impulses > 20, "too few collisions to test anything"
    assert np.max(np.abs(hn.momentum() - p0)) <= rel_tol * scale


@pytest.mark.parametrize("mode", ["parallel", "sequential"])
def test_newtons_cradle(mode):
    # Reference: a line of equal touching elastic balls (e = 1) passes the first ball's
    # momentum to the last one: v_last -> v_0, every other ball -> 0 (Eq. 10 applied to
    # the current approach velocity, sweep after sweep down the chain).
    runtime_for("cpu", "f64")
    r = 0.05
    x = np.array([[2 * r * i, 0.0, 0.0] for i in range(5)])
    v = np.zeros((5, 3))
    v[0, 0] = 1.0
    hn = ContactHarness(x, v, r, 1.0, h=1e-3, gravity=(0, 0, 0), restitution=1.0, threshold=0.01,
                        mode=mode)
    for _ in range(20):
        hn.step()
    vx = hn.v()[:, 0]
    assert vx[4] >= 0.95
    assert np.all(np.abs(vx[:4]) <= 0.05)


def settle(hn, steps):
    """Run; returns kinetic energy and max penetration (fraction of r) per step."""
    ke, pen = [], []
    for _ in range(steps):
        hn.step()
        ke.append(hn.kinetic_energy())
        pen.append(hn.max_penetration())
    return np.array(ke), np.array(pen)


def check_settled(ke, pen, settle_from):
    # Reference: a resting stack is static, v = 0: after settling the kinetic energy stays
    # below 1e-4 of its peak (no jitter, no explosion), and every gap stays >= -0.01 r.
    assert np.max(pen[settle_from:]) <= 0.01, np.max(pen[settle_from:])
    assert np.max(ke[settle_from:]) <= 1e-4 * np.max(ke), (np.max(ke[settle_from:]), np.max(ke))


def test_resting_column_settles():
    runtime_for("cpu", "f32")
    r, n = 0.05, 10
    y = r + np.arange(n) * 2.1 * r + 0.05 * r   # gaps of 0.1 r: the column drops onto itself
    x = np.stack([np.zeros(n), y, np.zeros(n)], 1)
    hn = ContactHarness(x, np.zeros((n, 3)), r, 1.0, h=1 / 600, box_min=(-0.5, 0, -0.5),
                        box_max=(0.5, 3, 0.5), restitution=0.5, wall_restitution=0.5,
                        threshold=0.1, max_push_speed=0.02)
    ke, pen = settle(hn, 400)
    check_settled(ke, pen, 250)
    np.testing.assert_allclose(hn.x()[:, [0, 2]], 0.0, atol=1e-6)   # symmetric: no drift


@pytest.mark.slow
def test_small_pile_settles():
    # Frictionless spheres slosh for ~1400 steps (2.3 s) before they come to rest: slow.
    runtime_for("cpu", "f32")
    rng = np.random.default_rng(8)
    r = 0.025
    g = np.stack(np.meshgrid(np.arange(7), np.arange(3), np.arange(7), indexing="ij"), -1).reshape(-1, 3)
    x = 0.05 + g * 2.2 * r + rng.uniform(-0.05, 0.05, g.shape) * r
    hn = ContactHarness(x, np.zeros_like(x), r, 1.0, h=1 / 600, box_min=(0.0, 0.0, 0.0),
                        box_max=(0.44, 1.0, 0.44), restitution=0.0, wall_restitution=0.0,
                        threshold=0.1, max_push_speed=0.02)
    ke, pen = settle(hn, 2100)
    check_settled(ke, pen, 1500)


def test_elastic_gas_keeps_energy():
    # Reference: elastic impulses (e = 1, walls too) conserve kinetic energy exactly; the
    # capped push-out is the only source, so |E - E0| <= 1% over the run.
    runtime_for("cpu", "f64")
    x, v = random_gas(11, 200, box=0.6, r=0.03, speed=1.0)
    hn = ContactHarness(x, v, 0.03, 1.0, h=2e-3, gravity=(0, 0, 0), box_min=(0, 0, 0),
                        box_max=(0.6, 0.6, 0.6), restitution=1.0, wall_restitution=1.0, threshold=0.0)
    e0 = hn.kinetic_energy()
    worst = 0.0
    collisions = 0
    for _ in range(300):
        collisions += hn.solver.sweeps_used() > 0
        hn.step()
        worst = max(worst, abs(hn.kinetic_energy() - e0) / e0)
    assert collisions > 100, "too few collisions to test anything"
    assert worst <= 0.01, worst


@pytest.mark.slow
def test_elastic_gas_5000_particles_10000_steps():
    runtime_for("cpu", "f32")
    x, v = random_gas(12, 5000, box=1.0, r=0.012, speed=1.0)
    hn = ContactHarness(x, v, 0.012, 1.0, h=1e-3, gravity=(0, 0, 0), box_min=(0, 0, 0),
                        box_max=(1, 1, 1), restitution=1.0, wall_restitution=1.0, threshold=0.0)
    e0 = hn.kinetic_energy()
    for step in range(10000):
        hn.step()
        if step % 100 == 0:
            assert abs(hn.kinetic_energy() - e0) <= 0.01 * e0
    assert abs(hn.kinetic_energy() - e0) <= 0.01 * e0


def pile_snapshot(seed=3):
    """A settling pile in the middle of its fall: a dense contact set for solver comparisons."""
    rng = np.random.default_rng(seed)
    r = 0.025
    g = np.stack(np.meshgrid(np.arange(6), np.arange(5), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
    x = 0.05 + g * 2.05 * r + rng.uniform(-0.02, 0.02, g.shape) * r
    return x, r


@pytest.mark.parametrize("precision", ["f64"])
def test_parallel_contact_solve_converges_to_sequential(precision):
    # Reference: the contact solve is the projection of v onto {v : v_ab.n >= target_k}
    # in the mass metric, whose solution is unique; projected Gauss-Seidel converges to it
    # in any order, and so does projected SOR for 0 < omega < 2 (the World's over-relaxed
    # Eq. 11).  The coloured order, the sequential (paper) order and the coloured order
    # over-relaxed by 1.5 (and by 1.6 with the last two sweeps at omega 1, the Gauss-Seidel
    # tail) must agree once all have converged: to 1e-6 of g h after 3000 sweeps.
    rt = runtime_for("cpu", precision)
    x, r = pile_snapshot()
    h = 1 / 600
    results = {}
    for mode, omega, tail in (("parallel", 1.0, 0), ("sequential", 1.0, 0), ("parallel", 1.5, 0), ("parallel", 1.6, 2)):
        hn = ContactHarness(x, np.zeros_like(x), r, 1.0, h=h, box_min=(0, 0, 0), box_max=(0.4, 1, 0.4),
                            contact_iterations=3000, mode=mode, max_push_speed=0.05, margin=0.1 * r)
        v = np.zeros_like(x)
        v[:, 1] = -G * h * np.linspace(1, 3, len(x))   # uneven approach: many active contacts
        hn.state.particle_v.from_numpy(v.astype(hn.np_real))
        hn.generate_contacts()
        hn.clusters.build(hn.contacts, hn.n)
        hn.solver.solve_contacts(hn.state, hn.model, hn.contacts, hn.clusters, h=h, iterations=3000,
                                 max_push_speed=0.05, mode=mode, relaxation=omega, tail=tail)
        results[mode, omega] = hn.v()
    assert int(hn.clusters.cluster_largest[None]) > 0.9 * len(x)
    tol = 1e-6 * G * h + 100 * rt.eps
    np.testing.assert_allclose(results["parallel", 1.0], results["sequential", 1.0], atol=tol)
    np.testing.assert_allclose(results["parallel", 1.5], results["sequential", 1.0], atol=tol)
    np.testing.assert_allclose(results["parallel", 1.6], results["sequential", 1.0], atol=tol)


# ---------------------------------------------------------------------------- slab order (sim.slabs)
def _slab_pile(mode="cluster", big_cluster=8, packed_min=None, squeeze=1.0):
    """The pile snapshot in the cluster order, its clusters of more than ``big_cluster``
    contacts swept in slabs (the World's threshold is 4096; 8 puts this pile's one cluster there);
    ``squeeze`` < 1 moves the particles towards their centre (penetrations)."""
    x, r = pile_snapshot()
    x = x.mean(axis=0) + (x - x.mean(axis=0)) * squeeze
    h = 1 / 600
    hn = ContactHarness(x, np.zeros_like(x), r, 1.0, h=h, box_min=(0, 0, 0), box_max=(0.4, 1, 0.4),
                        mode=mode, max_push_speed=0.05, margin=0.1 * r, big_cluster=big_cluster,
                        packed_min=packed_min)
    v = np.zeros_like(x)
    v[:, 1] = -G * h * np.linspace(1, 3, len(x))   # uneven approach: every contact live
    v[:, 0] = 0.3 * G * h * np.sin(np.arange(len(x)))
    hn.state.particle_v.from_numpy(v.astype(hn.np_real))
    hn.generate_contacts()
    hn.clusters.build(hn.contacts, hn.n)
    hn.solver.forget()
    return hn, h


def test_slab_order_is_a_conflict_free_permutation_in_key_order():
    # Reference (sim.slabs): the slab order holds every contact of the big clusters exactly
    # once; inside a slab the contacts keep their (cluster, key) order; and two slabs of one
    # parity share no particle, which is what lets one parallel loop sweep them with the
    # bits of one thread (no particle written by two tasks at once).
    runtime_for("cpu", "f64")
    hn, h = _slab_pile()
    cl, co = hn.clusters, hn.contacts
    slabs = hn.solver.gauss_seidel.slabs
    slabs.build(hn.state, hn.model, co, cl)
    used = int(slabs.slabs[None])
    start = slabs.task_start.to_numpy()
    order = slabs.slab_contact.to_numpy()
    m = cl.contact_stored
    cluster_order = cl.contact_order.to_numpy()[:m]
    position = np.empty(m, np.int64)
    position[cluster_order] = np.arange(m)
    counts = cl.cluster_contact_count.to_numpy()[:int(cl.cluster_count[None])]
    a, b = co.contact_a.to_numpy()[:m], co.contact_b.to_numpy()[:m]
    starts = cl.cluster_start.to_numpy()
    big = set()
    for c in np.nonzero(counts > 8)[0]:
        big.update(cluster_order[starts[c]:starts[c] + counts[c]].tolist())
    assert used >= 3 and len(big) > 0.9 * m          # several slabs; the pile is one cluster
    assert sorted(order[:start[-1]].tolist()) == sorted(big)
    from sim.slabs import MAX_SLABS
    for parity in (0, 1):
        owner = {}
        for t in range(parity, used, 2):
            ks = order[start[t]:start[t + 1]]
            assert np.all(np.diff(position[ks]) > 0)           # (cluster, key) order kept
            for p in set(a[ks].tolist()) | set(b[ks][b[ks] >= 0].tolist()):
                assert owner.setdefault(p, t) == t, (p, owner[p], t)   # one task per particle
    assert np.all(start[used:MAX_SLABS + 1] == start[used])   # no slab past the used ones


def test_slab_sweep_is_gauss_seidel_in_slab_order():
    # Reference: one Eq. 11 sweep (cold start) in numpy, contact by contact in the slab
    # order, v_a += w_a dJ n, v_b -= w_b dJ n with J_k = max(J_k + (-max(gap, 0)/h - v_ab.n) /
    # (w_a + w_b), 0), then the small clusters in key order.  Squeezed so that approaching
    # contacts overlap (Eq. 11 acts).  The parallel sweep must be that sequence: each velocity takes at most
    # ~12 updates of a few roundings each (f64; the projection does not amplify them), so
    # 64 eps of the largest speed.
    rt = runtime_for("cpu", "f64")
    hn, h = _slab_pile(squeeze=0.97)
    cl, co = hn.clusters, hn.contacts
    m = cl.contact_stored
    v0 = hn.v().copy()
    hn.solver.solve_contacts(hn.state, hn.model, co, cl, h=h, iterations=1, max_push_speed=0.0, mode="cluster")
    slabs = hn.solver.gauss_seidel.slabs
    start = slabs.task_start.to_numpy()
    used = int(slabs.slabs[None])
    order = slabs.slab_contact.to_numpy()
    from sim.slabs import MAX_SLABS
    tasks = list(range(0, used, 2)) + list(range(1, used, 2)) + [MAX_SLABS]
    seq = [order[start[t]:start[t + 1]] for t in tasks]
    big = set(np.concatenate(seq).tolist())
    small = [k for k in cl.contact_order.to_numpy()[:m] if k not in big]
    a, b = co.contact_a.to_numpy()[:m], co.contact_b.to_numpy()[:m]
    nrm = co.contact_normal.to_numpy()[:m].astype(np.float64)
    gap = co.contact_gap.to_numpy()[:m].astype(np.float64)
    w = 1.0 / hn.mass

    def sweep(keys):
        v = v0.copy()
        J = np.zeros(m)
        for k in keys:
            wa, wb = w[a[k]], (w[b[k]] if b[k] >= 0 else 0.0)
            vn = (v[a[k]] - (v[b[k]] if b[k] >= 0 else 0.0)) @ nrm[k]
            new = max(J[k] + (-max(gap[k], 0.0) / h - vn) / (wa + wb), 0.0)
            dj, J[k] = new - J[k], new
            v[a[k]] += dj * wa * nrm[k]
            if b[k] >= 0:
                v[b[k]] -= dj * wb * nrm[k]
        return v
    v = sweep(list(np.concatenate(seq)) + small)
    assert len(small) < 0.1 * m
    assert np.abs(hn.v() - v0).max() > 0                   # Eq. 11 stopped approaches
    tol = 64 * rt.eps * np.abs(v).max()
    np.testing.assert_allclose(hn.v(), v, rtol=0, atol=tol)
    # and the order is seen: the cluster order's sequence (not cut in slabs) gives other velocities
    assert np.abs(sweep(cl.contact_order.to_numpy()[:m]) - hn.v()).max() > 100 * tol


@pytest.mark.parametrize("lanes", [2, 3, 4])
def test_slabs_swept_several_at_once_give_the_bits_of_one_after_another(lanes):
    # Reference: slabs of one parity share no particle (test above), so a worker that sweeps
    # ``lanes`` of them at once, one contact of each in turn (sim.slabs.LANES), runs the same
    # updates on the same values as one slab after another, each in its own order: a whole
    # contact solve (collisions, Eq. 11 and push-out, 8 sweeps each, in slabs on both
    # threads) must give x and v bit for bit (f64, cpu), whatever the lanes.
    rt = runtime_for("cpu", "f64")
    # a row of 64 x 3 x 3 particles 1.98 r apart (overlapping), squeezed along the row and
    # falling unevenly: one cluster, ~40 slabs of 3 r, several per worker and parity
    r, h = 0.01, 1 / 600
    g = np.stack(np.meshgrid(np.arange(64), np.arange(3), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    x = (g * 1.98 * r + r * 1.5).astype(np.float64)
    v = np.zeros_like(x)
    v[:, 0] = -0.2 * (x[:, 0] - x[:, 0].mean())
    v[:, 1] = -G * h * np.linspace(1, 3, len(x))
    runs = []
    for n in (1, lanes):
        hn = ContactHarness(x, v, r, 1.0, h=h, box_min=(0, 0, 0), box_max=(1.4, 0.2, 0.2), mode="cluster",
                            max_push_speed=0.05, margin=0.1 * r, big_cluster=8)
        hn.generate_contacts()
        hn.clusters.build(hn.contacts, hn.n)
        hn.solver.forget()
        hn.solver.gauss_seidel.lanes = n
        x0 = hn.x().copy()
        hn.solver.solve_collisions(hn.state, hn.model, hn.contacts, hn.clusters, hn.collider_restitution, h=h,
                                   iterations=8, restitution=0.3, mode="cluster")
        hn.solver.solve_contacts(hn.state, hn.model, hn.contacts, hn.clusters, h=h, iterations=8,
                                 max_push_speed=0.05, slop=0.0, mode="cluster")
        slabs = hn.solver.gauss_seidel.slabs
        assert int(slabs.slabs[None]) >= 2 * lanes * rt.threads       # several slabs a worker and parity
        runs.append((hn.x().copy(), hn.v().copy()))
    assert np.abs(runs[0][0] - x0).max() > 0                           # pushed apart
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_mark_live_marks_a_cluster_where_any_of_its_contacts_is_live():
    # Reference (GaussSeidel.mark_live): a cluster is live iff one of its contacts closes
    # within the step or overlaps, gap + h min(v_ab . n, 0) < 0, or carries an impulse > 0
    # (numpy over every contact).  Clusters: pairs 2 r + 1 mm apart, approaching (live) or
    # separating (dead), one dead pair with an impulse (live), and 6-particle chains whose only
    # live contact is the first, or the last, in the cluster's order (the scan may stop at
    # the first live contact only).  No gravity, f64.
    runtime_for("cpu", "f64")
    r, h, d = 0.01, 1e-3, 0.021
    x, v = [], []
    for p in range(6):                                   # pairs at y = 0.1 p
        x += [[0.0, 0.1 * p, 0.0], [d, 0.1 * p, 0.0]]
        s = 2.0 if p % 2 == 0 else -2.0                  # approaching: closes 4 mm in the step
        v += [[s, 0.0, 0.0], [-s, 0.0, 0.0]]
    for c, live_at in ((0, 0), (1, 4)):                  # chains at z = 0.2 c + 0.3
        for i in range(6):                               # every pair separates at 0.5 m/s, but
            x.append([d * i, 0.0, 0.3 + 0.2 * c])        # (live_at, live_at + 1) closes at 1.5 m/s
            v.append([0.5 * i - (2.0 if i > live_at else 0.0), 0.0, 0.0])
    x, v = np.array(x), np.array(v)
    hn = ContactHarness(x, v, r, 1.0, h=h, gravity=(0.0, 0.0, 0.0), mode="cluster", margin=0.002)
    m = hn.generate_contacts()
    hn.clusters.build(hn.contacts, hn.n)
    a, b = hn.contacts.contact_a.to_numpy()[:m], hn.contacts.contact_b.to_numpy()[:m]
    nrm = hn.contacts.contact_normal.to_numpy()[:m]
    gap = hn.contacts.contact_gap.to_numpy()[:m]
    impulse = np.zeros(hn.contacts.capacity)
    k_dead = int(np.nonzero((a == 2) & (b == 3))[0][0])  # pair 1 separates: give it an impulse
    impulse[k_dead] = 1e-6
    field = hn.solver._no_impulse
    field.from_numpy(impulse)
    gs = hn.solver.gauss_seidel
    gs.mark_live(hn.state, hn.model, hn.contacts, hn.clusters, field, h)
    vab = v[a] - v[b]
    live = (gap + h * np.minimum(np.einsum("ij,ij->i", vab, nrm), 0.0) < 0) | (impulse[:m] > 0)
    label = hn.clusters.particle_cluster.to_numpy()
    roots = hn.clusters.cluster_root.to_numpy()[:hn.clusters.cluster_count[None]]
    want = {int(root): bool(live[label[a] == root].any()) for root in roots}
    got = {int(root): bool(gs.label_live[int(root)]) for root in roots}
    assert len(roots) == 8 and got == want
    assert sorted(want.values()) == [False, False, True, True, True, True, True, True]
    field.fill(0)


def test_the_push_out_reuses_the_eq11_gather_bitwise(monkeypatch):
    # Reference: the same contact solve (Eq. 11, then the push-out) with the push-out gathering
    # its big cluster's contacts and masses again, as it did before it reused the Eq. 11 sweeps'
    # gather.  Nothing between the two writes a contact, a mass or a cluster, so the x and v
    # must agree bit for bit (f64, cpu), and the push-out must have moved something.
    runtime_for("cpu", "f64")
    from sim.impulses import GaussSeidel
    hn, h = _slab_pile(big_cluster=0, packed_min=16, squeeze=0.97)
    x0, v0 = hn.x().copy(), hn.v().copy()

    def solve():
        hn.solver.forget()
        hn.state.particle_x.from_numpy(x0.astype(hn.np_real))
        hn.state.particle_v.from_numpy(v0.astype(hn.np_real))
        hn.solver.solve_contacts(hn.state, hn.model, hn.contacts, hn.clusters, h=h, iterations=4,
                                 max_push_speed=0.05, slop=0.0, mode="cluster")
        return hn.x().copy(), hn.v().copy()
    x1, v1 = solve()
    sweep = GaussSeidel.sweep
    calls = []

    def gather_again(self, *args, gathered=False, **kw):
        calls.append(gathered)
        return sweep(self, *args, gathered=False, **kw)
    monkeypatch.setattr(GaussSeidel, "sweep", gather_again)
    x2, v2 = solve()
    assert calls == [False, True]                 # Eq. 11 gathers, the push-out would reuse it
    assert np.abs(x1 - x0).max() > 0              # the squeezed pile is pushed apart
    assert np.array_equal(x1, x2) and np.array_equal(v1, v2)

@pytest.mark.parametrize("arch_name,push,omega,sweeps,tail", [
    ("cpu", False, 1.0, 1, 0), ("cpu", False, 1.5, 1, 0), ("cpu", True, 1.0, 1, 0), ("cpu", False, 1.5, 3, 1),
    ("vulkan", False, 1.5, 1, 0), ("vulkan", False, 1.6, 3, 2)])
def test_packed_sweep_is_gauss_seidel_in_visit_order(arch_name, push, omega, sweeps, tail):
    # Reference (sim.impulses PackedClusters): a cluster of at least ``packed_min`` contacts
    # is swept in its visit order, S = STREAMS interleaved runs of its key order: visit
    # u = t S + s is key-order position s q + t (q = ceil(L / S); positions >= L skipped);
    # smaller clusters in key order.  ``sweeps`` sweeps (cold start) in numpy in that order:
    # Eq. 11 over-relaxed by omega (projected SOR), the last ``tail`` of them at omega 1
    # (the Gauss-Seidel tail, ``solve_contacts(tail=)``),
    # J_k = max(J_k + omega (-max(gap, 0)/h - v_ab.n) / (w_a + w_b), 0), v_a += w_a dJ n,
    # v_b -= w_b dJ n; or (push) the push-out's split impulse on displacements d with the
    # predicted gap p = gap + h v_ab.n, P_k = max(P_k + (min(-(p + slop), h u_max) - d_ab.n) /
    # (w_a + w_b), 0).  Each particle takes at most ~12 updates a sweep of a few roundings (f64
    # on the cpu, f32 on Vulkan), so 64 eps of the largest speed (or push) a sweep.
    from sim.impulses import STREAMS
    rt = runtime_for(arch_name, "f64" if arch_name == "cpu" else "f32")
    # no slabs; clusters of >= 16 contacts gathered; squeezed to 1.99 r apart (overlaps)
    hn, h = _slab_pile(big_cluster=0, packed_min=16, squeeze=0.97)
    cl, co = hn.clusters, hn.contacts
    m = cl.contact_stored
    v = hn.v().copy()
    v0 = v.copy()
    x0 = hn.x().copy()
    u_max, slop = 0.05, 0.0
    if push:
        hn.solver.solve_contacts(hn.state, hn.model, co, cl, h=h, iterations=1, max_push_speed=u_max,
                                 slop=slop, mode="cluster", velocities=False)
    else:
        hn.solver.solve_contacts(hn.state, hn.model, co, cl, h=h, iterations=sweeps, max_push_speed=0.0,
                                 mode="cluster", relaxation=omega, tail=tail)
    order = cl.contact_order.to_numpy()[:m]
    starts = cl.cluster_start.to_numpy()
    counts = cl.cluster_contact_count.to_numpy()[:int(cl.cluster_count[None])]
    seq, gathered = [], 0
    for c, L in enumerate(counts):
        keys = order[starts[c]:starts[c] + L]
        if L >= 16:
            q = -(-L // STREAMS)
            keys = [keys[s * q + t] for t in range(q) for s in range(STREAMS) if s * q + t < L]
            gathered += L
        seq.extend(keys)
    assert gathered > 0.9 * m                          # the pile is one big cluster
    a, b = co.contact_a.to_numpy()[:m], co.contact_b.to_numpy()[:m]
    nrm = co.contact_normal.to_numpy()[:m].astype(np.float64)
    gap = co.contact_gap.to_numpy()[:m].astype(np.float64)
    w = 1.0 / hn.mass
    J = np.zeros(m)
    d = np.zeros_like(v)
    for i in range(sweeps):
        w_i = omega if i < sweeps - tail else 1.0
        for k in seq:
            wa, wb = w[a[k]], (w[b[k]] if b[k] >= 0 else 0.0)
            vab = v[a[k]] - (v[b[k]] if b[k] >= 0 else 0.0)
            if push:
                target = min(-(gap[k] + h * (vab @ nrm[k]) + slop), h * u_max)
                dab = d[a[k]] - (d[b[k]] if b[k] >= 0 else 0.0)
                new = max(J[k] + (target - dab @ nrm[k]) / (wa + wb), 0.0)
            else:
                new = max(J[k] + w_i * (-max(gap[k], 0.0) / h - vab @ nrm[k]) / (wa + wb), 0.0)
            dj, J[k] = new - J[k], new
            moved = d if push else v
            moved[a[k]] += dj * wa * nrm[k]
            if b[k] >= 0:
                moved[b[k]] -= dj * wb * nrm[k]
    if push:
        assert np.abs(d).max() > 0                     # the pile penetrates: something to push
        np.testing.assert_allclose(hn.x() - x0, d, rtol=0, atol=64 * rt.eps * np.abs(x0).max())
    else:
        assert np.abs(hn.v() - v0).max() > 0              # overlapping and approaching: Eq. 11 acts
        np.testing.assert_allclose(hn.v(), v, rtol=0, atol=64 * sweeps * rt.eps * np.abs(v).max())


def test_slab_order_converges_to_sequential():
    # Reference: as test_parallel_contact_solve_converges_to_sequential: the projection is
    # unique, so Gauss-Seidel in the slab order and in the paper's order agree once
    # converged, to 1e-6 of g h after 3000 sweeps.
    rt = runtime_for("cpu", "f64")
    results = {}
    for mode in ("cluster", "sequential"):
        hn, h = _slab_pile(mode)
        hn.solver.solve_contacts(hn.state, hn.model, hn.contacts, hn.clusters, h=h, iterations=3000,
                                 max_push_speed=0.05, mode=mode)
        results[mode] = hn.v()
    assert int(hn.solver.gauss_seidel.slabs.slabs[None]) >= 3        # the cluster order swept slabs
    np.testing.assert_allclose(results["cluster"], results["sequential"], atol=1e-6 * G * h + 100 * rt.eps)


def test_collision_modes_agree_on_disjoint_pairs():
    # Reference: when every cluster is one pair, all orders are the same computation: the
    # three modes give bitwise identical velocities (Eq. 10 once per pair).
    runtime_for("cpu", "f64")
    rng = np.random.default_rng(9)
    n = 200
    x = np.repeat(rng.uniform(0, 10, (n // 2, 3)) * np.array([[1, 1, 1]]), 2, axis=0)
    x[1::2, 0] += 0.1
    v = rng.normal(size=(n, 3))
    v[0::2, 0] = np.abs(v[0::2, 0]) + 0.5
    v[1::2, 0] = -np.abs(v[1::2, 0]) - 0.5
    masses = rng.uniform(1, 2, n)
    out = []
    for mode in ("parallel", "cluster", "sequential"):
        hn = ContactHarness(x, v, 0.05, masses, h=1e-3, gravity=(0, 0, 0), restitution=0.8, mode=mode)
        hn.generate_contacts()
        hn.solve()
        out.append(hn.v())
    assert hn.clusters.cluster_count[None] == n // 2
    np.testing.assert_array_equal(out[0], out[1])
    np.testing.assert_array_equal(out[0], out[2])


def test_impact_toi_recorded():
    # Reference: a particle at height y0 = r + d falling at speed u meets the floor at
    # s = d / (u h); the position update x + h (s v_impact + (1 - s) v) with e = 1 puts it
    # at r + (1 - s) h u: it bounces from where it hit, not from below the floor.
    rt = runtime_for("cpu", "f64")
    r, h, u, d = 0.05, 0.01, 10.0, 0.04
    hn = ContactHarness([[0.5, r + d, 0.5]], [[0.0, -u, 0.0]], r, 1.0, h=h, gravity=(0, 0, 0),
                        box_min=(0, 0, 0), box_max=(1, 1, 1), wall_restitution=1.0, threshold=0.0)
    hn.step()
    s = d / (u * h)
    assert abs(hn.state.particle_impact_toi[0] - s) <= 8 * rt.eps
    assert abs(hn.x()[0, 1] - (r + (1 - s) * h * u)) <= 64 * rt.eps
    assert abs(hn.v()[0, 1] - u) <= 8 * rt.eps * u


def test_arch_matrix_cradle_and_head_on(arch):
    rt = runtime_for(arch, "f32")
    got, v, m = head_on(0.5, 10.0, "parallel")
    ref1 = (m[0] * v[0, 0] + m[1] * v[1, 0] + m[1] * 0.5 * (v[1, 0] - v[0, 0])) / m.sum()  # analytic
    assert abs(got[0, 0] - ref1) <= 16 * rt.eps * 1.5
    r = 0.05
    x = np.array([[2 * r * i, 0.0, 0.0] for i in range(5)])
    vc = np.zeros((5, 3))
    vc[0, 0] = 1.0
    hn = ContactHarness(x, vc, r, 1.0, h=1e-3, gravity=(0, 0, 0), restitution=1.0, threshold=0.01)
    for _ in range(5):
        hn.step()
    vx = hn.v()[:, 0]
    assert vx[4] >= 0.95 and np.all(np.abs(vx[:4]) <= 0.05)


# ---------------------------------------------------------------------------- determinism
DETERMINISM_SCRIPT = r"""
import hashlib, json, sys
import numpy as np
sys.path.insert(0, {root!r})
from sim import runtime
arch, threads, shuffle = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
runtime.init(arch, "f32", threads=threads)
from tests.contact_harness import ContactHarness
rng = np.random.default_rng(21)
r = 0.025
g = np.stack(np.meshgrid(np.arange(6), np.arange(5), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
x = 0.05 + g * 2.0 * r + rng.uniform(-0.05, 0.05, g.shape) * r   # touching lattice: contacts span the block
v = rng.normal(size=x.shape) * 0.3
m = rng.uniform(0.5, 2, len(x))
out = {{}}
for mode in sys.argv[5].split(","):
    hn = ContactHarness(x, v, r, m, h=1 / 600, box_min=(0, 0, 0), box_max=(0.4, 1, 0.4), restitution=0.5,
                        wall_restitution=0.5, threshold=0.05, mode=mode, shuffle_seed=shuffle)
    for _ in range(int(sys.argv[4])):
        hn.step()
    blob = hn.state.particle_x.to_numpy().tobytes() + hn.state.particle_v.to_numpy().tobytes()
    out[mode] = hashlib.sha256(blob).hexdigest()
    out["largest"] = int(hn.clusters.cluster_largest[None])
print(json.dumps(out))
"""


def run_determinism(arch, threads, shuffle, steps, modes):
    code = DETERMINISM_SCRIPT.format(root=str(ROOT))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code, arch, str(threads), str(shuffle), str(steps),
                          ",".join(modes)], capture_output=True, text=True, timeout=300, env=env, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # the default suite checks determinism end to end: tests/test_world_solver.py
def test_bitwise_deterministic_across_runs_threads_and_push_order():
    # Reference: identical input gives identical bits: no float atomics on the state, contacts ranked by
    # key, colours from fixed priorities.  The push order of the contacts is shuffled
    # differently in every run (the narrow phase's atomic pushes give no order).
    modes = ("parallel", "sequential")
    runs = [run_determinism("cpu", t, s, 60, modes) for t, s in ((1, 1), (2, 2), (2, 3))]
    assert runs[0]["largest"] >= 20     # a real multi-particle cluster is being solved
    for mode in modes:
        assert len({r[mode] for r in runs}) == 1, (mode, runs)


def test_vulkan_deterministic_across_runs(arch):
    # Measured: vulkan (lavapipe) repeats bitwise too, whatever the push order.
    if arch != "vulkan":
        pytest.skip("vulkan case of the arch matrix")
    runs = [run_determinism("vulkan", 2, s, 8, ("parallel",)) for s in (1, 2)]
    assert runs[0]["parallel"] == runs[1]["parallel"], runs
