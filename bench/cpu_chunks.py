"""How Taichi's cpu backend splits a short top-level loop over its threads.

    python bench/cpu_chunks.py [--threads 2] [--rounds 40] [--no-pass]

A loop of n iterations, each 513 logs (about the work of one audio frame), timed for n = 100 …
1500, against the same loop serialised (``ti.loop_config(serialize=True)``), round-robin.  Prints
the median wall and CPU time and the share of runs in which the wall time was under 0.75 of the
CPU time (both threads worked).  Taichi 1.7 rewrites each top-level range-for into
``cpu_max_num_threads`` chunks of at least 512 iterations (``make_cpu_multithreaded_range_for``);
``--no-pass`` starts Taichi with ``make_cpu_multithreading_loop=False`` (the legacy scheduler's ~32
blocks per thread) to compare.  docs/benchmarks.md, "Why two threads rarely halve the FFT".
"""
import argparse
import statistics
import time

import taichi as ti


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--no-pass", action="store_true")
    a = ap.parse_args()
    ti.init(arch=ti.cpu, cpu_max_num_threads=a.threads, offline_cache=False, log_level=ti.WARN,
            make_cpu_multithreading_loop=not a.no_pass)
    size = 1500
    value = ti.field(ti.f32, (size, 513))
    out = ti.field(ti.f32, size)

    @ti.func
    def body(g):
        s = 0.0
        for k in range(513):
            s += ti.log(1.0 + value[g, k] + k)
        out[g] = s

    @ti.kernel
    def parallel(n: ti.i32):
        for g in range(n):
            body(g)

    @ti.kernel
    def serial(n: ti.i32):
        ti.loop_config(serialize=True)
        for g in range(n):
            body(g)

    kernels = (parallel, serial)
    for k in kernels:
        k(10)
        ti.sync()
    print(f"threads {a.threads}, make_cpu_multithreading_loop={not a.no_pass}, {a.rounds} rounds")
    print("| n | parallel wall ms | CPU ms | runs on 2 threads | serial wall ms |")
    print("|---:|---:|---:|---:|---:|")
    for n in (100, 300, 600, 861, 1000, 1500):
        times = {k.__name__: [] for k in kernels}
        for _ in range(a.rounds):
            for k in kernels:
                c0, t0 = time.process_time(), time.perf_counter()
                k(n)
                ti.sync()
                times[k.__name__].append(((time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
        par = times["parallel"]
        share = sum(w < 0.75 * c for w, c in par) / len(par)
        print(f"| {n} | {statistics.median(w for w, _ in par):.2f} | {statistics.median(c for _, c in par):.2f} | "
              f"{share:.0%} | {statistics.median(w for w, _ in times['serial']):.2f} |")


if __name__ == "__main__":
    main()
