"""Wall time of the step's parts, per call, launches included (what the kernel profiler misses).

    PYTHONPATH=. python bench/stage_wall.py SCENE [--skip S] [--frames F] [--threads T]
    SANDBOX_TREE=<other checkout> python bench/stage_wall.py ...   (the same for another tree)

Builds the World users run (app.builder), runs ``skip`` frames untimed (the first compiles),
then ``frames`` frames with the World's detection, grid build, cluster build and solves
wrapped in wall-clock timers.  Prints ms/step of the whole step and, per part, ms/step,
calls/step and ms/call, and how many kernels a step launches.  Each part's time includes
Taichi's launch cost for every kernel it launches, which ``profile_kernels.py`` does not show.
cpu arch, the scene's precision.  The host is noisy: compare trees by alternating processes,
several rounds, and compare medians.
"""
import collections
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import counted_launches, scene_frames_args
    a = scene_frames_args(threads=True)

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision, threads=a.threads)
    w = build_world(scene)[0]
    sub = scene.meta.substeps
    acc, cnt = collections.defaultdict(float), collections.Counter()

    def wrap(obj, name, label):
        f = getattr(obj, name)

        def timed(*args, **kw):
            t = time.perf_counter()
            r = f(*args, **kw)
            acc[label] += time.perf_counter() - t
            cnt[label] += 1
            return r
        setattr(obj, name, timed)
    for obj, name, label in ((w.narrow, "detect", "narrow phase detect"), (w.narrow, "prepare", "narrow phase prepare"),
                             (w.grid, "build", "grid build"), (w.clusters, "build", "clusters build"),
                             (w.solver, "solve_collisions", "collision solve"),
                             (w.solver, "solve_contacts", "contact solve"), (w, "_found", "gate read")):
        if obj is not None:
            wrap(obj, name, label)
    for _ in range(a.skip + 1):
        w.advance(sub)
    acc.clear()
    cnt.clear()
    with counted_launches() as launches:
        t = time.perf_counter()
        for _ in range(a.frames):
            w.advance(sub)
        total = time.perf_counter() - t
    steps = a.frames * sub
    print(f"{a.scene}: frames {a.skip + 2}-{a.skip + 1 + a.frames}, {total / steps * 1e3:.2f} ms/step, "
          f"{launches[0] / steps:.1f} launches/step, load {os.getloadavg()[0]:.2f}")
    for k, v in sorted(acc.items(), key=lambda kv: -kv[1]):
        print(f"  {k:22s} {v / steps * 1e3:7.2f} ms/step {cnt[k] / steps:6.2f} calls/step "
              f"{v / cnt[k] * 1e3:7.3f} ms/call")
    print(f"  {'rest':22s} {(total - sum(acc.values())) / steps * 1e3:7.2f} ms/step")


if __name__ == "__main__":
    main()
