"""``sandbox bench --suite`` and ``sandbox stress``: scaling, run time against error, stress.

Each measurement runs in a process of its own (``python -m app.bench_suite WORKER ARGS``
prints one JSON line): ``ti.init`` resets every field, peak RSS is per process, and a
precision is per process.  The parent collects the lines, writes ``suite.json`` and, with
``docs``, the generated report (``docs/benchmarks_suite.md``) and its plots (app.bench_report).

Workers:

* ``scaling SCENE ARCH FRAMES``: one warm-up frame (kernel compile, excluded), then FRAMES
  frames timed with a sync after every stage; ms/step, particle-steps/s, ns per particle-step
  per stage, peak RSS against ``app.memory``'s estimate.
* ``sweep CASE PRECISION [LABEL ...]``: one world per process, rewound and reconfigured for
  every setting (``World.reconfigure``: a new world would compile every kernel again); each
  setting is warmed up for 2 steps, then run for the case's simulated seconds with only
  ``World.step`` timed; errors from ``app.bench_cases``.
* ``stress CASE FULL``: the case's scene frame by frame as ``sandbox run`` steps it (NaN check
  per frame, replay naming the stage on failure), health per frame, RSS sampled.
"""
from __future__ import annotations

import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SIZES = ("1k", "10k", "100k", "1m")
SCALING_FRAMES = {"1k": 4, "10k": 4, "100k": 2, "1m": 1}
"""Timed frames after the warm-up frame: the falling blocks land at frame ~8 (a kernel first
called at the landing would compile inside the timed window), so all of them end before."""
QUICK_SCALING = ("fall_1k",)
"""--quick checks the report's shape, not speed: one scene.  Each worker process spends ~25 s of
CPU getting its kernels ready even with Taichi's offline cache warm (26 s user for the fall_1k
worker, 28 s for the quick stress case, 2026-12-17), and a second scene checks no more of the
table's shape."""


def peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def rss_now() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


# ------------------------------------------------------------------ workers (one process each)

def scaling_worker(scene_path: str, arch: str, frames: int) -> dict:
    from .memory import estimate
    from .scene import load_scene
    from .session import Session
    scene = load_scene(scene_path)
    est = estimate(scene, render=False)
    t0 = time.perf_counter()
    s = Session(scene, arch=arch, render=False)
    build_s = time.perf_counter() - t0
    w = s.world
    w.profile = True                   # per-stage times: sync after every stage
    t0 = time.perf_counter()
    s.advance_frame()
    first_s = time.perf_counter() - t0
    w.reset_timers()
    steps0 = w.step_index
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(frames):
        s.advance_frame()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = w.step_index - steps0
    n = w.capacity
    stage_ms = w.stage_ms()
    return {"scene": Path(scene_path).stem, "particles": n, "arch": s.runtime.arch, "threads": s.runtime.threads,
            "precision": s.runtime.precision, "frames": frames, "steps": steps,
            "ms_per_step": 1e3 * wall / steps, "cpu_ms_per_step": 1e3 * cpu / steps,
            "particle_steps_per_s": n * steps / wall, "ns_per_particle_step": 1e9 * wall / (n * steps),
            "stage_ms": stage_ms, "stage_ns_per_particle": {k: 1e6 * v / n for k, v in stage_ms.items()},
            "build_s": build_s, "first_frame_s": first_s, "peak_rss": peak_rss(), "estimate": est.total,
            "contacts": w.contact_report()["contacts"], "time_s": w.time}


def _sweep_scene(case: str, precision: str):
    from .bench_cases import sweep_scene_text
    from .scene import parse_scene
    text, name = sweep_scene_text(case, ROOT)
    text = text.replace('precision = "f32"', f'precision = "{precision}"')
    return parse_scene(text, ROOT / "scenes" / "bench" / name)


