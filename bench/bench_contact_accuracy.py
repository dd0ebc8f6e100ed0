"""Contact accuracy through the World on the scenes of the accuracy issue (docs/benchmarks.md).

    PYTHONPATH=. python bench/bench_contact_accuracy.py CASE [STEPS] [--precision f32|f64] [--passes N]
        [--iterations N] [--push F] [--no-shock] [--no-contact-stage | --eq11] [--seed S]

CASE: ``gas`` (an elastic gas, no gravity, e = 1, ~0.5 r per step, closed box),
``midair`` (two blocks of different density meeting at 6 m/s relative under gravity, far from
the walls), ``block`` (a cubic block of ~2,000 particles dropped into a small box).
Prints, per run: the deepest and mean overlap over all steps (fraction of r), the count of steps
whose deepest overlap exceeds 10 % r, kinetic energy drift (gas), the horizontal momentum
drift (midair: x and z carry no gravity and no wall is reached), the final largest speed
(block) and ms per step.
"""
import sys
import time

import numpy as np

ITERATIONS = 8
CONTACT_STAGE = None       # gas: None = the World's default (push-out only without gravity);
                           # --eq11: stages.contact_impulses = true; --no-contact-stage: false
PASSES = 0                 # --passes N: WorldConfig.collision_passes (0: auto, 1: no recheck)
SHOCK = True               # --no-shock: WorldConfig.shock_propagation = False
PUSH = -1.0                # --push F: push-out cap, F r_min per step (WorldConfig.max_push_speed; <0: auto)
SEED = 7                   # --seed S: the gas's random velocities (one gas is one chaotic trajectory)


def push_speed(r, h):
    return -1.0 if PUSH < 0 else PUSH * r / h


def build(case, precision):
    from sim import runtime
    runtime.init("cpu", precision)
    from sim.world import World, WorldConfig
    rng = np.random.default_rng(SEED)
    if case == "gas":
        h, r = 1 / 120, 1 / 60              # 1 m/s: v h = 0.5 r per step
        side = 13
        g = (np.arange(side) + 0.5) / side
        x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * 0.6
        v = rng.normal(0, 1, x.shape)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v -= v.mean(axis=0)
        cfg = WorldConfig(dt=h, gravity=(0.0, 0.0, 0.0), restitution=1.0, domain_min=(0, 0, 0),
                          domain_max=(0.6, 0.6, 0.6), domain_restitution=1.0, solver_mode="cluster",
                          stages={} if CONTACT_STAGE is None else {"contact_impulses": CONTACT_STAGE},
                          collision_passes=PASSES, max_push_speed=push_speed(r, h))
        m = np.full(len(x), 1e-3)
        return World(cfg, x, v, np.full(len(x), r), m)
    if case == "midair":
        r = 0.01
        s = 2.1 * r
        a = np.stack(np.meshgrid(*(np.arange(12) * s,) * 3, indexing="ij"), -1).reshape(-1, 3)
        xa = a + [-0.3 - 12 * s, 1.0, -6 * s]
        xb = a + [0.3, 1.0, -6 * s]
        x = np.concatenate([xa, xb])
        v = np.concatenate([np.tile([3.0, 0, 0], (len(a), 1)), np.tile([-3.0, 0, 0], (len(a), 1))])
        m = np.concatenate([np.full(len(a), 4e-3), np.full(len(a), 1e-3)])     # density ratio 4
        cfg = WorldConfig(dt=1 / 240, restitution=0.2, domain_min=(-3, -20, -3), domain_max=(3, 4, 3),
                          solver_mode="cluster", solver_iterations=ITERATIONS, collision_passes=PASSES,
                          max_push_speed=push_speed(r, 1 / 240))
        return World(cfg, x, v, np.full(len(x), r), m)
    if case == "block":
        r = 0.01
        s = 2.06 * r
        a = np.stack(np.meshgrid(*(np.arange(13) * s,) * 3, indexing="ij"), -1).reshape(-1, 3)
        x = a + [-6 * s, 0.1, -6 * s]
        cfg = WorldConfig(dt=1 / 240, restitution=0.1, domain_min=(-0.16, 0, -0.16), domain_max=(0.16, 1.0, 0.16),
                          solver_mode="cluster", solver_iterations=ITERATIONS, collision_passes=PASSES,
                          max_push_speed=push_speed(r, 1 / 240), shock_propagation=SHOCK)
        return World(cfg, x, np.zeros_like(x), np.full(len(x), r), np.full(len(x), 4e-3))
    raise SystemExit(f"unknown case {case}")


