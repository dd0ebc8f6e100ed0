"""Audio features per hop — RMS, centroid, spectral flux, bands, onsets, tempo, beats — as Taichi
kernels on the STFT magnitudes that ``sim.fourier`` already keeps on the device.

Framing is the STFT's (sim/fourier.py): frame f covers samples [f·hop, f·hop + N), windowed,
the last frame zero-padded; frames F = 1 + ceil(max(0, n − N)/hop).  A frame's **time** is its
centre, t_f = (f·hop + N/2)/sr: a click at t shows (as flux) in the frame whose window weight
jumps most, whose centre lies within ±N/4 of t (hop = N/2, Hann), so a click at t is reported at
t ± N/(4 sr) (±5.8 ms at 44.1 kHz, N = 1024), plus up to half a hop where the jump is split.

Per-frame features (kernels; X_fk = STFT bin k of frame f, k = 0 … N/2, f_k = k·sr/N):

* ``rms``        sqrt(Σ_t s²[f·hop + t] / N): the frame's raw (un-windowed) samples, zeros past the end.
* ``centroid``   Σ_k f_k |X_fk| / Σ_k |X_fk|  [Hz]; 0 for a silent frame.
* compression    a_fk = |X_fk|·2/Σw (a sinusoid's amplitude: 1 for a full-scale sine on a bin),
                 c_fk = log(1 + γ a_fk), γ = ``compression`` (default 100; γ = 0: c = a, linear).
                 Log compression makes a quiet hat's onset count beside a loud kick's (and makes
                 flux independent of the overall gain to first order).
* ``flux``       Σ_k max(0, c_fk − c_(f−1)k), frame −1 = zeros.  ``onset_strength`` = flux.
* ``band_onset`` (F, B) the same sum over the bins of band b only (kick / snare / hat apart).
* ``band_energy`` (F, B) (2 / (N Σ_t w_t²)) · Σ_{k∈b} |X_fk|² over the bins whose centre f_k lies in
                 [edge_b, edge_b+1).  The scale makes it the band's mean-square power (Parseval,
                 bins 0 < k < N/2): a full-scale sine inside a band gives 0.5 (= its rms²), white
                 noise of variance σ² gives σ² × the band's share of 0 … sr/2.  Bands: B log-spaced
                 edges fmin·(fmax/fmin)^(b/B) (defaults 8, 30 Hz … min(16 kHz, sr/2)), or explicit
                 ``band_edges`` [Hz].
* ``band_smooth`` (F, B) y_f = y_(f−1) + a (x_f − y_(f−1)), a = 1 − exp(−hop/(sr τ)), τ = ``attack``
                 while x rises above y, ``decay`` while it falls (defaults 0.01 s, 0.2 s); y_−1 = 0.
                 One thread per band, serial over frames.
* onsets         peak picking, one thread per column (column 0 = the mix's flux, column 1 + b = band
                 b's flux), serial over frames.  Frame d is an onset when its value x_d
                 - is > 0 and the maximum over [d − pre_max, d + post_max],
                 - is ≥ the floor: the flux of a bin-centred sinusoid of amplitude A = 10^(onset_floor/20)
                   appearing from silence, Σ_m log(1 + γ A |Ŵ_m|/Σw) over the window's lobe (Hann:
                   log(1 + γA) + 2 log(1 + γA/2)); default −40 dBFS, the compression knee A = 1/γ.
                   Without it a relative threshold fires on leakage before a band's first loud event
                   (a kick's click in the snare band) and on hiss once the scale has decayed in a long
                   quiet passage.  Material whose loudest events stay below ~−40 dBFS needs a lower floor,
                 - is ≥ mean over [d − pre_avg, d + post_avg] + δ_d, δ_d = ``onset_threshold`` · p_d,
                 - comes ≥ ``refractory`` s after the column's previous onset,
                 windows clipped to the frames that exist.  The column's scale p_d is a *causal
                 decaying maximum*, p_f = max(x_f, ρ p_(f−1)), ρ = exp(−hop/(sr · peak_memory))
                 (default memory 3 s): robust to a loud intro or a quiet outro (a global max or
                 median would not be), known live without looking ahead, and exact (max and one
                 product per frame), so the offline and the live path decide alike.  An onset's
                 strength is x_d / p_d ∈ (0, 1].  The look-ahead L = max(post_max, post_avg) ≤ 2
                 hops, so a live onset is decided when frame d + L is complete: at most
                 2 hops + one frame after the event.

Tempo and beats (numpy, serial by nature; from the mix's onset envelope):

* ``estimate_tempo``: autocorrelation r(ℓ) = Σ_f e_f e_(f+ℓ) of the envelope (smoothed by a Gaussian
  of σ = 1 frame, so that a period of 21.5 frames is one peak, not split over lags 21 and 22 and
  beaten by the exactly aligned lag 43; then mean-removed) over the lags of ``tempo_min`` …
  ``tempo_max`` BPM, in two steps:

  1. Pulse comb.  Each local maximum ℓ of r (counting the lags just outside the range) is scored by
     S(ℓ) = Σ_{p=1..4} max_{|j − pℓ| ≤ ⌊p/2⌋} r(j) (``pulse_comb``), the autocorrelation at the lag
     and at its multiples (a harmonic sum like Percival & Tzanetakis' enhanced autocorrelation, 2014,
     or Davies & Plumbley's comb, 2007), times a mild log-Gaussian prior
     W(ℓ) = exp(−½ (log2(ℓ/ℓ_120) / 1.4)²) centred on 120 BPM (1.4 octaves wide, Ellis 2007).  The
     multiples of a beat (2, 3, 4 beats: half bar, bar) recur; those of a syncopated figure do not:
     on drumloop.ogg the kick on 1 → the "and" of 2 and the snare → accented-hat pairs make
     r(1.5 beats) = 0.40 r(0) beat r(1 beat) = 0.30 r(0) (it read 71.2 BPM), while S is 1.59 r(0)
     against 1.99 r(0).  A tooth takes the best lag within pℓ ± p/2, where the p-th multiples of the
     periods ℓ ± ½ lie; r sums over the overlap, so a long tooth counts by the envelope it has seen.
     The best lag ℓ̂ must have periodicity r(ℓ̂)/r(0) ≥ 0.1, and there must be a local maximum at all
     (an envelope without a beat decays from the shortest lag), else there is no tempo (0) and no
     beats.  ℓ̂ is refined by a parabola through S·W at its neighbours.
  2. Metrical level.  S (like r) says how periodic a level is, and where a backbeat dominates the
     envelope the slowest strongly periodic level wins: flux sums log-compressed rises over linear
     bins, so a broadband snare (flux ≈ 140–260) outweighs a kick with its hat (≈ 40–80), and 2
     beats, snare to snare, is the most periodic lag (the drumloop pattern at 128 BPM, 6 s at
     22.05 kHz: S = 2.14 r(0) at 2 beats, 1.71 r(0) at the beat; the prior's 0.82 against 1.00 does
     not overturn it).  Which octave is "the" tempo is a choice of level, not of strength: listeners
     tend to tap the metrical level nearest a preferred tempo around 120 BPM (van Noorden & Moelants
     1999, McKinney & Moelants 2006).  So among the octave relatives 2^k ℓ̂ (k ≠ 0) inside the range
     that are levels of the envelope — a local maximum of r within ±max(1, 5 %) lags with r ≥ 0.05
     r(0) — the one W weights most (nearest 120 BPM) replaces ℓ̂ (``metrical_level``).  A click
     track has no level at half its period (r < 0 between the clicks): it reads as itself from 60 to
     ~170 BPM, and as half above (180 → 90).  A groove with periodic eighths reads double below ~85
     BPM (the drumloop pattern at 80 → 160).  The level's 0.05 lies below the 0.1 for any tempo at
     all: a kick-on-the-"and"-of-2 groove at 140 BPM has its beat at r = 0.07 r(0); white noise has
     0.03.

  The period is then refined by the least-squares period of the tracked beats when that is within
  10 % of it and inside the range.
* ``track_beats``: Ellis' dynamic programme ("Beat tracking by dynamic programming", JNMR 2007):
  C(f) = o(f) + max_{f − 2P ≤ j ≤ f − P/2} [C(j) − α log²((f − j)/P)], α = 100, o the envelope over
  its std smoothed by a Gaussian of std P/32; backtrack from the best-scoring (largest C) of the
  strong local maxima of C (> half their median) within one period of the last one (the last alone
  may be the clip's final frame or an off-beat, and the path that reaches it bends the last beats),
  weak beats at both ends trimmed.  Serial over frames by nature, so it is numpy (in blocks of
  round(P/2) frames, which cannot link to each other: ``beat_programme``).
* ``beat_phase``: (t − b_i)/(b_(i+1) − b_i) between consecutive beats, extrapolated with the period
  before the first and after the last beat, in [0, 1).

Two paths run the *same* kernels: ``analyze`` (one launch per kernel over every frame of a clip)
and ``FeatureStream`` (the live path: blocks of complete hops as samples arrive).  Per-frame
arithmetic and the order of every serial loop are the same, and the state that crosses a block
(previous magnitude row, smoothing state, the onset columns' rings, scale and last onset) lives
in fields, so a file fed chunk by chunk gives bitwise the same rows and onsets as ``analyze``.
The STFT layout is fixed per arch for both paths ("frame" on cpu, "stage" on GPUs).
No kernel uses float atomics or float64 unless the runtime's precision is f64, so every kernel
runs on cpu, cuda and vulkan.  ``features_reference`` is the plain numpy version of every kernel
feature (tests compare the two).
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations at definition

import math
from dataclasses import dataclass, field, fields

import numpy as np
import taichi as ti

from .runtime import data_oriented
from sim import fourier, runtime

VALUE_NAMES = ("rms", "centroid", "flux", "onset", "beat", "beat_phase",
               "band:K", "band_raw:K", "band_onset:K", "band_flux:K")
TEMPO_PRIOR_BPM = 120.0          # centre of the tempo prior
TEMPO_PRIOR_OCTAVES = 1.4        # its width (std of log2 tempo), Ellis 2007
BEAT_TIGHTNESS = 100.0           # α of the DP: how strongly beats keep the period
LIVE_TEMPO_WINDOW = 8.0          # [s] envelope the live tempo looks at
LIVE_TEMPO_EVERY = 1.0           # [s] how often the live tempo is re-estimated
NO_ONSET = -(1 << 30)            # "no previous onset" frame index
ENVELOPE_SMOOTHING = np.exp(-0.5 * np.arange(-3, 4) ** 2)   # σ = 1 frame, before the autocorrelation
MIN_PERIODICITY = 0.1            # r(ℓ)/r(0) below this: no tempo (a held chord: 0.02, clicks: 0.8)
TEMPO_HARMONICS = 4              # K: the comb scores a lag ℓ by r at ℓ, 2ℓ, …, Kℓ
LEVEL_PERIODICITY = 0.05         # r/r(0) an octave relative of the comb's lag needs to count as a metrical level
OCTAVE_TOLERANCE = 0.05          # … within this fraction (≥ 1 lag) of 2^k times that lag


# --------------------------------------------------------------------------------------
# configuration and the host-side plan derived from it
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FeatureConfig:
    """How features are computed; times in seconds, frequencies in Hz, windows in hops."""
    frame_size: int = 1024                # N: STFT frame [samples]
    hop: int = 512                        # [samples] between frames
    window: str = "hann"                  # "hann" | "rect"
    bands: int = 8                        # B log-spaced bands (ignored when band_edges is given)
    fmin: float = 30.0                    # [Hz] lowest band edge
    fmax: float | None = None             # [Hz] highest band edge; None: min(16 kHz, sr/2)
    band_edges: tuple | None = None       # [Hz] explicit increasing edges (B + 1), override the above
    attack: float = 0.01                  # [s] band_smooth time constant while rising
    decay: float = 0.2                    # [s] band_smooth time constant while falling
    onset_threshold: float = 0.1          # δ = threshold × the column's decaying maximum
    refractory: float = 0.1               # [s] minimum time between onsets of one column
    tempo_min: float = 60.0               # [BPM]
    tempo_max: float = 200.0              # [BPM]
    compression: float = 100.0            # γ of c = log(1 + γ a); 0: flux on linear amplitude
    pre_max: int = 3                      # [hops] onset must be the max over [d − pre_max, d + post_max]
    post_max: int = 2                     # [hops] look-ahead of the max, ≤ 2
    pre_avg: int = 10                     # [hops] and ≥ mean over [d − pre_avg, d + post_avg] + δ
    post_avg: int = 2                     # [hops] look-ahead of the mean, ≤ 2
    peak_memory: float = 3.0              # [s] time constant of the decaying maximum that scales δ
    onset_floor: float = -40.0            # [dBFS] an onset's flux must be at least that of a sinusoid of
                                          # this amplitude appearing from silence (−inf: no floor)

    def __post_init__(self):
        if self.band_edges is not None and not isinstance(self.band_edges, tuple):
            try:
                object.__setattr__(self, "band_edges", tuple(float(e) for e in self.band_edges))
            except (TypeError, ValueError):
                raise ValueError(f"band_edges must be a list of frequencies in Hz (got {self.band_edges!r})") from None

    def validate(self, sample_rate: float | None = None) -> "FeatureConfig":
        """Raise ValueError naming the field for a value the features cannot use; returns self."""
        def need(ok: bool, name: str, what: str):
            if not ok:
                raise ValueError(f"{name} must be {what} (got {getattr(self, name)!r})")

        def integer(name: str, lo: int, hi: int | None = None):
            v = getattr(self, name)
            ok = isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo and (hi is None or v <= hi)
            need(ok, name, f"an integer >= {lo}" + (f" and <= {hi}" if hi is not None else ""))

        def positive(name: str, allow_zero: bool = False):
            v = getattr(self, name)
            ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and math.isfinite(v)
            need(ok and (v >= 0 if allow_zero else v > 0), name, "a finite number " + (">= 0" if allow_zero else "> 0"))

        integer("frame_size", 2)
        integer("hop", 1)
        need(self.window in fourier.WINDOWS, "window", f"one of {', '.join(fourier.WINDOWS)}")
        integer("bands", 1)
        positive("fmin")
        if self.fmax is not None:
            positive("fmax")
            need(self.fmax > self.fmin, "fmax", f"> fmin = {self.fmin}")
        if self.band_edges is not None:
            e = np.asarray(self.band_edges, np.float64)
            need(e.ndim == 1 and e.size >= 2 and np.all(np.isfinite(e)) and np.all(e >= 0) and np.all(np.diff(e) > 0),
                 "band_edges", "at least two increasing frequencies >= 0 in Hz")
        positive("attack")
        positive("decay")
        positive("onset_threshold", allow_zero=True)
        positive("refractory", allow_zero=True)
        positive("tempo_min")
        positive("tempo_max")
        need(self.tempo_max > self.tempo_min, "tempo_max", f"> tempo_min = {self.tempo_min}")
        positive("compression", allow_zero=True)
        integer("pre_max", 0)
        integer("post_max", 0, 2)
        integer("pre_avg", 0)
        integer("post_avg", 0, 2)
        positive("peak_memory")
        need(isinstance(self.onset_floor, (int, float, np.integer, np.floating)) and not isinstance(self.onset_floor, bool)
             and not math.isnan(self.onset_floor) and self.onset_floor < math.inf, "onset_floor",
             "a level in dBFS (a number; -inf: no floor)")
        if sample_rate is not None:
            if not (isinstance(sample_rate, (int, float, np.integer, np.floating)) and math.isfinite(sample_rate)
                    and sample_rate > 0):
                raise ValueError(f"sample_rate must be a number > 0 (got {sample_rate!r})")
            nyquist = 0.5 * float(sample_rate)
            if self.band_edges is None:             # (explicit edges above sr/2 just give empty bands)
                if self.fmax is not None and self.fmax > nyquist:
                    raise ValueError(f"fmax must be <= sample_rate/2 = {nyquist:g} Hz (got {self.fmax!r})")
                top = min(16000.0, nyquist) if self.fmax is None else self.fmax
                if self.fmin >= top:
                    raise ValueError(f"fmin must be < the top band edge {top:g} Hz (got {self.fmin!r})")
        return self

    def edges(self, sample_rate: float) -> np.ndarray:
        """Band edges [Hz], (B + 1,) float64."""
        if self.band_edges is not None:
            return np.asarray(self.band_edges, np.float64)
        fmax = min(16000.0, 0.5 * float(sample_rate)) if self.fmax is None else float(self.fmax)
        return self.fmin * (fmax / self.fmin) ** (np.arange(self.bands + 1) / self.bands)


@dataclass(frozen=True)
class FeaturePlan:
    """Everything the kernels need from (config, sample rate), computed once on the host in float64."""
    config: FeatureConfig
    sample_rate: float
    band_edges: np.ndarray = field(repr=False)       # [Hz] (B + 1,)
    column_lo: np.ndarray = field(repr=False)        # first bin of column c (0: all bins), (B + 1,)
    column_hi: np.ndarray = field(repr=False)        # one past its last bin, (B + 1,)
    amplitude_scale: float                           # 2/Σw: |X| → sinusoid amplitude
    energy_scale: float                              # 2/(N Σw²): Σ|X|² → mean-square power
    attack_coef: float                               # a = 1 − exp(−hop/(sr·attack))
    decay_coef: float                                # a = 1 − exp(−hop/(sr·decay))
    peak_decay: float                                # ρ = exp(−hop/(sr·peak_memory))
    refractory_frames: int                           # ceil(refractory·sr/hop)
    onset_floor: float                               # flux of a sinusoid at onset_floor dBFS appearing from silence
    lookahead: int                                   # L = max(post_max, post_avg)
    history: int                                     # P = max(pre_max, pre_avg)

    @staticmethod
    def build(config: FeatureConfig, sample_rate: float) -> "FeaturePlan":
        config.validate(sample_rate)
        n, hop, sr = config.frame_size, config.hop, float(sample_rate)
        edges = config.edges(sr)
        freqs = fourier.bin_frequencies(n, sr)
        # bins whose centre lies in [edge_b, edge_b+1): a contiguous run [lo_b, hi_b)
        idx = np.searchsorted(freqs, edges, side="left")
        lo = np.r_[0, idx[:-1]].astype(np.int32)
        hi = np.r_[freqs.size, idx[1:]].astype(np.int32)
        w = fourier.window_values(config.window, n)
        coef = (lambda tau: 1.0 - math.exp(-hop / (sr * tau)))
        return FeaturePlan(
            config=config, sample_rate=sr, band_edges=edges, column_lo=lo, column_hi=hi,
            amplitude_scale=2.0 / float(w.sum()), energy_scale=2.0 / (n * float((w * w).sum())),
            attack_coef=coef(config.attack), decay_coef=coef(config.decay),
            peak_decay=math.exp(-hop / (sr * config.peak_memory)),
            refractory_frames=int(math.ceil(config.refractory * sr / hop - 1e-9)),
            onset_floor=sinusoid_flux(config, 10.0 ** (config.onset_floor / 20.0)),
            lookahead=max(config.post_max, config.post_avg), history=max(config.pre_max, config.pre_avg))

    @property
    def bands(self) -> int:
        return self.band_edges.size - 1

    @property
    def frame_rate(self) -> float:
        """Frames per second, sr/hop."""
        return self.sample_rate / self.config.hop

    def frame_times(self, frames: np.ndarray | int) -> np.ndarray:
        """Frame centres [s]: (f·hop + N/2)/sr."""
        f = np.arange(frames) if np.isscalar(frames) else np.asarray(frames)
        return (f * self.config.hop + 0.5 * self.config.frame_size) / self.sample_rate

    def key(self) -> tuple:
        return (self.config, self.sample_rate)


def sinusoid_flux(config: FeatureConfig, amplitude: float) -> float:
    """Flux of a bin-centred sinusoid of ``amplitude`` (1 = full scale) appearing from silence:
    Σ_m c(A |Ŵ_m| / Σw) over the bins its window spectrum Ŵ reaches (c the compression)."""
    if amplitude <= 0:
        return 0.0
    w = fourier.window_values(config.window, config.frame_size)
    lobe = amplitude * np.abs(np.fft.fft(w)) / w.sum()          # a at k0 + m, m = 0 … N−1 (periodic)
    lobe = lobe[lobe > 1e-12 * amplitude]                        # Hann: A, A/2, A/2; rect: A
    c = np.log1p(config.compression * lobe) if config.compression > 0 else lobe
    return float(c.sum())


def stft_layout() -> str:
    """The STFT layout both paths use (fixed so they run the same FFT code): "frame" on cpu, else "stage"."""
    return "frame" if runtime.current().arch == "cpu" else "stage"


# --------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------

@data_oriented
class FeatureKernels:
    """Feature fields for blocks of up to ``capacity`` frames, allocated once, and their kernels.

    ``run(magnitude, samples, frames, frame_base, valid_samples, final)`` computes the features of
    frames 0 … frames−1 of ``magnitude`` (a FourierTransform's ``bin_magnitude``) and advances the
    onset columns; the state that links one block to the next stays in fields (``reset()`` zeroes it).
    Columns: 0 = the mix (all bins), 1 + b = band b.
    """

    def __init__(self, capacity: int, plan: FeaturePlan, real=None):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1 (got {capacity})")
        cfg = plan.config
        self.plan = plan
        self.real = runtime.current().real if real is None else real
        self.np_real = np.float64 if self.real == ti.f64 else np.float32
        self.capacity = int(capacity)
        self.frame_size, self.hop = cfg.frame_size, cfg.hop
        self.bins = cfg.frame_size // 2 + 1
        self.bands = plan.bands
        self.columns = self.bands + 1
        self.lookahead, self.history = plan.lookahead, plan.history
        self.ring = plan.lookahead + plan.history + 1          # frames an onset decision can see
        self.events = self.capacity + self.lookahead + 1       # decisions per run, bound
        # compile-time constants (rounded once to the working precision inside the kernels)
        self.gamma = float(cfg.compression)
        self.fold_limit = 2.0 ** 1000 if self.real == ti.f64 else 2.0 ** 100   # see fold
        self.amplitude_scale, self.energy_scale = plan.amplitude_scale, plan.energy_scale
        self.attack_coef, self.decay_coef, self.peak_decay = plan.attack_coef, plan.decay_coef, plan.peak_decay
        self.threshold = float(cfg.onset_threshold)
        self.refractory_frames = int(plan.refractory_frames)
        self.onset_floor = float(plan.onset_floor)
        self.pre_max, self.post_max, self.pre_avg, self.post_avg = cfg.pre_max, cfg.post_max, cfg.pre_avg, cfg.post_avg
        K, C, B = self.capacity, self.columns, self.bands
        # one row of outputs per frame of a block, (K, width): read back with one copy
        self.row_rms, self.row_centroid = 0, 1                   # [-], [Hz]
        self.row_energy = 2                                      # C entries: mean-square power, column c
        self.row_flux = 2 + C                                    # C entries: Σ max(0, Δc), column c
        self.row_smooth = 2 + 2 * C                              # B entries: band_smooth
        self.row_width = 2 + 2 * C + B
        self.frame_row = ti.field(self.real, (K, self.row_width))          # (K, 2 + 2C + B)
        self.column_bins = ti.field(ti.i32, (C, 2))                        # [first bin, one past last], (C, 2)
        # state carried from block to block
        self.previous_magnitude = ti.field(self.real, self.bins)           # |X| of the frame before the block, (bins,)
        self.smooth_state = ti.field(self.real, B)                         # y of the last frame, (B,)
        self.peak_state = ti.field(self.real, C)                           # decaying max p, (C,)
        self.last_onset = ti.field(ti.i32, C)                              # frame of the last onset, (C,)
        self.ring_value = ti.field(self.real, (C, self.ring))              # x_f at f mod ring, (C, ring)
        self.ring_peak = ti.field(self.real, (C, self.ring))               # p_f at f mod ring, (C, ring)
        # onsets decided in a run: [frame, frame whose arrival decided it (−1: final flush)], strength x/p
        self.event_count = ti.field(ti.i32, C)                             # (C,)
        self.event_frame = ti.field(ti.i32, (C, self.events, 2))           # (C, E, 2)
        self.event_strength = ti.field(self.real, (C, self.events))        # (C, E)
        self.bin_hz = plan.sample_rate / cfg.frame_size                    # [Hz] f_k = k · bin_hz
        # host buffers the export kernel fills in one launch (on cpu it writes them in place): the rows,
        # then per column the strengths; per column [count, frames (E), deciding frames (E)]
        self.real_out = np.zeros(K * self.row_width + C * self.events, self.np_real)
        self.int_out = np.zeros(C * (1 + 2 * self.events), np.int32)
        self.column_bins.from_numpy(np.stack([plan.column_lo, plan.column_hi], axis=1).astype(np.int32))
        self.reset()

    # ---- math --------------------------------------------------------------------------

    @ti.func
    def rise(self, magnitude, previous):
        """One bin's share of the flux Σ max(0, c − c_prev), c = log(1 + γ a), a = |X|·2/Σw, as a pair
        [numerator, denominator].

        γ > 0: [max(x, x_prev), x_prev], x = 1 + γa ≥ 1: the log of their ratio is the bin's rise (0
        where x does not rise: the two are equal).  A column multiplies the numerators and the
        denominators (``gather``) and takes the log of the two products' ratio once (``flux_of``), so
        a frame costs four multiplications per bin and a log per column instead of a log per rising bin
        (libm's logf, ~13 ns, was most of the kernel) or a division per bin.  γ = 0: [max(0, a − b), 1],
        the linear rise, summed."""
        a = magnitude * ti.cast(self.amplitude_scale, self.real)
        b = previous * ti.cast(self.amplitude_scale, self.real)
        result = ti.Vector([ti.max(a - b, 0.0), 1.0], dt=self.real)
        if ti.static(self.gamma > 0):
            gamma = ti.cast(self.gamma, self.real)
            x_prev = 1.0 + gamma * b
            result = ti.Vector([ti.max(1.0 + gamma * a, x_prev), x_prev], dt=self.real)
        return result

    @ti.func
    def fold(self, acc, num, den):
        """acc[3:6] = [P_num, P_den, s] (the flux is s + log(P_num / P_den)) times the factor num/den ≥ 1.

        P_den ≤ P_num (each factor has den ≤ num, both ≥ 1).  Where P_num·num would pass 2^100 (f32) /
        2^1000 (f64; also where it is inf), the products go to s as log(P_num/P_den) + log(num/den)
        and restart at 1, so neither overflows."""
        if ti.static(self.gamma > 0):
            q = acc[3] * num
            if q > ti.cast(self.fold_limit, self.real):
                acc[5] += ti.log(acc[3] / acc[4]) + ti.log(num / den)
                acc[3] = 1.0
                acc[4] = 1.0
            else:
                acc[3] = q
                acc[4] *= den
        else:
            acc[5] += num
        return acc

    @ti.func
    def add_sums(self, acc, magnitude: ti.template(), g, k):
        """Bin k of frame g into a column's sums acc[0:3] = [Σ f_k|X|, Σ|X|, Σ|X|²] (no test: a loop
        of these alone may vectorise)."""
        m = magnitude[g, k]
        acc[0] += ti.cast(k, self.real) * ti.cast(self.bin_hz, self.real) * m
        acc[1] += m
        acc[2] += m * m
        return acc

    @ti.func
    def add_rise(self, acc, magnitude: ti.template(), g, k, fresh):
        """Bin k of frame g's rise factor into acc[3:6] (``fold``)."""
        r = self.bin_rise(magnitude, g, k, fresh)
        return self.fold(acc, r[0], r[1])

    @ti.func
    def gather(self, acc, magnitude: ti.template(), g, k, fresh):
        """Bin k of frame g into a column's acc = [Σ f_k|X|, Σ|X|, Σ|X|², P_num, P_den, s]."""
        return self.add_rise(self.add_sums(acc, magnitude, g, k), magnitude, g, k, fresh)

    @ti.func
    def merge(self, acc, part):
        """A band's accumulator into the mix's: the sums added, the band's factor P_num/P_den folded in."""
        acc[0] += part[0]
        acc[1] += part[1]
        acc[2] += part[2]
        acc[5] += part[5]
        return self.fold(acc, part[3], part[4])

    @ti.func
    def flux_of(self, acc):
        """A column's flux from its accumulator (exactly 0 where no bin rose: P_num = P_den)."""
        result = acc[5]
        if ti.static(self.gamma > 0):
            result += ti.log(acc[3] / acc[4])
        return result

    @ti.func
    def decide(self, c, d, last, count, decided_at):
        """Onset test of frame d of column c with frames ≤ ``last`` known (window clipped to [0, last])."""
        x = self.ring_value[c, d % self.ring]
        is_peak = x > 0 and x >= ti.cast(self.onset_floor, self.real)
        for j in range(ti.max(0, d - self.pre_max), ti.min(last, d + self.post_max) + 1):
            if self.ring_value[c, j % self.ring] > x:
                is_peak = False
        total = ti.cast(0.0, self.real)
        lo = ti.max(0, d - self.pre_avg)
        hi = ti.min(last, d + self.post_avg)
        for j in range(lo, hi + 1):
            total += self.ring_value[c, j % self.ring]
        mean = total / ti.cast(hi - lo + 1, self.real)
        peak = self.ring_peak[c, d % self.ring]
        delta = ti.cast(self.threshold, self.real) * peak
        if is_peak and x >= mean + delta and d - self.last_onset[c] >= self.refractory_frames:
            self.last_onset[c] = d
            self.event_frame[c, count, 0] = d
            self.event_frame[c, count, 1] = decided_at
            self.event_strength[c, count] = x / peak
            count += 1
        return count

    # ---- kernels (one top-level parallel loop each) ------------------------------------

    @ti.func
    def bin_rise(self, magnitude: ti.template(), g, k, fresh):
        """Bin k of frame g's rise [numerator, denominator] (``rise``); the frame before frame g is row
        g − 1 (for g = 0 the previous block's last frame; zeros where ``fresh``, a new clip, as after
        ``reset``)."""
        previous = ti.select(fresh != 0, 0.0, self.previous_magnitude[k])
        if g > 0:
            previous = magnitude[g - 1, k]
        return self.rise(magnitude[g, k], previous)

    @ti.kernel
    def frame_kernel(self, magnitude: ti.template(), samples: ti.template(), frames: ti.i32, valid: ti.i32,
                     fresh: ti.i32):
        """One thread per frame: rms of the raw samples; then one pass over the bins for the centroid and,
        per column (0 = all bins, 1 + b = band b), the energy (2/(NΣw²))·Σ|X|² and the flux
        Σ max(0, c_fk − c_(f−1)k).  The bands are consecutive runs of bins, so each bin is read once and
        added to its band (or, outside the bands, to the mix); each band's sums then go to the mix."""
        for g in range(frames):
            square = ti.cast(0.0, self.real)
            start = g * self.hop                        # the samples the frame has (zeros past the end add
            for t in range(ti.max(0, ti.min(self.frame_size, valid - start))):   # nothing): no branch or
                v = samples[start + t]                  # select in the body (a branch cost 4×, a select 3×
                square += v * v                         # this loop on cpu: 2.3 → 0.7 ms for 10 s)
            self.frame_row[g, self.row_rms] = ti.sqrt(square / ti.cast(self.frame_size, self.real))
            zero = ti.Vector([0.0, 0.0, 0.0, 1.0, 1.0, 0.0], dt=self.real)
            total = zero                                                    # the mix: all bins
            for k in range(0, self.column_bins[1, 0]):                      # below the first band
                total = self.gather(total, magnitude, g, k, fresh)
            for b in range(self.bands):
                band = zero
                lo = self.column_bins[1 + b, 0]
                hi = self.column_bins[1 + b, 1]
                for k in range(lo, hi):         # the sums: no test in the loop, so LLVM may vectorise it
                    band = self.add_sums(band, magnitude, g, k)
                for k in range(lo, hi):         # the flux factors, with the fold's overflow test
                    band = self.add_rise(band, magnitude, g, k, fresh)
                self.frame_row[g, self.row_energy + 1 + b] = band[2] * ti.cast(self.energy_scale, self.real)
                self.frame_row[g, self.row_flux + 1 + b] = self.flux_of(band)
                total = self.merge(total, band)
            for k in range(self.column_bins[self.bands, 1], self.bins):    # above the last band
                total = self.gather(total, magnitude, g, k, fresh)
            centroid = ti.cast(0.0, self.real)
            if total[1] > 0:
                centroid = total[0] / total[1]
            self.frame_row[g, self.row_centroid] = centroid
            self.frame_row[g, self.row_energy] = total[2] * ti.cast(self.energy_scale, self.real)
            self.frame_row[g, self.row_flux] = self.flux_of(total)

    @ti.kernel
    def column_state_kernel(self, magnitude: ti.template(), frames: ti.i32, frame_base: ti.i32, final: ti.i32,
                            fresh: ti.i32):
        """One thread per column, serial over the block's frames: the column's onsets, and for a band
        column its attack/decay envelope; the mix column also keeps the last magnitude row.

        Onsets: frame f enters the ring with its decaying max p_f = max(x_f, ρ p_(f−1)); frame f − L is
        then decided; ``final`` decides the last L frames with their windows clipped to the end.
        Envelope of band b = c − 1: y = y + a(x − y), a = attack while x > y, else decay.
        """
        for c in range(self.columns):
            if fresh != 0:                                  # a new clip: the column's state as reset_kernel leaves it
                self.reset_column(c)
            if c == 0 and frames > 0:                       # the next block's flux starts from this row
                for k in range(self.bins):
                    self.previous_magnitude[k] = magnitude[frames - 1, k]
            if c > 0:
                y = self.smooth_state[c - 1]
                for g in range(frames):
                    x = self.frame_row[g, self.row_energy + c]
                    a = ti.cast(self.decay_coef, self.real)
                    if x > y:
                        a = ti.cast(self.attack_coef, self.real)
                    y = y + a * (x - y)
                    self.frame_row[g, self.row_smooth + c - 1] = y
                self.smooth_state[c - 1] = y
            count = 0
            peak = self.peak_state[c]
            for g in range(frames):
                f = frame_base + g
                x = self.frame_row[g, self.row_flux + c]
                peak = ti.max(x, ti.cast(self.peak_decay, self.real) * peak)
                self.ring_value[c, f % self.ring] = x
                self.ring_peak[c, f % self.ring] = peak
                d = f - self.lookahead
                if d >= 0:
                    count = self.decide(c, d, f, count, f)
            self.peak_state[c] = peak
            if final != 0:
                total = frame_base + frames
                for d in range(ti.max(0, total - self.lookahead), total):
                    count = self.decide(c, d, total - 1, count, -1)
            self.event_count[c] = count

    @ti.kernel
    def export_kernel(self, frames: ti.i32, real_out: ti.types.ndarray(), int_out: ti.types.ndarray()):
        """The first ``frames`` rows and every column's decided onsets into the host buffers, one
        thread per row and then per column (a to_numpy per field was 0.2–0.4 ms each, most of it
        Python; this is one launch)."""
        W, E = ti.static(self.row_width, self.events)
        for i in range(frames + self.columns):
            if i < frames:
                for j in range(W):
                    real_out[i * W + j] = self.frame_row[i, j]
            else:
                c = i - frames
                count = self.event_count[c]
                base = c * (1 + 2 * E)
                int_out[base] = count
                for e in range(count):
                    int_out[base + 1 + e] = self.event_frame[c, e, 0]
                    int_out[base + 1 + E + e] = self.event_frame[c, e, 1]
                    real_out[self.capacity * W + c * E + e] = self.event_strength[c, e]

    @ti.func
    def reset_column(self, c):
        """Zero the state of column c that links blocks (the mix's also clears the previous row)."""
        self.peak_state[c] = 0.0
        self.last_onset[c] = NO_ONSET
        self.event_count[c] = 0
        if c > 0:
            self.smooth_state[c - 1] = 0.0
        for j in range(self.ring):
            self.ring_value[c, j] = 0.0
            self.ring_peak[c, j] = 0.0
        if c == 0:
            for k in range(self.bins):
                self.previous_magnitude[k] = 0.0

    @ti.kernel
    def reset_kernel(self):
        """Zero the state that links blocks, one thread per column."""
        for c in range(self.columns):
            self.reset_column(c)

    # ---- launchers ---------------------------------------------------------------------

    def reset(self) -> None:
        """Zero the state that links blocks (a new clip or stream starts)."""
        self.reset_kernel()

    def _check_frames(self, frames: int) -> None:
        if not 0 <= frames <= self.capacity:
            raise ValueError(f"frames must be in 0 … {self.capacity} (got {frames})")

    def run(self, magnitude, samples, frames: int, frame_base: int, valid_samples: int, final: bool,
            fresh: bool = False) -> None:
        """Features of frames 0 … frames−1 of ``magnitude`` (global frame index frame_base + g).
        ``fresh``: a new clip, as if ``reset()`` ran first (without its launch)."""
        self._check_frames(frames)
        self.frame_kernel(magnitude, samples, frames, valid_samples, int(fresh))
        self.column_state_kernel(magnitude, frames, frame_base, 1 if final else 0, int(fresh))

    def results(self, frames: int) -> tuple[dict, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
        """The last run's outputs in one launch (``export_kernel``): (rows, decided).

        rows: the per-frame outputs of the first ``frames`` rows as float64 arrays; decided: per
        column, (frames, strengths, deciding frame or −1) of the onsets the run decided."""
        self._check_frames(frames)
        self.export_kernel(frames, self.real_out, self.int_out)
        W, C, B, E = self.row_width, self.columns, self.bands, self.events
        row = self.real_out[: frames * W].reshape(frames, W).astype(np.float64)
        part = (lambda start, width: np.ascontiguousarray(row[:, start: start + width]))
        rows = {"rms": part(self.row_rms, 1)[:, 0].copy(), "centroid": part(self.row_centroid, 1)[:, 0].copy(),
                "flux": part(self.row_flux, 1)[:, 0].copy(), "band_energy": part(self.row_energy + 1, B),
                "band_onset": part(self.row_flux + 1, B), "band_smooth": part(self.row_smooth, B)}
        ints = self.int_out.reshape(C, 1 + 2 * E)
        strength = self.real_out[self.capacity * W:].reshape(C, E)
        decided = []
        for c in range(C):
            n = int(ints[c, 0])
            decided.append((ints[c, 1: 1 + n].astype(np.int64), strength[c, :n].astype(np.float64),
                            ints[c, 1 + E: 1 + E + n].astype(np.int64)))
        return rows, decided


# one FeatureKernels per (runtime, frames, plan) for the offline path; ti.init drops them all
_cache: dict = {}


def kernels_for(frames: int, plan: FeaturePlan) -> FeatureKernels:
    rt = runtime.current()
    if _cache.get("runtime") is not rt:
        _cache.clear()
        _cache["runtime"] = rt
    key = (int(frames), plan.key())
    if key not in _cache:
        _cache[key] = FeatureKernels(frames, plan, rt.real)
    return _cache[key]


def transform_frames(transform: fourier.FourierTransform, frames: int, layout: str) -> None:
    """STFT (magnitudes) of frames 0 … frames−1 of ``transform``'s loaded samples only (the live
    path's blocks): the same kernels ``FourierTransform.run`` launches, for fewer frames."""
    transform.run_frames(frames, "auto", layout)


# --------------------------------------------------------------------------------------
# tempo and beats (numpy: serial by nature)
# --------------------------------------------------------------------------------------

def tempo_prior(lag_s: np.ndarray) -> np.ndarray:
    """W = exp(−½ (log2(lag / 0.5 s) / 1.4)²): mild log-Gaussian prior centred on 120 BPM."""
    return np.exp(-0.5 * (np.log2(np.asarray(lag_s) * TEMPO_PRIOR_BPM / 60.0) / TEMPO_PRIOR_OCTAVES) ** 2)


def pulse_comb(r: np.ndarray, lags: np.ndarray, harmonics: int = TEMPO_HARMONICS) -> np.ndarray:
    """S(ℓ) = Σ_{p=1..K} max_{|j − pℓ| ≤ ⌊p/2⌋} r(j) for each lag ℓ (≥ 1), r = 0 past its end.

    An integer lag ℓ stands for the periods ℓ ± ½, whose p-th multiple lies within pℓ ± p/2: the
    tooth takes the best lag there, so a period of 21.5 frames scores its multiples 43, 64.5, 86
    in full.  r is the biased autocorrelation (a sum over the overlap), so a long tooth counts by
    the envelope it has seen."""
    r = np.asarray(r, np.float64)
    lags = np.maximum(np.asarray(lags, np.int64), 1)
    need = harmonics * int(lags.max()) + harmonics // 2 + 1
    padded = np.concatenate([r, np.zeros(max(0, need - r.size))])
    total = np.zeros(lags.size)
    for p in range(1, harmonics + 1):
        h = p // 2
        total += padded[p * lags[None, :] + np.arange(-h, h + 1)[:, None]].max(axis=0)
    return total


def estimate_tempo(envelope: np.ndarray, frame_rate: float, tempo_min: float = 60.0,
                   tempo_max: float = 200.0) -> tuple[float, float]:
    """(tempo [BPM], period [frames]) from the onset envelope's autocorrelation r (module docstring):
    the local maximum of r whose pulse comb S(ℓ) = Σ_p r(pℓ) (``pulse_comb``) × the tempo prior is
    largest, then the metrical level among its octave relatives that the prior prefers;
    (0, 0) when the envelope shows no period in the range: silence, too short, no local maximum of r
    (an envelope without a beat decays from the shortest lag: a sweep, a held chord), or periodicity
    r(ℓ)/r(0) below ``MIN_PERIODICITY``."""
    e = np.asarray(envelope, np.float64)
    if e.size >= 3:                    # Gaussian, σ = 1 frame: a period of 21.5 frames shows as
        e = np.convolve(e, ENVELOPE_SMOOTHING, "same")   # one peak at 21.5, not split over 21 and 22
    x = e - e.mean() if e.size else e
    lag_min, lag_max = 60.0 * frame_rate / tempo_max, 60.0 * frame_rate / tempo_min
    lag_lo = max(1, int(math.ceil(lag_min - 1e-9)))                          # tempo ≤ tempo_max
    lag_hi = min(int(math.floor(lag_max + 1e-9)), x.size - 2)
    if lag_hi < lag_lo or not np.any(x):
        return 0.0, 0.0
    size = 1 << int(math.ceil(math.log2(2 * x.size)))
    spectrum = np.fft.rfft(x, size)
    r = np.fft.irfft(spectrum * np.conj(spectrum), size)[: x.size]          # r(ℓ) = Σ_f x_f x_(f+ℓ)
    if r[0] <= 0:
        return 0.0, 0.0
    lags = np.arange(lag_lo - 1, lag_hi + 2)                                # one lag either side
    lagged = r[np.clip(lags, 0, x.size - 1)]
    score = np.maximum(pulse_comb(r, lags), 0.0) * tempo_prior(np.maximum(lags, 1) / frame_rate)
    inner = lagged[1:-1]
    peak = (inner > 0) & (inner >= lagged[:-2]) & (inner >= lagged[2:])   # local maxima of r in the range
    if not np.any(peak):
        return 0.0, 0.0
    i = int(np.argmax(np.where(peak, score[1:-1], -1.0))) + 1               # the best of them by S × W
    if lagged[i] < MIN_PERIODICITY * r[0]:
        return 0.0, 0.0
    s0, s1, s2 = score[i - 1], score[i], score[i + 1]
    bend = s0 - 2.0 * s1 + s2
    shift = 0.5 * (s0 - s2) / bend if bend < 0 else 0.0
    period = metrical_level(r, lags[1:-1][peak], lags[i] + float(np.clip(shift, -0.5, 0.5)), lag_min, lag_max,
                            frame_rate)
    period = float(np.clip(period, lag_min, lag_max))
    return 60.0 * frame_rate / period, period


def metrical_level(r: np.ndarray, peaks: np.ndarray, period: float, lag_min: float, lag_max: float,
                   frame_rate: float) -> float:
    """The octave relative 2^k · period (k ≠ 0, inside [lag_min, lag_max]) that the tempo prior weights
    most, among those that are metrical levels of the envelope: a local maximum of r (``peaks``) lies
    within ±max(1, OCTAVE_TOLERANCE · 2^k period) lags of it with r ≥ LEVEL_PERIODICITY · r(0);
    ``period`` itself when none is weighted more.  The octave is then a choice of level (the one
    nearest the prior's 120 BPM), not of which level is most periodic (module docstring)."""
    best, weight = period, float(tempo_prior(period / frame_rate))
    peaks = np.asarray(peaks, np.int64)
    strong = peaks[r[peaks] >= LEVEL_PERIODICITY * r[0]]
    octaves = int(math.ceil(math.log2(lag_max / lag_min))) if lag_max > lag_min else 0
    for k in range(-octaves, octaves + 1):
        target = period * 2.0 ** k
        if k == 0 or not lag_min <= target <= lag_max:
            continue
        if not np.any(np.abs(strong - target) <= max(1.0, OCTAVE_TOLERANCE * target)):
            continue
        w = float(tempo_prior(target / frame_rate))
        if w > weight:
            best, weight = target, w
    return best


def track_beats(envelope: np.ndarray, period: float, tightness: float = BEAT_TIGHTNESS) -> np.ndarray:
    """Beat frames by Ellis' dynamic programme (see the module docstring); empty without a period.

    Serial over frames (each frame's best predecessor depends on the previous scores), so numpy,
    in blocks of frames that do not depend on each other (``beat_programme``).
    """
    e = np.asarray(envelope, np.float64)
    if period <= 0 or e.size < 2 or e.std() == 0:
        return np.zeros(0, np.int64)
    span = max(1, int(round(period)))
    gauss = np.exp(-0.5 * (np.arange(-span, span + 1) * 32.0 / period) ** 2)
    local = np.convolve(e / e.std(), gauss, "same")                       # o(f)
    cumulative, backlink = beat_programme(local, period, tightness)
    # last beat: of the strong local maxima of C (above half the median local maximum) within one period
    # of the last one, the best-scoring.  The last one alone may be the clip's final frame or an off-beat,
    # and the path that reaches it bends the beats before it (a groove's last beats 50–100 ms early)
    interior = np.r_[False, (cumulative[1:-1] > cumulative[:-2]) & (cumulative[1:-1] >= cumulative[2:]), False]
    interior[-1] = e.size > 1 and cumulative[-1] > cumulative[-2]
    if not np.any(interior):
        return np.zeros(0, np.int64)
    strong = np.flatnonzero(interior & (cumulative > 0.5 * np.median(cumulative[interior])))
    ends = strong if strong.size else np.flatnonzero(interior)[-1:]
    ends = ends[ends >= ends[-1] - period]
    beats = [int(ends[np.argmax(cumulative[ends])])]
    while backlink[beats[-1]] >= 0:
        beats.append(int(backlink[beats[-1]]))
    beats = np.array(beats[::-1], np.int64)
    # trim weak beats at both ends: smoothed local score at the beats ≤ half its rms
    if beats.size > 2:
        smooth = np.convolve(local[beats], np.hanning(5)[1:-1], "same")
        threshold = 0.5 * math.sqrt(float(np.mean(smooth ** 2)))
        keep = np.flatnonzero(smooth > threshold)
        if keep.size:
            beats = beats[keep[0]: keep[-1] + 1]
    return beats


def beat_programme(local: np.ndarray, period: float, tightness: float = BEAT_TIGHTNESS,
                   block: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ellis' DP scores C and back-links: C(f) = o(f) + max_{f−far ≤ j ≤ f−near} [C(j) − α log²((f−j)/P)]
    (0 and no link where no j ≥ 0), near = round(P/2) ≥ 1, far = round(2P) ≥ 2; links only from the
    first frame with o ≥ 1 % of its max on.

    A frame's predecessors lie ≥ near frames back, so the frames of a block of ``near`` (default)
    consecutive frames depend only on earlier blocks: each block is one vectorised gather + argmax
    (its rows are the frame-by-frame loop's candidates, in the same order, summed alike), 861 frames
    in ~86 steps instead of 861 (the loop took ~21 of tempo_and_beats' ~23 ms for 10 s of audio).
    Bitwise equal to ``beat_programme_reference`` (tested)."""
    local = np.asarray(local, np.float64)
    n = local.size
    near, far = max(1, int(round(period / 2))), max(2, int(round(2 * period)))
    offsets = np.arange(far, near - 1, -1)                                # f − j for j = f − far … f − near
    penalty = -tightness * np.log(offsets / period) ** 2
    cumulative = np.zeros(n)
    backlink = np.full(n, -1, np.int64)
    step = near if block is None else max(1, min(int(block), near))
    rows = np.arange(step)
    back = rows[:, None] - offsets[None, :]                               # j − start, ascending per row
    for start in range(0, n, step):
        count = min(step, n - start)
        j = start + back[:count]
        if start >= far:                                                  # every predecessor exists
            candidates = cumulative[j] + penalty
        else:
            candidates = np.where(j >= 0, cumulative[np.maximum(j, 0)] + penalty, -np.inf)
        b = np.argmax(candidates, axis=1)                                 # first best, as the loop's
        best = candidates[rows[:count], b]
        if start < far:
            has = np.isfinite(best)                                       # some j ≥ 0
            best = np.where(has, best, 0.0)
            link = np.where(has, start + rows[:count] - offsets[b], -1)
        else:
            link = start + rows[:count] - offsets[b]
        cumulative[start:start + count] = local[start:start + count] + best
        backlink[start:start + count] = link
    strong = np.flatnonzero(local >= 0.01 * local.max())
    backlink[: strong[0] if strong.size else n] = -1                      # links start at the first strong frame
    return cumulative, backlink


def beat_programme_reference(local: np.ndarray, period: float, tightness: float = BEAT_TIGHTNESS
                             ) -> tuple[np.ndarray, np.ndarray]:
    """``beat_programme`` frame by frame (the plain loop it replaced; the reference for the tests)."""
    local = np.asarray(local, np.float64)
    near, far = max(1, int(round(period / 2))), max(2, int(round(2 * period)))
    offsets = np.arange(far, near - 1, -1)
    penalty = -tightness * np.log(offsets / period) ** 2
    cumulative = np.zeros(local.size)
    backlink = np.full(local.size, -1, np.int64)
    started = False
    floor = 0.01 * local.max()
    for f in range(local.size):
        lo, hi = f - far, f - near                                        # predecessors j ∈ [lo, hi]
        best_score, best_j = 0.0, -1
        if hi >= 0:
            start = max(lo, 0)
            candidates = cumulative[start: hi + 1] + penalty[start - lo:]
            b = int(np.argmax(candidates))
            best_score, best_j = float(candidates[b]), start + b
        cumulative[f] = local[f] + best_score
        if started or local[f] >= floor:
            backlink[f] = best_j
            started = True
    return cumulative, backlink


def refine_period(beat_times: np.ndarray, period_s: float, tempo_min: float = 0.0,
                  tempo_max: float = math.inf) -> float:
    """Least-squares beat period [s] of the tracked beats when within 10 % of ``period_s`` and of a
    tempo inside [tempo_min, tempo_max], else period_s."""
    if beat_times.size < 4 or period_s <= 0:
        return period_s
    index = np.round((beat_times - beat_times[0]) / period_s)
    if np.unique(index).size < 3:
        return period_s
    fitted = float(np.polyfit(index, beat_times, 1)[0])
    inside = fitted > 0 and tempo_min <= 60.0 / fitted <= tempo_max
    return fitted if inside and abs(fitted - period_s) <= 0.1 * period_s else period_s


def beat_phase(times: np.ndarray, beats: np.ndarray, period_s: float) -> np.ndarray:
    """Phase in [0, 1) of each time between consecutive beats; extrapolated with the period outside."""
    times = np.asarray(times, np.float64)
    phase = np.zeros(times.size)
    if beats.size == 0 or period_s <= 0:
        return phase
    i = np.searchsorted(beats, times, side="right") - 1
    inside = (i >= 0) & (i < beats.size - 1)
    gap = beats[np.minimum(i[inside] + 1, beats.size - 1)] - beats[i[inside]]
    phase[inside] = (times[inside] - beats[i[inside]]) / gap
    before = i < 0
    phase[before] = ((times[before] - beats[0]) / period_s) % 1.0
    after = i >= beats.size - 1
    phase[after] = ((times[after] - beats[-1]) / period_s) % 1.0
    return np.clip(phase, 0.0, np.nextafter(1.0, 0.0))


# --------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------

@dataclass
class Features:
    """Features of one channel, one row per STFT frame (F frames, B bands); times in seconds."""
    sample_rate: float
    hop: int
    frame_size: int
    times: np.ndarray                 # [s] frame centres (f·hop + N/2)/sr, (F,)
    rms: np.ndarray                   # [-] (F,)
    centroid: np.ndarray              # [Hz] (F,)
    flux: np.ndarray                  # Σ max(0, Δc), (F,)
    band_edges: np.ndarray            # [Hz] (B + 1,)
    band_energy: np.ndarray           # [-] mean-square power per band, (F, B)
    band_smooth: np.ndarray           # [-] attack/decay-smoothed band_energy, (F, B)
    onset_strength: np.ndarray        # = flux, (F,)
    band_onset: np.ndarray            # per-band flux, (F, B)
    onsets: np.ndarray                # [s] onset times of the mix, (n,)
    onset_strengths: np.ndarray       # (0, 1] per onset, (n,)
    band_onsets: list                 # [s] per band, B arrays
    band_onset_strengths: list        # (0, 1] per band onset, B arrays
    tempo_bpm: float                  # [BPM], 0 when none was found
    beats: np.ndarray                 # [s] (m,)
    beat_phase: np.ndarray            # [0, 1) (F,)
    onset_frames: np.ndarray = None   # frame index of each onset, (n,)
    band_onset_frames: list = None    # per band, B arrays
    beat_frames: np.ndarray = None    # frame index of each beat, (m,)

    @property
    def frames(self) -> int:
        return int(self.times.size)

    @property
    def bands(self) -> int:
        return int(self.band_edges.size - 1)

    def value(self, name: str) -> np.ndarray:
        """One feature per frame, (F,) float64: "rms", "centroid", "flux", "onset" (onset strength at
        onset frames, else 0), "beat" (1 at beat frames, else 0), "beat_phase", "band:K" (smoothed
        band energy), "band_raw:K" (band energy), "band_onset:K" (band K's onset strengths at its
        onset frames, else 0), "band_flux:K" (band K's flux).  KeyError for an unknown name,
        ValueError for a bad band K."""
        if not isinstance(name, str):
            raise KeyError(f"feature name must be a string (got {name!r})")
        simple = {"rms": self.rms, "centroid": self.centroid, "flux": self.flux, "beat_phase": self.beat_phase}
        if name in simple:
            return np.asarray(simple[name], np.float64).copy()
        if name == "onset":
            return self._pulses(self.onset_frames, self.onset_strengths)
        if name == "beat":
            return self._pulses(self.beat_frames, np.ones(len(self.beat_frames)))
        kind, sep, index = name.partition(":")
        if not sep or kind not in ("band", "band_raw", "band_onset", "band_flux"):
            raise KeyError(f"unknown feature {name!r} (known: {', '.join(VALUE_NAMES)})")
        try:
            k = int(index)
        except ValueError:
            raise ValueError(f"feature {name!r}: band index must be an integer 0 … {self.bands - 1}") from None
        if not 0 <= k < self.bands:
            raise ValueError(f"feature {name!r}: band index must be 0 … {self.bands - 1} ({self.bands} bands)")
        if kind == "band":
            return self.band_smooth[:, k].astype(np.float64, copy=True)
        if kind == "band_raw":
            return self.band_energy[:, k].astype(np.float64, copy=True)
        if kind == "band_flux":
            return self.band_onset[:, k].astype(np.float64, copy=True)
        return self._pulses(self.band_onset_frames[k], self.band_onset_strengths[k])

    def _pulses(self, frames, values) -> np.ndarray:
        out = np.zeros(self.frames)
        frames = np.asarray(frames, np.int64)
        ok = (frames >= 0) & (frames < self.frames)
        out[frames[ok]] = np.asarray(values, np.float64)[ok]
        return out

    def to_json(self) -> dict:
        """Every field as plain Python numbers and lists (json.dumps-ready)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                out[f.name] = v.tolist()
            elif isinstance(v, list):
                out[f.name] = [np.asarray(a).tolist() for a in v]
            elif isinstance(v, (np.floating, np.integer)):
                out[f.name] = v.item()
            else:
                out[f.name] = v
        return out


def _assemble(plan: FeaturePlan, rows: dict, picks: list, tempo_bpm: float, beat_frames: np.ndarray,
              beats: np.ndarray, phase: np.ndarray) -> Features:
    frames = rows["rms"].size
    times = plan.frame_times(frames)
    time_of = (lambda f: plan.frame_times(np.asarray(f, np.int64)))
    return Features(
        sample_rate=plan.sample_rate, hop=plan.config.hop, frame_size=plan.config.frame_size, times=times,
        rms=rows["rms"], centroid=rows["centroid"], flux=rows["flux"], band_edges=plan.band_edges.copy(),
        band_energy=rows["band_energy"], band_smooth=rows["band_smooth"], onset_strength=rows["flux"].copy(),
        band_onset=rows["band_onset"], onsets=time_of(picks[0][0]), onset_strengths=picks[0][1],
        band_onsets=[time_of(p[0]) for p in picks[1:]], band_onset_strengths=[p[1] for p in picks[1:]],
        tempo_bpm=float(tempo_bpm), beats=beats, beat_phase=phase, onset_frames=picks[0][0],
        band_onset_frames=[p[0] for p in picks[1:]], beat_frames=beat_frames)


def tempo_and_beats(plan: FeaturePlan, envelope: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Offline (tempo [BPM], beat frames, beat times [s], beat phase (F,)) of an onset envelope."""
    cfg = plan.config
    fr = plan.frame_rate
    _, period = estimate_tempo(envelope, fr, cfg.tempo_min, cfg.tempo_max)
    beat_frames = track_beats(envelope, period)
    beats = plan.frame_times(beat_frames)
    period_s = refine_period(beats, period / fr, cfg.tempo_min, cfg.tempo_max) if period > 0 else 0.0
    tempo = 60.0 / period_s if period_s > 0 else 0.0
    return tempo, beat_frames, beats, beat_phase(plan.frame_times(np.asarray(envelope).size), beats, period_s)


# --------------------------------------------------------------------------------------
# offline path
# --------------------------------------------------------------------------------------

def _mono(samples) -> np.ndarray:
    x = np.asarray(samples, np.float64)
    if x.ndim != 1:
        x = x.reshape(-1) if x.ndim == 2 and 1 in x.shape else x
    if x.ndim != 1:
        raise ValueError(f"samples must be a mono array (n,), got shape {x.shape}; use analyze_channels")
    if x.size == 0:
        raise ValueError("samples must hold at least one sample")
    if not np.all(np.isfinite(x)):
        raise ValueError("samples contain NaN or Inf")
    return x


def analyze(samples: np.ndarray, sample_rate: float, config: FeatureConfig | None = None) -> Features:
    """Features of a mono clip: the STFT (sim.fourier, magnitudes kept on the device) then one launch
    of each feature kernel over every frame; tempo and beats from the onset envelope (numpy)."""
    config = FeatureConfig() if config is None else config
    plan = FeaturePlan.build(config, sample_rate)
    x = _mono(samples)
    transform = fourier.transform_for(x.size, config.frame_size, config.hop, config.window)
    transform.run(x, "auto", stft_layout())
    kernels = kernels_for(transform.frames, plan)
    kernels.run(transform.bin_magnitude, transform.sample_value, transform.frames, 0, x.size, final=True, fresh=True)
    rows, decided = kernels.results(transform.frames)
    picks = [(fr, st) for fr, st, _ in decided]
    tempo, beat_frames, beats, phase = tempo_and_beats(plan, rows["flux"])
    return _assemble(plan, rows, picks, tempo, beat_frames, beats, phase)


def analyze_channels(data: np.ndarray, sample_rate: float, config: FeatureConfig | None = None) -> dict:
    """{"mix": features of the channel mean, "left": channel 0, "right": channel 1} for data (n, C);
    one channel: all three are the mix (the same object).  More than two: left/right are channels 0/1."""
    data = np.asarray(data, np.float64)
    if data.ndim == 1:
        data = data[:, None]
    if data.ndim != 2 or data.shape[1] < 1:
        raise ValueError(f"data must be (n, channels), got shape {data.shape}")
    mix = analyze(data.mean(axis=1) if data.shape[1] > 1 else data[:, 0], sample_rate, config)
    if data.shape[1] == 1:
        return {"mix": mix, "left": mix, "right": mix}
    return {"mix": mix, "left": analyze(data[:, 0], sample_rate, config),
            "right": analyze(data[:, 1], sample_rate, config)}


# --------------------------------------------------------------------------------------
# live path
# --------------------------------------------------------------------------------------

@dataclass
class OnsetEvent:
    """An onset the stream decided: column 0 = mix, 1 + b = band b."""
    column: int
    frame: int
    time: float                       # [s] frame centre
    strength: float                   # (0, 1]
    decided_at: int                   # samples pushed when it could be decided (its last look-ahead frame)


@dataclass
class FeatureRows:
    """What one ``push`` / ``finish`` completed: rows of frames ``frames`` and the onsets decided."""
    frames: np.ndarray                # global frame indices, (r,)
    times: np.ndarray                 # [s] (r,)
    rms: np.ndarray
    centroid: np.ndarray
    flux: np.ndarray
    band_energy: np.ndarray           # (r, B)
    band_smooth: np.ndarray           # (r, B)
    band_onset: np.ndarray            # (r, B)
    beat_phase: np.ndarray            # live phase, (r,)
    onsets: list                      # OnsetEvent, in decision order
    beats: np.ndarray                 # [s] live beats passed in these rows
    tempo_bpm: float                  # current live estimate (0: none yet)

    @property
    def onset_strength(self) -> np.ndarray:
        return self.flux


class FeatureStream:
    """Live features: ``push`` any number of samples, get the rows of the hops they complete.

    The same ``FeatureKernels`` as ``analyze`` run on blocks of up to ``block_frames`` complete
    frames (a FourierTransform of N + (block_frames − 1)·hop samples, filled from the unconsumed
    tail of the input, fewer than N + hop samples), so rows and onsets equal ``analyze()``'s bitwise.
    An onset is decided once its L ≤ 2 look-ahead frames are complete (``OnsetEvent.decided_at``).
    ``finish()`` runs the zero-padded last frames and decides the remaining onsets.

    Tempo and beats live: every ``LIVE_TEMPO_EVERY`` s the tempo is re-estimated from the last
    ``LIVE_TEMPO_WINDOW`` s of the envelope (``estimate_tempo``), its beat phase is the comb offset
    that collects the most envelope, and beats are predicted forward from it as frames arrive.
    Causal, so it differs from the offline DP (which sees the whole file both ways).

    Every row is kept for ``features()`` (~20 KB per second of audio); ``keep_rows=False`` keeps
    only the onset events, for long live sessions.  ``reset()`` starts over without recompiling.
    """

    def __init__(self, config: FeatureConfig | None = None, sample_rate: float = 44100, block_frames: int = 16,
                 keep_rows: bool = True):
        self.config = FeatureConfig() if config is None else config
        self.keep_rows = bool(keep_rows)            # False: a long live session keeps only the onsets
        self.plan = FeaturePlan.build(self.config, sample_rate)
        if int(block_frames) != block_frames or block_frames < 1:
            raise ValueError(f"block_frames must be an integer >= 1 (got {block_frames!r})")
        cfg = self.config
        self.block_frames = int(block_frames)
        self.block_samples = cfg.frame_size + (self.block_frames - 1) * cfg.hop
        rt = runtime.current()
        self.transform = fourier.FourierTransform(self.block_samples, cfg.frame_size, cfg.hop, cfg.window, rt.real)
        self.kernels = FeatureKernels(self.block_frames, self.plan, rt.real)
        self.layout = stft_layout()
        self._staging = np.zeros(self.block_samples, self.transform.np_real)
        self.reset()

    def reset(self) -> None:
        """Start a new stream with the same fields and compiled kernels (no samples, no state)."""
        self.kernels.reset()
        self._tail = np.zeros(0)                       # input from sample frames_done·hop on
        self.samples_pushed = 0
        self.frames_done = 0
        self.finished = False
        self.events: list[OnsetEvent] = []
        self._rows: list[dict] = []
        self._envelope: list[float] = []
        self._tempo_bpm, self._period = 0.0, 0.0       # live estimate, period in frames
        self._tempo_at = 0                             # frame of the last estimate
        self._next_beat = None                         # predicted frame (float) of the next beat
        self._last_beat = None
        self._beat_frames: list[float] = []

    # ---- input -------------------------------------------------------------------------

    def push(self, chunk) -> FeatureRows:
        """Add samples (any count); returns the rows of the frames they complete."""
        if self.finished:
            raise RuntimeError("FeatureStream.push after finish()")
        x = np.asarray(chunk, np.float64).reshape(-1)
        if not np.all(np.isfinite(x)):
            raise ValueError("chunk contains NaN or Inf")
        self._tail = np.concatenate([self._tail, x])
        self.samples_pushed += x.size
        n, hop = self.config.frame_size, self.config.hop
        out = []
        while self._tail.size >= n:
            frames = min(self.block_frames, 1 + (self._tail.size - n) // hop)
            out.append(self._block(self._tail[: n + (frames - 1) * hop], frames, final=False))
            self._tail = self._tail[frames * hop:]
        return self._merge(out)

    def finish(self) -> FeatureRows:
        """Run the zero-padded last frames (as ``analyze`` frames the clip) and decide every onset left."""
        if self.finished:
            return self._merge([])
        self.finished = True
        n, hop = self.config.frame_size, self.config.hop
        total = fourier.frame_count(self.samples_pushed, n, hop) if self.samples_pushed else 0
        out = []
        remaining = total - self.frames_done
        if remaining <= 0:
            out.append(self._block(np.zeros(0), 0, final=True))
        while remaining > 0:
            frames = min(self.block_frames, remaining)
            out.append(self._block(self._tail[: n + (frames - 1) * hop], frames, final=frames == remaining))
            self._tail = self._tail[frames * hop:]
            remaining -= frames
        return self._merge(out)

    # ---- blocks ------------------------------------------------------------------------

    def _block(self, samples: np.ndarray, frames: int, final: bool) -> dict:
        self._staging[:] = 0
        self._staging[: samples.size] = samples
        if frames > 0:
            self.transform.load(self._staging)
            transform_frames(self.transform, frames, self.layout)
        # valid = the real samples of the block (the rest is zeros): the rms loop then has the trip
        # count analyze() gives the same frame, so the two sum alike (bitwise)
        self.kernels.run(self.transform.bin_magnitude, self.transform.sample_value, frames, self.frames_done,
                         samples.size, final)
        rows, decided = self.kernels.results(frames)
        rows["frames"] = np.arange(self.frames_done, self.frames_done + frames)
        self.frames_done += frames
        events = []
        n, hop = self.config.frame_size, self.config.hop
        for c, (fr, st, dec) in enumerate(decided):
            for f, s, d in zip(fr.tolist(), st.tolist(), dec.tolist()):
                at = self.samples_pushed if d < 0 else min(d * hop + n, self.samples_pushed)
                events.append(OnsetEvent(c, f, float(self.plan.frame_times(np.array([f]))[0]), s, int(at)))
        events.sort(key=lambda e: (e.decided_at, e.column, e.frame))
        self.events.extend(events)
        rows["onsets"] = events
        self._live_tempo(rows)
        if self.keep_rows:
            self._rows.append(rows)
        return rows

    def _live_tempo(self, rows: dict) -> None:
        """Running tempo and predicted beats for the block's rows (see the class docstring)."""
        fr = self.plan.frame_rate
        cfg = self.config
        self._envelope.extend(rows["flux"].tolist())
        window = int(LIVE_TEMPO_WINDOW * fr)
        if len(self._envelope) > 2 * window + self.block_frames:
            del self._envelope[: len(self._envelope) - window - self.block_frames]
        phases, beats = [], []
        for f in rows["frames"].tolist():
            if f - self._tempo_at >= LIVE_TEMPO_EVERY * fr and f + 1 >= 60.0 * fr / cfg.tempo_min * 2:
                self._estimate(f)
            if self._next_beat is not None and f + 0.5 >= self._next_beat:
                beats.append(self._next_beat)
                self._last_beat = self._next_beat
                self._next_beat += self._period
            if self._last_beat is not None and self._period > 0:
                phases.append(((f - self._last_beat) / self._period) % 1.0)
            else:
                phases.append(0.0)
        self._beat_frames.extend(beats)
        rows["beat_phase"] = np.clip(np.array(phases, np.float64), 0.0, np.nextafter(1.0, 0.0))
        rows["beats"] = (np.array(beats, np.float64) * cfg.hop + 0.5 * cfg.frame_size) / self.plan.sample_rate
        rows["tempo_bpm"] = self._tempo_bpm

    def _estimate(self, f: int) -> None:
        fr = self.plan.frame_rate
        history = np.asarray(self._envelope, np.float64)
        first = self.frames_done - history.size               # global frame of history[0]
        stop = f + 1 - first
        start = max(0, stop - int(LIVE_TEMPO_WINDOW * fr))
        env = history[start:stop]                             # the envelope up to frame f
        base = first + start                                  # global frame of env[0]
        self._tempo_at = f
        bpm, period = estimate_tempo(env, fr, self.config.tempo_min, self.config.tempo_max)
        if period <= 0:
            return
        offsets = np.arange(int(math.ceil(period)))
        teeth = np.arange(0.0, env.size, period)
        score = [env[np.minimum(np.round(o + teeth).astype(np.int64), env.size - 1)].sum() for o in offsets]
        phase = float(offsets[int(np.argmax(score))])
        latest = base + phase + period * math.floor((f - base - phase) / period)   # last comb tooth ≤ f
        candidate = latest + period
        if self._last_beat is not None:
            while candidate < self._last_beat + 0.5 * period:
                candidate += period
        self._tempo_bpm, self._period, self._next_beat = bpm, period, candidate

    def _merge(self, parts: list) -> FeatureRows:
        B = self.plan.bands
        cat = (lambda key, shape: np.concatenate([p[key] for p in parts]) if parts else np.zeros(shape))
        return FeatureRows(
            frames=cat("frames", 0).astype(np.int64), times=self.plan.frame_times(cat("frames", 0).astype(np.int64)),
            rms=cat("rms", 0), centroid=cat("centroid", 0), flux=cat("flux", 0),
            band_energy=cat("band_energy", (0, B)), band_smooth=cat("band_smooth", (0, B)),
            band_onset=cat("band_onset", (0, B)), beat_phase=cat("beat_phase", 0),
            onsets=[e for p in parts for e in p["onsets"]], beats=cat("beats", 0), tempo_bpm=self._tempo_bpm)

    # ---- everything so far -------------------------------------------------------------

    def features(self) -> Features:
        """All rows and onsets so far as ``Features`` (tempo, beats and phase: the live estimates);
        with ``keep_rows=False`` the rows are empty and only onsets, tempo and beats remain."""
        rows = self._merge(self._rows)
        table = {"rms": rows.rms, "centroid": rows.centroid, "flux": rows.flux, "band_energy": rows.band_energy,
                 "band_smooth": rows.band_smooth, "band_onset": rows.band_onset}
        picks = []
        for c in range(self.plan.bands + 1):
            mine = [e for e in self.events if e.column == c]
            picks.append((np.array([e.frame for e in mine], np.int64), np.array([e.strength for e in mine], np.float64)))
        beat_frames = np.array(self._beat_frames, np.float64)
        beats = (beat_frames * self.config.hop + 0.5 * self.config.frame_size) / self.plan.sample_rate
        return _assemble(self.plan, table, picks, self._tempo_bpm, np.round(beat_frames).astype(np.int64),
                         beats, rows.beat_phase)


# --------------------------------------------------------------------------------------
# plain numpy reference of every kernel feature (float64)
# --------------------------------------------------------------------------------------

def pick_reference(values: np.ndarray, plan: FeaturePlan) -> tuple[np.ndarray, np.ndarray]:
    """Onset frames and strengths of one column, the peak-picking rules by plain loops."""
    cfg = plan.config
    x = np.asarray(values, np.float64)
    peak = np.zeros(x.size)
    p = 0.0
    for f in range(x.size):                                  # causal decaying maximum
        p = max(x[f], plan.peak_decay * p)
        peak[f] = p
    frames, strengths, last = [], [], NO_ONSET
    for d in range(x.size):
        lo, hi = max(0, d - cfg.pre_max), min(x.size - 1, d + cfg.post_max)
        mean = x[max(0, d - cfg.pre_avg): min(x.size - 1, d + cfg.post_avg) + 1].mean()
        if (x[d] > 0 and x[d] >= plan.onset_floor and x[d] >= x[lo: hi + 1].max() and x[d] >= mean + cfg.onset_threshold * peak[d]
                and d - last >= plan.refractory_frames):
            frames.append(d)
            strengths.append(x[d] / peak[d])
            last = d
    return np.array(frames, np.int64), np.array(strengths, np.float64)


def features_reference(samples: np.ndarray, sample_rate: float, config: FeatureConfig | None = None,
                       magnitudes: np.ndarray | None = None) -> dict:
    """Every kernel feature in float64 numpy: rms, centroid, flux, band_energy, band_smooth, band_onset,
    and per column (0 = mix, 1 + b = band b) the onset (frames, strengths).  ``magnitudes`` (F, bins)
    replaces numpy's STFT (to compare the feature arithmetic alone)."""
    config = FeatureConfig() if config is None else config
    plan = FeaturePlan.build(config, sample_rate)
    n, hop = config.frame_size, config.hop
    x = np.asarray(samples, np.float64).reshape(-1)
    if magnitudes is None:
        magnitudes = np.abs(fourier.spectrum_reference(x, n, hop, config.window))
    mag = np.asarray(magnitudes, np.float64)
    raw = fourier.frames_reference(x, n, hop, "rect")                       # un-windowed frames
    rms = np.sqrt((raw ** 2).mean(axis=1))
    freqs = fourier.bin_frequencies(n, sample_rate)
    total = mag.sum(axis=1)
    centroid = np.where(total > 0, (mag @ freqs) / np.where(total > 0, total, 1.0), 0.0)
    amplitude = mag * plan.amplitude_scale
    c = np.log1p(config.compression * amplitude) if config.compression > 0 else amplitude
    rise = np.maximum(c - np.vstack([np.zeros(c.shape[1]), c[:-1]]), 0.0)
    B = plan.bands
    band_energy = np.zeros((mag.shape[0], B))
    band_onset = np.zeros((mag.shape[0], B))
    for b in range(B):
        lo, hi = plan.column_lo[b + 1], plan.column_hi[b + 1]
        band_energy[:, b] = (mag[:, lo:hi] ** 2).sum(axis=1) * plan.energy_scale
        band_onset[:, b] = rise[:, lo:hi].sum(axis=1)
    band_smooth = np.zeros_like(band_energy)
    y = np.zeros(B)
    for f in range(mag.shape[0]):
        a = np.where(band_energy[f] > y, plan.attack_coef, plan.decay_coef)
        y = y + a * (band_energy[f] - y)
        band_smooth[f] = y
    flux = rise.sum(axis=1)
    picks = [pick_reference(flux, plan)] + [pick_reference(band_onset[:, b], plan) for b in range(B)]
    return {"rms": rms, "centroid": centroid, "flux": flux, "band_energy": band_energy, "band_smooth": band_smooth,
            "band_onset": band_onset, "picks": picks, "band_edges": plan.band_edges, "times": plan.frame_times(mag.shape[0])}
