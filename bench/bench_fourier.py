"""Fourier parameterization benchmark: Taichi FFT / DFT vs numpy.fft vs the paper's C·F product.

    PYTHONPATH=. python bench/bench_fourier.py [--arch cpu] [--precision f32 f64] [--repeats 7]

Cases: one 1024-sample and one 4096-sample transform, a 1 s and a 10 s clip at 44.1 kHz
(frames of 1024, hop 512).  Times are medians over ``--repeats`` calls, after one warm-up
call whose extra time (kernel compilation, field allocation) is reported separately as
"first call".  Every Taichi time includes copying the samples in and the result out
(what a caller pays).  Error: max over frames of ||X − X̂||₂/||X̂||₂, X̂ = numpy float64.

``--radix``: only the FFT pass-radix comparison instead — the 10 s clip's STFT (frames 1024,
hop 512, "frame" layout — four frames side by side —, magnitudes only, samples already loaded) with
passes of radix 2, 4 (the layout's default) and 8 (``FourierTransform(radix_bits=…)``; radix 16
and 32 left out: four lanes of them take minutes to compile), timed round-robin with numpy's rfft of the prepared
frames (wall and CPU-time medians; first call = compilation).

Targets (issue 5): (1) 10 s clip parameterized (transform + bin selection + mapping,
``audio_particles``) in ≤ 2× numpy's rfft of the same frames; (2) the 1024-sample
transform ≥ 10,000× faster than the paper's sequential 6966.87 ms.
Prints a markdown table for docs/benchmarks.md.
"""
# ruff: noqa: B023 -- each timing lambda is called inside its own loop iteration
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import taichi as ti

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import timed, timed_together  # noqa: E402

from sim import fourier, params, runtime

PAPER_SEQUENTIAL_MS = 6966.87       # the paper's N = 1024 DFT, sequential (Intel i7, §6)
SAMPLE_RATE = 44100




def rel_error(got, ref) -> float:
    got = np.atleast_2d(got)
    ref = np.atleast_2d(ref)
    return float(np.max(np.linalg.norm(got - ref, axis=1) / np.linalg.norm(ref, axis=1)))


