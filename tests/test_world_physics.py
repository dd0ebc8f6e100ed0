"""Physics held to rounding, through the World users run (issue 14, item 6).

Every test here builds ``sim.world.World`` itself (never tests/contact_harness.py), states its
reference equation, and takes its tolerance from the working precision's unit round-off
``eps`` (``sim.runtime.current().eps``), the step size h and the number of rounded
operations; where a bound is physical (an overlap, a settling speed) the reason is beside it.

Cost: a World instantiates every kernel for its own fields (~9 s of compile / cache load on
this 2-core machine before its first step), so the default tests share worlds: one world per
restitution for the two-body and cradle tests, one f64 world under gravity for the stacks and
a falling lattice, one for the mid-air block collision, one f32 world for free fall
(default part ~65 s here; the pile, ~2 min, is slow).  Each
shared run is computed once (``functools.cache``) and returns numpy arrays only, so a later
``ti.init`` by another test cannot invalidate it.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from tests.conftest import SCENES, runtime_for, world_from_scene

G = 9.81
H = 1.0 / 240.0                  # [s] the shipped scenes' step (fps 60 x 4 substeps)


def lattice(shape, spacing, origin):
    """Centres of a cubic lattice, shape (nx, ny, nz), as an (n, 3) float64 array."""
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(origin, np.float64) + spacing * idx


def world(cfg, x, v, radius, mass):
    from sim.world import World
    n = len(x)
    return World(cfg, x, v, np.broadcast_to(radius, (n,)).astype(np.float64),
                 np.broadcast_to(mass, (n,)).astype(np.float64))


# ---------------------------------------------------------------------------------------------
# 1 + 2: two-body head-on and Newton's cradle (f64, no gravity, no walls)

RATIOS = (1.0, 10.0, 1000.0)
R_BALL = 0.05                    # [m]
V1, V2 = 1.0, -0.5               # [m/s] the head-on pair's approach speeds along x
CRADLE_Z = 8.0                   # [m] the cradle's line, 2 m from the last pair


@functools.cache
def no_gravity_run(e: float) -> dict:
    """One f64 world with restitution e: three head-on pairs (masses 1 and ratio) 2 m apart in
    z, and, for e = 1, a five-ball cradle; 6 steps of 1/240 s, no gravity, no domain."""
    rt = runtime_for("cpu", "f64")
    from sim.world import WorldConfig
    r, gap = R_BALL, 0.01        # a 1 cm gap closes at 1.5 m/s inside step 2: the TOI path
    x, v, m = [], [], []
    for k, ratio in enumerate(RATIOS):
        x += [[0.0, 0.0, 2.0 * k], [2 * r + gap, 0.0, 2.0 * k]]
        v += [[V1, 0.0, 0.0], [V2, 0.0, 0.0]]
        m += [1.0, ratio]
    if e == 1.0:                 # five equal touching balls, the first one struck at 1 m/s
        x += [[2 * r * i, 0.0, CRADLE_Z] for i in range(5)]
        v += [[1.0, 0.0, 0.0]] + [[0.0, 0.0, 0.0]] * 4
        m += [1.0] * 5
    cfg = WorldConfig(dt=H, gravity=(0.0, 0.0, 0.0), restitution=e)
    w = world(cfg, np.array(x), np.array(v), r, np.array(m))
    for _ in range(6):           # 6 steps: the pairs have met (step 2) and parted, the cradle has fired
        w.step()
    a = w.arrays()
    return {"v": a["v"], "x": a["x"], "eps": rt.eps}


@pytest.mark.parametrize("e", [0.0, 0.5, 1.0])
def test_two_body_head_on_through_world(e):
    # Reference (1-D impact with restitution e, Eq. 9-10 along the line of centres):
    #   v1' = (m1 v1 + m2 v2 + m2 e (v2 - v1)) / (m1 + m2)
    #   v2' = (m1 v1 + m2 v2 + m1 e (v1 - v2)) / (m1 + m2)
    # The pair meets inside step 2 (TOI split), then moves apart (or together for e = 0).
    # Tolerance: the impulse J = -(1 + e) v_n / (1/m1 + 1/m2) and v += J n / m are ~10 rounded
    # operations; later steps whose contact does not approach add nothing; 16 eps on the
    # speed scale |v1| + |v2| = 1.5 m/s (f64: 5e-15, the issue asks <= 1e-9 relative).
    run = no_gravity_run(e)
    eps, vel = run["eps"], run["v"]
    scale = abs(V1) + abs(V2)
    tol = 16 * eps * scale
    for k, ratio in enumerate(RATIOS):
        m1, m2 = 1.0, ratio
        ref1 = (m1 * V1 + m2 * V2 + m2 * e * (V2 - V1)) / (m1 + m2)
        ref2 = (m1 * V1 + m2 * V2 + m1 * e * (V1 - V2)) / (m1 + m2)
        got = vel[2 * k: 2 * k + 2]
        assert abs(got[0, 0] - ref1) <= tol, (e, ratio, got[0, 0] - ref1)
        assert abs(got[1, 0] - ref2) <= tol, (e, ratio, got[1, 0] - ref2)
        # the line of centres is exactly x, so no impulse leaks into y or z
        assert np.all(np.abs(got[:, 1:]) <= tol)
        # momentum m1 v1 + m2 v2: Eq. 9 is equal and opposite; ~4 roundings of m v
        p = m1 * got[0, 0] + m2 * got[1, 0]
        assert abs(p - (m1 * V1 + m2 * V2)) <= 4 * eps * (m1 + m2) * scale


def test_newtons_cradle_through_world():
    # Reference: five equal touching balls, e = 1, no gravity.  Eq. 10 applied to the current
    # approach velocity of each contact, sweep after sweep, passes the impulse down the chain:
    # v = (v0, 0, 0, 0, 0) -> (0, 0, 0, 0, v0); momentum sum m v = m v0 and kinetic energy
    # sum m v^2 / 2 = m v0^2 / 2 are kept.  Tolerance: four elastic exchanges in series, each
    # ~16 rounded operations on the speed v0, so 64 eps v0 per ball (f64: 1.4e-14 relative;
    # the issue asks <= 1e-9); the momentum and energy sums add five such errors.
    run = no_gravity_run(1.0)
    eps, v0 = run["eps"], 1.0
    vx = run["v"][2 * len(RATIOS):, 0]
    tol = 64 * eps * v0
    assert abs(vx[4] - v0) <= tol, vx[4] - v0
    assert np.all(np.abs(vx[:4]) <= tol), vx[:4]
    assert np.all(np.abs(run["v"][2 * len(RATIOS):, 1:]) <= tol)
    assert abs(vx.sum() - v0) <= 5 * tol
    assert abs(0.5 * (vx ** 2).sum() - 0.5 * v0 ** 2) <= 5 * 2 * tol * v0


# ---------------------------------------------------------------------------------------------
# 3 + 5: free fall of a loose lattice, and stacks resting on the floor (f64, gravity)

FALL_SHAPE = (3, 3, 3)
FALL_V0 = (0.2, 3.0, -0.1)       # [m/s]
FALL_X0 = (0.3, 6.0, 0.0)        # [m] 6 m up: in 0.5 s it climbs to 6.46 m and is back at 6.3 m
STACK_R = 0.02                   # [m]
# bottom to top; mass ratio 1000 and 100 between neighbours
COLUMNS = {"heavy_on_light": (1.0, 1.0, 1000.0), "light_on_heavy": (1000.0, 1.0, 1.0),
           "heavy_on_light_2": (1.0, 100.0), "light_on_heavy_2": (100.0, 1.0)}
SETTLE_STEPS = 120               # 0.5 s: a 0.1 r drop lands within 0.02 s
WATCH_STEPS = 30                 # the last 0.125 s: every step checked


def falling_lattice(r, v0, x0):
    """A 3x3x3 lattice at spacing 2.2 r: every neighbour pair is 0.2 r apart, inside the
    narrow phase's first shell (0.5 r), so it is a speculative contact at every step."""
    x = lattice(FALL_SHAPE, 2.2 * r, x0)
    return x, np.tile(np.asarray(v0, np.float64), (len(x), 1))


