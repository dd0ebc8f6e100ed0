"""How long a process takes to get a scene's kernels ready: build + first frame + second frame.

    PYTHONPATH=. python bench/warm_start.py SCENE [--frames N]

Run it twice: the first process may compile (offline cache cold for this structure), a later
one shows the warm start.  ``SANDBOX_FAST_FRONTEND=0`` runs Taichi's own front end instead of
sim.runtime's memoised one (docs/benchmarks.md, "A new World in a new Taichi program"); alternate
the two for an A/B.  cpu arch, the scene's precision; process CPU time printed beside.
"""
import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--frames", type=int, default=1, help="frames timed as 'first frame'")
    a = ap.parse_args()
    import taichi as ti

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision)
    t0 = time.perf_counter()
    world, _ = build_world(scene)
    t1 = time.perf_counter()
    for _ in range(a.frames):
        world.advance(scene.meta.substeps)
    ti.sync()
    t2 = time.perf_counter()
    world.advance(scene.meta.substeps)
    ti.sync()
    t3 = time.perf_counter()
    front = "memoised" if runtime._FAST_FRONTEND else "Taichi's own"
    print(f"{Path(a.scene).name}: build {t1 - t0:.2f} s, first {a.frames} frame(s) {t2 - t1:.2f} s, next frame "
          f"{t3 - t2:.3f} s; CPU {time.process_time():.1f} s; front end {front}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
