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
    from timing import scene_frames_args
    a = scene_frames_args()
    import numpy as np
    from taichi.lang import kernel_impl

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    if not runtime._FAST_LAUNCH:
        sys.exit("the fast launch path is off (SANDBOX_FAST_LAUNCH=0 or another Taichi than 1.7.4)")
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision)
    sub = scene.meta.substeps
    worlds = [build_world(scene)[0] for _ in range(2)]
    for _ in range(a.skip + 1):             # the first frame compiles
        for w in worlds:
            w.advance(sub)
    launches = [0]
    call = kernel_impl.Kernel.__call__

    def counted(self, *args, **kwargs):
        launches[0] += 1
        return call(self, *args, **kwargs)

    kernel_impl.Kernel.__call__ = counted
    times = ([], [])
    for f in range(a.frames):
        for k in ((0, 1) if f % 2 == 0 else (1, 0)):
            runtime.set_fast_launch(k == 1)
            t = time.perf_counter()
            worlds[k].advance(sub)
            times[k].append((time.perf_counter() - t) / sub * 1e3)
    runtime.set_fast_launch(True)
    kernel_impl.Kernel.__call__ = call
    taichi_ms, ours_ms = (float(np.median(t)) for t in times)
    taichi_mean, ours_mean = (float(np.mean(t)) for t in times)
    same = all((getattr(worlds[0].state, f).to_numpy() == getattr(worlds[1].state, f).to_numpy()).all()
               for f in ("particle_x", "particle_v"))
    per_step = launches[0] / (2 * a.frames * sub)
    print(f"{a.scene}: {worlds[0].capacity} particles, frames {a.skip + 2}-{a.skip + 1 + a.frames}, "
          f"{per_step:.0f} launches/step: Taichi's launch path {taichi_ms:.2f} ms/step, ours {ours_ms:.2f} "
          f"ms/step, ratio {ours_ms / taichi_ms:.3f} (means {taichi_mean:.2f}, {ours_mean:.2f}: "
          f"{ours_mean / taichi_mean:.3f}); same bits: {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