def sweep_worker(case: str, precision: str, labels: list[str], reference_path: str | None,
                 write_reference: str | None, repeats: int = 1) -> dict:
    """Every setting in ``labels`` (all of ``sweep_settings`` when empty) on one world, timed
    ``repeats`` times (median; errors from the first run: the cpu step is deterministic).
    ``write_reference``: also run the reference settings and save its final state there."""
    from sim.world import World

    from .bench_cases import REFERENCE, SWEEP_SECONDS, Recorder, gas_velocities, sweep_errors, sweep_settings
    from .session import Session
    scene = _sweep_scene(case, precision)
    s = Session(scene, arch="cpu", render=False)
    w = s.world
    base = w.cfg
    fps, substeps0 = scene.meta.fps, scene.meta.substeps
    x0 = s.initial.x.copy()
    v0 = gas_velocities(len(x0)) if case == "gas" else s.initial.v.copy()
    settings = dict(sweep_settings(substeps0, base.solver_iterations))
    if write_reference:
        settings = {"reference": {"substeps": REFERENCE["substeps_factor"] * substeps0,
                                  "solver_iterations": REFERENCE["solver_iterations"]}, **settings}
    chosen = list(settings) if not labels else [lab for lab in settings if lab in labels or lab == "reference"]
    reference = dict(np.load(reference_path)) if reference_path and os.path.exists(reference_path) else None

    def configure(changes: dict) -> int:
        sub = int(changes.get("substeps", substeps0))
        kw = {k: getattr(base, k) for k in World.RECONFIGURABLE}
        kw.update({k: v for k, v in changes.items() if k != "substeps"})
        kw["dt"] = 1.0 / (fps * sub)
        w.reconfigure(**kw)
        w.rewind(x0, v0)
        return sub

    for label in chosen:               # warm-up: every solver mode / ccd mode compiles on first use
        configure(settings[label])
        for _ in range(2):
            w.step()
    seconds = SWEEP_SECONDS[case]
    runs = {label: [] for label in chosen}
    rows = {}
    for rep in range(repeats):          # round-robin: a change of the machine's load hits every setting alike
        for label in chosen:
            if rep and label == "reference":
                continue
            sub = configure(settings[label])
            steps = max(1, round(seconds * fps * sub))
            start = w.arrays()
            h0 = w.health()
            w.contact_report()
            rec = Recorder(w)
            wall = cpu = 0.0
            for _ in range(steps):
                c0, t0 = time.process_time(), time.perf_counter()
                w.step()
                wall += time.perf_counter() - t0
                cpu += time.process_time() - c0
                if rep == 0:
                    rec.after_step()
            runs[label].append((cpu, wall))
            if rep:
                continue
            end = w.arrays()
            if label == "reference" and write_reference:
                np.savez(write_reference, **end)
                reference = end
            errors = sweep_errors(case, rec, start, end, h0["total_energy"], h0["kinetic_energy"], w.time,
                                  w.gravity, None if label == "reference" else reference)
            rows[label] = {"case": case, "precision": precision, "setting": label, "substeps": sub, "steps": steps,
                           "simulated_s": w.time, "errors": errors,
                           "config": {k: getattr(w.cfg, k) for k in World.RECONFIGURABLE}}
    for label, row in rows.items():
        cpu = float(np.median([c for c, _ in runs[label]]))
        wall = float(np.median([t for _, t in runs[label]]))
        row.update({"repeats": len(runs[label]), "cpu_s": cpu, "wall_s": wall,
                    "cpu_s_per_simulated_s": cpu / row["simulated_s"], "wall_s_per_simulated_s": wall / row["simulated_s"],
                    "cpu_s_per_simulated_s_runs": [c / row["simulated_s"] for c, _ in runs[label]],
                    "ms_per_step": 1e3 * wall / row["steps"]})
    rows = list(rows.values())
    return {"case": case, "precision": precision, "particles": w.capacity, "rows": rows, "peak_rss": peak_rss()}