def radix_comparison(args) -> None:
    """The same STFT with passes of radix 2, 4, 8, round-robin with numpy's rfft."""
    import os
    rt = runtime.init(args.arch, args.precision[0], threads=args.threads)
    load_start = os.getloadavg()[0]
    x = np.random.default_rng(0).uniform(-1, 1, 441000)
    frames = fourier.frames_reference(x, 1024, 512)
    ref = fourier.spectrum_reference(x, 1024, 512)
    cases = {"numpy rfft of prepared frames": lambda: np.fft.rfft(frames, axis=1)}
    errors = {}
    for bits in (1, 2, 3):
        transform = fourier.FourierTransform(x.size, 1024, 512, "hann", radix_bits=bits)
        transform.load(x)
        name = f"Taichi FFT, radix {2 ** bits} passes (log2 radix {fourier.radix_plan(512, bits)})"
        cases[name] = lambda t=transform: (t.run(None, "fft", "frame"), ti.sync())
        transform.run(None, "fft", "frame", complex_out=True)
        errors[name] = rel_error(transform.spectrum(), ref)
    result = timed_together(cases, args.repeats * 3)
    base, base_cpu = result["numpy rfft of prepared frames"][1:]
    print(f"machine: {rt.arch}, {rt.precision}, {rt.threads} threads; 10 s clip, frames 1024, hop 512 (861 frames); "
          f"load average {load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; {args.repeats * 3} rounds")
    print()
    print("| case | first call ms | median ms | × numpy rfft | CPU ms | × numpy rfft (CPU) | rel. error |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, (first, med, cpu) in result.items():
        print(f"| {name} | {first:.1f} | {med:.2f} | {med / base:.2f} | {cpu:.2f} | {cpu / base_cpu:.2f} | "
              f"{errors.get(name, 0.0):.1e} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--precision", nargs="+", default=["f32", "f64"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--radix", action="store_true", help="only the pass-radix comparison (10 s clip, first precision)")
    ap.add_argument("--threads", type=int, default=None, help="Taichi cpu threads (default: all cores)")
    args = ap.parse_args()
    if args.radix:
        radix_comparison(args)
        return
    rng = np.random.default_rng(0)
    cases = [("N = 1024 (one transform)", 1024, 1024, 1024), ("N = 4096 (one transform)", 4096, 4096, 4096),
             ("1 s clip (44,100 samples)", 44100, 1024, 512), ("10 s clip (441,000 samples)", 441000, 1024, 512)]
    signals = {n: rng.uniform(-1, 1, n) for _, n, _, _ in cases}
    print("| precision | case | method | first call ms | median ms | rel. error |")
    print("|---|---|---|---:|---:|---:|")
    summary = []
    for precision in args.precision:
        runtime.init(args.arch, precision, threads=args.threads)
        for label, n, frame_size, hop in cases:
            x = signals[n]
            ref = fourier.spectrum_reference(x, frame_size, hop)
            frames = fourier.frames_reference(x, frame_size, hop)
            rows = []
            for method in ("fft", "dft"):
                reps = args.repeats if method == "fft" or n <= 44100 else max(1, args.repeats // 3)
                first, med = timed(lambda m=method: fourier.spectrogram(x, frame_size, hop, method=m), reps)
                err = rel_error(fourier.spectrum(x, frame_size, hop, method=method), ref)
                rows.append((f"Taichi {method.upper()}", first, med, err))
            if precision == args.precision[0]:
                first, med = timed(lambda: np.fft.rfft(frames, axis=1), args.repeats)
                rows.append(("numpy rfft of prepared frames", first, med, 0.0))
                first, med = timed(lambda: np.abs(fourier.spectrum_reference(x, frame_size, hop)), args.repeats)
                rows.append(("numpy framing + window + rfft + abs", first, med, 0.0))
                if n == 1024:
                    first, med = timed(lambda: fourier.paper_matrix_dft(x), 3)
                    err = rel_error(fourier.paper_matrix_dft(x)[: frame_size // 2 + 1],
                                    np.fft.rfft(x))
                    rows.append(("paper C·F matrix product (numpy BLAS, float64)", first, med, err))
            for name, first, med, err in rows:
                print(f"| {precision} | {label} | {name} | {first:.2f} | {med:.3f} | {err:.1e} |")
            if n == 1024:
                fft_ms = rows[0][2]
                summary.append(f"{precision}: 1024-sample Taichi FFT {fft_ms:.3f} ms = "
                               f"{PAPER_SEQUENTIAL_MS / fft_ms:,.0f}x faster than the paper's sequential "
                               f"{PAPER_SEQUENTIAL_MS} ms (error {rows[0][3]:.1e})")
        # target 1: 10 s clip parameterized vs numpy rfft of the same frames
        x = signals[441000]
        spec = SimpleNamespace(count=20000, frame_size=1024, hop=512, window="hann", mapping="spectral",
                               emit="stream", position_min=[-1.6, 0.05, -0.15], position_max=[1.6, 0.2, 0.15],
                               velocity_min=[0, 2, 0], velocity_max=[0, 7.5, 0], mass_min=0.5, mass_max=2.0)
        frames = fourier.frames_reference(x, 1024, 512)
        for mapping in ("spectral", "paper"):
            spec.mapping = mapping
            first, med = timed(lambda: params.audio_particles(x, SAMPLE_RATE, spec, 1), args.repeats)
            _, np_fft = timed(lambda: np.fft.rfft(frames, axis=1), args.repeats)
            _, np_pipe = timed(lambda: np.abs(fourier.spectrum_reference(x, 1024, 512)), args.repeats)
            summary.append(f"{precision}: 10 s clip parameterized ({mapping}, 20,000 particles) {med:.2f} ms "
                           f"(first call {first:.0f} ms) = {med / np_fft:.2f}x numpy rfft of the same frames "
                           f"({np_fft:.2f} ms), {med / np_pipe:.2f}x numpy framing+rfft+abs ({np_pipe:.2f} ms)")
    print()
    for line in summary:
        print("- " + line)


if __name__ == "__main__":
    main()
