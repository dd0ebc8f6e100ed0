"""Reduction of the Vulkan/lavapipe miscompile behind docs/detection.md ('Vulkan').

    PYTHONPATH=. python bench/repro_vulkan_atomic_loop.py [--arch vulkan]

Each case runs ``for i in range(n)`` over 256 threads and compares a counter (or the
written slots) with the exact value computed in numpy.  On Taichi 1.7.4 + Mesa lavapipe the
cases marked 'nested + atomic' fail deterministically; all pass on cpu.
"""
import argparse

import numpy as np
import taichi as ti


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="vulkan")
    arch = ap.parse_args().arch
    ti.init(arch=getattr(ti, arch), log_level=ti.ERROR)
    n = 256
    start, cnt, off = ti.field(ti.i32, n), ti.field(ti.i32, n), ti.field(ti.i32, n)
    c0, c1, spread = ti.field(ti.i32, ()), ti.field(ti.i32, 1), ti.field(ti.i32, 64)
    out = ti.field(ti.i32, 30000)
    cn = np.random.default_rng(0).integers(0, 8, n).astype(np.int32)
    cnt.from_numpy(cn)
    start.from_numpy(np.concatenate([[0], np.cumsum(cn)[:-1]]).astype(np.int32))
    per_i = np.array([sum(int(cn[(i + o) % n]) for o in range(27)) for i in range(n)])
    off.from_numpy(np.concatenate([[0], np.cumsum(per_i)[:-1]]).astype(np.int32))
    one_loop, nested = int(cn.sum()), int(per_i.sum())
    slots = np.concatenate([[(i + o) % n * 1000 + k for o in range(27) for k in range(cn[(i + o) % n])]
                            for i in range(n)])

    @ti.kernel
    def single_loop_atomic():
        for i in range(n):
            for k in range(start[i], start[i] + cnt[i]):
                ti.atomic_add(c0[None], 1)

    @ti.kernel
    def nested_atomic_0d():
        for i in range(n):
            for o in range(27):
                j = (i + o) % n
                for k in range(start[j], start[j] + cnt[j]):
                    ti.atomic_add(c0[None], 1)

    @ti.kernel
    def nested_atomic_1d():
        for i in range(n):
            for o in range(27):
                j = (i + o) % n
                for k in range(start[j], start[j] + cnt[j]):
                    ti.atomic_add(c1[0], 1)

    @ti.kernel
    def nested_atomic_spread():
        for i in range(n):
            for o in range(27):
                j = (i + o) % n
                for k in range(start[j], start[j] + cnt[j]):
                    ti.atomic_add(spread[i % 64], 1)

    @ti.kernel
    def nested_local_then_atomic():
        for i in range(n):
            s = 0
            for o in range(27):
                j = (i + o) % n
                for k in range(start[j], start[j] + cnt[j]):
                    s += 1
            ti.atomic_add(c0[None], s)

    @ti.kernel
    def nested_stores():
        for i in range(n):
            m = 0
            for o in range(27):
                j = (i + o) % n
                for k in range(cnt[j]):
                    out[off[i] + m] = j * 1000 + k
                    m += 1

    @ti.kernel
    def nested_stores_plus_atomic():
        for i in range(n):
            m = 0
            for o in range(27):
                j = (i + o) % n
                for k in range(cnt[j]):
                    out[off[i] + m] = j * 1000 + k
                    m += 1
                    ti.atomic_add(c0[None], 1)

    def counter(kernel, read, want):
        c0.fill(0); c1.fill(0); spread.fill(0)
        kernel(); ti.sync()
        return read(), want

    def stores(kernel):
        out.fill(-1)
        kernel(); ti.sync()
        got = out.to_numpy()[: len(slots)]
        return int((got == slots).sum()), len(slots)

    cases = [
        ("single loop + atomic (0-d)", lambda: counter(single_loop_atomic, lambda: int(c0[None]), one_loop)),
        ("nested + atomic (0-d)", lambda: counter(nested_atomic_0d, lambda: int(c0[None]), nested)),
        ("nested + atomic (1-element 1-D)", lambda: counter(nested_atomic_1d, lambda: int(c1[0]), nested)),
        ("nested + atomic (64 counters)", lambda: counter(nested_atomic_spread,
                                                           lambda: int(spread.to_numpy().sum()), nested)),
        ("nested, local count, atomic after", lambda: counter(nested_local_then_atomic,
                                                               lambda: int(c0[None]), nested)),
        ("nested, plain stores (slots right)", lambda: stores(nested_stores)),
        ("nested, plain stores + atomic (slots right)", lambda: stores(nested_stores_plus_atomic)),
    ]
    bad = 0
    for name, run in cases:
        got, want = run()
        bad += got != want
        print(f"{name:45s} {got:6d} / {want:6d}  {'ok' if got == want else 'WRONG'}")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
