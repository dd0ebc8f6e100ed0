"""Shock propagation (sim/shock.py) and the speculative reach of the narrow phase, in the World.

Reference for the shock pass: particles taken one by one in order of height (a plain
sequential numpy loop), each projected onto its support constraints with the supports'
final velocities held fixed, by ``LOCAL_SWEEPS`` Gauss-Seidel sweeps over its incidence list:

    for each support s of i (collider, or centre lower by >= w along up):
        vs = v_s - max(v_s . up, 0) up                (a support passes on sinking only)
        if (v_i - vs) . n_si < t = -max(gap, 0)/h:  v_i += (t - (v_i - vs) . n_si) n_si

Only particles of *grounded* clusters are projected: clusters with a contact against a static
collider (the pass holds supports fixed, which only static geometry justifies).

Any order by height is a valid order for the banded parallel pass (a support is >= w lower,
so in a lower band), so the two agree to rounding (f64: the same operations in the same
order per particle: identical).
"""
import numpy as np
import pytest

from tests.conftest import runtime_for


def _settling_world(n=400, seed=5):
    from sim.world import World, WorldConfig
    rng = np.random.default_rng(seed)
    r = 0.02
    x = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(0.03, 0.6, n), rng.uniform(-0.2, 0.2, n)])
    keep = [0]
    for i in range(1, n):                                     # no initial overlaps
        if np.min(np.linalg.norm(x[keep] - x[i], axis=1)) > 2.05 * r:
            keep.append(i)
    x = x[keep]
    cfg = WorldConfig(dt=1 / 240, restitution=0.1, domain_min=(-0.25, 0.0, -0.25), domain_max=(0.25, 1.0, 0.25),
                      solver_mode="cluster", solver_iterations=8)
    w = World(cfg, x, np.zeros_like(x), np.full(len(x), r), np.full(len(x), 0.03))
    for _ in range(60):
        w.step()
    return w


def _reference(x, v, a, b, nrm, gap, start, lst, inv_mass, label, h, up, w, sweeps, moving=None):
    """``moving``: a list that gets, per projected particle, how many of its sweeps moved it."""
    v = v.copy()
    height = x @ up
    grounded = set(label[a[b < 0]].tolist())
    for i in np.argsort(height, kind="stable"):
        if inv_mass[i] <= 0 or label[i] not in grounded:
            continue
        vi = v[i].copy()
        moved = 0
        for _ in range(sweeps):
            before = vi.copy()
            for k in lst[start[i]:start[i + 1]]:
                other = b[k] if a[k] == i else a[k]
                n = nrm[k] if a[k] == i else -nrm[k]
                if other < 0:
                    vs = np.zeros(3)
                else:
                    if height[i] - height[other] < w:
                        continue
                    vs = v[other] - max(v[other] @ up, 0.0) * up
                t = -max(gap[k], 0.0) / h
                vn = (vi - vs) @ n
                if vn < t:
                    vi = vi + (t - vn) * n
            moved += int(np.any(vi != before))
        if moving is not None:
            moving.append(moved)
        v[i] = vi
    return v


