"""What one kernel launch costs from Python on the cpu arch, parallel against serial loops.

    PYTHONPATH=. python bench/launch_cost.py [--threads T] [--launches N]

Times N launches of small kernels (best of 3): a parallel top-level loop of 1 iteration, the
same loop with ``ti.loop_config(serialize=True)``, a kernel without a loop, parallel and serial
loops of 1,000 / 20,000 / 100,000 light iterations, two parallel loops in one kernel, and a
serial one-iteration kernel given three data-oriented objects, two scalars and a flag (the shape
of most of the World's kernels) through Taichi's own launch path and through ``sim.runtime``'s
(``set_fast_launch``).  The difference between the parallel and the serial one-iteration loop is
the dispatch to Taichi's thread pool that ``sim.runtime.serial_loops`` saves in small Worlds
(docs/benchmarks.md, "Serial light loops"); the last two rows are the launch path
(docs/benchmarks.md, "Kernel launches").
"""
import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--launches", type=int, default=1000)
    a = ap.parse_args()
    import taichi as ti

    from sim import runtime
    runtime.init("cpu", "f32", threads=a.threads or None)
    f = ti.field(ti.f32, 100_000)

    @runtime.data_oriented
    class Holder:
        def __init__(self):
            self.values = ti.field(ti.f32, 4)
            self.count = ti.field(ti.i32, ())

    @ti.kernel
    def parallel_1():
        for i in range(1):
            f[i] += 1.0

    @ti.kernel
    def serial_1():
        ti.loop_config(serialize=True)
        for i in range(1):
            f[i] += 1.0

    @ti.kernel
    def no_loop():
        f[0] += 1.0

    @ti.kernel
    def two_parallel_loops():
        for i in range(1):
            f[i] += 1.0
        for i in range(1):
            f[i + 1] += 1.0

    @ti.kernel
    def parallel_n(n: ti.i32):
        for i in range(n):
            f[i] = ti.sqrt(f[i] + 1.0)

    @ti.kernel
    def serial_n(n: ti.i32):
        ti.loop_config(serialize=True)
        for i in range(n):
            f[i] = ti.sqrt(f[i] + 1.0)

    @ti.kernel
    def objects(a: ti.template(), b: ti.template(), c: ti.template(), h: ti.f64, n: ti.i32, flag: ti.template()):
        ti.loop_config(serialize=True)
        for i in range(1):
            a.values[i] += b.values[i] + c.values[i] + ti.cast(h, ti.f32) + n + a.count[None]

    holders = [Holder() for _ in range(3)]

    def launch(fast):
        def run(*args):
            objects(*args)
        run.fast = fast
        return run

    cases = [("parallel loop, 1 iteration", parallel_1, ()), ("serial loop, 1 iteration", serial_1, ()),
             ("no loop", no_loop, ()), ("two parallel loops, 1 iteration each", two_parallel_loops, ())]
    for n in (1_000, 20_000, 100_000):
        cases += [(f"parallel loop, {n:,} iterations", parallel_n, (n,)), (f"serial loop, {n:,} iterations", serial_n, (n,))]
    cases += [("3 objects + 2 scalars + flag, Taichi's launch path", launch(False), (*holders, 0.5, 3, True)),
              ("3 objects + 2 scalars + flag, sim.runtime's", launch(True), (*holders, 0.5, 3, True))]
    for name, fn, args in cases:
        runtime.set_fast_launch(getattr(fn, "fast", True))
        fn(*args)
        ti.sync()
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(a.launches):
                fn(*args)
            ti.sync()
            best = min(best, (time.perf_counter() - t) / a.launches * 1e6)
        print(f"{name:52s} {best:7.1f} us/launch")


if __name__ == "__main__":
    main()
