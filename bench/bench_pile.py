"""Settling of a pile through the World: kinetic energy and overlaps per window of steps.

    PYTHONPATH=. python bench/bench_pile.py scenes/pile.toml [STEPS] [FROM] [WINDOW]

Steps the scene on cpu with its own settings, records the kinetic energy and the deepest and
mean overlap (depth / radius, at each step's start) every step, and prints per window from
step FROM: KE / peak (max, median), deepest overlap (max, median), mean overlap (max); then
the 30 deepest contacts of the last step and where they are (docs/solver.md "Resting piles").
"""
import sys
import time

import numpy as np

from app.builder import build_world
from app.scene import load_scene
from sim import runtime


def main():
    path = sys.argv[1]
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 960
    start = int(sys.argv[3]) if len(sys.argv) > 3 else 240
    window = int(sys.argv[4]) if len(sys.argv) > 4 else 120
    scene = load_scene(path)
    runtime.init("cpu", scene.meta.precision)
    w, _ = build_world(scene)
    ke, pen_max, pen_mean = [], [], []
    t0 = time.time()
    for _ in range(steps):
        w.step()
        ke.append(w.health()["kinetic_energy"])
        c = w.contact_report()
        pen_max.append(c["penetration_max"])
        pen_mean.append(c["penetration_mean"])
    ke, pen_max, pen_mean = map(np.array, (ke, pen_max, pen_mean))
    peak = ke.max()
    print(f"{w.state.count()} particles, solver {w.cfg.solver_mode}, peak KE {peak:.4g} J at step {ke.argmax()}, "
          f"{time.time() - t0:.0f} s")
    print("| window (steps) | KE / peak, max | KE / peak, median | deepest overlap, max | deepest, median | mean overlap, max |")
    print("|---|---|---|---|---|---|")
    for lo in range(start, steps, window):
        s = slice(lo, lo + window)
        print(f"| {lo}-{min(lo + window, steps)} | {ke[s].max() / peak:.2e} | {np.median(ke[s]) / peak:.2e} | "
              f"{100 * pen_max[s].max():.2f} % r | {100 * np.median(pen_max[s]):.2f} % r | {100 * pen_mean[s].max():.2f} % r |")
    print({k: round(v, 2) for k, v in w.stage_ms().items()})
    m, n = w.contact_last, w.state.count()
    a = w.contacts.contact_a.to_numpy()[:m]
    b = w.contacts.contact_b.to_numpy()[:m]
    r = w.model.particle_radius.to_numpy()[:n]
    depth = -w.contacts.contact_gap.to_numpy()[:m] / r[a]
    x = w.state.particle_x.to_numpy()[:n]
    lo_, hi_ = np.asarray(w.cfg.domain_min), np.asarray(w.cfg.domain_max)
    wall = np.minimum((x - lo_).min(axis=1), (hi_ - x).min(axis=1)) - r     # gap to the nearest wall
    kinds = {}
    for k in np.argsort(-depth)[:30]:
        near = wall[a[k]] < 0.05 * r[a[k]] or (b[k] >= 0 and wall[b[k]] < 0.05 * r[b[k]])
        kind = "collider" if b[k] < 0 else ("at a wall" if near else "interior")
        kinds[kind] = kinds.get(kind, 0) + 1
    print(f"last step: {m} contacts, {(depth > 0.01).sum()} deeper than 1 % r; the 30 deepest: {kinds}")


if __name__ == "__main__":
    main()
