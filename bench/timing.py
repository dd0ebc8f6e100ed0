"""Timing helpers shared by the bench scripts (run as scripts: ``bench/`` is on sys.path)."""
from __future__ import annotations

import contextlib
import os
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


def scene_frames_args(threads: bool = False, passes: bool = False, threshold: bool = False):
    """The command line of the one-process A/B scripts (``bench/ab_*.py``): SCENE [--skip S] [--frames F]
    (and [--threads T] with ``threads``: the cpu threads, default all cores; [--passes P] with
    ``passes``: the collision passes a step, default the scene's; [--threshold T] with
    ``threshold``: the slab threshold in contacts, default 4096)."""
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--skip", type=int, default=5)
    ap.add_argument("--frames", type=int, default=12)
    if threads:
        ap.add_argument("--threads", type=int, default=None)
    if passes:
        ap.add_argument("--passes", type=int, default=0)
    if threshold:
        ap.add_argument("--threshold", type=int, default=4096)
    return ap.parse_args()


def alternate(worlds, substeps, skip: int, frames: int, before=None, each_frame=None):
    """The one-process A/B loop of ``bench/ab_*.py``: both Worlds advance ``skip + 1`` frames
    untimed (the first compiles), then ``frames`` frames alternately, which World goes first
    swapping every frame (``before(k)`` runs before World k's frame, ``each_frame()`` after both;
    ``skip = -1``: no untimed frame).  ``substeps``: steps a frame, one for both or a pair (two
    step lengths, ``bench/ab_small_steps.py``).
    Returns the two lists of ms/step and whether the two states agree bit for bit."""
    import numpy as np
    subs = tuple(substeps) if isinstance(substeps, (list, tuple)) else (substeps, substeps)
    for _ in range(skip + 1):
        for k, w in enumerate(worlds):
            if before is not None:
                before(k)
            w.advance(subs[k])
    times = ([], [])
    for f in range(frames):
        for k in ((0, 1) if f % 2 == 0 else (1, 0)):
            if before is not None:
                before(k)
            t = time.perf_counter()
            worlds[k].advance(subs[k])
            times[k].append((time.perf_counter() - t) / subs[k] * 1e3)
        if each_frame is not None:
            each_frame()
    same = all(np.array_equal(getattr(worlds[0].state, f).to_numpy(), getattr(worlds[1].state, f).to_numpy())
               for f in ("particle_x", "particle_v"))
    return times, same


def rotate(worlds, substeps: int, frames: int, before=None, after=None) -> list:
    """The many-World form of ``alternate``: the Worlds advance ``frames`` frames of
    ``substeps`` steps each, frame by frame, who goes first turning every frame, so the
    machine's load falls on all alike (``before(k)`` runs before World k's frame, ``after(k)``
    after it, untimed).  Returns per World the ms/step of every frame (the first compiles)."""
    ms = [[] for _ in worlds]
    order = list(range(len(worlds)))
    for f in range(frames):
        for k in order[f % len(order):] + order[:f % len(order)]:
            if before is not None:
                before(k)
            t = time.perf_counter()
            worlds[k].advance(substeps)
            ms[k].append((time.perf_counter() - t) / substeps * 1e3)
            if after is not None:
                after(k)
    return ms


def ab_line(a, names, times, same, extra: str = "") -> str:
    """The result line of a one-process A/B (``alternate``): median ms/step of each variant, their
    ratio (second over first), whether the states agree bit for bit, the load."""
    import numpy as np
    first, second = (float(np.median(t)) for t in times)
    return (f"{a.scene}: frames {a.skip + 2}-{a.skip + 1 + a.frames}{extra}: {names[0]} {first:.2f} ms/step, "
            f"{names[1]} {second:.2f} ms/step, ratio {second / first:.3f}; same bits: {same}; "
            f"load {os.getloadavg()[0]:.2f}")


@contextlib.contextmanager
def counted_launches():
    """Count every Taichi kernel launch inside the block: yields a one-element list, the count."""
    from taichi.lang import kernel_impl
    launches = [0]
    call = kernel_impl.Kernel.__call__

    def counted(self, *args, **kwargs):
        launches[0] += 1
        return call(self, *args, **kwargs)
    kernel_impl.Kernel.__call__ = counted
    try:
        yield launches
    finally:
        kernel_impl.Kernel.__call__ = call


def start_scene(path, threads=None):
    """Load the scene at ``path`` and start the cpu runtime at its precision (the A/B scripts)."""
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(path)
    runtime.init("cpu", scene.meta.precision, threads=threads)
    return scene