def main(argv):
    case = argv[0]
    steps = int(argv[1]) if len(argv) > 1 and not argv[1].startswith("--") else 600
    precision = argv[argv.index("--precision") + 1] if "--precision" in argv else "f64"
    global ITERATIONS, CONTACT_STAGE, PASSES, PUSH, SHOCK, SEED
    SEED = int(argv[argv.index("--seed") + 1]) if "--seed" in argv else SEED
    SHOCK = "--no-shock" not in argv
    PASSES = int(argv[argv.index("--passes") + 1]) if "--passes" in argv else PASSES
    CONTACT_STAGE = False if "--no-contact-stage" in argv else (True if "--eq11" in argv else None)
    ITERATIONS = int(argv[argv.index("--iterations") + 1]) if "--iterations" in argv else \
        (16 if case == "block" else ITERATIONS)
    PUSH = float(argv[argv.index("--push") + 1]) if "--push" in argv else PUSH
    w = build(case, precision)
    a0 = w.arrays()
    ke0 = 0.5 * np.sum(a0["m"] * np.sum(a0["v"] ** 2, axis=1))
    p0 = (a0["m"][:, None] * a0["v"]).sum(axis=0)
    deep, mean, over10, ke_peak = [], [], 0, ke0
    t0 = time.perf_counter()
    for k in range(steps):
        if k == 2:                          # the first steps compile (every recheck pass too)
            t0 = time.perf_counter()
        w.step()
        c = w.contact_report()
        deep.append(c["penetration_max"])
        mean.append(c["penetration_mean"])
        over10 += c["penetration_max"] > 0.10
        if case == "block" and k % 10 == 0:
            a = w.arrays()
            ke_peak = max(ke_peak, 0.5 * np.sum(a["m"] * np.sum(a["v"] ** 2, axis=1)))
    wall = time.perf_counter() - t0
    a = w.arrays()
    ke = 0.5 * np.sum(a["m"] * np.sum(a["v"] ** 2, axis=1))
    p = (a["m"][:, None] * a["v"]).sum(axis=0)
    after = len(deep) // 3
    print(f"{case} {precision}: {w.capacity} particles, {steps} steps, {1e3 * wall / max(1, steps - 2):.1f} ms/step "
          f"(from step 2), passes {PASSES}; "
          f"deepest overlap {max(deep):.4f} r (after the first third {max(deep[after:]):.4f} r, median "
          f"{np.median(deep):.4f}), mean overlap {np.mean(mean):.5f} r, steps over 10 % r: {over10}")
    print(f"  collision passes per step {w.contact_report()['collision_passes'] / steps:.2f}")
    if case == "gas":
        print(f"  kinetic energy drift {(ke - ke0) / ke0:.3e}")
    if case == "midair":
        print(f"  horizontal momentum drift |dp_xz| / |p_x of one block| = "
              f"{np.hypot(p[0] - p0[0], p[2] - p0[2]) / (0.5 * np.sum(a0['m'] * np.abs(a0['v'][:, 0]))):.3e}")
    if case == "block":
        print(f"  final max speed {np.linalg.norm(a['v'], axis=1).max():.2e} m/s, KE / peak {ke / max(ke_peak, 1e-30):.2e}")


if __name__ == "__main__":
    main(sys.argv[1:])