@functools.cache
def gravity_f64_run() -> dict:
    """Stacks on the floor of a tall box plus a lattice in free fall high above them."""
    rt = runtime_for("cpu", "f64")
    from sim.world import WorldConfig
    r = STACK_R
    xs, ms, column_of = [], [], []
    for j, masses in enumerate(COLUMNS.values()):
        for i, mi in enumerate(masses):
            # dropped from 0.1 r above the floor and above each other (they land, then rest)
            xs.append([-0.8 + 0.2 * j, r + (2 * r + 0.1 * r) * i + 0.1 * r, 0.0])
            ms.append(mi)
            column_of.append(j)
    n_stack = len(xs)
    xf, vf = falling_lattice(r, FALL_V0, FALL_X0)
    x = np.concatenate([np.array(xs), xf])
    v = np.concatenate([np.zeros((n_stack, 3)), vf])
    m = np.concatenate([np.array(ms), np.ones(len(xf))])
    cfg = WorldConfig(dt=H, gravity=(0.0, -G, 0.0), restitution=0.5,
                      domain_min=(-1.0, 0.0, -1.0), domain_max=(1.0, 8.0, 1.0))
    w = world(cfg, x, v, r, m)
    assert "contact_impulses" in w.enabled and w.shock is not None
    watch = []
    for k in range(SETTLE_STEPS):
        w.step()
        if k >= SETTLE_STEPS - WATCH_STEPS:
            a = w.arrays()
            watch.append((a["x"][:n_stack], a["v"][:n_stack]))
    a = w.arrays()
    return {"eps": rt.eps, "n_stack": n_stack, "column_of": np.array(column_of), "m": m,
            "x0": x, "v0": v, "x": a["x"], "v": a["v"], "watch": watch}


def free_fall_check(eps, x0, v0, x, v, h, g, n):
    # Reference (semi-implicit Euler, Eq. 3-4, exact in exact arithmetic):
    #   v_n = v0 + n h g,   x_n = x0 + n h v0 + h^2 g n (n + 1) / 2.
    # Tolerance: step k rounds v += h g (<= 2 eps |v|) and x += h v (<= 2 eps |x|); an error
    # in v_k reaches x through every later step, so over n steps
    #   |dv| <= 2 n eps max|v|,   |dx| <= 2 n eps max|x| + n^2 h eps max|v| (+ 2 steps' slack).
    xr = x0 + n * h * v0 + h * h * g * n * (n + 1) / 2.0
    vr = v0 + n * h * g
    peak_x = max(np.abs(x0).max(), np.abs(xr).max()) + np.abs(v0).max() ** 2 / (2 * np.abs(g).max())
    peak_v = max(np.abs(v0).max(), np.abs(vr).max())
    tol_v = 2 * (n + 2) * eps * peak_v
    tol_x = 2 * (n + 2) * eps * peak_x + (n + 2) ** 2 * h * eps * peak_v
    assert np.max(np.abs(v - vr)) <= tol_v, (np.max(np.abs(v - vr)), tol_v)
    assert np.max(np.abs(x - xr)) <= tol_x, (np.max(np.abs(x - xr)), tol_x)


