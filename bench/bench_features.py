"""Audio-feature benchmark: sim/features on 10 s of 44.1 kHz audio (frames 1024, hop 512) against
numpy's rfft of the same prepared (framed, windowed) frames.

    PYTHONPATH=. python bench/bench_features.py [--arch cpu] [--precision f32] [--threads T] [--repeats 15]

Rows, timed round-robin (every case once per round, ``--repeats`` rounds after one warm-up call
each, whose extra time — kernel compilation, field allocation — is the "first call" column), so a
change of the machine's load hits every case alike; medians of wall time and of this process's
CPU time (all threads: it leaves out the time other processes took from the 2 cores):

* numpy rfft of the prepared frames (the baseline: framing and window already done);
* numpy framing + window + rfft + abs;
* Taichi STFT alone: samples in, FFT + magnitudes on the device, nothing copied out;
* Taichi STFT + magnitudes copied out (what ``fourier.spectrogram`` costs);
* features, kernels only: STFT + every per-hop feature kernel + one copy of the rows (no tempo);
* tempo + beats (numpy autocorrelation and Ellis' DP, serial by nature);
* ``analyze``: everything a caller gets (STFT, kernels, onsets, tempo, beats, beat phase);

then, apart (fewer calls): the numpy reference of the kernel features (``features_reference``,
float64) and ``FeatureStream.push`` of one hop (live path), per hop, against the hop's duration.

``--parts``: instead, the parts of "features, kernels only" (samples in, FFT kernel, feature
kernels, copies out) and numpy's log1p of as many values, round-robin with numpy's rfft.

``--pin CORE --threads 1`` runs everything on one core: unpinned, the ratios move by up to 2×
between processes on the 2-core VM (threads migrate between the cores); pinned, a run is steadier,
though the ratio still moves with the host's load.

Runs the tree it sits in (it puts that tree first on ``sys.path``, whatever PYTHONPATH says), and
any older checkout's copy runs that checkout (it falls back to their APIs: ``reset()`` +
``rows()`` / ``decided()``).  A before/after of the feature kernels is best measured in one process:
``bench/ab_features.py``.  Target (issue 10): features ≤ 2× numpy's rfft of the prepared frames.
Prints a markdown table.
"""
# ruff: noqa: B023 -- each timing lambda is called inside its own loop iteration
from __future__ import annotations

import argparse
import inspect
import os
import sys
from pathlib import Path

import numpy as np
import taichi as ti

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import timed, timed_together  # noqa: E402

from sim import features, fourier, runtime

SAMPLE_RATE = 44100
SECONDS = 10.0




def music_like(n: int, seed: int = 0) -> np.ndarray:
    """Noise bursts at 120 BPM eighths over a bass tone: onsets, bands and a tempo to find."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / SAMPLE_RATE
    x = 0.2 * np.sin(2 * np.pi * 55.0 * t)
    step = int(0.25 * SAMPLE_RATE)
    burst = np.exp(-np.arange(step) / (0.03 * SAMPLE_RATE))
    for i in range(0, n - step, step):
        x[i:i + step] += 0.3 * rng.standard_normal(step) * burst
    return x


def takes_fresh(kernels) -> bool:
    """Whether this checkout's feature kernels start a clip themselves (``run(..., fresh=True)``)."""
    return "fresh" in inspect.signature(type(kernels).run).parameters


def run_fresh(kernels, transform, n_samples: int) -> None:
    """The kernels over every frame of a new clip (older checkouts: ``reset()`` first)."""
    if takes_fresh(kernels):
        kernels.run(transform.bin_magnitude, transform.sample_value, transform.frames, 0, n_samples, final=True,
                    fresh=True)
    else:
        kernels.reset()
        kernels.run(transform.bin_magnitude, transform.sample_value, transform.frames, 0, n_samples, final=True)


def fetch(kernels, frames: int):
    """The rows and decided onsets (one export launch; older checkouts: rows() and decided())."""
    if hasattr(kernels, "results"):
        return kernels.results(frames)
    return kernels.rows(frames), kernels.decided()


