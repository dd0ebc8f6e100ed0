"""The STFT kernel of another tree's sim/fourier.py against this tree's, in one process.

    PYTHONPATH=. python bench/ab_fourier.py BEFORE_TREE [--pin CORE] [--threads T] [--repeats 31]

Cross-process runs on this host move by up to 2× with the same code, so a change to the FFT is
measured here: BEFORE_TREE's ``sim/fourier.py`` is loaded as a second module beside this tree's
(it must work with this tree's ``sim.runtime``).  Both transform the same 10 s of 44.1 kHz audio
(frames 1024, hop 512: 861 frames; the features' layout), samples in and magnitudes left on the
device, round-robin with numpy's rfft of the prepared frames (the issue-10 baseline); medians of
wall and CPU time.  Prints a markdown table and the largest difference of the two trees'
magnitudes, relative to the largest magnitude.
"""
# ruff: noqa: B023 -- each timing lambda is called inside its own loop iteration
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import taichi as ti

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_features as bf  # noqa: E402
from ab_features import load_module, start  # noqa: E402
from timing import timed_together  # noqa: E402

from sim import features, fourier  # noqa: E402


def main() -> None:
    a, rt = start(__doc__, "sim/fourier.py")
    old = load_module(a.before, "fourier")
    x = bf.music_like(int(bf.SAMPLE_RATE * bf.SECONDS))
    cfg = features.FeatureConfig()
    n, hop = cfg.frame_size, cfg.hop
    frames = fourier.frames_reference(x, n, hop, cfg.window)
    layout = features.stft_layout()
    after = fourier.FourierTransform(x.size, n, hop, cfg.window)
    before = old.FourierTransform(x.size, n, hop, cfg.window)
    cases = {
        "numpy rfft of prepared frames": lambda: np.fft.rfft(frames, axis=1),
        f"STFT, before ({a.before})": lambda: (before.run(x, "auto", layout), ti.sync()),
        "STFT, after (this tree)": lambda: (after.run(x, "auto", layout), ti.sync()),
    }
    result = timed_together(cases, a.repeats)
    base, base_cpu = result["numpy rfft of prepared frames"][1:]
    print(f"machine: {rt.arch}, {rt.precision}, {rt.threads} threads; {a.repeats} rounds; "
          f"load average {os.getloadavg()[0]:.1f}")
    print()
    print("| case | median ms | × numpy rfft | CPU ms | × numpy rfft (CPU) |")
    print("|---|---:|---:|---:|---:|")
    for name, (_, med, cpu) in result.items():
        print(f"| {name} | {med:.2f} | {med / base:.2f} | {cpu:.2f} | {cpu / base_cpu:.2f} |")
    mb, ma = before.magnitudes(), after.magnitudes()
    print(f"\nmagnitudes: max |after − before| = {np.abs(ma - mb).max() / mb.max():.2e} of the largest")


if __name__ == "__main__":
    main()