def test_free_fall_of_a_touching_lattice_f64():
    # The lattice's neighbours are speculative contacts at every step, but nothing approaches
    # (all share one velocity, bit for bit), so the full pipeline -- shell contacts, both
    # solvers, warm start, the box's position pass -- must leave the exact free fall alone.
    run = gravity_f64_run()
    s = slice(run["n_stack"], None)
    free_fall_check(run["eps"], run["x0"][s], run["v0"][s], run["x"][s], run["v"][s], H,
                    np.array([0.0, -G, 0.0]), SETTLE_STEPS)


def test_free_fall_of_a_touching_lattice_f32():
    # Same reference in f32, unbounded (no domain: the free position pass).  The World stores
    # x0, v0 in f32 and receives g and h as f32 kernel arguments, so the reference starts from
    # those rounded values and is evaluated in f64.
    rt = runtime_for("cpu", "f32")
    from sim.world import WorldConfig
    r, n = 0.01, 120
    x0, v0 = falling_lattice(r, (1.0, 2.0, 0.5), (0.0, 3.0, 0.0))
    w = world(WorldConfig(dt=H, gravity=(0.0, -G, 0.0)), x0, v0, r, 1.0)
    assert "contact_impulses" in w.enabled
    for _ in range(n):
        w.step()
    assert w.contact_report()["contacts"] >= 54          # the 54 lattice neighbours are contacts
    a = w.arrays()
    f32 = lambda z: np.asarray(z, np.float32).astype(np.float64)
    free_fall_check(rt.eps, f32(x0), f32(v0), a["x"], a["v"], float(np.float32(H)),
                    f32([0.0, -G, 0.0]), n)


def test_stacks_rest_on_the_floor():
    # Reference: a column resting on the floor is static: v = 0 for every ball, and the floor
    # and each ball below carry the weight above (the contact solver cancels one step's gravity
    # g h every step).  Columns: 3 balls with a 1000:1 mass ratio, heavy on light and light on
    # heavy, and 2 balls with 100:1, each dropped 0.1 r; checked at every step of the last
    # 0.125 s of 0.5 s.  Bounds (physical):
    #  * speed <= g h (0.04 m/s): a ball held by its contacts loses each step's gravity
    #    increment g h in the same step; one faster than that is falling or bouncing
    #    (impacts under 2 g h are inelastic, so a resting ball has no bounce to keep);
    #  * overlap <= 1 % r per contact (floor and neighbours): the solver leaves penetrations up
    #    to the slop (0.5 % r) alone by design and removes what is beyond it, so 1 % r is twice
    #    the slop.
    run = gravity_f64_run()
    r, col = STACK_R, run["column_of"]
    worst_speed, worst_overlap = 0.0, 0.0
    for x, v in run["watch"]:
        worst_speed = max(worst_speed, float(np.linalg.norm(v, axis=1).max()))
        floor = r - x[:, 1]                                  # depth of each ball into the floor
        same = col[1:] == col[:-1]                           # neighbours within a column
        d = np.linalg.norm(x[1:] - x[:-1], axis=1)
        pair = (2 * r - d)[same]
        worst_overlap = max(worst_overlap, float(max(floor.max(), pair.max())) / r)
    print(f"stacks: max speed {worst_speed:.3e} m/s ({worst_speed / (G * H):.2e} g h), "
          f"deepest overlap {worst_overlap:.4f} r")
    assert worst_speed <= G * H, worst_speed
    assert worst_overlap <= 0.01, worst_overlap
    # the columns stand: each ball is above the one below (no ball squeezed out sideways)
    x = run["x"][: run["n_stack"]]
    assert np.all(np.abs(x[:, [0, 2]] - run["x0"][: run["n_stack"]][:, [0, 2]]) <= 1e-9)


# ---------------------------------------------------------------------------------------------
# 4: momentum of a mid-air collision of two blocks of different density (f64, gravity)

BLOCK = (7, 7, 7)                # 343 particles a block, 686 in all
BLOCK_STEPS = 12                 # 1/20 s: the impact and the light block's rebound


