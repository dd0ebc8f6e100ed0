"""Big clusters swept from gathered fields in the visit order (default) against the key order
through ``contact_order``, in one process.

    PYTHONPATH=. python bench/ab_packed.py SCENE [--skip S] [--frames F]

Builds the scene's World twice, the first with ``sim.impulses.PACKED_MIN = 0`` (no cluster
gathered: every cluster's contact and push-out sweeps in key order, as before 2026-12-24),
the second as users run it (clusters of at least ``PACKED_MIN`` contacts gathered, swept in
``STREAMS`` interleaved runs of the key order; sim.impulses ``PackedClusters``).  Both advance
``skip`` frames, then ``frames`` frames alternately (who goes first swapping every frame).
Prints the median ms/step of each and their ratio, and for accuracy the deepest overlap
per frame (``contact_report()['penetration_frame_max']``, depth / r) of each: median and max
over the timed frames.  The two orders are different Gauss-Seidel orders, so the states
differ.  cpu arch, the scene's precision.
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import alternate, scene_frames_args, start_scene
    a = scene_frames_args()
    import numpy as np

    from app.builder import build_world
    from sim import impulses
    scene = start_scene(a.scene)
    default = impulses.PACKED_MIN
    impulses.PACKED_MIN = 0
    worlds = [build_world(scene)[0]]
    impulses.PACKED_MIN = default
    worlds.append(build_world(scene)[0])
    deepest = ([], [])
    timed = [False]

    def each_frame():
        for i, w in enumerate(worlds):
            report = w.contact_report()
            if timed[0]:
                deepest[i].append(report["penetration_frame_max"])
        timed[0] = True

    times, _ = alternate(worlds, scene.meta.substeps, a.skip, a.frames, before=None, each_frame=each_frame)
    key_ms, packed_ms = (float(np.median(t)) for t in times)
    d0, d1 = (np.asarray(d) for d in deepest)
    print(f"{a.scene}: {int(worlds[1].state.count())} particles live at the end, frames "
          f"{a.skip + 2}-{a.skip + 1 + a.frames}: key order {key_ms:.2f} ms/step, gathered {packed_ms:.2f} ms/step, "
          f"ratio {packed_ms / key_ms:.3f}; deepest overlap per frame (depth / r) median {np.median(d0):.4f} vs "
          f"{np.median(d1):.4f}, max {d0.max():.4f} vs {d1.max():.4f}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
