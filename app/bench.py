"""``sandbox bench``: per-arch stage timings and cross-arch accuracy for one scene.

Each arch runs in its own process (``ti.init`` resets everything, and thread counts are
fixed per process).  Per arch: one warm-up frame (kernel compile, excluded), then
``repeats`` timed runs of ``frames`` frames from the initial state; medians are reported.
Accuracy: the final state of every arch against the first arch's, as the largest position
difference over the smallest radius.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def bench_one(scene_path: str, arch: str, frames: int, repeats: int, precision, threads, state_out: str) -> dict:
    from .scene import load_scene
    from .session import Session
    scene = load_scene(scene_path)
    runs = []
    compile_s = None
    for rep in range(repeats + 1):
        s = Session(scene, arch=arch, precision=precision, threads=threads, render=False)
        s.world.profile = True          # per-stage times: sync after every stage
        import time
        t0 = time.perf_counter()
        s.advance_frame()
        first = time.perf_counter() - t0
        if rep == 0:
            compile_s = first
            continue
        w = s.world
        w.reset_timers()
        steps_before = w.step_index
        t0 = time.perf_counter()
        for _ in range(frames):
            s.advance_frame()
        wall = time.perf_counter() - t0
        runs.append({"wall_s": wall, "stage_ms": w.stage_ms(), "steps": w.step_index - steps_before})
    final = s.world.arrays()
    np.savez(state_out, **final)
    steps = runs[0]["steps"]
    wall = statistics.median(r["wall_s"] for r in runs)
    stage_ms = {k: statistics.median(r["stage_ms"][k] for r in runs) for k in runs[0]["stage_ms"]}
    return {
        "arch": s.runtime.arch, "precision": s.runtime.precision, "threads": s.runtime.threads,
        "particles": s.world.particle_total, "frames": frames, "steps": steps, "repeats": repeats,
        "first_frame_s": compile_s, "wall_s_median": wall,
        "ms_per_step": 1e3 * wall / max(1, steps),
        "particle_steps_per_s": s.world.particle_total * steps / wall if wall > 0 else None,
        "stage_ms": stage_ms, "stages_run": [x.name for x in s.world.plan if x.enabled],
        "health": s.world.health(),
    }


def run_bench(scene, arches, frames, json_path, repeats, precision, threads) -> int:
    results = []
    states = {}
    with tempfile.TemporaryDirectory() as tmp:
        for arch in arches:
            state = str(Path(tmp) / f"{arch}.npz")
            cmd = [sys.executable, "-m", "app.bench", str(scene.path), arch, str(frames), str(repeats),
                   precision or "", str(threads or 0), state]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if os.environ.get("SANDBOX_TAICHI_LOG"):       # --verbose: the child's Taichi output, as it came
                sys.stderr.write("".join(line + "\n" for line in p.stdout.splitlines()[:-1]) + p.stderr)
            if p.returncode != 0:
                msg = (p.stderr.strip().splitlines() or ["failed"])[-1]
                print(f"sandbox bench: {arch}: {msg}", file=sys.stderr)
                results.append({"arch": arch, "error": msg})
                continue
            res = json.loads(p.stdout.strip().splitlines()[-1])
            results.append(res)
            states[arch] = dict(np.load(state))
    ref = next(iter(states.values()), None)
    for res in results:
        if "error" in res or ref is None:
            continue
        st = states[res["arch"]]
        if st["x"].shape == ref["x"].shape:
            res["max_dx_over_radius_vs_" + next(iter(states))] = float(
                np.abs(st["x"] - ref["x"]).max() / ref["r"].min())
    doc = {"scene": str(scene.path), "frames": frames, "results": results}
    for res in results:
        if "error" in res:
            print(f"{res['arch']:>7}: error: {res['error']}")
            continue
        stages = ", ".join(f"{k} {v:.3f}" for k, v in res["stage_ms"].items())
        print(f"{res['arch']:>7}: {res['particles']} particles, {res['ms_per_step']:.3f} ms/step "
              f"({res['particle_steps_per_s']:.3g} particle-steps/s), first frame {res['first_frame_s']:.2f} s; "
              f"stage ms/step: {stages}")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(doc, indent=2) + "\n")
    return 0 if all("error" not in r for r in results) else 3


if __name__ == "__main__":
    if not os.environ.get("SANDBOX_TAICHI_LOG"):           # as app.cli: Taichi's warnings only with --verbose
        import warnings
        warnings.filterwarnings("ignore", module=r"taichi")
    path, arch, frames, repeats, precision, threads, state = sys.argv[1:8]
    out = bench_one(path, arch, int(frames), int(repeats), precision or None, int(threads) or None, state)
    print(json.dumps(out))
