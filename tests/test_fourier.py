"""sim/fourier: Taichi DFT and FFT against numpy.fft (float64), Parseval, pure tones.

Error measure (norm-wise, per frame): e = max_f ||X_f − X̂_f||₂ / ||X̂_f||₂ with X̂ the
float64 numpy.fft.rfft of the same windowed frames.  Bounds: the issue's 1e-12 (f64) and
1e-5 (f32).  They follow from round-off: an FFT's norm-wise error grows like c·eps·log2 N,
a direct DFT's like c·eps·√N (twiddles are rounded once from float64, so c is small).  With
eps = 2^-23, c = 8: FFT 8·eps·log2(4096) = 1.1e-5, DFT 8·eps·√1024 = 3.1e-5 in the worst
case; measured f32 errors are 1.5e-7 (FFT, N ≤ 16384) and 6e-7 (DFT, N = 1024), so the
issue's 1e-5 holds for the sizes tested here (see docs/fourier.md).  f64: 8·eps·√4096 = 1e-13.
The FFT runs in passes of radix ≤ 8 ("stage") or ≤ 4 ("frame", four frames side by side): a
radix-R DFT in registers per butterfly group, the same log2 N levels of butterflies, each rounding
as a radix-2 one would, with the twiddles rounded once, so the c·eps·log2 N bound holds unchanged;
N = 2 (no pass) and 8 (a radix-2 and a radix-4 pass, or one radix-4 pass) are cases.
"""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import ROOT, runtime_for

ISSUE_BOUND = {"f64": 1e-12, "f32": 1e-5}


def relative_error(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(got - ref, axis=1) / np.linalg.norm(ref, axis=1)))


