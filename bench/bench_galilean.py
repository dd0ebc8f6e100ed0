"""Galilean invariance of a step: the same block at rest and translating (docs/benchmarks.md).

    PYTHONPATH=. [SANDBOX_PRECISION=f64] python bench/bench_galilean.py SCENE_AT_REST SCENE_MOVING FRAMES [--threads T]

Runs both scenes (each in its own process, cpu) for FRAMES frames through the World users run
and prints, per scene: mean contacts per particle over the steps, ms per step (stage sum, first
frame excluded) and, for the pair, the largest difference in shape: the moving block's final
positions minus its translation u t (u = its initial velocity minus the resting one's, t the
simulated time) against the resting block's, over the smallest radius.  Walls are far enough
that the moving block never reaches them.
"""
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def one(scene_path: str, frames: int, threads: int, state_out: str) -> dict:
    import time

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(scene_path)
    runtime.init("cpu", os.environ.get("SANDBOX_PRECISION") or scene.meta.precision, threads=threads or None)
    w, init = build_world(scene)
    contacts = []
    w.advance(scene.meta.substeps)              # first frame compiles: excluded from timings
    w.reset_timers()
    t0 = time.perf_counter()
    for _ in range(frames - 1):
        for _ in range(scene.meta.substeps):
            w.step()
            contacts.append(w.contact_last)
    wall = time.perf_counter() - t0
    steps = len(contacts)
    a = w.arrays()
    np.savez(state_out, x=a["x"], v0=init.v, t=w.time)
    return {"scene": scene_path, "particles": int(w.capacity), "steps": steps,
            "contacts_per_particle": float(np.mean(contacts)) / w.capacity,
            "contacts_max": int(max(contacts)), "ms_per_step_wall": 1e3 * wall / steps,
            "stage_ms": {k: round(v, 2) for k, v in w.stage_ms().items()},
            "penetration_max": w.contact_report()["penetration_max"], "r_min": float(a["r"].min())}


def main(argv):
    rest, moving, frames = argv[0], argv[1], int(argv[2])
    threads = int(argv[argv.index("--threads") + 1]) if "--threads" in argv else 0
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in (("rest", rest), ("moving", moving)):
            st = str(Path(tmp) / f"{name}.npz")
            p = subprocess.run([sys.executable, __file__, "--one", path, str(frames), str(threads), st],
                               capture_output=True, text=True)
            if p.returncode != 0:
                sys.exit(p.stderr)
            out[name] = json.loads(p.stdout.strip().splitlines()[-1])
            out[name]["state"] = dict(np.load(st))
    r, m = out["rest"], out["moving"]
    u = (m["state"]["v0"] - r["state"]["v0"]).mean(axis=0)
    t = float(m["state"]["t"])
    shape = float(np.abs(m["state"]["x"] - u * t - r["state"]["x"]).max() / r["r_min"])
    for name in ("rest", "moving"):
        d = out[name]
        print(f"{name:>6}: {d['particles']} particles, {d['contacts_per_particle']:.2f} contacts/particle "
              f"(max {d['contacts_max']}), {d['ms_per_step_wall']:.1f} ms/step, stages {d['stage_ms']}")
    print(f"ratios moving/rest: contacts {m['contacts_per_particle'] / max(r['contacts_per_particle'], 1e-12):.3f}, "
          f"ms/step {m['ms_per_step_wall'] / r['ms_per_step_wall']:.3f}; shape difference {shape:.2e} r "
          f"(translation u = {u.tolist()} m/s over t = {t:.3f} s)")


if __name__ == "__main__":
    if sys.argv[1] == "--one":
        path, frames, threads, st = sys.argv[2:6]
        print(json.dumps(one(path, int(frames), int(threads), st)))
    else:
        main(sys.argv[1:])