@functools.cache
def block_collision_run() -> dict:
    """A dense block (4000 kg/m^3) and a light one (1000 kg/m^3), cubic at 2.06 r, r = 1 cm,
    meeting at 6 m/s relative along x, the light one offset by half a spacing in y and z (so
    the contacts are oblique), in free fall with no wall anywhere.  The World rechecks up to 8
    collision passes a step, as a scene asks with ``physics.collision_passes = 8`` (auto under
    gravity is 1: docs/benchmarks.md "Recheck from the effective start")."""
    rt = runtime_for("cpu", "f64")
    from sim.world import WorldConfig
    r = 0.01
    s = 2.06 * r
    xa = lattice(BLOCK, s, (0.0, 0.0, 0.0))
    xb = lattice(BLOCK, s, (BLOCK[0] * s + 0.2 * r, 0.5 * s, 0.5 * s))
    x = np.concatenate([xa, xb])
    vol = 4.0 / 3.0 * np.pi * r ** 3
    m = np.concatenate([np.full(len(xa), 4000.0 * vol), np.full(len(xb), 1000.0 * vol)])
    v = np.zeros_like(x)
    v[: len(xa), 0], v[len(xa):, 0] = 3.0, -3.0
    v[:, 2] = 0.5                 # a common drift in z: its momentum must survive too
    cfg = WorldConfig(dt=H, gravity=(0.0, -G, 0.0), restitution=0.5, collision_passes=8)
    w = world(cfg, x, v, r, m)
    assert not cfg.has_domain and "contact_impulses" in w.enabled
    p0 = (m[:, None] * v).sum(axis=0)
    dp, pen, scale, updates = [], [], float(np.abs(m[:, None] * v).sum()), 0
    passes = 0
    for k in range(BLOCK_STEPS):
        w.step()
        c = w.contact_report()
        pen.append(c["penetration_max"])
        step_passes, passes = c["collision_passes"] - passes, c["collision_passes"]
        a = w.arrays()
        mv = a["m"][:, None] * a["v"]
        scale = max(scale, float(np.abs(mv).sum()))
        # velocity updates this step: each contact changes two particles once per sweep
        # (collision sweeps of every pass, warm start, contact sweeps, shock pass), at most
        # (passes + 1) iters + 2 sweeps
        updates += 2 * c["contacts"] * ((max(step_passes, 1) + 1) * cfg.solver_iterations + 2)
        dp.append(mv.sum(axis=0) - p0 - np.array([0.0, -G * H * (k + 1) * m.sum(), 0.0]))
    return {"eps": rt.eps, "dp": np.array(dp), "pen": np.array(pen), "updates": updates,
            "scale": scale, "n": len(x),
            "contacts_max": w.contact_max}


def test_block_collision_keeps_momentum():
    # Reference: Eq. 9-11 apply equal and opposite impulses to each pair, and no wall is
    # touched, so sum m v changes only by gravity: p_x, p_z constant, p_y(n) = p_y(0) - n h g M.
    # Tolerance: each velocity update v += J n / m (and each step's v += h g) rounds particle
    # i's momentum by <= 2 eps |m_i v_i|.  Particle i gets U updates (its contacts x sweeps:
    # collision, warm start, contact, shock; counted from the World's contact counts), whose
    # roundings are independent and add like a random walk, sqrt(U); four standard deviations,
    # summed over the particles as if all drifted the same way:
    #   |dp| <= 4 sqrt(U) 2 eps max_t sum_i |m_i v_i|
    # (U ~ 1.3e3 here: ~290 eps x sum |m v|, the example is 1e3 eps).
    run = block_collision_run()
    eps = run["eps"]
    assert run["contacts_max"] > 1000                     # the blocks did meet
    per_particle = run["updates"] / run["n"] + BLOCK_STEPS
    tol = 4 * np.sqrt(per_particle) * 2 * eps * run["scale"]
    worst = np.abs(run["dp"]).max(axis=0)
    print(f"block collision: |dp| = {worst} N s, tol {tol:.2e} ({tol / run['scale'] / eps:.0f} eps sum|m v|), "
          f"|dp| / sum|m v| = {worst / run['scale']} = {worst / run['scale'] / eps} eps")
    assert np.all(worst <= tol), (worst, tol)


def test_block_collision_overlap():
    # Bound (physical): the spheres are rigid, so an overlap is solver error, never material
    # compression; each approaching pair is a speculative contact whose constraint lets its
    # gap close only to zero by the step's end, so a converged solve leaves none.  The issue
    # allows 10 % r at any step of the impact (a 6 m/s relative speed is 1.25 r a step).
    # With one collision pass (auto under gravity) it was 0.43 r: the second layer of each
    # block meets the other's first after the first layers' bounce, unseen without a recheck.
    run = block_collision_run()
    deepest = float(run["pen"].max())
    print(f"block collision: deepest overlap per step {np.round(run['pen'], 4)} r")
    assert deepest <= 0.10, deepest


def test_a_tall_block_lands_without_deep_overlaps():
    # Bound (physical, as test_block_collision_overlap): scenes/bench/fall_10k.toml, a cubic
    # lattice of 22 x 22 x 22 particles (gaps of 6 % r) falls 0.3 m and lands at 2.4 m/s, 2.5 r
    # a step (h = 1/120 s).  Its layers have no relative velocity, so each is stopped in the
    # step it lands only if the collision sweeps carry the floor's impulse up the column: in
    # key order about one layer a sweep, 22 sweeps for the block.  A layer stopped a step late
    # would crash 2.5 r into the one below.  The issue allows 10 % r at any step of an impact.
    # With the collision sweeps capped at 8 (the Eq. 11 sweep count) the block broke into a
    # heap, 1.35 r deepest overlap; the auto cap (WorldConfig.collision_sweeps, 4 x 8 = 32)
    # measured 3.75 % r over the same 30 frames (docs/benchmarks.md).
    scene, w = world_from_scene(SCENES / "bench" / "fall_10k.toml")
    assert w.cfg.collision_sweeps() >= 22
    deepest = []
    for _ in range(scene.meta.frames):      # 1 s: free fall, impact (frame 7), settling
        w.advance(scene.meta.substeps)
        deepest.append(w.contact_report()["penetration_frame_max"])
    print(f"fall_10k: deepest overlap per frame {np.round(deepest, 4)} r")
    assert max(deepest[7:]) > 0                                # it landed
    assert max(deepest) <= 0.10, deepest


