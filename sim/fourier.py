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
* ``fft``: Stockham autosort FFT for power-of-two N, O(N log N), natural-order output without
  a bit-reversal pass.  The real frame is packed as an M = N/2-point complex one and unpacked
  after (X_k = E_k + W_N^k O_k, two bins per load).  The M-point transform runs in as few
  passes of radix ≤ R as cover log2 M, each butterfly group's R points in registers; the window
  is applied as pass 0 loads the samples, and only magnitudes are written unless a caller asks
  for the complex bins.  Two layouts:
  ``"frame"`` — one thread runs every pass of LANES = 4 frames side by side, in SIMD registers
  (radix ≤ 4: M = 512 in a radix-2 and four radix-4 passes; one kernel launch; best on CPUs and
  whenever frames ≥ cores), ``"stage"`` — one kernel per pass with one thread per butterfly
  group of every frame (radix ≤ 8: three radix-8 passes; best on GPUs when frames are few; 4
  launches at N = 1024).
  Non-power-of-two frames go through ``dft`` ("auto").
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

import math

import numpy as np
import taichi as ti

from sim import runtime

WINDOWS = ("hann", "rect")
METHODS = ("auto", "fft", "dft")
LAYOUTS = ("auto", "frame", "stage")
FRAME_BATCH = 2048          # frames per batch of scratch buffers (2 × 2048 × N/2 complex)
RADIX_BITS = 3              # "stage" layout: FFT passes of radix ≤ 2^3 = 8 (against 2, 4, 16: docs/fourier.md)
FRAME_RADIX_BITS = 2        # "frame" layout: radix ≤ 4 (against 2 and 8, four lanes) ...
LANES = 4                   # ... for this many frames side by side (against 1, 2, 8): docs/benchmarks.md,
                            # "The FFT four frames at a time"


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
# FFT plan (host side)
# --------------------------------------------------------------------------------------

