"""Timing helpers shared by the bench scripts (run as scripts: ``bench/`` is on sys.path)."""
from __future__ import annotations

import statistics
import time


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first-call ms, median ms of the following ``repeats`` calls)."""
    t0 = time.perf_counter()
    fn()
    first = (time.perf_counter() - t0) * 1e3
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) * 1e3)
    return first, statistics.median(runs)


def timed_together(cases: dict, repeats: int) -> dict:
    """Time several cases round-robin, so a change of the machine's load hits all alike.

    ``cases``: name -> callable (which must finish its work before returning, e.g. end with
    ``ti.sync()``).  One warm-up call each, then ``repeats`` rounds calling every case once.
    Returns name -> (first-call wall ms, median wall ms, median CPU ms of this process: all its
    threads, so it excludes the time the OS gave to other processes but counts a Taichi
    kernel's threads together)."""
    first, wall, cpu = {}, {name: [] for name in cases}, {name: [] for name in cases}
    for name, fn in cases.items():
        t0 = time.perf_counter()
        fn()
        first[name] = (time.perf_counter() - t0) * 1e3
    for _ in range(repeats):
        for name, fn in cases.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            fn()
            wall[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.process_time() - c0) * 1e3)
    return {name: (first[name], statistics.median(wall[name]), statistics.median(cpu[name])) for name in cases}


def scene_frames_args(threads: bool = False):
    """The command line of the one-process A/B scripts (``bench/ab_*.py``): SCENE [--skip S] [--frames F]
    (and [--threads T] with ``threads``: the cpu threads, default all cores)."""
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--skip", type=int, default=5)
    ap.add_argument("--frames", type=int, default=12)
    if threads:
        ap.add_argument("--threads", type=int, default=None)
    return ap.parse_args()
