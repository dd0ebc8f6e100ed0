"""Milliseconds per step, frame by frame, through a scene's phases (free fall, impact, settling).

    PYTHONPATH=. python bench/bench_phases.py SCENE [--frames F] [--skip S] [--threads T] [--json FILE] [--no-calm] [--no-slabs]

Builds the World users run (app.builder), cpu arch, the scene's precision; frame 0 (the first
calls compile) and ``--skip`` frames after it are run untimed (``--skip 40`` times the fountain
once its pool has formed).  Prints per frame: wall ms per step, contacts, inert steps of the
frame (``World.inert``: no cluster build or solve), detections skipped so far (sim.calm) and
the deepest overlap of the frame, then
the median ms/step, particle-steps/s and deepest overlap of each phase: frames before the first non-inert step
(free fall), the next ``--impact`` frames, and the rest (settling); last, each stage's mean
ms/step over the timed frames (``World.stage_ms``).
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--impact", type=int, default=4, help="frames counted as the impact phase")
    ap.add_argument("--skip", type=int, default=0, help="frames run untimed after frame 0")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json")
    ap.add_argument("--no-calm", action="store_true",
                    help="detect in every step, as before calm steps (WorldConfig.skip_calm_detection = False)")
    ap.add_argument("--no-slabs", action="store_true",
                    help="sweep every cluster on one thread, as before the slab order (sim.slabs.BIG_CLUSTER = 0)")
    a = ap.parse_args()
    import numpy as np

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    if a.no_slabs:
        import sim.slabs
        sim.slabs.BIG_CLUSTER = 0       # read when the World allocates its solver
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision, threads=a.threads or None)
    w, _ = build_world(scene)
    if a.no_calm:
        w.calm = None       # what skip_calm_detection = False builds: no proof, every step detects
    sub = scene.meta.substeps
    w.advance(sub)
    for _ in range(a.skip):
        w.advance(sub)
    w.contact_report()
    w.reset_timers()
    rows = []
    for f in range(1 + a.skip, a.frames + 1 + a.skip):
        inert0 = getattr(w, "inert_steps", 0)
        t = time.perf_counter()
        w.advance(sub)
        ms = 1e3 * (time.perf_counter() - t) / sub
        rep = w.contact_report()
        rows.append(dict(frame=f, ms_per_step=ms, contacts=rep["contacts"],
                         inert=getattr(w, "inert_steps", 0) - inert0, skipped=rep.get("detections_skipped", 0),
                         overlap_max=rep["penetration_frame_max"]))
        print(f"frame {f:3d}  {ms:8.1f} ms/step  contacts {rep['contacts']:8d}  inert {rows[-1]['inert']}/{sub}  detections skipped {rows[-1]['skipped']}"
              f"  deepest {rep['penetration_frame_max']:.4f} r", flush=True)
    first_live = next((i for i, r in enumerate(rows) if r["inert"] < sub), len(rows))
    phases = {"free_fall": rows[:first_live], "impact": rows[first_live:first_live + a.impact],
              "settling": rows[first_live + a.impact:]}
    n = w.capacity
    out = {"scene": a.scene, "particles": n, "threads": a.threads or os.cpu_count(),
           "load": os.getloadavg()[0], "frames": rows, "phases": {}}
    for name, rs in phases.items():
        if rs:
            med = float(np.median([r["ms_per_step"] for r in rs]))
            deepest = [r["overlap_max"] for r in rs]
            out["phases"][name] = {"frames": [rs[0]["frame"], rs[-1]["frame"]], "ms_per_step": med,
                                   "particle_steps_per_s": n / (med * 1e-3), "deepest_max": max(deepest),
                                   "deepest_median": float(np.median(deepest))}
            print(f"{name:10s} frames {rs[0]['frame']}-{rs[-1]['frame']}: {med:.1f} ms/step = "
                  f"{n / (med * 1e-3) / 1e6:.2f} M particle-steps/s; deepest overlap per frame: "
                  f"median {np.median(deepest):.3f} r, worst {max(deepest):.3f} r")
    out["stage_ms"] = w.stage_ms()
    print("stage ms/step over the timed frames: " + ", ".join(f"{k} {v:.2f}" for k, v in out["stage_ms"].items()))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