@pytest.mark.parametrize("serial", [True, False])
def test_shock_pass_matches_sequential_reference(serial):
    runtime_for("cpu", "f64")
    from sim.shock import LOCAL_SWEEPS, ShockPass
    w = _settling_world()
    for name in ("integrate_velocities", "broad_phase", "narrow_phase", "clusters"):
        getattr(w, "_stage_" + name)()
    n, m = w.state.count(), w.contact_last
    rng = np.random.default_rng(2)
    v = w.state.particle_v.to_numpy()[:n] + rng.normal(0.0, 0.05, (n, 3))   # something to project
    full = w.state.particle_v.to_numpy()
    full[:n] = v
    w.state.particle_v.from_numpy(full)
    c, cl = w.contacts, w.clusters
    args = dict(x=w.state.particle_x.to_numpy()[:n], v=v, a=c.contact_a.to_numpy()[:m], b=c.contact_b.to_numpy()[:m],
                nrm=c.contact_normal.to_numpy()[:m], gap=c.contact_gap.to_numpy()[:m],
                start=cl.particle_contact_start.to_numpy()[:n + 1], lst=cl.particle_contact_list.to_numpy(),
                inv_mass=w.model.particle_inv_mass.to_numpy()[:n], label=cl.particle_cluster.to_numpy()[:n])
    up, bw = np.array([0.0, 1.0, 0.0]), 0.25 * 0.02
    # ``stop_early`` (the default) ends a particle's projection at a sweep that moves nothing,
    # which the next would repeat: bit for bit the projection with every sweep
    runs = []
    for stop_early in (True, False):
        w.state.particle_v.from_numpy(full)
        shock = ShockPass(w.capacity, w.runtime.real, serial=serial)
        shock.stop_early = stop_early
        shock.velocities(w.state, w.model, c, cl, h=w.h, up=up, band_width=bw)
        runs.append((shock.changed_count(), w.state.particle_v.to_numpy()[:n]))
    (changed, got), (changed_all, got_all) = runs
    moving = []
    want = _reference(**args, h=w.h, up=up, w=bw, sweeps=LOCAL_SWEEPS, moving=moving)
    assert changed > n // 10                                   # the perturbation gave it work
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert changed == changed_all and np.array_equal(got, got_all)
    moving = np.array(moving)      # projections that stop after 1 and after 2+ moving sweeps both met
    assert (moving == 1).sum() > 0 and (moving >= 2).sum() > 0 and (moving < LOCAL_SWEEPS).sum() > n // 10


def test_falling_stack_is_caught_by_the_speculative_reach():
    # Reference: a column of 8 balls with gaps of 5 % r falls rigidly (no relative velocity)
    # at 1 m/s onto the floor, 23 % r a step.  The layers have no relative velocity, so the
    # closing test alone sees each gap only once the ball below has stopped, and the ball
    # then crashes into it by ~(23 - 5) % r a step.  Either speculative term catches it
    # (sim/narrow_phase.py): the first shell (World default 0.5 r: gaps of 5 % r are
    # contacts whatever the speeds) or the collider approach (f = 1: near the floor, pairs
    # lined up along the approach within f h |S . n|); with the shell the shock pass stops
    # the column layer by layer (measured: worst overlap 3.5 % r, from the time-of-impact
    # split of the position update).  Bound 6 % r: a quarter of the 23 % r a step it would
    # crash by, above the measured 3.5 %.
    runtime_for("cpu", "f64")
    import dataclasses

    from sim.world import World, WorldConfig
    r, k = 0.0195, 8
    y = 0.05 + np.arange(k) * 2.1 * r
    x = np.column_stack([np.zeros(k), y, np.zeros(k)])
    v = np.tile([0.0, -1.0, 0.0], (k, 1))
    worst = {}
    for reach, shell in ((1.0, 0.5), (0.0, 0.5), (0.0, 0.0)):
        cfg = WorldConfig(dt=1 / 240, restitution=0.0, domain_min=(-0.1, 0.0, -0.1), domain_max=(0.1, 1.0, 0.1),
                          solver_mode="cluster", solver_iterations=8)
        w = World(dataclasses.replace(cfg, speculative_reach=reach, speculative_shell=shell), x, v, np.full(k, r),
                  np.full(k, 0.03))
        pen = 0.0
        for _ in range(30):                  # it lands at step 6; the layers stop by step 12
            w.step()
            pen = max(pen, w.contact_report()["penetration_max"])
        worst[(reach, shell)] = pen
    assert worst[(1.0, 0.5)] <= 0.06, worst
    assert worst[(0.0, 0.5)] <= 0.06, worst
    assert worst[(0.0, 0.0)] >= 0.15, worst