def cases(arch: str):
    """(frame_size, samples, hop, method, layout): small on vulkan (lavapipe is slow)."""
    if arch == "vulkan":
        return [(64, 300, 32, "fft", "frame"), (64, 300, 32, "fft", "stage"), (48, 200, 20, "dft", "auto")]
    return [(8, 40, 4, "fft", "frame"), (1024, 6000, 512, "fft", "frame"), (1024, 6000, 512, "fft", "stage"),
            (4096, 9000, 4096, "fft", "frame"), (1024, 3000, 700, "dft", "auto"), (1000, 4000, 300, "auto", "auto"),
            (2, 9, 1, "fft", "frame")]


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_transforms_match_numpy_fft_on_random_signals(arch, precision):
    # Reference: X̂_fk = Σ_t x_ft e^{-i2πkt/N} by numpy.fft.rfft in float64 (Eq. 5 per frame).
    runtime_for(arch, precision)
    from sim import fourier
    rng = np.random.default_rng(11)
    for frame_size, n, hop, method, layout in cases(arch):
        x = rng.uniform(-1.0, 1.0, n)
        ref = fourier.spectrum_reference(x, frame_size, hop, "hann")
        got = fourier.spectrum(x, frame_size, hop, "hann", method, layout)
        assert got.shape == (fourier.frame_count(n, frame_size, hop), frame_size // 2 + 1)
        err = relative_error(got, ref)
        assert err <= ISSUE_BOUND[precision], (frame_size, method, layout, err)
        mag = fourier.spectrogram(x, frame_size, hop, "hann", method, layout)
        # |X| inherits the complex error: | |X| − |X̂| | ≤ |X − X̂|
        assert relative_error(mag, np.abs(ref)) <= ISSUE_BOUND[precision]


def test_real_signal_chord_fft_and_dft_agree_with_numpy():
    # Reference: numpy.fft.rfft (float64) of the shipped chord's frames, rect and Hann windows.
    runtime_for("cpu", "f64")
    from app.audio import load_audio
    from sim import fourier
    x, _ = load_audio(ROOT / "assets" / "chord.wav")
    for window in ("hann", "rect"):
        ref = fourier.spectrum_reference(x, 512, 256, window)
        for method in ("fft", "dft"):
            assert relative_error(fourier.spectrum(x, 512, 256, window, method), ref) <= 1e-12


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_parseval(precision):
    # Σ_t x_t² = (1/N) Σ_{k=0}^{N−1} |X_k|² = (|X_0|² + 2Σ_{0<k<N/2}|X_k|² + |X_{N/2}|²)/N.
    # Relative error bound: the spectrum's (bound above) doubled for squaring.
    rt = runtime_for("cpu", precision)
    from sim import fourier
    rng = np.random.default_rng(3)
    frame_size = 2048
    x = rng.standard_normal(frame_size * 4) * 0.3
    mag = fourier.spectrogram(x, frame_size, frame_size, "rect")
    weight = np.full(frame_size // 2 + 1, 2.0)
    weight[[0, -1]] = 1.0
    energy_freq = (mag ** 2 * weight).sum(axis=1) / frame_size
    energy_time = (fourier.frames_reference(x, frame_size, frame_size, "rect") ** 2).sum(axis=1)
    bound = 2 * 8 * rt.eps * np.log2(frame_size)
    np.testing.assert_allclose(energy_freq, energy_time, rtol=bound)


def test_pure_tone_peaks_at_its_bin(arch):
    # x_t = sin(2π k0 t / N): rect window → X_k = −iN/2 at k0, 0 elsewhere (exact bin);
    # off-bin f (Hann): the largest |X_k| is at round(f·N/sr).
    rt = runtime_for(arch, "f32")
    from sim import fourier
    frame_size = 256 if arch == "cpu" else 64
    t = np.arange(frame_size * 3)
    for k0 in (1, 5, frame_size // 4):
        x = np.sin(2 * np.pi * k0 * t / frame_size)
        mag = fourier.spectrogram(x, frame_size, frame_size, "rect")
        assert np.all(np.argmax(mag, axis=1) == k0)
        # other bins are round-off only: ≤ 32·eps·log2 N of the peak (c = 32: a loose constant)
        others = np.delete(mag, k0, axis=1)
        assert others.max() <= 8 * rt.eps * np.log2(frame_size) * mag[:, k0].max() * 4  # 4 · 8 = 32
        np.testing.assert_allclose(mag[:, k0], frame_size / 2, rtol=8 * rt.eps * np.log2(frame_size))
    sr = 8000.0
    f = 1234.5
    x = np.sin(2 * np.pi * f * np.arange(frame_size * 4) / sr)
    mag = fourier.spectrogram(x, frame_size, frame_size // 2, "hann")
    assert np.all(np.argmax(mag[:-1], axis=1) == round(f * frame_size / sr))   # last frame is padded


def test_load_rounds_float64_samples_as_numpy_does():
    # FourierTransform.load hands float64 samples to Taichi's copy kernel on cpu (no numpy astype):
    # the stored float32 values must be numpy's round-to-nearest of each sample, bit for bit.
    runtime_for("cpu", "f32")
    from sim import fourier
    rng = np.random.default_rng(12)
    x = np.concatenate([rng.uniform(-1, 1, 5000), rng.standard_normal(500) * 1e-39,   # float32 subnormals
                        [0.0, -0.0, 1.0 + 2.0 ** -24, 1.0 + 3 * 2.0 ** -24, 3.4e38, 1e-46]])
    transform = fourier.FourierTransform(x.size, 64, 32, "hann")
    transform.load(x)
    assert np.array_equal(transform.sample_value.to_numpy()[:x.size].view(np.uint32), x.astype(np.float32).view(np.uint32))


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_magnitudes_hold_over_the_whole_range_in_every_lane(precision):
    # The "frame" layout takes |X| = sqrt(re² + im²) plainly for LANES frames at a time, and stores a
    # group's bins again by the scaled hypot where some square leaves [2^-100, 2^100] (f64: 2^∓1000):
    # a frame whose squares under- or overflow must still get |X̂| to round-off, next to ordinary
    # frames in the same group of lanes.  Reference: |numpy.fft.rfft| (float64) per frame, relative
    # to the frame's norm, bound as test_transforms_match_numpy_fft_on_random_signals.
    runtime_for("cpu", precision)
    from sim import fourier
    tiny, huge = (1e-30, 1e25) if precision == "f32" else (1e-160, 1e150)
    n, hop = 64, 64
    rng = np.random.default_rng(5)
    x = rng.uniform(-1.0, 1.0, 11 * n)                           # 11 frames: two full groups and a part
    for f, scale in ((1, tiny), (5, huge), (6, 0.0), (10, tiny)):
        x[f * n:(f + 1) * n] *= scale                             # one quiet, loud or silent frame per group
    ref = np.abs(fourier.spectrum_reference(x, n, hop, "hann"))
    got = fourier.spectrogram(x, n, hop, "hann", "fft", "frame")
    norm = np.maximum(np.linalg.norm(ref, axis=1), np.finfo(float).tiny)
    err = np.linalg.norm(got - ref, axis=1) / norm
    assert got.shape == ref.shape
    assert np.all(err[np.arange(11) != 6] <= ISSUE_BOUND[precision]), err
    assert np.all(got[6] == 0.0)                                  # digital silence: exact zeros


def test_lanes_across_batches_equal_one_frame_at_a_time():
    # More frames than one batch (FRAME_BATCH), in groups of LANES: every frame's magnitudes equal
    # those of the same frame transformed alone (a clip of just its samples), bit for bit: a lane's
    # arithmetic does not depend on its neighbours, its group or its batch.
    runtime_for("cpu", "f32")
    from sim import fourier
    n, hop = 8, 4
    frames = fourier.FRAME_BATCH + 2 * fourier.LANES + 1
    x = np.random.default_rng(9).uniform(-1.0, 1.0, (frames - 1) * hop + n)
    got = fourier.spectrogram(x, n, hop, "hann", "fft", "frame")
    assert got.shape[0] == frames
    for f in (0, 1, fourier.LANES + 2, fourier.FRAME_BATCH - 1, fourier.FRAME_BATCH, frames - 1):
        alone = fourier.spectrogram(x[f * hop: f * hop + n], n, hop, "hann", "fft", "frame")
        assert np.array_equal(got[f], alone[0]), f


def test_framing_zero_pads_the_last_frame():
    # frames = 1 + ceil(max(0, n − N)/hop); frame f = s[f·hop : f·hop + N]·w, zeros past the end.
    runtime_for("cpu", "f64")
    from sim import fourier
    assert fourier.frame_count(10, 16, 4) == 1
    assert fourier.frame_count(16, 16, 4) == 1
    assert fourier.frame_count(17, 16, 4) == 2
    assert fourier.frame_count(441000, 1024, 512) == 861
    x = np.arange(1, 18, dtype=np.float64)
    frames = fourier.frames_reference(x, 16, 4, "rect")
    assert frames.shape == (2, 16)
    np.testing.assert_array_equal(frames[1], np.r_[x[4:], np.zeros(3)])
    got = fourier.spectrum(x, 16, 4, "rect")
    np.testing.assert_allclose(got, np.fft.rfft(frames, axis=1), rtol=0, atol=1e-12 * np.abs(x).sum())


def test_paper_matrix_dft_and_dft_reference_equal_numpy_fft():
    # T = C·F (Eq. 5): every row of T is X_k = Σ_t x_t e^{-i2πkt/N}; float64 matmul error ≤ N·eps·Σ|x|.
    from sim import fourier
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, 128)
    bound = 128 * 2.0 ** -52 * np.abs(x).sum()
    np.testing.assert_allclose(fourier.paper_matrix_dft(x), np.fft.fft(x), rtol=0, atol=bound)
    np.testing.assert_allclose(fourier.dft_reference(x), np.fft.rfft(x), rtol=0, atol=bound)
    with pytest.raises(ValueError, match="small-N"):
        fourier.paper_matrix_dft(np.zeros(8192))


def test_bad_framing_is_rejected():
    runtime_for("cpu", "f32")
    from sim import fourier
    x = np.ones(100)
    with pytest.raises(ValueError, match="frame_size"):
        fourier.spectrogram(x, 1, 1)
    with pytest.raises(ValueError, match="hop"):
        fourier.spectrogram(x, 16, 0)
    with pytest.raises(ValueError, match="window"):
        fourier.spectrogram(x, 16, 8, window="hamming")
    with pytest.raises(ValueError, match="power-of-two"):
        fourier.spectrogram(x, 12, 6, method="fft")
    with pytest.raises(ValueError, match="method"):
        fourier.spectrogram(x, 16, 8, method="fast")
