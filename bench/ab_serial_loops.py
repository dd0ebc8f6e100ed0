"""Serial light loops against parallel ones, in one process (``sim.runtime.serial_loops``).

    PYTHONPATH=. python bench/ab_serial_loops.py SCENE [--skip S] [--frames F]

Builds the scene's World twice: once with ``SERIAL_PARTICLES = 0`` (every loop parallel, as
before 2026-12-21) and once with the default (a World of at most that many particles runs its
light loops on one thread).  Both advance ``skip`` frames, then ``frames`` frames alternately,
which World goes first swapping every frame, so a change of the machine's load hits both
alike; prints the median (and mean) ms/step of each, their ratios, and whether the two states agree bit
for bit.  cpu arch, the scene's precision.
"""
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import alternate, scene_frames_args, start_scene
    a = scene_frames_args()
    import numpy as np

    from app.builder import build_world
    from sim import runtime
    scene = start_scene(a.scene)
    sub = scene.meta.substeps
    default = runtime.SERIAL_PARTICLES
    worlds = []
    for limit in (0, default):               # read when each World allocates its stages
        runtime.SERIAL_PARTICLES = limit
        w, _ = build_world(scene)
        w.advance(sub)                       # compiles
        worlds.append(w)
    runtime.SERIAL_PARTICLES = default
    times, same = alternate(worlds, sub, a.skip - 1, a.frames)    # each World ran one frame above
    par, ser = (float(np.median(t)) for t in times)
    par_mean, ser_mean = (float(np.mean(t)) for t in times)
    print(f"{a.scene}: {worlds[0].capacity} particles (serial light loops: {worlds[1].grid.serial}), "
          f"frames {a.skip + 1}-{a.skip + a.frames}: parallel {par:.1f} ms/step, serial light loops {ser:.1f} "
          f"ms/step, ratio {ser / par:.3f} (means {par_mean:.1f}, {ser_mean:.1f}: {ser_mean / par_mean:.3f}); "
          f"same bits: {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
