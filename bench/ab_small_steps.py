"""Small steps against big ones: two scenes in one process, frames alternating.

    PYTHONPATH=. python bench/ab_small_steps.py A.toml B.toml [--skip 0] [--frames 180]

A and B are the same scene at other ``substeps`` / ``solver_iterations`` (Macklin et al.,
"Small Steps in Physics Simulation", 2019: n substeps of fewer sweeps each instead of one
step of many).  Their steps differ in length, so the unit here is the *frame* (the same
simulated time for both): each World advances its own substeps per frame, which World goes
first swapping every frame (``bench/timing.alternate``), after ``skip`` frames run in turn
untimed.  Prints ms per frame (median, mean) and B / A, and per World, over the timed frames,
the kinetic energy at each frame's end and the deepest and mean overlap over each frame's
steps (read outside the timing).
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main():
    import numpy as np
    from timing import alternate, start_scene

    from app.builder import build_world
    from app.scene import load_scene
    p = argparse.ArgumentParser()
    p.add_argument("scenes", nargs=2)
    p.add_argument("--skip", type=int, default=0)
    p.add_argument("--frames", type=int, default=180)
    a = p.parse_args()
    scenes = [start_scene(a.scenes[0]), load_scene(a.scenes[1])]
    worlds = [build_world(s)[0] for s in scenes]
    subs = [int(s.meta.substeps) for s in scenes]
    for w, k in zip(worlds, subs):
        print(f"{w.state.count()} particles, {k} substeps of {w.h * 1e3:.3f} ms, "
              f"{w.cfg.solver_iterations} iterations")
    rows = ([], [])

    def each_frame():
        for w, r in zip(worlds, rows):
            c = w.contact_report()
            r.append((w.health()["kinetic_energy"], c["penetration_frame_max"], c["penetration_frame_mean"]))

    per_step, _ = alternate(worlds, subs, a.skip - 1, a.frames, each_frame=each_frame)
    times = [np.array(t) * k for t, k in zip(per_step, subs)]           # ms per frame
    med = [float(np.median(t)) for t in times]
    print(f"ms per frame (frames {a.skip}-{a.skip + a.frames}): A median {med[0]:.1f} mean {np.mean(times[0]):.1f}, "
          f"B median {med[1]:.1f} mean {np.mean(times[1]):.1f}; B / A {med[1] / med[0]:.3f} (medians), "
          f"{np.sum(times[1]) / np.sum(times[0]):.3f} (sums)")
    for name, r in zip("AB", rows):
        r = np.array(r)
        peak = r[:, 0].max()
        late = r[len(r) // 3:]          # from a third of the run on (pile.toml: after its first second)
        print(f"{name}: from frame {a.skip + len(r) // 3}: KE / peak max {late[:, 0].max() / peak:.2e}, "
              f"last {r[-1, 0] / peak:.2e}; deepest per frame max {late[:, 1].max():.4f} r, "
              f"median {np.median(late[:, 1]):.4f} r, over 10 % r in {int((late[:, 1] > 0.1).sum())} of "
              f"{len(late)} frames; mean max {late[:, 2].max():.5f} r")


if __name__ == "__main__":
    main()
