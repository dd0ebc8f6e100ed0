"""The collision sweeps' cap against the Eq. 11 / push-out sweep count, per World, in one process.

    PYTHONPATH=. python bench/ab_sweep_caps.py SCENE C:S[,C:S ...] [--frames F]

Each variant ``C:S`` builds a World of the scene whose collision solve may take at most C sweeps
(``WorldConfig.collision_iterations``; 0: the scene's, auto 4 x solver_iterations) and whose
Eq. 11 and push-out take S sweeps (``solver_iterations``; 0: the scene's).  The Worlds advance
frame by frame in rotation (who goes first turns every frame), so the machine's load falls on
all alike.  Printed per variant: the deepest overlap per frame (``contact_report()
['penetration_frame_max']``, depth / r), worst and median over the frames, the frames over
10 % r, and the median ms/step with its ratio to the first variant.  cpu arch, the scene's
precision.  docs/benchmarks.md, "Where the deep overlaps come from".
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import rotate, start_scene
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("variants", help="C:S,... collision sweep cap : Eq. 11 sweeps (0: the scene's)")
    ap.add_argument("--frames", type=int, default=0, help="0: the scene's")
    a = ap.parse_args()
    import numpy as np

    from app.builder import build_world
    scene = start_scene(a.scene)
    variants = [tuple(int(x) for x in v.split(":")) for v in a.variants.split(",")]
    worlds = []
    for cap, sweeps in variants:
        w = build_world(scene)[0]
        changes = {}
        if cap:
            changes["collision_iterations"] = cap
        if sweeps:
            changes["solver_iterations"] = sweeps
            if not cap:     # keep the scene's cap, not the auto one of the new sweep count
                changes["collision_iterations"] = w.cfg.collision_sweeps()
        if changes:
            w.reconfigure(**changes)
        worlds.append(w)
    deep = [[] for _ in variants]
    ms = rotate(worlds, scene.meta.substeps, a.frames or scene.meta.frames,
                after=lambda k: deep[k].append(worlds[k].contact_report()["penetration_frame_max"]))
    base = float(np.median(ms[0][1:]))
    for k, w in enumerate(worlds):
        d = np.asarray(deep[k])
        t = float(np.median(ms[k][1:]))
        print(f"{a.scene}: collision cap {w.cfg.collision_sweeps()}, Eq. 11 sweeps {w.cfg.solver_iterations}: "
              f"deepest per frame worst {d.max():.4f} median {np.median(d):.4f}, frames over 10 % r "
              f"{int((d > 0.1).sum())} of {len(d)}; {t:.2f} ms/step, x{t / base:.3f}")
    print(f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
