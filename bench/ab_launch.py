"""Taichi's own kernel-launch path against ours, in one process (``sim.runtime.set_fast_launch``).

    PYTHONPATH=. python bench/ab_launch.py SCENE [--skip S] [--frames F]

Builds the scene's World twice; both advance ``skip`` frames, then ``frames`` frames alternately,
one World with Taichi 1.7.4's launch path (its template keys and ``ti.data_oriented`` reader),
the other with ``sim.runtime``'s, which World goes first swapping every frame, so a change of
the machine's load hits both alike.  Prints the median (and mean) ms/step of each, their ratio,
kernel launches per step, and whether the two states agree bit for bit (they must: the same
compiled kernels run).  cpu arch, the scene's precision.
"""
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import alternate, counted_launches, scene_frames_args, start_scene
    a = scene_frames_args()
    import numpy as np

    from app.builder import build_world
    from sim import runtime
    if not runtime._FAST_LAUNCH:
        sys.exit("the fast launch path is off (SANDBOX_FAST_LAUNCH=0 or another Taichi than 1.7.4)")
    scene = start_scene(a.scene)
    sub = scene.meta.substeps
    worlds = [build_world(scene)[0] for _ in range(2)]

    def path(k):
        runtime.set_fast_launch(k == 1)
    alternate(worlds, sub, a.skip, 0, before=path)          # the first frame compiles
    with counted_launches() as launches:
        times, same = alternate(worlds, sub, -1, a.frames, before=path)    # the untimed frames ran above
    runtime.set_fast_launch(True)
    taichi_ms, ours_ms = (float(np.median(t)) for t in times)
    taichi_mean, ours_mean = (float(np.mean(t)) for t in times)
    per_step = launches[0] / (2 * a.frames * sub)
    print(f"{a.scene}: {worlds[0].capacity} particles, frames {a.skip + 2}-{a.skip + 1 + a.frames}, "
          f"{per_step:.0f} launches/step: Taichi's launch path {taichi_ms:.2f} ms/step, ours {ours_ms:.2f} "
          f"ms/step, ratio {ours_ms / taichi_ms:.3f} (means {taichi_mean:.2f}, {ours_mean:.2f}: "
          f"{ours_mean / taichi_mean:.3f}); same bits: {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
