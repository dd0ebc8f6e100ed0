"""Benchmark: broad + narrow phase ms per step (grid build + detect, domain walls included).

    PYTHONPATH=. python bench/bench_detection.py                 # 1 thread and all threads
    PYTHONPATH=. python bench/bench_detection.py --threads 2 --sizes 10000 --json out.json

Each thread count runs in its own process (``sim.runtime.init(threads=...)`` is per
process).  Configurations: ``pile`` = a dense jittered lattice at contact (spacing 1.98 r,
slow random velocities: ~6 contacts per particle), ``gas`` = uniform at 5 % volume fraction
with speeds ~ 1 m/s.  At 10k the same process times the references: the parallel Taichi
O(n^2) pair loop, the paper's swap-NStack 2000 forward links (parallel), and the numpy
brute force (sequential).  ``--reorder`` also times ``CellOrder.apply`` and the step
after it (particles sorted by cell instead of random order).  Medians over ``--repeats`` after one warm-up (compile) call.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RADIUS = 0.01
H = 1.0 / 600.0
MARGIN = 0.01 * RADIUS


def make_config(name: str, n: int, rng):
    if name == "pile":
        side = int(round(n ** (1 / 3)))
        while side ** 3 < n:
            side += 1
        g = np.arange(side) * 1.98 * RADIUS
        x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)[:n]
        x = x + rng.normal(0, 0.002 * RADIUS, x.shape)
        v = rng.normal(0, 0.05, (n, 3))
    else:
        volume = n * (4 / 3) * np.pi * RADIUS ** 3 / 0.05
        side = volume ** (1 / 3)
        x = rng.uniform(0, side, (n, 3))
        v = rng.normal(0, 1.0, (n, 3))
    rng.shuffle(x)                                  # emission order is not spatial order
    return x, v


def _timed(fn, repeats: int, sync) -> float:
    fn(); sync()                                    # warm-up: compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(); sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def run_one(threads: int, sizes, configs, repeats: int, reorder: bool, refs: bool) -> dict:
    from sim import runtime
    rt = runtime.init("cpu", "f32", threads=threads)
    import taichi as ti

    from sim.broad_phase import CellOrder, Grid
    from sim.colliders import Colliders
    from sim.contacts import Contacts
    from sim.model import Model, State
    from sim.narrow_phase import NarrowPhase
    from sim.reference_pairs import BruteForcePairs, brute_force_contact_pairs
    rng = np.random.default_rng(0)
    out = {"threads": threads, "rows": []}
    for n in sizes:
        for name in configs:
            x, v = make_config(name, n, rng)
            lo, hi = x.min(0) - 2 * RADIUS, x.max(0) + 2 * RADIUS
            model, state = Model(n, rt.real), State(n, rt.real)
            model.load(np.full(n, RADIUS), np.ones(n))
            state.load(x, v, n)
            grid = Grid(n, rt.real, lo, hi, cell_size_hint=2 * RADIUS)
            walls = Colliders([dict(shape="domain", min=lo, max=hi)], rt.real)
            contacts = Contacts(10 * n, rt.real)
            narrow = NarrowPhase(rt.real)

            def step():
                grid.build(state, model, H, MARGIN)
                narrow.detect(state, model, grid, walls, contacts, H, "auto", MARGIN)

            ms = _timed(step, repeats, ti.sync)
            assert not contacts.overflowed()
            row = dict(n=n, config=name, ms=ms, contacts=contacts.pushed(),
                       msteps_per_s=n / ms / 1e3, ns_per_particle=ms * 1e6 / n,
                       grid=("hashed" if grid.hashed else "dense"), levels=grid.stats()["level_count"])
            if reorder:
                order = CellOrder(n, rt.real)
                fields = [model.particle_radius, model.particle_mass, model.particle_inv_mass,
                          model.particle_emit_time, model.particle_tag, state.particle_x, state.particle_v]
                step(); ti.sync()
                t0 = time.perf_counter()
                order.apply(grid, fields); ti.sync()         # once: a second apply would re-scramble
                row["ms_reorder_once"] = (time.perf_counter() - t0) * 1e3
                row["ms_sorted_by_cell"] = _timed(step, repeats, ti.sync)
                state.load(x, v, n)
            if refs and n <= 10_000:
                bf = BruteForcePairs(n, 10 * n, rt.real)
                row["ms_bruteforce_taichi"] = _timed(lambda: bf.contact_pairs(state, model, H, MARGIN),
                                                     max(1, repeats // 2), ti.sync)
                row["ms_swap_nstack_taichi"] = _timed(lambda: bf.forward_links(state, model, MARGIN),
                                                      max(1, repeats // 2), ti.sync)
                if threads == 1:
                    t0 = time.perf_counter()
                    brute_force_contact_pairs(x, np.full(n, RADIUS), v, H, MARGIN)
                    row["ms_bruteforce_numpy"] = (time.perf_counter() - t0) * 1e3
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=None, help="one thread count (else 1 and all)")
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--configs", default="pile,gas")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--reorder", action="store_true", help="also time the pile sorted by cell")
    ap.add_argument("--no-refs", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    sizes = [int(s) for s in a.sizes.split(",")]
    configs = a.configs.split(",")
    if a.threads is not None:
        res = run_one(a.threads, sizes, configs, a.repeats, a.reorder, not a.no_refs)
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1))
        return 0
    results = []
    for threads in sorted({1, os.cpu_count() or 1}):
        tmp = ROOT / f".bench_detection_{threads}.json"
        cmd = [sys.executable, __file__, "--threads", str(threads), "--sizes", a.sizes, "--configs",
               a.configs, "--repeats", str(a.repeats), "--json", str(tmp)]
        cmd += ["--reorder"] if a.reorder else []
        cmd += ["--no-refs"] if a.no_refs else []
        subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        results.append(json.loads(tmp.read_text()))
        tmp.unlink()
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
