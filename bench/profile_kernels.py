"""Per-kernel time of a scene's steps (Taichi's kernel profiler), to find where a stage spends.

    PYTHONPATH=. python bench/profile_kernels.py SCENE [--frames F] [--skip S] [--threads T] [--top K]

Builds the World users run (app.builder), runs ``skip`` frames untimed (the first compiles),
then ``frames`` frames with the profiler on, and prints the ``top`` kernels by total time with
their call counts and mean ms per call.  cpu arch, the scene's precision.
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ["SANDBOX_KERNEL_PROFILER"] = "1"


def _records(ti) -> dict:
    """{kernel name: (total ms, calls)} over every launch so far."""
    prog = ti.lang.impl.get_runtime().prog
    prog.sync_kernel_profiler()
    prog.update_kernel_profiler()
    rows = {}
    for r in prog.get_kernel_profiler_records():
        name = r.name.rsplit("_c", 1)[0]
        t, c = rows.get(name, (0.0, 0))
        rows[name] = (t + r.kernel_time, c + 1)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--skip", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--top", type=int, default=25)
    a = ap.parse_args()
    import taichi as ti

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision, threads=a.threads or None)
    w, _ = build_world(scene)
    for _ in range(a.skip):
        w.advance(scene.meta.substeps)
    before = _records(ti)                   # the profiler keeps every record: subtract these
    for _ in range(a.frames):
        w.advance(scene.meta.substeps)
    steps = a.frames * scene.meta.substeps
    rows = _records(ti)
    for name, (t, c) in before.items():
        t1, c1 = rows[name]
        rows[name] = (t1 - t, c1 - c)
    rows = {k: v for k, v in rows.items() if v[1] > 0}
    total = sum(t for t, _ in rows.values())
    print(f"{w.capacity} particles, {steps} steps, kernels {total / steps:.1f} ms/step, contacts {w.contact_last}")
    for name, (t, c) in sorted(rows.items(), key=lambda kv: -kv[1][0])[: a.top]:
        print(f"{t / steps:9.2f} ms/step {c / steps:6.1f} calls/step {t / c:8.3f} ms/call  {name}")


if __name__ == "__main__":
    main()
