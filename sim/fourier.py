"""Fourier analysis of audio frames in Taichi kernels (the paper's §4.1–4.2, Eq. 5).

The paper writes the DFT as a matrix product C·F = T with F_tk = e^{-i2πkt/N} (Eq. 5) and C
holding the samples in every row, C, F, T ∈ R^{N×N}: N³ work and three N×N matrices (1.4 GB),
so it stopped at N = 1024.  Here the same transform runs per *frame* of an audio clip:

* framing: frame f covers samples [f·hop, f·hop + N), multiplied by a window (periodic Hann
  w_t = ½ − ½cos(2πt/N) by default, or "rect"); the last frame is zero-padded so every
  sample is analysed: frames = 1 + ceil(max(0, n − N) / hop).
* ``dft``: the paper's formulation as a matrix–vector product per frame, T_k = Σ_t x_t F_tk,
  with F never stored: F_tk = W[(k·t) mod N] is read from an N-entry table of roots of unity
  (computed once in float64), the index advanced by k each step so it never overflows.
  O(N²) per frame, any N.
* ``fft``: radix-2 Stockham autosort FFT for power-of-two N, O(N log N), natural-order
  output without a bit-reversal pass; log2 N stages ping-pong between two buffers.  Two
  layouts of the same butterflies: ``"frame"`` — one thread per frame runs all stages in
  registers/L1 (one kernel launch; best on CPUs and whenever frames ≥ cores), ``"stage"`` —
  one kernel per stage with one thread per butterfly of every frame (best on GPUs when
  frames are few).  Non-power-of-two frames go through ``dft`` ("auto").
* Only the non-negative bins k = 0 … N/2 of the real input are produced (the rest are their
  conjugates).

Departures from the paper, and why: per-frame analysis instead of one N-sample transform
(a song is millions of samples; the spectrum must follow the music in time); O(N log N)
instead of N³; F never materialised.  ``paper_matrix_dft`` keeps the paper's N×N product as
the benchmark's baseline only.

Layers: ``@ti.func`` math (complex product, Stockham butterfly, windowed sample), one
``@ti.kernel`` per stage with one top-level parallel loop, and the launchers ``spectrogram``
/ ``spectrum`` (plus ``FourierTransform`` when a caller wants to keep the fields).  Fields
are allocated once per (clip length, frame size, hop, window) and reused; long clips are
processed in batches of at most ``FRAME_BATCH`` frames so scratch memory stays bounded.
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations at definition

import numpy as np
import taichi as ti

from sim import runtime

WINDOWS = ("hann", "rect")
METHODS = ("auto", "fft", "dft")
LAYOUTS = ("auto", "frame", "stage")
FRAME_BATCH = 2048          # frames per batch of scratch buffers (2 × 2048 × N complex)


# --------------------------------------------------------------------------------------
# sizes and windows (shared by kernels and references)
# --------------------------------------------------------------------------------------

def is_power_of_two(n: int) -> bool:
    return n >= 1 and (n & (n - 1)) == 0


def check_framing(frame_size: int, hop: int, window: str = "hann") -> None:
    """Raise ValueError for a framing the transforms cannot run."""
    if int(frame_size) != frame_size or frame_size < 2:
        raise ValueError(f"frame_size must be an integer >= 2 (got {frame_size!r})")
    if int(hop) != hop or hop < 1:
        raise ValueError(f"hop must be an integer >= 1 (got {hop!r})")
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {', '.join(WINDOWS)} (got {window!r})")


def frame_count(n_samples: int, frame_size: int, hop: int) -> int:
    """Frames covering every sample: 1 + ceil(max(0, n − N) / hop)."""
    return 1 + max(0, -(-(int(n_samples) - int(frame_size)) // int(hop)))


def window_values(window: str, frame_size: int) -> np.ndarray:
    """Window w_t, t = 0 … N−1, float64: periodic Hann (the DFT-even form) or rect."""
    t = np.arange(frame_size, dtype=np.float64)
    if window == "hann":
        return 0.5 - 0.5 * np.cos(2.0 * np.pi * t / frame_size)
    if window == "rect":
        return np.ones(frame_size)
    raise ValueError(f"window must be one of {', '.join(WINDOWS)} (got {window!r})")


def roots_of_unity(frame_size: int) -> np.ndarray:
    """W_j = e^{-i2πj/N}, j = 0 … N−1, as (N, 2) float64 [re, im] — Eq. 5's F_tk = W_{kt mod N}."""
    angle = -2.0 * np.pi * np.arange(frame_size, dtype=np.float64) / frame_size
    return np.stack([np.cos(angle), np.sin(angle)], axis=1)


