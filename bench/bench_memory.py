"""Memory: the estimate (app.memory) against the measured peak RSS, and RSS over a long run.

    python bench/bench_memory.py peak SIDE [--precision f32] [--frames 2]
        a cubic block of SIDE^3 particles (spacing 2 r) falling in a box, built and run for
        --frames frames with the renderer (as `sandbox run`); prints one JSON line: particles,
        the estimate by part, the peak RSS (resource.getrusage ru_maxrss) and their ratio.
    python bench/bench_memory.py flat SIDE --steps N [--every K]
        N steps of the same scene (no renderer), RSS (/proc/self/statm) sampled every K steps;
        prints each sample as a JSON line as it is taken, then one line with the growth from
        the first sample after warm-up (the first frame compiles the kernels) to the last.
    python bench/bench_memory.py run SIDE --steps N [--every K] [--out DIR]
        the same scene through `sandbox run` (a child process: the frame loop, its per-frame
        health and stage records, the renderer, run.json) with a PNG every K steps; the child's
        VmRSS / VmHWM (/proc/PID/status) are sampled as each PNG appears, printed as JSON lines;
        then one line: RSS at the first PNG after warm-up, at the last PNG, the peak in the loop
        and the peak overall (writing run.json at the end included), the exit status.

Each measurement runs in its own process (peak RSS is per process).  Results: docs/reliability.md.
"""
import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SCENE = """
[scene]
name = "mem_{side}"
fps = 60
substeps = 2
precision = "{precision}"
[physics]
gravity = [0.0, -9.81, 0.0]
[domain]
min = [-0.05, 0.0, -0.05]
max = [{box}, {box}, {box}]
[[particles]]
kind = "block"
min = [0.0, 0.02, 0.0]
max = [{top}, {top_y}, {top}]
spacing = 0.02
radius = 0.0095
[render]
width = 640
height = 480
"""


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def scene_file(side: int, precision: str) -> Path:
    top = 0.02 * (side - 1) + 1e-6
    text = SCENE.format(side=side, precision=precision, top=top, top_y=0.02 + top, box=top + 0.3)
    path = Path(tempfile.mkdtemp()) / f"mem_{side}.toml"
    path.write_text(text)
    return path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("peak", "flat", "run"))
    ap.add_argument("side", type=int)
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None, help="run: the output folder (default: a temporary one)")
    args = ap.parse_args()
    if args.mode == "run":
        return through_sandbox_run(args)
    from app.memory import estimate
    from app.scene import load_scene
    from app.session import Session
    scene = load_scene(scene_file(args.side, args.precision))
    render = args.mode == "peak"
    est = estimate(scene, render=render)
    session = Session(scene, arch="cpu", render=render)
    if args.mode == "peak":
        for _ in range(args.frames):
            session.advance_frame()
            session.draw()
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        print(json.dumps({"particles": scene.particle_count, "precision": args.precision,
                          "estimate": est.total, "parts": est.parts, "peak_rss": peak,
                          "peak_over_estimate": round(peak / est.total, 3)}))
        return
    world = session.world
    samples = []
    t0 = time.perf_counter()
    frames = -(-args.steps // scene.meta.substeps)
    every = max(1, args.every // scene.meta.substeps)
    for f in range(frames):                 # as `sandbox run --no-png` does, frame by frame
        session.advance_frame()
        world.health()
        world.contact_report()
        if f % every == 0 or f == frames - 1:
            samples.append({"step": world.step_index, "rss": rss_bytes(), "seconds": round(time.perf_counter() - t0, 1),
                            "cluster_event_rows": len(world.cluster_events)})
            print(json.dumps(samples[-1]), flush=True)      # as it goes: a long run that is cut still says something
    base = samples[1]["rss"] if len(samples) > 1 else samples[0]["rss"]
    print(json.dumps({"particles": scene.particle_count, "steps": world.step_index, "samples": samples,
                      "growth_bytes": samples[-1]["rss"] - base,
                      "cluster_event_rows": len(world.cluster_events)}))


def _status(pid: int) -> dict:
    """VmRSS and VmHWM of a live process, in bytes (empty once it has ended)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return {k: int(v.split()[0]) * 1024 for k, v in (line.split(":", 1) for line in f)
                    if k in ("VmRSS", "VmHWM")}
    except (OSError, ValueError):
        return {}


def through_sandbox_run(args) -> None:
    import subprocess
    scene = scene_file(args.side, args.precision)
    substeps = 2
    frames = -(-args.steps // substeps) + 1            # frame 0 is the initial state: no step
    every = max(1, args.every // substeps)
    out = args.out or Path(tempfile.mkdtemp()) / "run"
    cmd = [sys.executable, "-m", "app.cli", "run", str(scene), "--frames", str(frames), "--every", str(every),
           "--out", str(out), "--force", "--arch", "cpu"]
    print(json.dumps({"command": " ".join(cmd), "frames": frames, "png_every_frames": every}), flush=True)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(cmd, cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples, seen, last = [], set(), {}
    t0 = time.perf_counter()
    while proc.poll() is None:
        st = _status(proc.pid)
        last = st or last
        new = sorted(p.name for p in out.glob("frame_*.png")) if out.is_dir() else []
        for name in new:
            if name not in seen and st:
                seen.add(name)
                frame = int(name[6:-4])
                samples.append({"frame": frame, "step": frame * substeps, "rss": st["VmRSS"], "hwm": st["VmHWM"],
                                "seconds": round(time.perf_counter() - t0, 1)})
                print(json.dumps(samples[-1]), flush=True)
        time.sleep(0.2)
    stdout, stderr = proc.communicate()
    doc = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
    warm = samples[1] if len(samples) > 1 else (samples[0] if samples else None)
    end = samples[-1] if samples else None
    print(json.dumps({
        "exit_code": proc.returncode, "stdout": stdout.strip()[-300:], "stderr": stderr.strip()[-300:],
        "particles": doc.get("particle_count"), "steps": doc.get("steps"), "frames": doc.get("frames"),
        "wall_s": round(time.perf_counter() - t0, 1),
        "rss_start": warm and warm["rss"], "rss_start_step": warm and warm["step"],
        "rss_end": end and end["rss"], "rss_end_step": end and end["step"],
        "growth_fraction": warm and end and round((end["rss"] - warm["rss"]) / warm["rss"], 4),
        "growth_bytes_per_step": warm and end and end["step"] > warm["step"] and
        round((end["rss"] - warm["rss"]) / (end["step"] - warm["step"]), 2),
        "peak_in_loop": end and end["hwm"], "peak_overall": last.get("VmHWM"),
        "cluster_event_rows": len((doc.get("cluster_events") or {}).get("step") or []),
        "health_rows": len(doc.get("health_series") or [])}), flush=True)


if __name__ == "__main__":
    main()
