"""Benchmark of the cluster and impulse-solver stages (issue 4).

    PYTHONPATH=. python bench/bench_solver.py [--quick] [--json FILE]

Three tables, each from child processes (``sim.runtime.init(threads=...)`` needs a fresh
process per thread count); setup (positions, contacts from numpy) is not timed:

1. *Pile*: a packed pile whose largest cluster holds > 90% of the particles; median time of
   ``Clusters.build``, ``solve_collisions`` and ``solve_contacts`` (8 iterations each) per
   mode ("parallel" = coloured Gauss-Seidel, "cluster" = the paper's clusters-in-parallel,
   "sequential" = the paper's sequential algorithm) at 1 and 2 threads.
2. *Linearity*: solver time per contact over piles of growing size (parallel mode).
3. *Paper*: the paper's 600 particles, 200 frames (one substep a frame here), summed
   collision and contact solve times, sequential vs parallel.

Ratios measured in one run on one machine mean something; absolute times on a shared CPU
do not.  Vulkan on lavapipe is never timed here.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def packed_pile(n, r, seed=0):
    """A jittered cubic packing at 1.98 r spacing in a box just big enough: one big cluster."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    x = r + g * 1.98 * r + rng.uniform(-0.01, 0.01, g.shape) * r
    box_max = x.max(axis=0) + r
    h = 1 / 600
    v = np.zeros_like(x)
    v[:, 1] = -9.81 * h * (1 + 0.2 * rng.random(n))       # after gravity: every contact active
    return x, v, box_max, h


def child(args):  # noqa: C901 - three benchmark tables, each timed inline
    # ruff: B023 is a false positive here: every lambda is called at once, in its iteration.
    from sim import runtime
    runtime.init("cpu", args.precision, threads=args.threads)
    import taichi as ti

    from tests.contact_harness import ContactHarness
    out = {"threads": args.threads}
    r = 0.01
    reps = args.repeats

    def timed(fn):
        ti.sync()
        t = time.perf_counter()
        fn()
        ti.sync()
        return time.perf_counter() - t

    def pile_case(n, modes):
        x, v, box_max, h = packed_pile(n, r)
        res = {}
        for mode in modes:
            hn = ContactHarness(x, v, r, 1.0, h=h, box_min=(0, 0, 0), box_max=box_max, gravity=(0, 0, 0),
                                restitution=0.5, threshold=0.1, margin=0.05 * r, mode=mode,
                                contact_capacity=14 * n, warm_start=0.0)
            m = hn.generate_contacts()
            v0 = hn.state.particle_v.to_numpy()
            x0 = hn.state.particle_x.to_numpy()
            tb, tc, tk = [], [], []
            for rep in range(reps + 1):           # the first repeat compiles: dropped
                hn.state.particle_v.from_numpy(v0)
                hn.state.particle_x.from_numpy(x0)
                b = timed(lambda: hn.clusters.build(hn.contacts, hn.n))
                if mode == "parallel":
                    b += timed(lambda: hn.solver.colour(hn.contacts, hn.clusters))
                c = timed(lambda: hn.solver.solve_collisions(
                    hn.state, hn.model, hn.contacts, hn.clusters, hn.collider_restitution, h=h,
                    iterations=8, restitution=0.5, threshold=0.0, mode=mode))
                k = timed(lambda: hn.solver.solve_contacts(
                    hn.state, hn.model, hn.contacts, hn.clusters, h=h, iterations=8,
                    max_push_speed=0.02, warm_start=0.0, mode=mode))
                if rep:
                    tb.append(b)
                    tc.append(c)
                    tk.append(k)
            res[mode] = {"particles": n, "contacts": m, "largest": int(hn.clusters.cluster_largest[None]),
                         "colours": hn.solver.colours, "colour_rounds": hn.solver.colour_rounds,
                         "hook_rounds": hn.clusters.hook_rounds, "build_s": float(np.median(tb)),
                         "collision_s": float(np.median(tc)), "contact_s": float(np.median(tk))}
        return res

    out["pile"] = pile_case(args.pile, ("parallel", "cluster", "sequential"))
    out["linearity"] = [pile_case(n, tuple(args.linearity_modes)) for n in args.sizes]

    # The paper's scene: 600 particles, 200 frames.
    rng = np.random.default_rng(1)
    n = 600
    g = np.stack(np.meshgrid(np.arange(10), np.arange(6), np.arange(10), indexing="ij"), -1).reshape(-1, 3)
    x = 0.05 + g * 0.055 + rng.uniform(-0.002, 0.002, g.shape)
    v = rng.normal(size=(n, 3)) * 0.5
    paper = {}
    for mode, timed_pass in (("sequential", 0), ("sequential", 1), ("parallel", 0), ("parallel", 1)):
        # Pass 0 compiles (the sweep kernels are built per colour count): not kept.
        hn = ContactHarness(x, v, 0.025, 1.0, h=1 / 60, box_min=(0, 0, 0), box_max=(0.6, 1.0, 0.6),
                            restitution=0.5, wall_restitution=0.5, threshold=0.1, mode=mode,
                            shuffle_seed=0)
        totals = {"collision_s": 0.0, "contact_s": 0.0, "build_s": 0.0}
        hn.step()                                          # compile
        for _ in range(200):
            st = hn.state
            vv = st.particle_v.to_numpy()
            vv[: hn.n] += (hn.h * hn.gravity).astype(hn.np_real)
            st.particle_v.from_numpy(vv)
            st.particle_v_impact.from_numpy(vv)
            hn.generate_contacts()
            totals["build_s"] += timed(lambda: hn.clusters.build(hn.contacts, hn.n))
            totals["collision_s"] += timed(lambda: hn.solver.solve_collisions(
                st, hn.model, hn.contacts, hn.clusters, hn.collider_restitution, h=hn.h, iterations=8,
                restitution=0.5, threshold=0.1, mode=mode))
            totals["contact_s"] += timed(lambda: hn.solver.solve_contacts(
                st, hn.model, hn.contacts, hn.clusters, h=hn.h, iterations=8, max_push_speed=0.02,
                slop=hn.slop, mode=mode))
            xx = st.particle_x.to_numpy()
            s = st.particle_impact_toi.to_numpy()[:, None]
            xx = xx + hn.np_real(hn.h) * (s * st.particle_v_impact.to_numpy() + (1 - s) * st.particle_v.to_numpy())
            st.particle_x.from_numpy(xx.astype(hn.np_real))
        if timed_pass:
            paper[mode] = totals
    out["paper"] = paper
    print(json.dumps(out))