def stress_worker(case: str, full: bool) -> dict:
    from sim.world import NumericalError

    from .bench_cases import stress_scene
    from .scene import parse_scene
    from .session import Session
    text, seconds = stress_scene(case, full, ROOT)
    scene = parse_scene(text, ROOT / "scenes" / "bench" / f"stress_{case}.toml")
    t_start = time.perf_counter()
    s = Session(scene, arch="cpu", render=False)
    w = s.world
    steps = max(1, round(seconds / w.h))
    frames = -(-steps // s.substeps)
    sample_every = max(1, frames // 50)
    h0 = w.health()
    e0, ke0 = h0["total_energy"], h0["kinetic_energy"]
    nonfinite = outside = escaped = 0
    deepest = 0.0
    e_max, ke_peak = e0, ke0
    rss, failure = [], None
    emits = "emission" in w.enabled
    for f in range(frames):
        try:
            s.advance_frame()
        except NumericalError as e:
            failure = {"message": str(e), "step": e.step, "particle": e.particle, "stage": e.stage}
            break
        h = w.health()
        c = w.contact_report()
        nonfinite = max(nonfinite, h["nonfinite_count"])
        outside = max(outside, h["outside_domain"])
        deepest = max(deepest, c["penetration_frame_max"])
        e_max, ke_peak = max(e_max, h["total_energy"]), max(ke_peak, h["kinetic_energy"])
        if f % sample_every == 0 or f == frames - 1:
            rss.append((w.step_index, rss_now()))
            escaped = max(escaped, _centres_outside(w))
    last = w.contact_report()
    warm = rss[1][1] if len(rss) > 2 else (rss[0][1] if rss else 0)
    checks = {}
    if failure is None and case in ("fast", "mass_ratio"):
        x, r = w.arrays()["x"], float(w.arrays()["r"].min())
        if case == "fast":          # the bullet aimed at the wall of particles (at x = 0) must not pass it
            checks["bullet_x_over_r"] = float(x[-2, 0] / r)
        else:                       # the heavy ball must stay on the layer (it rests ~2.4 r up, centres at r)
            checks["heavy_y_over_r"] = float(x[-1, 1] / r)
    return {"case": case, "full": full, "particles": w.capacity, "live_particles": w.state.count(),
            "steps": w.step_index, "simulated_s": w.time, "wall_s": time.perf_counter() - t_start,
            "nonfinite": nonfinite, "outside_domain": outside, "escaped": escaped, "deepest_overlap_r": deepest,
            "final_deepest_overlap_r": last["penetration_max"],
            "energy_growth": None if emits else max(0.0, (e_max - e0) / max(ke_peak, 1e-300)),
            "restitution": scene.physics.restitution, "peak_rss": peak_rss(),
            "rss_samples": rss, "rss_growth": (rss[-1][1] - warm) / warm if warm else 0.0,
            "checks": checks, "failure": failure}


def _centres_outside(w) -> int:
    """Particles whose centre lies beyond a wall: through it, not resting on it.  (The health
    figure ``outside_domain`` counts surfaces more than the contact slop, 0.5 % r, into a wall,
    which a heap pressed onto the floor reaches without anything passing through.)"""
    if w.cfg.domain_min is None:
        return 0
    x = w.state.particle_x.to_numpy()[: w.state.count()]
    return int(((x < np.asarray(w.cfg.domain_min)) | (x > np.asarray(w.cfg.domain_max))).any(axis=1).sum())


WORKERS = {"scaling": scaling_worker, "sweep": sweep_worker, "stress": stress_worker}


def _worker_main(argv: list[str]) -> int:
    name, args = argv[0], json.loads(argv[1])
    out = WORKERS[name](**args)
    print(json.dumps(out))
    return 3 if isinstance(out, dict) and out.get("failure") else 0


# ------------------------------------------------------------------ the parent

def run_worker(name: str, timeout: float | None = None, **kwargs) -> dict:
    """Run one worker in a fresh process; its JSON line, or {"error": last stderr line}."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    cmd = [sys.executable, "-m", "app.bench_suite", name, json.dumps(kwargs)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s", **kwargs}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if lines:
        return json.loads(lines[-1])
    tail = (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]
    return {"error": tail, **kwargs}


def machine() -> dict:
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=ROOT).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                    text=True, cwd=ROOT).stdout.strip())
    except OSError:
        commit, dirty = "", False
    if not commit:     # a tree outside git (git archive): the caller says which commit it is
        commit = os.environ.get("SANDBOX_BENCH_COMMIT", "unknown")
    import taichi
    return {"cores": os.cpu_count(), "cpu_model": model, "machine": platform.machine(),
            "python": platform.python_version(), "taichi": ".".join(map(str, taichi.__version__)),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "commit": commit + ("+dirty" if dirty else ""), "load_average": list(os.getloadavg())}


def run_scaling(quick: bool, arches: list[str], jobs: int, log) -> list[dict]:
    """One process per scene and arch; side by side only with ``jobs`` > 1 (--quick: a shape check)."""
    scenes = QUICK_SCALING if quick else [f"{fam}_{s}" for s in SIZES for fam in ("fall", "dam")]

    def one(arch_name):
        arch, name = arch_name
        frames = SCALING_FRAMES[name.split("_")[1]]
        log(f"scaling {name} on {arch}, {frames} timed frame(s)")
        row = run_worker("scaling", scene_path=str(ROOT / "scenes" / "bench" / f"{name}.toml"), arch=arch,
                         frames=frames)
        row.setdefault("scene", name)
        row["load_average"] = os.getloadavg()[0]
        return row
    with ThreadPoolExecutor(max(1, jobs)) as pool:
        return list(pool.map(one, [(a, n) for a in arches for n in scenes]))


SWEEP_REPEATS = 3


def run_sweep(quick: bool, out: Path, jobs: int, log) -> list[dict]:
    from .bench_cases import QUICK_SETTINGS, SWEEP_CASES
    cases = ("two_body",) if quick else SWEEP_CASES
    labels = list(QUICK_SETTINGS) if quick else []
    needs_reference = {"dam"}
    results = []

    def one(case, precision, labels, ref_in, ref_out):
        log(f"sweep {case} {precision}")
        return run_worker("sweep", case=case, precision=precision, labels=labels, reference_path=ref_in,
                          write_reference=ref_out, repeats=1 if quick else SWEEP_REPEATS)

    refs = {c: str(out / f"reference_{c}.npz") for c in cases if c in needs_reference}
    first = [(c, "f64", ["default"], None, refs.get(c)) for c in cases] if not quick else []
    second = [(c, "f32", labels, refs.get(c), None) for c in cases]
    with ThreadPoolExecutor(max(1, jobs)) as pool:
        for batch in (first, second):     # the f64 runs write the references the f32 runs read
            results += list(pool.map(lambda a: one(*a), batch))
    return results


def run_stress(cases, full: bool, jobs: int, log) -> list[dict]:
    def one(case):
        log(f"stress {case}{' (full size)' if full else ''}")
        return run_worker("stress", case=case, full=full)
    with ThreadPoolExecutor(max(1, jobs)) as pool:
        return list(pool.map(one, cases))


PAPER_COMMANDS = (
    ("Fourier: the 1024-sample transform against the paper's sequential 6966.87 ms and its C·F product",
     ["bench/bench_fourier.py", "--precision", "f32", "--repeats", "3"]),
    ("Detection at 1,024 and 10,000 particles, with the paper's swap-NStack and its OpenMP / sequential figures",
     ["bench/bench_detection.py", "--sizes", "1024,10000", "--configs", "pile", "--repeats", "3"]),
    ("The paper's 600 particles x 200 frames per stage, sequential vs parallel (it reports 5.37x overall)",
     ["bench/bench_solver.py", "--quick"]),
)
"""The existing scripts that print the paper's tables beside ours (docs/benchmarks.md has the
longer runs); the suite keeps their output verbatim."""
PEER_COMMANDS = (
    ("Peers on fall_1k (1,000 particles, 0.4 s from rest): LAMMPS's granular DEM and Warp's DEM example on cpu, "
     "each calibrated to our deepest overlap; MuJoCo at its defaults", ["bench/bench_peers.py", "--scene",
                                                                         "scenes/bench/fall_1k.toml"]),
    ("LAMMPS on fall_10k (10,648 particles, 0.4 s from rest), calibrated to our deepest overlap, 1 and 2 OpenMP "
     "threads", ["bench/bench_peers.py", "--scene", "scenes/bench/fall_10k.toml", "--peers", "lammps"]),
    ("LAMMPS on fall_100k (97,336 particles, 0.4 s from rest), calibrated to our deepest overlap, 1 OpenMP thread "
     "(the 10k run above compares 1 and 2)",
     ["bench/bench_peers.py", "--scene", "scenes/bench/fall_100k.toml", "--peers", "lammps", "--lammps-threads", "1"]),
    ("LAMMPS on the pile (scenes/pile.toml, 23,840 particles, 0.5 s from rest: the landing and the first settling), "
     "calibrated to our deepest overlap, 2 OpenMP threads (issue 12 asks the pile as well as the block; ~15 min)",
     ["bench/bench_peers.py", "--scene", "scenes/pile.toml", "--seconds", "0.5", "--peers", "lammps",
      "--lammps-threads", "2"]),
)


def run_scripts(commands, log) -> list[dict]:
    """Each (title, script args) in a process of its own; its stdout kept verbatim."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    rows = []
    for title, args in commands:
        log(" ".join(args))
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, env=env)
        banner = ("[Taichi]", "Warp ", "   ", "Module ")       # runtime start-up lines, not results
        row = {"title": title, "command": "PYTHONPATH=. python " + " ".join(args), "seconds": time.perf_counter() - t0,
               "stdout": "\n".join(ln for ln in p.stdout.splitlines() if not ln.startswith(banner))}
        if p.returncode != 0:
            row["error"] = (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]
        rows.append(row)
    return rows