# ---------------------------------------------------------------------------------------------
# 5b: the recheck (WorldConfig.collision_passes): a bounce into a pair that was no contact

def test_recheck_catches_a_bounce_into_a_neighbour():
    # Three equal balls on the x axis, f64, no gravity, no walls, e = 1, h = 0.01 s, r = 1 cm:
    # A at x = 0 moving at +2 m/s (2 r a step), B at rest 0.05 r beyond A's surface, C at rest
    # 0.8 r beyond B's: over the first shell (0.5 r), and still, so B-C is no contact at
    # step start.  A-B meet at s = 0.05 r / 2 r = 0.025 of the step (TOI split).
    # One collision pass (the paper): Eq. 10 with e = 1 and equal masses swaps the velocities,
    # B leaves at 2 m/s and covers (1 - s) h 2 m/s = 1.95 r, so B-C overlap by
    # 1.95 r - 0.8 r = 1.15 r at the step's end; exactly, up to rounding of O(eps x).
    # With the recheck (collision_passes = 2) the solved velocities close B-C within the step,
    # the second pass finds it and passes the momentum on: A and B at rest, C at 2 m/s, no
    # overlap (A-B end touching: gap 0 up to rounding).  Momentum m v = 2 m and kinetic
    # energy are kept either way (equal-mass elastic swaps are exact up to a few roundings).
    import dataclasses
    rt = runtime_for("cpu", "f64")
    from sim.world import WorldConfig
    r, h, speed = 0.01, 0.01, 2.0
    x = np.array([[0.0, 0, 0], [2 * r + 0.05 * r, 0, 0], [4 * r + 0.85 * r, 0, 0]])
    v = np.array([[speed, 0, 0], [0.0, 0, 0], [0.0, 0, 0]])
    cfg = WorldConfig(dt=h, gravity=(0.0, 0.0, 0.0), restitution=1.0, collision_passes=2)
    w = world(cfg, x, v, r, 1.0)
    tol_v = 16 * rt.eps * speed                  # a few rounded impulse updates of O(speed)
    tol_x = 16 * rt.eps * (np.abs(x).max() + h * speed)
    results = {}
    for passes in (2, 1):
        w.cfg = dataclasses.replace(cfg, collision_passes=passes)
        w.state.load(x, v, 3)
        w.solver.forget()
        w.step()
        a = w.arrays()
        gaps = np.diff(a["x"][:, 0]) - 2 * r
        results[passes] = (a["v"][:, 0].copy(), gaps)
        assert abs(a["v"][:, 0].sum() - speed) <= tol_v                           # momentum
        assert abs((a["v"][:, 0] ** 2).sum() - speed ** 2) <= 2 * speed * tol_v  # energy
    v2, gaps2 = results[2]
    assert np.allclose(v2, [0.0, 0.0, speed], atol=tol_v, rtol=0), v2
    assert gaps2.min() >= -tol_x, gaps2 / r
    v1, gaps1 = results[1]
    assert np.allclose(v1, [0.0, speed, 0.0], atol=tol_v, rtol=0), v1
    assert abs(gaps1[1] + 1.15 * r) <= tol_x + 1e-12, gaps1 / r     # the overlap the recheck removes


def elastic_gas(**changes):
    """512 particles (r = 1/60 m, 1 g) on a cubic lattice in a box of side 0.37 m with e = 1
    walls, 20 % volume fraction (gaps ~0.8 r), unit speeds in random directions (seeded, zero
    mean), e = 1, no gravity, h = 1/120 s (~0.5 r a step), on the runtime started last;
    ``changes`` go to the WorldConfig.  Returns the World and the initial velocities."""
    from sim.world import WorldConfig
    rng = np.random.default_rng(11)
    r, h, side, k = 1 / 60, 1 / 120, 0.6 * 8 / 13, 8
    g = (np.arange(k) + 0.5) / k
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * side
    v = rng.normal(0, 1, x.shape)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v -= v.mean(axis=0)
    cfg = WorldConfig(dt=h, gravity=(0.0, 0.0, 0.0), restitution=1.0, domain_min=(0, 0, 0),
                      domain_max=(side, side, side), domain_restitution=1.0, **changes)
    return world(cfg, x, v, r, 1e-3), v