def convergence(n=3000, iterations=(1, 2, 4, 8, 16, 32, 64), reference_iterations=3000):
    """Contact-solve error per sweep count, coloured vs sequential order, on one pile.

    Error: max_i |v_i - v*_i| / (g h), v* = the sequential solve after many sweeps (the
    unique projection both orders converge to); cold start, no push-out.
    """
    from sim import runtime
    runtime.init("cpu", "f64", threads=2)
    from tests.contact_harness import ContactHarness
    r = 0.01
    x, v, box_max, h = packed_pile(n, r)

    def solve(mode, k):
        hn = ContactHarness(x, v, r, 1.0, h=h, box_min=(0, 0, 0), box_max=box_max, gravity=(0, 0, 0),
                            margin=0.05 * r, mode=mode, contact_capacity=14 * n, warm_start=0.0)
        hn.generate_contacts()
        hn.clusters.build(hn.contacts, hn.n)
        hn.solver.solve_contacts(hn.state, hn.model, hn.contacts, hn.clusters, h=h, iterations=k,
                                 max_push_speed=0.0, warm_start=0.0, mode=mode)
        return hn.v(), hn.clusters.contact_stored
    ref, m = solve("sequential", reference_iterations)
    print(f"## contact-solve convergence: {n} particles, {m} contacts, error = max |v - v*| / (g h)\n")
    print("| sweeps | sequential (paper order) | parallel (coloured) |")
    print("|---|---|---|")
    for k in iterations:
        e = [np.abs(solve(mode, k)[0] - ref).max() / (9.81 * h) for mode in ("sequential", "parallel")]
        print(f"| {k} | {e[0]:.3e} | {e[1]:.3e} |")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--child", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--precision", default="f32")
    p.add_argument("--pile", type=int, default=16000)
    p.add_argument("--sizes", type=int, nargs="*", default=[2000, 4000, 8000, 16000])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--linearity-modes", nargs="*", default=["parallel", "cluster"],
                   help="solver modes of the linearity table")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    p.add_argument("--json", type=Path)
    p.add_argument("--convergence", action="store_true", help="only the convergence table")
    args = p.parse_args()
    if args.convergence:
        return convergence()
    if args.quick:
        args.pile, args.sizes, args.repeats = 3000, [1000, 2000, 3000], 3
    if args.child:
        return child(args)
    results = {}
    for threads in (1, 2):
        cmd = [sys.executable, __file__, "--child", "--threads", str(threads), "--precision", args.precision,
               "--pile", str(args.pile), "--repeats", str(args.repeats), "--sizes", *map(str, args.sizes),
               "--linearity-modes", *args.linearity_modes]
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if r.returncode:
            sys.exit(r.stderr[-3000:])
        results[threads] = json.loads(r.stdout.strip().splitlines()[-1])
    report(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


def report(results):
    one, two = results[1], results[2]
    p1 = one["pile"]
    any_ = p1["parallel"]
    print(f"## pile: {any_['particles']} particles, {any_['contacts']} contacts, largest cluster "
          f"{any_['largest']} ({100 * any_['largest'] / any_['particles']:.1f}%), {any_['colours']} colours "
          f"({any_['colour_rounds']} Jones-Plassmann rounds, "
          f"{str(any_['hook_rounds']) + ' hook rounds' if any_['hook_rounds'] else 'components by a serial union-find'})\n")
    print("| mode | threads | clusters (+colouring) ms | collisions ms | contacts ms | solver total ms |")
    print("|---|---|---|---|---|---|")
    for mode in ("sequential", "cluster", "parallel"):
        for t, res in ((1, one), (2, two)):
            c = res["pile"][mode]
            tot = c["build_s"] + c["collision_s"] + c["contact_s"]
            print(f"| {mode} | {t} | {1e3 * c['build_s']:.2f} | {1e3 * c['collision_s']:.2f} | "
                  f"{1e3 * c['contact_s']:.2f} | {1e3 * tot:.2f} |")

    def total(res, mode):
        c = res["pile"][mode]
        return c["build_s"] + c["collision_s"] + c["contact_s"]
    print(f"\nparallel, 2 threads vs 1: {total(one, 'parallel') / total(two, 'parallel'):.2f}x; "
          f"parallel 2 threads vs sequential: {total(one, 'sequential') / total(two, 'parallel'):.2f}x; "
          f"cluster mode 2 threads vs 1: {total(one, 'cluster') / total(two, 'cluster'):.2f}x\n")
    for mode in two["linearity"][0]:
        print(f"## linearity ({mode}, 1 and 2 threads)\n")
        print("| particles | contacts | solver ms, 1 thread | 2 threads | us per contact (2 threads) |")
        print("|---|---|---|---|---|")
        for c1, c2 in zip(one["linearity"], two["linearity"]):
            t1 = c1[mode]["collision_s"] + c1[mode]["contact_s"]
            t2 = c2[mode]["collision_s"] + c2[mode]["contact_s"]
            print(f"| {c2[mode]['particles']} | {c2[mode]['contacts']} | {1e3 * t1:.2f} | {1e3 * t2:.2f} | "
                  f"{1e6 * t2 / c2[mode]['contacts']:.3f} |")
        print()
    print("\n## paper's scene: 600 particles, 200 frames (s, summed; 2 threads)\n")
    print("| stage | sequential | parallel | paper sequential | paper parallel |")
    print("|---|---|---|---|---|")
    pp = two["paper"]
    print(f"| collision | {pp['sequential']['collision_s']:.4f} | {pp['parallel']['collision_s']:.4f} | 8.6204 | 0.0116 |")
    print(f"| contact | {pp['sequential']['contact_s']:.4f} | {pp['parallel']['contact_s']:.4f} | 0.2363 | 0.0141 |")
    print(f"| clusters | {pp['sequential']['build_s']:.4f} | {pp['parallel']['build_s']:.4f} | - | - |")


if __name__ == "__main__":
    main()
