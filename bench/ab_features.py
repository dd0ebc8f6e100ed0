"""Features "kernels only" of another tree's sim/features.py against this tree's, in one process.

    PYTHONPATH=. python bench/ab_features.py BEFORE_TREE [--threads T] [--repeats 31]

Cross-process runs of bench/bench_features.py on this host move by up to 2× with the same code
(the STFT's speed relative to numpy's rfft changes from one process to the next), so a change to
the STFT or the feature kernels is measured here: BEFORE_TREE's ``sim/fourier.py`` and
``sim/features.py`` are loaded as second modules beside this tree's (the old features module bound
to the old fourier; both use this tree's ``sim.runtime``).  Each tree runs its own STFT and
kernels on the same clip, samples in and rows out, round-robin with numpy's rfft of the prepared
frames (10 s of 44.1 kHz, frames 1024, hop 512: 861 frames); medians of wall and CPU time.  Prints
a markdown table and checks that both give the same onset frames.
"""
# ruff: noqa: B023 -- each timing lambda is called inside its own loop iteration
from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import taichi as ti

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_features as bf  # noqa: E402
from timing import timed_together  # noqa: E402

from sim import features, fourier, runtime  # noqa: E402


def load_module(tree: str, name: str):
    spec = importlib.util.spec_from_file_location(f"sim.{name}_before", Path(tree) / "sim" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_before(tree: str):
    """The tree's features module, its ``from sim import fourier`` bound to the tree's fourier."""
    import sim
    old_fourier = load_module(tree, "fourier")
    saved = sys.modules["sim.fourier"]
    sys.modules["sim.fourier"], sim.fourier = old_fourier, old_fourier
    try:
        return load_module(tree, "features")
    finally:
        sys.modules["sim.fourier"], sim.fourier = saved, saved


def start(doc: str, what: str):
    """The A/B scripts' command line (BEFORE_TREE [--threads T] [--pin CORE] [--repeats R]), the
    process pinned where asked, Taichi started on cpu in f32: (args, runtime)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("before", help=f"a checkout whose {what} is the 'before'")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--pin", type=int, default=None, metavar="CORE",
                    help="run the process (and Taichi's threads) on this core only: steadier figures on "
                         "this shared VM (use with --threads 1)")
    ap.add_argument("--repeats", type=int, default=31)
    a = ap.parse_args()
    if a.pin is not None:
        os.sched_setaffinity(0, {a.pin})      # before ti.init: its threads inherit the mask
    return a, runtime.init("cpu", "f32", threads=a.threads)


def main() -> None:
    a, rt = start(__doc__, "sim/features.py (and sim/fourier.py)")
    old = load_before(a.before)
    x = bf.music_like(int(bf.SAMPLE_RATE * bf.SECONDS))
    cfg = features.FeatureConfig()
    plan = features.FeaturePlan.build(cfg, bf.SAMPLE_RATE)
    frames = fourier.frames_reference(x, cfg.frame_size, cfg.hop, cfg.window)
    layout = features.stft_layout()
    transform = fourier.FourierTransform(x.size, cfg.frame_size, cfg.hop, cfg.window)
    before_transform = old.fourier.FourierTransform(x.size, cfg.frame_size, cfg.hop, cfg.window)
    after_kernels = features.FeatureKernels(transform.frames, plan)
    before_kernels = old.FeatureKernels(transform.frames, old.FeaturePlan.build(old.FeatureConfig(), bf.SAMPLE_RATE))

    def kernels_only(kernels, transform):
        transform.run(x, "auto", layout)
        bf.run_fresh(kernels, transform, x.size)
        return bf.fetch(kernels, transform.frames)

    cases = {
        "numpy rfft of prepared frames": lambda: np.fft.rfft(frames, axis=1),
        f"STFT alone, before ({a.before})": lambda: (before_transform.run(x, "auto", layout), ti.sync()),
        "STFT alone, after (this tree)": lambda: (transform.run(x, "auto", layout), ti.sync()),
        f"kernels only, before ({a.before})": lambda: kernels_only(before_kernels, before_transform),
        "kernels only, after (this tree)": lambda: kernels_only(after_kernels, transform),
    }
    result = timed_together(cases, a.repeats)
    base, base_cpu = result["numpy rfft of prepared frames"][1:]
    print(f"machine: {rt.arch}, {rt.precision}, {rt.threads} threads; {a.repeats} rounds")
    print()
    print("| case | median ms | × numpy rfft | CPU ms | × numpy rfft (CPU) |")
    print("|---|---:|---:|---:|---:|")
    for name, (_, med, cpu) in result.items():
        print(f"| {name} | {med:.2f} | {med / base:.2f} | {cpu:.2f} | {cpu / base_cpu:.2f} |")
    (rows_b, dec_b), (rows_a, dec_a) = kernels_only(before_kernels, before_transform), kernels_only(after_kernels, transform)
    same = all(np.array_equal(p[0], q[0]) for p, q in zip(dec_b, dec_a))
    print(f"\nflux max |after − before| {np.abs(rows_a['flux'] - rows_b['flux']).max():.3g} "
          f"(max flux {rows_b['flux'].max():.4g}); onset frames the same: {same}")


if __name__ == "__main__":
    main()