def test_an_elastic_gas_stays_apart_with_the_recheck():
    # Reference: elastic hard spheres never overlap (the event-driven solution), and every
    # Eq. 9-10 exchange with e = 1 keeps the pair's kinetic energy.  A step-based solver
    # overlaps where a particle meets a second one within the step after its first bounce:
    # the recheck (auto without gravity: up to 8 passes, each detecting from where every
    # particle's post-impact leg starts) finds most of those meetings (with 2 passes this gas
    # overlaps by 0.78 r, 118 of 150 steps over 10 % r), and a step that ends with such a pass
    # moves every particle along the path its detection tested (``finish_recheck``; with the
    # cluster rule instead: 0.139 r in 1 of 150 steps).  Issue 14's bound for a gas at ~0.5 r a
    # step: the deepest overlap at every step <= 10 % r.  Energy: each exchange and
    # wall reflection rounds once, O(eps) relative; ~10^5 of them over the run keep the drift
    # well under 1e-11 (f64).  512 particles, 20 % volume fraction (gaps ~0.8 r), speeds
    # ~1 m/s = 0.5 r a step, e = 1 walls, no gravity, 150 steps.
    rt = runtime_for("cpu", "f64")
    w, v = elastic_gas()
    assert w.cfg.passes() == 8
    ke0 = 0.5e-3 * np.sum(v ** 2)
    deepest = []
    for _ in range(150):
        w.step()
        deepest.append(w.contact_report()["penetration_max"])
    ke = 0.5e-3 * np.sum(w.arrays()["v"] ** 2)
    deepest = np.array(deepest)
    print(f"gas: deepest overlap {deepest.max():.4f} r, steps over 10 % r: {(deepest > 0.10).sum()} of {len(deepest)}")
    assert w.contact_report()["collision_passes"] > 300      # the recheck ran: > 2 passes a step
    assert abs(ke / ke0 - 1.0) <= 1e4 * rt.eps, ke / ke0 - 1.0
    assert deepest.max() <= 0.10                             # issue 14's bound, every step


def test_no_gravity_pushes_an_overlap_out_on_positions_only():
    # Two equal balls at rest overlapping by 0.1 r, f64, no gravity, no walls.  Without gravity
    # the contact stage is the push-out on positions alone (WorldConfig.contact_velocities):
    # each step the pair separates by the cap h * max_push_speed = 0.01 r (auto) while the
    # overlap exceeds the slop (0.005 r, auto), the last step by what is left above the slop:
    #   depth_k = max(slop, 0.1 r - 0.01 r k)
    # and no velocity changes: exactly 0 (positions only), so momentum and energy stay 0.
    runtime_for("cpu", "f64")
    import sim.runtime as rtm
    from sim.world import WorldConfig
    r = 0.01
    x = np.array([[0.0, 0, 0], [1.9 * r, 0, 0]])
    cfg = WorldConfig(dt=H, gravity=(0.0, 0.0, 0.0), restitution=0.5)
    w = world(cfg, x, np.zeros_like(x), r, 1.0)
    assert "contact_impulses" in w.enabled and not cfg.contact_velocities()
    tol = 64 * rtm.current().eps * 2 * r
    for k in range(1, 13):
        w.step()
        a = w.arrays()
        depth = 2 * r - (a["x"][1, 0] - a["x"][0, 0])
        assert abs(depth - max(0.005 * r, 0.1 * r - 0.01 * r * k)) <= tol, (k, depth / r)
        assert np.all(a["v"] == 0.0)
        assert abs(a["x"][:, 0].sum() - x[:, 0].sum()) <= tol      # symmetric: the centre stays


# ---------------------------------------------------------------------------------------------
# 6: a small pile settles (f32)

@pytest.mark.slow
def test_small_pile_settles():
    # A 13^3 cubic block at spacing 2.06 r, r = 1 cm (2,197 particles), dropped 3 cm into a
    # box that fits it (0.02 r of play a side), e = 0.1 and 16 sweeps as scenes/pile.toml, f32.
    # Reference: a resting pile is static, v = 0, and rigid spheres do not overlap.  Bounds
    # (issue 14's targets, physical): from 1 s on, the deepest overlap <= 1 % r at every step
    # (twice the slop of 0.5 % r the solver leaves alone) and the mean <= 0.3 % r; every speed
    # below 1 mm/s within 3 s (a millimetre a second is a visible creep at a 60 fps frame); the
    # kinetic energy <= 1e-5 of its peak at the landing.
    # (An aligned lattice stands in columns; a jittered one keeps compacting for seconds:
    # scenes/heap.toml.)
    runtime_for("cpu", "f32")
    from sim.world import WorldConfig
    r, k = 0.01, 13
    s = 2.06 * r
    half = 0.5 * k * s + 0.02 * r
    x = lattice((k, k, k), s, (-half + 0.02 * r + 0.5 * s, r + 0.03, -half + 0.02 * r + 0.5 * s))
    n = len(x)
    cfg = WorldConfig(dt=H, gravity=(0.0, -G, 0.0), restitution=0.1, solver_iterations=16,
                      domain_min=(-half, 0.0, -half), domain_max=(half, 0.6, half))
    w = world(cfg, x, np.zeros_like(x), r, 1000.0 * 4.0 / 3.0 * np.pi * r ** 3)
    pen_max, pen_mean, ke, speed = [], [], [], []
    for _ in range(720):          # 3 s
        w.step()
        c = w.contact_report()
        pen_max.append(c["penetration_max"])
        pen_mean.append(c["penetration_mean"])
        ke.append(w.health()["kinetic_energy"])
        speed.append(float(np.linalg.norm(w.state.particle_v.to_numpy()[:n], axis=1).max()))
    pen_max, pen_mean, ke, speed = map(np.array, (pen_max, pen_mean, ke, speed))
    late = slice(240, None)
    print(f"pile: deepest after 1 s {pen_max[late].max():.4f} r (landing {pen_max.max():.4f} r), "
          f"mean {pen_mean[late].max():.4f} r, max speed at 3 s {speed[-1]:.2e} m/s, "
          f"KE / peak after 1 s {ke[late].max() / ke.max():.2e}")
    assert ke.max() > 0.5 * n * 1000.0 * 4.0 / 3.0 * np.pi * r ** 3 * G * 0.03   # it fell
    assert pen_max[late].max() <= 0.01
    assert pen_mean[late].max() <= 0.003
    assert speed[-1] <= 1e-3
    assert ke[late].max() <= 1e-5 * ke.max()
    assert w.health()["outside_domain"] == 0