def radix_plan(half: int, radix_bits: int) -> list[int]:
    """log2 of each pass's radix for an M = ``half``-point FFT (M a power of two): as few passes of
    radix ≤ 2^radix_bits as cover log2 M, their sizes as even as possible, the smaller first (M = 512,
    radix_bits 3: [3, 3, 3], three radix-8 passes; M = 256: [2, 3, 3]; M = 1: no pass).  Smaller
    first: pass 0 (which also loads the windowed samples) is compiled on its own, and the passes
    after it then share one radix and so one compiled body."""
    total = half.bit_length() - 1
    if total <= 0:
        return []
    passes = -(-total // max(1, int(radix_bits)))
    return sorted(total // passes + (1 if p < total % passes else 0) for p in range(passes))


def pass_groups(plan: list[int]) -> list[tuple[int, int, int, int]]:
    """The passes after pass 0 as runs of equal radix: (log2 radix, first pass, count, log2 of the
    stride before the run's first pass)."""
    groups = []
    for p in range(1, len(plan)):
        if groups and groups[-1][0] == plan[p]:
            bits, first, count, log_s = groups[-1]
            groups[-1] = (bits, first, count + 1, log_s)
        else:
            groups.append((plan[p], p, 1, sum(plan[:p])))
    return groups


def bit_reverse(u: int, bits: int) -> int:
    """u with its ``bits`` low bits in reverse order (the output order of an in-place radix-2 DIF)."""
    return int(format(u, f"0{bits}b")[::-1], 2) if bits else 0


# --------------------------------------------------------------------------------------
# Taichi math
# --------------------------------------------------------------------------------------

@ti.func
def complex_mul(a, b):
    """(a_re + i a_im)(b_re + i b_im) for 2-vectors [re, im]."""
    return ti.Vector([a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0]])


@ti.func
def scaled_hypot(a, b):
    """sqrt(a² + b²) without under/overflow of the squares (quiet signals in f32)."""
    big = ti.max(ti.abs(a), ti.abs(b))
    result = big
    if big > 0:
        ra = a / big
        rb = b / big
        result = big * ti.sqrt(ra * ra + rb * rb)
    return result


@ti.func
def safe_square(s, tiny: ti.template(), huge: ti.template()):
    """Whether a sum of squares s lies in ``hypot``'s safe range tiny ≤ s ≤ huge (false for NaN)."""
    return (s >= tiny) & (s <= huge)


@ti.func
def hypot(a, b, tiny: ti.template(), huge: ti.template()):
    """sqrt(a² + b²): the plain form where the sum of squares is safe, else ``scaled_hypot``.

    Safe means tiny ≤ a² + b² ≤ huge (2^∓100 in f32, 2^∓1000 in f64): the larger square is then a
    normal number and the smaller one, even where it underflows, changes the sum by < 2^-49 of
    it (f32), below the round-off; nothing overflows.  The plain form costs one sqrt and no
    division; the scaled one two divisions (it ran on every bin before)."""
    s = a * a + b * b
    result = ti.sqrt(s)
    if not safe_square(s, tiny, huge):      # also NaN / inf: the scaled form decides
        result = scaled_hypot(a, b)
    return result


@ti.func
def dft_in_registers(v, bits: ti.template(), lanes: ti.template()):
    """In-place radix-2 decimation-in-frequency DFT of R = 2^bits points held in registers, for
    ``lanes`` frames side by side.

    ``v`` is a (2·lanes, R) matrix, row j the real parts of lane j's points and row lanes + j their
    imaginary parts ((2, R) = [re; im] for one lane), indexed only with compile-time constants (so it
    stays in registers).  Every lane goes through the same operations, written lane after lane, so
    LLVM's SLP vectoriser packs the lanes into SIMD registers; each lane's arithmetic is the one-lane
    arithmetic.  Its twiddles W_R^p = e^{-i2πp/R} are compile-time constants rounded once from
    float64, and p = 0 (W = 1) and 4p = n (W = −i) are exact.  Returns v with v[:, u] = Y_{bitrev(u)},
    Y_t = Σ_l x_l W_R^{tl} (the bit-reversed order of an in-place DIF).

    Unrolled (ti.static) because its constant twiddles and register-resident v are what make a pass
    fast; the same butterflies as loops over a table ran 20 % slower.  The passes' loads and stores
    around it are unrolled too: as plain loops (which LLVM unrolls only after its vectoriser ran)
    four lanes were not vectorised and ran 1.25× slower than one.  Compile time grows with radix ×
    lanes: radix 8 × 4 lanes took 13.6 s for the "frame" kernel, radix 4 × 4 lanes 1.6 s, radix 8 ×
    1 lane 0.6 s (cpu, N = 1024; docs/benchmarks.md, "The FFT four frames at a time")."""
    R = ti.static(1 << bits)
    for level in ti.static(range(bits)):
        n = ti.static(R >> level)
        h = ti.static(n // 2)
        for block in ti.static(range(R // n)):
            for p in ti.static(range(h)):
                a = ti.static(block * n + p)
                b = ti.static(block * n + p + h)
                for j in ti.static(range(lanes)):
                    re, im = ti.static(j, lanes + j)
                    ar, ai, br, bi = v[re, a], v[im, a], v[re, b], v[im, b]
                    v[re, a] = ar + br
                    v[im, a] = ai + bi
                    dr = ar - br
                    di = ai - bi
                    if ti.static(p == 0):
                        v[re, b] = dr
                        v[im, b] = di
                    elif ti.static(4 * p == n):                 # W = −i
                        v[re, b] = di
                        v[im, b] = -dr
                    else:
                        wr = ti.static(math.cos(2.0 * math.pi * p / n))
                        wi = ti.static(-math.sin(2.0 * math.pi * p / n))
                        v[re, b] = dr * wr - di * wi
                        v[im, b] = dr * wi + di * wr
    return v


@runtime.data_oriented
class FourierTransform:
    """Fields and kernels for the spectra of one clip length / framing, allocated once.

    ``run(samples, method, layout)`` fills ``bin_magnitude`` and (``complex_out``) ``bin_value``;
    ``magnitudes()`` / ``spectrum()`` copy them to the host.
    """

    def __init__(self, sample_count: int, frame_size: int, hop: int, window: str = "hann", real=None,
                 radix_bits: int | None = None):
        check_framing(frame_size, hop, window)
        if sample_count < 1:
            raise ValueError(f"sample_count must be >= 1 (got {sample_count})")
        if radix_bits is not None and (int(radix_bits) != radix_bits or not 1 <= radix_bits <= 5):
            raise ValueError(f"radix_bits must be an integer in 1 … 5 (got {radix_bits!r})")
        self.real = runtime.current().real if real is None else real
        self.np_real = np.float64 if self.real == ti.f64 else np.float32
        self.sample_count = int(sample_count)
        self.frame_size = int(frame_size)
        self.hop = int(hop)
        self.window = window
        self.frames = frame_count(sample_count, frame_size, hop)
        self.bins = self.frame_size // 2 + 1
        self.half = self.frame_size // 2                 # M: length of the packed complex FFT
        self.pow2 = is_power_of_two(self.frame_size)
        # log2 radix per pass, per layout (``radix_bits``: the same for both, for benchmarks)
        self.radix_bits = {"frame": FRAME_RADIX_BITS if radix_bits is None else int(radix_bits),
                           "stage": RADIX_BITS if radix_bits is None else int(radix_bits)}
        self.passes = {layout: radix_plan(self.half, bits) if self.pow2 else []
                       for layout, bits in self.radix_bits.items()}
        self.batch = min(self.frames, FRAME_BATCH)
        self.safe_square = (2.0 ** -1000, 2.0 ** 1000) if self.real == ti.f64 else (2.0 ** -100, 2.0 ** 100)
        # the "frame" layout transforms LANES frames at a time: rows and samples to a whole last group
        self.padded_frames = -(-self.frames // LANES) * LANES
        self.padded_count = (self.padded_frames - 1) * self.hop + self.frame_size   # ≥ n: every lane's samples
        self.sample_value = ti.field(self.real, self.padded_count)         # [-] mono samples, zeros past n, (P,)
        self.window_value = ti.field(self.real, self.frame_size)            # [-] w_t, (N,)
        self.root_value = ti.Vector.field(2, self.real, self.frame_size)    # W_j = e^{-i2πj/N}, (N, 2)
        # ping-pong scratch of the Stockham passes, flat: [(g·2 + buffer)·M + t] -> [re, im] per frame g
        # ("stage" layout), [re of LANES frames, im of LANES frames] per group g of LANES frames ("frame");
        # each allocated at its layout's first run (flat indexing: a 3-d field's address arithmetic
        # cost ~6× a 1-d one's in the pass loops)
        self.frame_value = None
        self.lane_value = None
        # rows past the last frame (to a whole group of lanes) hold the transforms of zeros
        self.bin_value = ti.Vector.field(2, self.real, (self.padded_frames, self.bins))   # X_fk, (F', bins, 2)
        self.bin_magnitude = ti.field(self.real, (self.padded_frames, self.bins))         # |X_fk|, (F', bins)
        self.window_value.from_numpy(window_values(window, self.frame_size).astype(self.np_real))
        self.root_value.from_numpy(roots_of_unity(self.frame_size).astype(self.np_real))

    # ---- math --------------------------------------------------------------------------

    @ti.func
    def windowed_sample(self, f, t):
        """x_ft = s[f·hop + t] · w_t; the field's zero tail pads the last frame, so no test (a select
        with a clamped index here cost the "frame" FFT ~20 %)."""
        return self.sample_value[f * self.hop + t] * self.window_value[t]

    @ti.func
    def scratch(self, g, buffer, t):
        """Flat index of z_t of frame (or group of lanes) g of the batch in ping-pong buffer ``buffer``."""
        return (g * 2 + buffer) * self.half + t

    @ti.func
    def stockham_pass(self, scratch: ti.template(), lanes: ti.template(), f, g, i, bits: ti.template(),
                      first: ti.template(), last: ti.template(), log_s, src):
        """Butterfly group i of one radix-R (R = 2^bits) DIF pass of the M-point Stockham FFT, for
        frames f … f + lanes − 1 (slot g of ``scratch``: ``frame_value`` for one lane, else ``lane_value``).

        Before the pass the sub-transforms have length n = M/s, s = 2^log_s = the product of the
        earlier radices (the stride), m = n/R.  Group i = q + s·p (q < s, p < m) loads
        x_l = z[q + s(p + lm)], l < R, from buffer ``src`` (``first``, pass 0: the windowed, packed
        samples z_t = x_{2t} + i·x_{2t+1} straight from the clip), forms Y_t = Σ_l x_l W_R^{tl} in
        registers, and stores y[q + s(Rp + t)] = Y_t · W_n^{tp} into the other buffer (W_n^{tp} =
        W_N^{(N/n)tp} = W_N^{2s·tp}, from the table; t·p < n so the index stays below N; the last
        pass has p = 0 and multiplies by W^0 = 1 exactly).  After the last pass z holds Z_k in
        natural order (Stockham autosort: no bit-reversal pass).  The stride is a run-time value,
        so the passes after pass 0 that share a radix share one compiled body."""
        R = ti.static(1 << bits)
        s = 1 << log_s
        m = (self.half >> log_s) >> bits
        q = i & (s - 1)
        p = i >> log_s
        v = ti.Matrix.zero(self.real, 2 * lanes, R)
        for l in ti.static(range(R)):
            t = q + s * (p + l * m)
            if ti.static(first):
                for j in ti.static(range(lanes)):
                    v[j, l] = self.windowed_sample(f + j, 2 * t)
                    v[lanes + j, l] = self.windowed_sample(f + j, 2 * t + 1)
            else:
                z = scratch[self.scratch(g, src, t)]
                for j in ti.static(range(2 * lanes)):
                    v[j, l] = z[j]
        v = dft_in_registers(v, bits, lanes)
        for u in ti.static(range(R)):
            t = ti.static(bit_reverse(u, bits))             # position u holds Y_t
            y = ti.Vector.zero(self.real, 2 * lanes)
            for j in ti.static(range(2 * lanes)):
                y[j] = v[j, u]
            if ti.static(not last):                         # the last pass has p = 0: W^0 = 1
                w = self.root_value[2 * s * t * p]
                for j in ti.static(range(lanes)):           # lane by lane
                    yj = complex_mul(ti.Vector([v[j, u], v[lanes + j, u]]), w)
                    y[j] = yj[0]
                    y[lanes + j] = yj[1]
            scratch[self.scratch(g, 1 - src, q + s * (R * p + t))] = y

    @ti.func
    def load_packed(self, scratch: ti.template(), lanes: ti.template(), f, g):
        """z_t into buffer 0 without a pass (M = 1, N = 2: the frame is its own transform)."""
        for t in range(self.half):
            z = ti.Vector.zero(self.real, 2 * lanes)
            for j in ti.static(range(lanes)):
                z[j] = self.windowed_sample(f + j, 2 * t)
                z[lanes + j] = self.windowed_sample(f + j, 2 * t + 1)
            scratch[self.scratch(g, 0, t)] = z

    @ti.func
    def bin_pair(self, z, zc, w, re, im):
        """(X_{M−k}, X_k) as (re, im, re, im) from Z_k = z[re] + i z[im], Z_{M−k} = zc[re] + i zc[im]
        and w = W_N^k (``store_bin_pair``)."""
        cr, ci = zc[re], -zc[im]                                    # conj Z_{M−k}
        er, ei = 0.5 * (z[re] + cr), 0.5 * (z[im] + ci)             # E_k
        dr, di = 0.5 * (z[re] - cr), 0.5 * (z[im] - ci)
        odd = complex_mul(w, ti.Vector([di, -dr]))                  # O_k = W_N^k · d/i
        return er - odd[0], -(ei - odd[1]), er + odd[0], ei + odd[1]

    @ti.func
    def store_bin_pair(self, scratch: ti.template(), lanes: ti.template(), src: ti.template(), f, g, k,
                       complex_out: ti.template(), guarded: ti.template(), lane):
        """X_k and X_{M−k} (k = 0 … M/2) from Z = FFT_M(z) (real-input FFT identity):
        E_k = (Z_k + conj Z_{M−k})/2,  O_k = (Z_k − conj Z_{M−k})/(2i),  X_k = E_k + W_N^k O_k,
        and, since E_{M−k} = conj E_k, O_{M−k} = conj O_k, W_N^{M−k} = −conj W_N^k:
        X_{M−k} = conj(E_k − W_N^k O_k).  One load of each Z and of W for two bins.  X_{M−k} is
        stored first, so at k = M/2 (both the same bin) X_k is the value kept.

        Buffer ``src`` of slot g of ``scratch`` holds Z of ``lanes`` frames, f the first.  ``guarded``:
        lane ``lane`` only (frame f + lane), its magnitudes by ``hypot``, right for any square.  Otherwise every lane, by the
        plain sqrt(re² + im²) with no branch (so the lanes vectorise), which is ``hypot``'s value
        wherever the square lies in its safe range; returns 1 where some lane's square does not (the
        caller then stores those bins again, guarded), else 0."""
        z = scratch[self.scratch(g, src, k & (self.half - 1))]
        zc = scratch[self.scratch(g, src, (self.half - k) & (self.half - 1))]
        w = self.root_value[k]
        tiny, huge = ti.static(self.safe_square)
        unsafe = 0
        if ti.static(guarded):
            mr, mi, vr, vi = self.bin_pair(z, zc, w, lane, lanes + lane)
            self.bin_magnitude[f + lane, self.half - k] = hypot(mr, mi, tiny, huge)
            self.bin_magnitude[f + lane, k] = hypot(vr, vi, tiny, huge)
            if ti.static(complex_out):
                self.bin_value[f + lane, self.half - k] = ti.Vector([mr, mi])
                self.bin_value[f + lane, k] = ti.Vector([vr, vi])
        else:
            for j in ti.static(range(lanes)):
                mr, mi, vr, vi = self.bin_pair(z, zc, w, j, lanes + j)
                s_m = mr * mr + mi * mi
                s_v = vr * vr + vi * vi
                self.bin_magnitude[f + j, self.half - k] = ti.sqrt(s_m)
                self.bin_magnitude[f + j, k] = ti.sqrt(s_v)
                unsafe |= ti.select(safe_square(s_m, tiny, huge) & safe_square(s_v, tiny, huge), 0, 1)
                if ti.static(complex_out):
                    self.bin_value[f + j, self.half - k] = ti.Vector([mr, mi])
                    self.bin_value[f + j, k] = ti.Vector([vr, vi])
        return unsafe

    # ---- kernels (one top-level parallel loop each) ------------------------------------

    @ti.kernel
    def load_kernel_samples(self, samples: ti.types.ndarray(), count: ti.i32):
        """s_j = samples[j], j < count, rounded to the working precision (as numpy's astype rounds).  The
        field's tail j ≥ n is zero from its allocation, and no kernel writes it."""
        for j in range(count):
            self.sample_value[j] = ti.cast(samples[j], self.real)

    @ti.kernel
    def dft_kernel(self, frame_offset: ti.i32, frames: ti.i32, complex_out: ti.template()):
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
            tiny, huge = ti.static(self.safe_square)
            self.bin_magnitude[f, k] = hypot(acc[0], acc[1], tiny, huge)
            if ti.static(complex_out):
                self.bin_value[f, k] = acc

    @ti.kernel
    def fft_by_frame_kernel(self, frame_offset: ti.i32, frames: ti.i32, complex_out: ti.template()):
        """Whole FFT of LANES frames per thread, side by side: the windowed load fused into pass 0, the
        passes, the bins (plain magnitudes, then the group's again by ``hypot`` where a square is not
        safe: digital silence, and the zero frames past the last).  frame_offset is a multiple of LANES.

        The last pass multiplies by its twiddles W^0 = 1 like the others: a body of its own without
        them (as the stage layout has) cost more compile time here than it saved (docs/benchmarks.md)."""
        L = ti.static(LANES)
        plan = ti.static(self.passes["frame"])
        final = ti.static(len(plan) % 2)                                # the buffer the last pass wrote
        for g in range((frames + L - 1) // L):
            f = frame_offset + g * L
            if ti.static(len(plan) == 0):
                self.load_packed(self.lane_value, L, f, g)
            else:
                for i in range(self.half >> plan[0]):
                    self.stockham_pass(self.lane_value, L, f, g, i, plan[0], True, False, 0, 0)
            for group in ti.static(pass_groups(plan)):                  # runs of passes of one radix
                bits, first_pass, count, log_s = ti.static(group)
                for j in range(count):
                    for i in range(self.half >> bits):
                        self.stockham_pass(self.lane_value, L, f, g, i, bits, False, False, log_s + j * bits,
                                           (first_pass + j) % 2)
            unsafe = 0
            for k in range(self.half // 2 + 1):
                unsafe |= self.store_bin_pair(self.lane_value, L, final, f, g, k, complex_out, False, 0)
            if unsafe != 0:
                for j in range(L):
                    for k in range(self.half // 2 + 1):
                        self.store_bin_pair(self.lane_value, L, final, f, g, k, complex_out, True, j)

    @ti.kernel
    def pass_kernel(self, frame_offset: ti.i32, frames: ti.i32, bits: ti.template(), first: ti.template(),
                    last: ti.template(), log_s: ti.i32, src: ti.i32):
        """One Stockham pass of every frame: one thread per butterfly group (stage layout)."""
        for g, i in ti.ndrange(frames, self.half >> bits):
            self.stockham_pass(self.frame_value, 1, frame_offset + g, g, i, bits, first, last, log_s, src)

    @ti.kernel
    def load_kernel(self, frame_offset: ti.i32, frames: ti.i32):
        """z_t of every frame into buffer 0 (stage layout, M = 1 only: otherwise pass 0 loads)."""
        for g in range(frames):
            self.load_packed(self.frame_value, 1, frame_offset + g, g)

    @ti.kernel
    def bins_kernel(self, frame_offset: ti.i32, frames: ti.i32, complex_out: ti.template()):
        """Bins k and M − k and their magnitudes from the last pass's buffer (stage layout)."""
        for g, k in ti.ndrange(frames, self.half // 2 + 1):
            self.store_bin_pair(self.frame_value, 1, ti.static(len(self.passes["stage"]) % 2), frame_offset + g, g,
                                k, complex_out, True, 0)

    # ---- launchers ---------------------------------------------------------------------

    def load(self, samples: np.ndarray) -> None:
        samples = np.asarray(samples).reshape(-1)
        if samples.size != self.sample_count:
            raise ValueError(f"expected {self.sample_count} samples, got {samples.size}")
        if not (runtime.current().arch == "cpu" and samples.dtype in (np.float32, np.float64)):
            samples = samples.astype(self.np_real, copy=False)
        # on cpu the copy kernel rounds float64 to float32 itself (as astype does: tested bitwise),
        # which saves numpy's pass over the clip: 2.3 -> 1.6 ms of CPU for 10 s at 44.1 kHz
        self.load_kernel_samples(np.ascontiguousarray(samples), self.sample_count)

    def resolve(self, method: str = "auto", layout: str = "auto") -> tuple[str, str]:
        """(method, layout) actually run: "auto" → fft for power-of-two N, else dft;
        layout "auto" → "frame" on cpu or when frames outnumber a GPU's useful threads."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)} (got {method!r})")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)} (got {layout!r})")
        if method == "fft" and not self.pow2:
            raise ValueError(f"method 'fft' needs a power-of-two frame_size (got {self.frame_size}); "
                             "use 'dft' or 'auto'")
        if method == "auto":
            method = "fft" if self.pow2 else "dft"
        if layout == "auto":
            layout = "frame" if (runtime.current().arch == "cpu" or self.frames >= 4096) else "stage"
        return method, layout

    def run_frames(self, frames: int, method: str = "auto", layout: str = "auto", frame_offset: int = 0,
                   complex_out: bool = False) -> None:
        """Transform frames frame_offset … frame_offset + frames − 1 of the loaded samples (at most
        one batch).  Magnitudes always; the complex bins too with ``complex_out``.  Launches: one
        ("frame" layout or dft), or one per pass + one ("stage": log2(N/2)/3 + 1 for radix 8)."""
        method, layout = self.resolve(method, layout)
        if not 0 <= frames <= self.batch:
            raise ValueError(f"frames must be in 0 … {self.batch} (got {frames})")
        if frames == 0:
            return
        complex_out = bool(complex_out)
        if method == "fft":
            if layout == "frame" and frame_offset % LANES:
                raise ValueError(f"frame_offset must be a multiple of {LANES} in the frame layout (got {frame_offset})")
            self._allocate_scratch(layout)
        if method == "dft":
            self.dft_kernel(frame_offset, frames, complex_out)
        elif layout == "frame":
            self.fft_by_frame_kernel(frame_offset, frames, complex_out)
        else:
            plan = self.passes["stage"]
            if not plan:
                self.load_kernel(frame_offset, frames)
            for p_index, bits in enumerate(plan):
                self.pass_kernel(frame_offset, frames, bits, p_index == 0, p_index == len(plan) - 1,
                                 sum(plan[:p_index]), p_index % 2)
            self.bins_kernel(frame_offset, frames, complex_out)

    def _allocate_scratch(self, layout: str) -> None:
        """The layout's ping-pong scratch, at its first run (once per transform)."""
        size = 2 * self.half                            # frame_size ≥ 2: M ≥ 1
        if layout == "frame" and self.lane_value is None:
            self.lane_value = ti.Vector.field(2 * LANES, self.real, -(-self.batch // LANES) * size)
        if layout == "stage" and self.frame_value is None:
            self.frame_value = ti.Vector.field(2, self.real, self.batch * size)

    def run(self, samples: np.ndarray | None = None, method: str = "auto", layout: str = "auto",
            complex_out: bool = False) -> None:
        """Transform every frame (samples loaded first when given); ``complex_out`` for ``spectrum()``."""
        self.resolve(method, layout)
        if samples is not None:
            self.load(samples)
        for offset in range(0, self.frames, self.batch):        # batches of frames, not particles
            self.run_frames(min(self.batch, self.frames - offset), method, layout, offset, complex_out)

    def magnitudes(self) -> np.ndarray:
        """|X_fk| as float64 (frames, N/2+1)."""
        return self.bin_magnitude.to_numpy()[: self.frames].astype(np.float64)

    def spectrum(self) -> np.ndarray:
        """X_fk as complex128 (frames, N/2+1); needs a run with ``complex_out``."""
        value = self.bin_value.to_numpy()[: self.frames].astype(np.float64)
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
    transform.run(samples, method, layout, complex_out=True)
    return transform.spectrum()
