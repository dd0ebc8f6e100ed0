"""A giant cluster swept in slabs on both cores against on one thread (gathered, 4 streams),
in one process: what a lower slab threshold would buy a scene whose big cluster stays under
``sim.slabs.BIG_CLUSTER`` (the fountain's pool: ~40k contacts).

    PYTHONPATH=. python bench/ab_slab_threshold.py SCENE [--skip S] [--frames F] [--threshold T]

Builds the scene's World twice, the first as users run it, the second with
``sim.slabs.BIG_CLUSTER = T`` (default 4096), so its clusters of more than T contacts are
swept in the slab order (sim.slabs) on the cpu's threads.  Both advance ``skip`` frames, then
``frames`` frames alternately.  Prints the median ms/step of each and their ratio, and the
deepest overlap per frame (``contact_report()['penetration_frame_max']``, depth / r) of each:
median and max over the timed frames.  The slab order is another Gauss-Seidel order, so the
states differ.  cpu arch, the scene's precision.
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import alternate, scene_frames_args, start_scene
    a = scene_frames_args(threshold=True)
    import numpy as np

    from app.builder import build_world
    from sim import slabs
    scene = start_scene(a.scene)
    thresholds = (slabs.BIG_CLUSTER, a.threshold)

    def use(k):     # read where a World builds its solver: at build and when its contact buffer grows
        slabs.BIG_CLUSTER = thresholds[k]
    worlds = []
    for k in range(2):
        use(k)
        worlds.append(build_world(scene)[0])
    deepest = ([], [])
    timed = [False]

    def each_frame():
        for i, w in enumerate(worlds):
            if timed[0]:
                deepest[i].append(w.contact_report()["penetration_frame_max"])
        timed[0] = True

    times, _ = alternate(worlds, scene.meta.substeps, a.skip, a.frames, before=use, each_frame=each_frame)
    use(0)
    one_ms, slab_ms = (float(np.median(t)) for t in times)
    d0, d1 = (np.asarray(d) for d in deepest)
    print(f"{a.scene}: {int(worlds[0].state.count())} particles live at the end, frames "
          f"{a.skip + 2}-{a.skip + 1 + a.frames}: one thread {one_ms:.2f} ms/step, slabs over {a.threshold} contacts "
          f"{slab_ms:.2f} ms/step, ratio {slab_ms / one_ms:.3f}; deepest overlap per frame (depth / r) median "
          f"{np.median(d0):.4f} vs {np.median(d1):.4f}, max {d0.max():.4f} vs {d1.max():.4f}; "
          f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