# ---------------------------------------------------------------------------------------------
# 5c: inert steps (WorldConfig.skip_inert_steps): skipped stages, the same bits

def _run(w, steps, probe):
    """Step ``w`` ``steps`` times: its x and v after each step (copies), and ``probe(w)``."""
    seen, probes = [], []
    for _ in range(steps):
        w.step()
        a = w.arrays()
        seen.append((a["x"].copy(), a["v"].copy()))
        probes.append(probe(w))
    return seen, probes


def _rerun(w, x, v, seen, probe, **changes):
    """The reference run of the same World: rewound to (x, v), reconfigured with ``changes``
    (nothing recompiles) and stepped again, x and v equal to ``seen`` bit for bit after every
    step; ``probe(w)`` after each step."""
    w.rewind(x, v)
    if changes:
        w.reconfigure(**changes)
    probes = []
    for s, (xs, vs) in enumerate(seen):
        w.step()
        a = w.arrays()
        assert np.array_equal(a["x"], xs) and np.array_equal(a["v"], vs), f"step {s}"
        probes.append(probe(w))
    return probes


def _lockstep(cfg, x, v, r, m, steps):
    """The same scene run twice in one World, skipping inert steps and then (``_rerun`` with
    ``skip_inert_steps`` off) running every stage: the steps at which the first run was inert,
    and any difference in x or v between the runs (bitwise, after every step).  Returns the
    inert flags and the first run's counters and cluster counts."""
    import types
    w = world(cfg, x, v, r, m)
    assert w.cfg.skip_inert_steps
    seen, inert = _run(w, steps, lambda w: w.inert)
    w.flush_events()
    first = types.SimpleNamespace(inert_steps=w.inert_steps, detections_skipped=w.detections_skipped,
                                  cluster_count=np.asarray(w.cluster_events.to_dict()["cluster_count"]))
    _rerun(w, x, v, seen, lambda w: None, skip_inert_steps=False)
    assert w.inert_steps == 0
    return np.array(inert), first


def test_inert_steps_are_skipped_with_the_same_bits():
    # Reference: the same World with every stage run (skip_inert_steps = False); exactness is
    # the claim (``World._found``: in a step where no contact closes, overlaps or carries a
    # warm-start impulse, every operation of the clusters, collision and contact stages is a
    # no-op), so the test is bitwise.  A 5x5x5 cubic block (spacing 2.06 r: every neighbour in
    # the first shell, so ~300 speculative contacts) 1.5 r above the floor, f32, falls
    # (inert), lands (impacts) and settles (resting contact with warm start) in 60 steps.
    runtime_for("cpu", "f32")
    from sim.world import WorldConfig
    r, h = 0.01, 1.0 / 120.0
    x = lattice((5, 5, 5), 2.06 * r, (0.0, 2.5 * r, 0.0))
    cfg = WorldConfig(dt=h, gravity=(0.0, -G, 0.0), restitution=0.1,
                      domain_min=(-0.2, 0.0, -0.2), domain_max=(0.3, 0.4, 0.3))
    inert, w = _lockstep(cfg, x, np.zeros_like(x), r, 1.0, 60)
    # falling 1.5 r from rest takes sqrt(2 * 1.5 r / g) = 0.055 s = 6.6 steps; the first steps
    # are inert, a resting pile never is (gravity closes its contacts every step)
    assert inert[:4].all() and not inert[-10:].any(), inert.astype(int)
    assert w.inert_steps == inert.sum()
    # the free-fall steps after the first were proved inert without a detection (sim.calm),
    # and still gave the same bits as the World that runs every stage
    assert 0 < w.detections_skipped < inert.sum(), (w.detections_skipped, inert.sum())
    counts = w.cluster_count
    assert (counts[inert] == 0).all() and (counts[~inert] > 0).all()   # inert: no clusters formed


def test_inert_gate_keeps_the_recheck_exact_in_a_gas():
    # Without gravity (push-out on positions, 2 collision passes): a sparse elastic gas, 27
    # particles 5 r apart at ~0.2 m/s (0.17 r a step per axis) in a box 1 m wide: pairs
    # meet every few steps (the recheck runs), and between meetings nothing approaches (inert).
    runtime_for("cpu", "f64")
    from sim.world import WorldConfig
    rng = np.random.default_rng(5)
    r = 0.01
    x = lattice((3, 3, 3), 5.0 * r, (0.0, 0.0, 0.0)) + rng.uniform(-0.5 * r, 0.5 * r, (27, 3))
    v = rng.normal(0.0, 0.2, (27, 3))
    cfg = WorldConfig(dt=1.0 / 120.0, gravity=(0.0, 0.0, 0.0), restitution=1.0,
                      domain_min=(-0.5, -0.5, -0.5), domain_max=(0.5, 0.5, 0.5))
    inert, _ = _lockstep(cfg, x, v, r, 1.0, 80)
    assert inert.any() and not inert.all(), inert.astype(int)


