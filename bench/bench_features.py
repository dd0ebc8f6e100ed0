"""Audio-feature benchmark: sim/features on 10 s of 44.1 kHz audio (frames 1024, hop 512) against
numpy's rfft of the same prepared (framed, windowed) frames.

    PYTHONPATH=. python bench/bench_features.py [--arch cpu] [--precision f32] [--repeats 9]

Rows (medians over ``--repeats`` calls after one warm-up call, whose extra time — kernel
compilation, field allocation — is the "first call" column):

* numpy rfft of the prepared frames (the baseline: framing and window already done);
* Taichi STFT alone: samples in, FFT + magnitudes on the device, nothing copied out;
* Taichi STFT + magnitudes copied out (what ``fourier.spectrogram`` costs);
* features, kernels only: STFT + every per-hop feature kernel + one copy of the rows (no tempo);
* tempo + beats (numpy autocorrelation and Ellis' DP, serial by nature);
* ``analyze``: everything a caller gets (STFT, kernels, onsets, tempo, beats, beat phase);
* the numpy reference of the kernel features (``features_reference``, float64) for scale;
* ``FeatureStream.push`` of one hop (live path), per hop, against the hop's duration.

Target (issue 10): features ≤ 2× numpy's rfft of the prepared frames.  Prints a markdown table.
"""
# ruff: noqa: B023 -- each timing lambda is called inside its own loop iteration
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import timed  # noqa: E402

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    rt = runtime.init(args.arch, args.precision)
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
        kernels.reset()
        kernels.run(transform.bin_magnitude, transform.sample_value, transform.frames, 0, x.size, final=True)
        return kernels.rows(transform.frames), kernels.decided()

    envelope = features.analyze(x, SAMPLE_RATE, cfg).flux
    rows = []
    rows.append(("numpy rfft of prepared frames", *timed(lambda: np.fft.rfft(frames, axis=1), args.repeats)))
    rows.append(("numpy framing + window + rfft + abs",
                 *timed(lambda: np.abs(fourier.spectrum_reference(x, n, hop, cfg.window)), args.repeats)))
    rows.append(("Taichi STFT alone (magnitudes stay on the device)",
                 *timed(lambda: transform.run(x, "auto", layout), args.repeats)))
    rows.append(("Taichi STFT + magnitudes copied out",
                 *timed(lambda: fourier.spectrogram(x, n, hop, cfg.window, layout=layout), args.repeats)))
    rows.append(("features, kernels only (STFT + per-hop kernels + rows)", *timed(kernels_only, args.repeats)))
    rows.append(("tempo + beats (numpy autocorrelation + DP)",
                 *timed(lambda: features.tempo_and_beats(plan, envelope), args.repeats)))
    rows.append(("analyze() (everything)", *timed(lambda: features.analyze(x, SAMPLE_RATE, cfg), args.repeats)))
    rows.append(("numpy reference features (float64)",
                 *timed(lambda: features.features_reference(x, SAMPLE_RATE, cfg), max(1, args.repeats // 3))))
    stream = features.FeatureStream(cfg, SAMPLE_RATE)

    def live():
        stream.reset()
        for i in range(0, 200 * hop, hop):
            stream.push(x[i:i + hop])

    first, med = timed(live, max(1, args.repeats // 3))
    hop_ms = 1e3 * hop / SAMPLE_RATE
    base = rows[0][2]
    print(f"machine: {rt.arch}, {rt.precision}, {rt.threads} threads; {SECONDS:.0f} s at {SAMPLE_RATE} Hz, "
          f"frames {n}, hop {hop}: {transform.frames} frames")
    print()
    print("| case | first call ms | median ms | × numpy rfft |")
    print("|---|---:|---:|---:|")
    for name, first_ms, median_ms in rows:
        print(f"| {name} | {first_ms:.1f} | {median_ms:.2f} | {median_ms / base:.2f} |")
    print(f"| FeatureStream.push, one hop (200 hops) | {first / 200:.2f} / hop | {med / 200:.2f} / hop | "
          f"{med / 200 / hop_ms:.2f} of a hop ({hop_ms:.1f} ms) |")
    print()
    feature_ms = dict((r[0], r[2]) for r in rows)
    print(f"- features (kernels only) = {feature_ms['features, kernels only (STFT + per-hop kernels + rows)'] / base:.2f}× "
          f"numpy rfft of the prepared frames (target ≤ 2×); analyze() = "
          f"{feature_ms['analyze() (everything)'] / base:.2f}×; STFT alone = "
          f"{feature_ms['Taichi STFT alone (magnitudes stay on the device)'] / base:.2f}×")


if __name__ == "__main__":
    main()