def parts(x, frames, transform, kernels, repeats, rt, load_start) -> None:
    """Where the time of "features, kernels only" goes: each launch on its own, round-robin."""
    transform.run(x)
    kernels.reset()
    bins = transform.bins
    mags = np.abs(frames[:, :bins]).astype(np.float32)
    extra = (0,) if takes_fresh(kernels) else ()       # the kernels' ``fresh`` argument, where they take it

    def synced(fn):
        return lambda: (fn(), ti.sync())

    cases = {
        "numpy rfft of prepared frames (float64)": lambda: np.fft.rfft(frames, axis=1),
        f"numpy log1p of {mags.size:,} float32 values": lambda: np.log1p(mags),
        "samples to the device (FourierTransform.load)": synced(lambda: transform.load(x)),
        "FFT kernel(s), magnitudes only": synced(lambda: transform.run_frames(transform.frames, "auto",
                                                                             features.stft_layout())),
        "feature frame kernel (rms, centroid, energy, flux)": synced(lambda: kernels.frame_kernel(
            transform.bin_magnitude, transform.sample_value, transform.frames, x.size, *extra)),
        "feature column-state kernel (smoothing, onsets)": synced(lambda: kernels.column_state_kernel(
            transform.bin_magnitude, transform.frames, 0, 1, *extra)),
        "rows and onsets copied to the host": lambda: fetch(kernels, transform.frames),
    }
    result = timed_together(cases, repeats)
    base, base_cpu = result["numpy rfft of prepared frames (float64)"][1:]
    print(f"machine: {rt.arch}, {rt.precision}, {rt.threads} threads; load average {load_start:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end; {repeats} rounds")
    print()
    print("| part | median ms | × numpy rfft | CPU ms | × numpy rfft (CPU) |")
    print("|---|---:|---:|---:|---:|")
    for name, (_, med, cpu) in result.items():
        print(f"| {name} | {med:.2f} | {med / base:.2f} | {cpu:.2f} | {cpu / base_cpu:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--threads", type=int, default=None, help="Taichi cpu threads (default: all cores)")
    ap.add_argument("--pin", type=int, default=None, metavar="CORE",
                    help="run the process (and Taichi's threads) on this core only: steadier figures on "
                         "this shared VM (use with --threads 1)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--parts", action="store_true", help="time the parts of 'features, kernels only' instead")
    args = ap.parse_args()
    if args.pin is not None:
        os.sched_setaffinity(0, {args.pin})      # before ti.init: its threads inherit the mask
    rt = runtime.init(args.arch, args.precision, threads=args.threads)
    load_start = os.getloadavg()[0]
    x = music_like(int(SAMPLE_RATE * SECONDS))
    cfg = features.FeatureConfig()
    n, hop = cfg.frame_size, cfg.hop
    plan = features.FeaturePlan.build(cfg, SAMPLE_RATE)
    frames = fourier.frames_reference(x, n, hop, cfg.window)
    transform = fourier.transform_for(x.size, n, hop, cfg.window)
    layout = features.stft_layout()
    kernels = features.kernels_for(transform.frames, plan)

    def kernels_only():
        transform.run(x, "auto", layout)
        run_fresh(kernels, transform, x.size)
        return fetch(kernels, transform.frames)

    if args.parts:
        parts(x, frames, transform, kernels, args.repeats, rt, load_start)
        return
    envelope = features.analyze(x, SAMPLE_RATE, cfg).flux

    def synced(fn):
        return lambda: (fn(), ti.sync())

    cases = {
        "numpy rfft of prepared frames": lambda: np.fft.rfft(frames, axis=1),
        "numpy framing + window + rfft + abs": lambda: np.abs(fourier.spectrum_reference(x, n, hop, cfg.window)),
        "Taichi STFT alone (magnitudes stay on the device)": synced(lambda: transform.run(x, "auto", layout)),
        "Taichi STFT + magnitudes copied out": lambda: fourier.spectrogram(x, n, hop, cfg.window, layout=layout),
        "features, kernels only (STFT + per-hop kernels + rows)": kernels_only,
        "tempo + beats (numpy autocorrelation + DP)": lambda: features.tempo_and_beats(plan, envelope),
        "analyze() (everything)": lambda: features.analyze(x, SAMPLE_RATE, cfg),
    }
    together = timed_together(cases, args.repeats)
    rows = [(name, *together[name]) for name in cases]
    first, med = timed(lambda: features.features_reference(x, SAMPLE_RATE, cfg), max(1, args.repeats // 3))
    rows.append(("numpy reference features (float64)", first, med, float("nan")))
    stream = features.FeatureStream(cfg, SAMPLE_RATE)

    def live():
        stream.reset()
        for i in range(0, 200 * hop, hop):
            stream.push(x[i:i + hop])

    first, med = timed(live, max(1, args.repeats // 3))
    hop_ms = 1e3 * hop / SAMPLE_RATE
    base, base_cpu = rows[0][2], rows[0][3]
    print(f"machine: {rt.arch}, {rt.precision}, {rt.threads} threads; {SECONDS:.0f} s at {SAMPLE_RATE} Hz, "
          f"frames {n}, hop {hop}: {transform.frames} frames; load average {load_start:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end; {args.repeats} rounds")
    print()
    print("| case | first call ms | median ms | × numpy rfft | CPU ms | × numpy rfft (CPU) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, first_ms, median_ms, cpu_ms in rows:
        cpu = "— | —" if cpu_ms != cpu_ms else f"{cpu_ms:.2f} | {cpu_ms / base_cpu:.2f}"    # nan: not timed together
        print(f"| {name} | {first_ms:.1f} | {median_ms:.2f} | {median_ms / base:.2f} | {cpu} |")
    print(f"| FeatureStream.push, one hop (200 hops) | {first / 200:.2f} / hop | {med / 200:.2f} / hop | "
          f"{med / 200 / hop_ms:.2f} of a hop ({hop_ms:.1f} ms) | — | — |")
    print()
    feature = dict((r[0], r[2]) for r in rows)
    feature_cpu = dict((r[0], r[3]) for r in rows)
    kernels_name, stft_name = "features, kernels only (STFT + per-hop kernels + rows)", "Taichi STFT alone (magnitudes stay on the device)"
    print(f"- features (kernels only) = {feature[kernels_name] / base:.2f}× numpy rfft of the prepared frames "
          f"(CPU time {feature_cpu[kernels_name] / base_cpu:.2f}×; target ≤ 2×); analyze() = "
          f"{feature['analyze() (everything)'] / base:.2f}× (CPU {feature_cpu['analyze() (everything)'] / base_cpu:.2f}×); "
          f"STFT alone = {feature[stft_name] / base:.2f}× (CPU {feature_cpu[stft_name] / base_cpu:.2f}×)")


if __name__ == "__main__":
    main()