def test_calm_steps_skip_the_detection_with_the_same_bits():
    # Reference: the same World detecting in every step (skip_calm_detection = False; that World
    # against one without the inert skip is the test above), the same scene rewound: bitwise x
    # and v, and the same penetration report, every step.  The claim (sim.calm) is exact: a step
    # skips its broad and narrow phases only when bounds on the gaps prove it inert, and the
    # proof lapses before any pair or wall contact becomes live.  f32, the whole scene moving
    # sideways at 1 m/s (the bounds read relative velocities only): a 5x5x5 cubic block falls
    # from 0.5 m, and one particle beside it at the same height closes the 0.1 r gap to the
    # block's side at 5 mm/s (contact after ~24 steps, in mid-air), before the block lands
    # (~38 steps).  Every skipped step must be one where the reference was inert.
    runtime_for("cpu", "f32")
    from sim.world import WorldConfig
    r, h = 0.01, 1.0 / 120.0
    s = 2.06 * r
    block = lattice((5, 5, 5), s, (0.0, 0.5, 0.0))
    side = [[-2.1 * r, 0.5 + 2 * s, 2 * s]]                        # gap 0.1 r to the block's x = 0 face
    x = np.concatenate([block, side])
    v = np.zeros_like(x)
    v[:, 0] = 1.0
    v[-1, 0] += 0.005
    cfg = WorldConfig(dt=h, gravity=(0.0, -G, 0.0), restitution=0.5,
                      domain_min=(-0.2, 0.0, -0.2), domain_max=(1.2, 0.8, 0.3))
    # one World: the calm run, then (rewound, reconfigured) the reference
    w = world(cfg, x, v, r, 1.0)
    assert w.cfg.skip_calm_detection
    seen, calm = _run(w, 50, lambda w: (w.detections_skipped, w.contact_report()["penetration_frame_max"]))
    skipped, pen = (list(c) for c in zip(*calm))
    vx_side = [vs[-1, 0] - vs[:-1, 0].mean() for _, vs in seen]
    probes = _rerun(w, x, v, seen, lambda w: (w.inert, w.contact_report()["penetration_frame_max"]),
                    skip_calm_detection=False)
    ref_inert, ref_pen = (list(c) for c in zip(*probes))
    assert ref_pen == pen                                          # the same penetration report
    ref = w
    did_skip = np.diff(np.concatenate([[0], skipped])) > 0
    ref_inert = np.asarray(ref_inert)
    print(f"calm: skipped {''.join(map(str, did_skip.astype(int)))}\n  inert {''.join(map(str, ref_inert.astype(int)))}")
    assert ref.detections_skipped == 0 and skipped[-1] >= 10, skipped
    assert not (did_skip & ~ref_inert).any(), (did_skip.astype(int), ref_inert.astype(int))
    assert vx_side[30] < 0.9 * 0.005, vx_side    # the side particle hit the block in mid-air
    assert not ref_inert[-5:].any()           # landed: resting contact, never inert


def test_a_grown_contact_buffer_keeps_the_warm_start():
    # Reference: the same scene with a contact buffer big enough from the start.  The contact
    # order does not depend on the capacity (sim.narrow_phase: by owner), so a World that
    # outgrows its buffer mid-run (it detects again into a doubled one) and carries last
    # step's impulses over must give the same bits; a cold start after the growth would not.
    # A 4x4x4 block resting on the floor (warm-started resting contacts every step) and one
    # ball dropped onto it from 6 r above, f32.  The buffer holds exactly the resting block's
    # contacts: its lattice neighbours at 2.06 r (gap 0.06 r, inside the first shell of 0.5 r;
    # the diagonal ones at 2.91 r are outside it), 3 x 4 x 4 x 3 = 144, and its bottom layer's
    # 16 on the floor: 160.  So it grows when the ball arrives, with impulses held.  The
    # reference is the same World rewound, its buffer grown: one World compiles its kernels once.
    runtime_for("cpu", "f32")
    from sim.world import WorldConfig
    r, h = 0.01, 1.0 / 120.0
    s = 2.06 * r
    block = lattice((4, 4, 4), s, (0.0, r, 0.0))
    x = np.concatenate([block, [[1.5 * s, r + 3 * s + 8 * r, 1.5 * s]]])
    resting = 144 + 16
    cfg = WorldConfig(dt=h, gravity=(0.0, -G, 0.0), restitution=0.1, contact_capacity=resting,
                      domain_min=(-0.2, 0.0, -0.2), domain_max=(0.3, 0.4, 0.3))
    w = world(cfg, x, np.zeros_like(x), r, 1.0)
    seen, probes = _run(w, 40, lambda w: (w.contact_last, w.contact_grows))
    assert probes[0] == (resting, 0)                      # step 0 fills the buffer exactly
    grown = [g for _, g in probes]
    assert w.contact_grows == 1 and 5 < grown.index(1)    # it grew once, when the ball arrived
    assert w.solver.contact_impulses.has_previous
    capacity = w.contacts.capacity
    _rerun(w, x, np.zeros_like(x), seen, lambda w: None)  # the reference: big enough from step 0
    assert w.contact_grows == 1 and w.contacts.capacity == capacity   # no growth in the reference
    assert w.contact_max < capacity