PARTS = ("scaling", "sweep", "stress", "paper", "peers")


def run_suite(out: Path, quick: bool = False, docs: Path | None = None, arches=("cpu",), jobs: int | None = None,
              parts=("scaling", "sweep", "stress")) -> int:
    """``parts`` other than every part: the others are kept from ``out/suite.json`` if it holds
    them (rerun one part of an earlier suite).  ``paper`` and ``peers`` run only when asked for."""
    from .bench_cases import QUICK_STRESS, STRESS_CASES
    from .bench_report import write_report
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)

    jobs = jobs or (2 if quick else 1)
    doc = {"quick": quick, "machine": machine(), **{part: [] for part in PARTS}}
    earlier = out / "suite.json"
    kept_seconds = 0.0
    if earlier.exists() and not set(PARTS) <= set(parts):
        old = json.loads(earlier.read_text())
        if old.get("quick") == quick:
            kept_seconds = old.get("seconds", 0.0)
            for part in PARTS:
                if part not in parts and old.get(part):
                    doc[part] = old[part]
                    om = old.get("machine", {})
                    doc.setdefault("kept_from", {})[part] = (old.get("kept_from", {}).get(part)
                                                             or f"{om.get('date')}, commit {om.get('commit')}")
    measured = {"scaling": lambda: run_scaling(quick, list(arches), jobs if quick else 1, log),
                "sweep": lambda: run_sweep(quick, out, jobs, log),
                "stress": lambda: run_stress(QUICK_STRESS if quick else STRESS_CASES, False, jobs, log)}
    chosen = [part for part in measured if part in parts]
    # --quick: the parts side by side (each is one or two processes that mostly compile kernels: one
    # after the other they leave a core idle); a measured suite runs them one after the other
    with ThreadPoolExecutor(len(chosen) if quick and chosen else 1) as pool:
        for part, rows in zip(chosen, list(pool.map(lambda part: measured[part](), chosen))):
            doc[part] = rows
    if "paper" in parts:
        doc["paper"] = run_scripts(PAPER_COMMANDS, log)
    if "peers" in parts:
        doc["peers"] = run_scripts(PEER_COMMANDS, log)
    doc["machine"]["load_average_end"] = list(os.getloadavg())
    doc["seconds"] = time.perf_counter() - t0 + kept_seconds     # the kept parts' time included
    (out / "suite.json").write_text(json.dumps(doc, indent=1) + "\n")
    write_report(doc, out, docs)
    errors = [r for part in PARTS for r in doc[part] if "error" in r]
    for r in errors:
        print(f"sandbox bench --suite: {r['error']}", file=sys.stderr)
    log(f"done: {out / 'suite.json'}" + (f", {docs / 'benchmarks_suite.md'}" if docs else ""))
    return 1 if errors else 0


def run_stress_command(cases, full: bool, json_path: Path | None, jobs: int = 1) -> int:
    """``sandbox stress``: the table on stdout; exit 3 naming step, particle and stage on a failure."""
    from .bench_report import stress_table
    rows = run_stress(cases, full, jobs, lambda m: print(m, file=sys.stderr, flush=True))
    print("\n".join(stress_table(rows)))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"machine": machine(), "stress": rows}, indent=1) + "\n")
    for r in rows:
        if r.get("failure"):
            print(f"sandbox stress: {r['case']}: {r['failure']['message']}", file=sys.stderr)
            return 3
        if "error" in r:
            print(f"sandbox stress: {r['case']}: {r['error']}", file=sys.stderr)
            return 1
    return 0


def fmt_bytes(n) -> str:
    return "—" if n is None or (isinstance(n, float) and math.isnan(n)) else f"{n / 2**20:,.0f} MiB"


if __name__ == "__main__":
    sys.exit(_worker_main(sys.argv[1:]))