def bin_frequencies(frame_size: int, sample_rate: float) -> np.ndarray:
    """Frequency of bin k = 0 … N/2 [Hz]: k · sample_rate / N."""
    return np.arange(frame_size // 2 + 1, dtype=np.float64) * (float(sample_rate) / frame_size)


# --------------------------------------------------------------------------------------
# plain references (numpy, float64)
# --------------------------------------------------------------------------------------

def frames_reference(samples: np.ndarray, frame_size: int, hop: int, window: str = "hann") -> np.ndarray:
    """Windowed frames (frames, N) float64, zero-padded at the end like the kernels."""
    check_framing(frame_size, hop, window)
    samples = np.asarray(samples, np.float64).reshape(-1)
    n_frames = frame_count(samples.size, frame_size, hop)
    padded = np.zeros((n_frames - 1) * hop + frame_size)
    padded[:samples.size] = samples
    index = np.arange(n_frames)[:, None] * hop + np.arange(frame_size)[None, :]
    return padded[index] * window_values(window, frame_size)[None, :]


def spectrum_reference(samples: np.ndarray, frame_size: int, hop: int, window: str = "hann") -> np.ndarray:
    """numpy.fft reference: rfft of every windowed frame, complex128 (frames, N/2+1)."""
    return np.fft.rfft(frames_reference(samples, frame_size, hop, window), axis=1)


def dft_reference(frame: np.ndarray) -> np.ndarray:
    """Brute-force DFT of one frame, X_k = Σ_t x_t e^{-i2πkt/N}, k = 0 … N/2 (float64, O(N²))."""
    frame = np.asarray(frame, np.float64)
    n = frame.size
    k = np.arange(n // 2 + 1)[:, None]
    t = np.arange(n)[None, :]
    return np.exp(-2j * np.pi * ((k * t) % n) / n) @ frame


def paper_matrix_dft(samples: np.ndarray) -> np.ndarray:
    """The paper's DFT (§4.1, Eq. 5): C·F = T with C_k = X in every row, F_tk = e^{-i2πkt/N}.

    The paper's baseline, kept for the benchmark only: three N×N matrices and N³
    multiply–adds for one N-sample transform (N = 1024: 6966.87 ms sequential in the paper).
    Every row of T is the same spectrum; returns row 0, complex128 (N,).  Refuses N > 4096
    (already 0.8 GB of matrices).
    """
    x = np.asarray(samples, np.float64).reshape(-1)
    n = x.size
    if n > 4096:
        raise ValueError(f"paper_matrix_dft is the small-N baseline only (N = {n} > 4096)")
    coefficient = np.broadcast_to(x, (n, n)).copy()                    # C: row k = the samples
    t = np.arange(n)
    exponent = np.exp(-2j * np.pi * (np.outer(t, t) % n) / n)           # F_tk (Eq. 5)
    product = coefficient @ exponent                                    # T = C·F, N³
    return product[0]


# --------------------------------------------------------------------------------------
# Taichi math
# --------------------------------------------------------------------------------------

@ti.func
def complex_mul(a, b):
    """(a_re + i a_im)(b_re + i b_im) for 2-vectors [re, im]."""
    return ti.Vector([a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0]])


@ti.func
def hypot(a, b):
    """sqrt(a² + b²) without under/overflow of the squares (quiet signals in f32)."""
    big = ti.max(ti.abs(a), ti.abs(b))
    result = big
    if big > 0:
        ra = a / big
        rb = b / big
        result = big * ti.sqrt(ra * ra + rb * rb)
    return result


@ti.data_oriented
class FourierTransform:
    """Fields and kernels for the spectra of one clip length / framing, allocated once.

    ``run(samples, method, layout)`` fills ``bin_value`` (complex spectrum) and
    ``bin_magnitude``; ``magnitudes()`` / ``spectrum()`` copy them to the host.
    """

    def __init__(self, sample_count: int, frame_size: int, hop: int, window: str = "hann", real=None):
        check_framing(frame_size, hop, window)
        if sample_count < 1:
            raise ValueError(f"sample_count must be >= 1 (got {sample_count})")
        self.real = runtime.current().real if real is None else real
        self.np_real = np.float64 if self.real == ti.f64 else np.float32
        self.sample_count = int(sample_count)
        self.frame_size = int(frame_size)
        self.hop = int(hop)
        self.window = window
        self.frames = frame_count(sample_count, frame_size, hop)
        self.bins = self.frame_size // 2 + 1
        self.half = self.frame_size // 2                 # M: length of the packed complex FFT
        self.quarter = max(self.half // 2, 1)            # butterflies per stage
        self.stages = self.half.bit_length() - 1 if is_power_of_two(self.frame_size) else 0
        self.batch = min(self.frames, FRAME_BATCH)
        self.sample_value = ti.field(self.real, self.sample_count)          # [-] mono samples, (n,)
        self.window_value = ti.field(self.real, self.frame_size)            # [-] w_t, (N,)
        self.root_value = ti.Vector.field(2, self.real, self.frame_size)    # W_j = e^{-i2πj/N}, (N, 2)
        # ping-pong scratch for the Stockham stages: [buffer, frame in batch, t] -> [re, im]
        self.frame_value = ti.Vector.field(2, self.real, (2, self.batch, max(self.half, 1)))
        self.bin_value = ti.Vector.field(2, self.real, (self.frames, self.bins))   # X_fk, (frames, bins, 2)
        self.bin_magnitude = ti.field(self.real, (self.frames, self.bins))         # |X_fk|, (frames, bins)
        self.window_value.from_numpy(window_values(window, self.frame_size).astype(self.np_real))
        self.root_value.from_numpy(roots_of_unity(self.frame_size).astype(self.np_real))

    # ---- math --------------------------------------------------------------------------

    @ti.func
    def windowed_sample(self, f, t):
        """x_ft = s[f·hop + t] · w_t, zero past the clip's end (padding of the last frame)."""
        j = f * self.hop + t
        value = ti.cast(0.0, self.real)
        if j < self.sample_count:
            value = self.sample_value[j] * self.window_value[t]
        return value

    @ti.func
    def stockham_butterfly(self, src, g, i, stage):
        """Stage ``stage`` (stride s = 2^stage, sub-transform length M/s) of the M-point FFT.

        Butterfly i = q + s·p (q < s):  a = z[q + sp], b = z[q + sp + M/2],
        y[q + 2sp] = a + b,  y[q + 2sp + s] = (a − b)·W_M^{ps},  W_M^{ps} = W_N^{2ps}
        (Stockham autosort: after log2 M stages the output is in natural order).
        """
        s = 1 << stage
        p = i >> stage
        a = self.frame_value[src, g, i]
        b = self.frame_value[src, g, i + self.quarter]
        j = i + s * p
        self.frame_value[1 - src, g, j] = a + b
        self.frame_value[1 - src, g, j + s] = complex_mul(a - b, self.root_value[2 * p * s])

    @ti.func
    def packed_pair(self, f, t):
        """z_t = x_{2t} + i·x_{2t+1}: the real frame packed into an M = N/2 point complex one."""
        return ti.Vector([self.windowed_sample(f, 2 * t), self.windowed_sample(f, 2 * t + 1)])

    @ti.func
    def unpacked_bin(self, src, g, k):
        """X_k = E_k + W_N^k O_k from Z = FFT_M(z), k = 0 … M (real-input FFT identity):
        E_k = (Z_k + conj Z_{M−k}) / 2,  O_k = (Z_k − conj Z_{M−k}) / (2i),  Z_M = Z_0."""
        z = self.frame_value[src, g, k % self.half]
        zc = self.frame_value[src, g, (self.half - k) % self.half]
        zc[1] = -zc[1]
        even = 0.5 * (z + zc)
        d = 0.5 * (z - zc)
        odd = ti.Vector([d[1], -d[0]])              # d / i
        return even + complex_mul(self.root_value[k], odd)

    @ti.func
    def store_bin(self, f, k, value):
        self.bin_value[f, k] = value
        self.bin_magnitude[f, k] = hypot(value[0], value[1])

    # ---- kernels (one top-level parallel loop each) ------------------------------------

    @ti.kernel
    def dft_kernel(self, frame_offset: ti.i32, frames: ti.i32):
        """Eq. 5 as a matrix–vector product per frame: X_fk = Σ_t x_ft F_tk, F_tk = W_{kt mod N}."""
        for g, k in ti.ndrange(frames, self.bins):
            f = frame_offset + g
            acc = ti.Vector([0.0, 0.0], dt=self.real)
            j = 0                                   # (k·t) mod N, advanced by k per sample
            for t in range(self.frame_size):
                acc += self.windowed_sample(f, t) * self.root_value[j]
                j += k
                if j >= self.frame_size:
                    j -= self.frame_size
            self.store_bin(f, k, acc)

    @ti.kernel
    def fft_by_frame_kernel(self, frame_offset: ti.i32, frames: ti.i32):
        """Whole Stockham FFT of one frame per thread: window, log2 N stages, bins."""
        for g in range(frames):
            f = frame_offset + g
            for t in range(self.half):
                self.frame_value[0, g, t] = self.packed_pair(f, t)
            for stage in range(self.stages):
                for i in range(self.quarter):
                    self.stockham_butterfly(stage % 2, g, i, stage)
            for k in range(self.bins):
                self.store_bin(f, k, self.unpacked_bin(self.stages % 2, g, k))

    @ti.kernel
    def frame_kernel(self, frame_offset: ti.i32, frames: ti.i32):
        """Windowed frames into buffer 0 (stage layout)."""
        for g, t in ti.ndrange(frames, self.half):
            self.frame_value[0, g, t] = self.packed_pair(frame_offset + g, t)

    @ti.kernel
    def stage_kernel(self, stage: ti.i32, frames: ti.i32):
        """One Stockham stage of every frame: one thread per butterfly (stage layout)."""
        for g, i in ti.ndrange(frames, self.quarter):
            self.stockham_butterfly(stage % 2, g, i, stage)

    @ti.kernel
    def bins_kernel(self, src: ti.i32, frame_offset: ti.i32, frames: ti.i32):
        """Bins k = 0 … N/2 and their magnitudes from the last stage's buffer (stage layout)."""
        for g, k in ti.ndrange(frames, self.bins):
            self.store_bin(frame_offset + g, k, self.unpacked_bin(src, g, k))

    # ---- launchers ---------------------------------------------------------------------

    def load(self, samples: np.ndarray) -> None:
        samples = np.asarray(samples).reshape(-1)
        if samples.size != self.sample_count:
            raise ValueError(f"expected {self.sample_count} samples, got {samples.size}")
        self.sample_value.from_numpy(samples.astype(self.np_real, copy=False))

    def resolve(self, method: str = "auto", layout: str = "auto") -> tuple[str, str]:
        """(method, layout) actually run: "auto" → fft for power-of-two N, else dft;
        layout "auto" → "frame" on cpu or when frames outnumber a GPU's useful threads."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)} (got {method!r})")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)} (got {layout!r})")
        pow2 = is_power_of_two(self.frame_size)
        if method == "fft" and not pow2:
            raise ValueError(f"method 'fft' needs a power-of-two frame_size (got {self.frame_size}); "
                             "use 'dft' or 'auto'")
        if method == "auto":
            method = "fft" if pow2 else "dft"
        if layout == "auto":
            layout = "frame" if (runtime.current().arch == "cpu" or self.frames >= 4096) else "stage"
        return method, layout

    def run(self, samples: np.ndarray | None = None, method: str = "auto", layout: str = "auto") -> None:
        """Transform every frame (samples loaded first when given)."""
        method, layout = self.resolve(method, layout)
        if samples is not None:
            self.load(samples)
        for offset in range(0, self.frames, self.batch):        # batches of frames, not particles
            frames = min(self.batch, self.frames - offset)
            if method == "dft":
                self.dft_kernel(offset, frames)
            elif layout == "frame":
                self.fft_by_frame_kernel(offset, frames)
            else:
                self.frame_kernel(offset, frames)
                for stage in range(self.stages):            # log2(N/2) launches
                    self.stage_kernel(stage, frames)
                self.bins_kernel(self.stages % 2, offset, frames)

    def magnitudes(self) -> np.ndarray:
        """|X_fk| as float64 (frames, N/2+1)."""
        return self.bin_magnitude.to_numpy().astype(np.float64, copy=False)

    def spectrum(self) -> np.ndarray:
        """X_fk as complex128 (frames, N/2+1)."""
        value = self.bin_value.to_numpy().astype(np.float64, copy=False)
        return value[..., 0] + 1j * value[..., 1]


# one FourierTransform per (runtime, clip length, framing); ti.init drops them all
_cache: dict = {}


def transform_for(sample_count: int, frame_size: int, hop: int, window: str = "hann") -> FourierTransform:
    """The cached ``FourierTransform`` for this size under the current runtime."""
    rt = runtime.current()
    if _cache.get("runtime") is not rt:
        _cache.clear()
        _cache["runtime"] = rt
    key = (int(sample_count), int(frame_size), int(hop), window)
    if key not in _cache:
        _cache[key] = FourierTransform(sample_count, frame_size, hop, window, rt.real)
    return _cache[key]


def spectrogram(samples: np.ndarray, frame_size: int, hop: int, window: str = "hann",
                method: str = "auto", layout: str = "auto") -> np.ndarray:
    """Magnitudes |X_fk| of every frame, float64 (frames, frame_size//2 + 1)."""
    samples = np.asarray(samples).reshape(-1)
    transform = transform_for(samples.size, frame_size, hop, window)
    transform.run(samples, method, layout)
    return transform.magnitudes()


def spectrum(samples: np.ndarray, frame_size: int, hop: int, window: str = "hann",
             method: str = "auto", layout: str = "auto") -> np.ndarray:
    """Complex spectra X_fk of every frame, complex128 (frames, frame_size//2 + 1)."""
    samples = np.asarray(samples).reshape(-1)
    transform = transform_for(samples.size, frame_size, hop, window)
    transform.run(samples, method, layout)
    return transform.spectrum()
