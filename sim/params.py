"""Spectra → initial particle states: the paper's parameter table (§4.2) and a spectral mapping.

Pipeline of ``audio_particles`` (the World builder's entry point):

1. ``sim.fourier.spectrogram``: |X_fk| for every frame f and bin k (Taichi kernels).
2. ``select_bins``: which bins become particles.  ``count`` particles are drawn from the
   spectrogram with probability proportional to bin energy |X_fk|² (Parseval: the share of
   the clip's energy), by stratified sampling — draw i lands at u_i = (i + U_i)/count on the
   cumulative energy, U_i ~ U[0,1) from the seed.  So each frame gets its energy's share of
   the particles to within 2 (loud beats emit more, silence emits none), each bin within a
   frame its share, draws come out in frame order (emission times non-decreasing), and the
   result is deterministic for a seed.  A strong bin may emit several particles.
3. ``map_kernel`` (Taichi, one thread per particle; ``map_particles_reference`` is the
   numpy twin): the chosen mapping turns (frame, bin, magnitude) into x, v, m, emit time and
   colour tag.  Every output goes through R, so it lies in its configured range.

R(f, lo, hi) = lo + clamp(f, 0, 1)·(hi − lo)  — the paper prints "min + (f/max − min) + max −
min", which is not bounded; the issue's reading above is.  Readings of the garbled table
and their reasons are in docs/fourier.md; in short, for ``mapping = "paper"``:

  rf     = |X_fk| of the particle's bin     RFMax = max |X_fk| over the clip
  fp     = rf / RFMax                       fp2   = rf / LastRF  (LastRF: previous particle's rf;
                                                                   RFMax for the first one)
  v_x    = R(fp, VMin_x, VMax_x)            (printed "VMax, VMax": a zero-width range)
  v_y    = R((1 + fp − LastRF/RFMax)/2, VMin_y, VMax_y)   (printed "fp − LastRF": mixed units)
  v_z    = R(k/(N/2), VMin_z, VMax_z)       (printed raw "rf": clamps to VMax for every bin)
  x      = R(U, PosMin, PosMax) per axis    mass = R(fp2, MassMin, MassMax)

``mapping = "spectral"`` makes the picture show the sound:

  x along axis 0 = R(log(1+k)/log(1+N/2), PosMin_x, PosMax_x)  (pitch is logarithmic: octaves
                   equally spaced), axes 1, 2 = R(U, …);  tag = k·sample_rate/N [Hz]
  speed fraction s = clamp(1 + 20·log10(rf/RFMax)/60 dB)   (loudness is logarithmic)
  v      = R(s, VMin, VMax) per axis;  mass = R(1 − pitch, MassMin, MassMax) (low notes heavy)

Emission: ``"start"`` — every particle at t = 0 (the paper); ``"stream"`` — frame f's
particles at t = f·hop/sample_rate, so a fountain plays the music in time; ``"onset"`` /
``"beat"`` — a burst per trigger (app.builder picks the frames: ``frame_weight`` gives each
trigger's frame its strength's share of the particles, ``frame_time`` the trigger's time).
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations at definition

import math

import numpy as np
import taichi as ti

from sim import fourier, runtime

MAPPINGS = ("paper", "spectral")
EMITS = ("start", "stream", "onset", "beat")
SPECTRAL_DYNAMIC_RANGE_DB = 60.0     # magnitudes this far below the loudest bin get VMin
LN10 = math.log(10.0)
_MAPPING_ID = {"paper": 0, "spectral": 1}
_EMIT_ID = {"start": 0, "stream": 1, "onset": 1, "beat": 1}   # onset/beat: times replaced after


# --------------------------------------------------------------------------------------
# R and its Taichi twin
# --------------------------------------------------------------------------------------

def R(f, lo, hi):
    """R(f, lo, hi) = lo + clamp(f, 0, 1)·(hi − lo), elementwise (numpy)."""
    f = np.clip(np.asarray(f, np.float64), 0.0, 1.0)
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    return np.clip(lo + f * (hi - lo), np.minimum(lo, hi), np.maximum(lo, hi))


@ti.func
def remap(f, lo, hi):
    """R(f, lo, hi) = lo + clamp(f, 0, 1)·(hi − lo), kept inside [min, max] against rounding."""
    value = lo + ti.math.clamp(f, 0.0, 1.0) * (hi - lo)
    return ti.math.clamp(value, ti.min(lo, hi), ti.max(lo, hi))


# --------------------------------------------------------------------------------------
# which bins become particles
# --------------------------------------------------------------------------------------

def select_bins(magnitude: np.ndarray, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Stratified energy-proportional draw of ``count`` (frame, bin) pairs, in frame order.

    Draw i takes the bin whose cumulative-energy interval holds (i + U_i)/count · E_total;
    bins with zero energy are never drawn.  Returns int64 arrays (count,).
    """
    magnitude = np.asarray(magnitude, np.float64)
    peak = float(magnitude.max()) if magnitude.size else 0.0
    scaled = magnitude / peak if peak > 0 else magnitude       # shares are scale-free; no underflow
    energy = (scaled * scaled).reshape(-1)
    cumulative = np.cumsum(energy)
    total = float(cumulative[-1]) if cumulative.size else 0.0
    if not (total > 0.0 and math.isfinite(total)):
        raise ValueError("the spectrogram has no energy (silent audio): no particles to draw")
    target = (np.arange(count, dtype=np.float64) + rng.random(count)) * (total / count)
    flat = np.minimum(np.searchsorted(cumulative, target, side="right"), energy.size - 1)
    bins = magnitude.shape[1]
    return flat // bins, flat % bins


# --------------------------------------------------------------------------------------
# mapping: Taichi kernel and numpy reference (same formulas)
# --------------------------------------------------------------------------------------
# ranges  (4, 3): position_min, position_max, velocity_min, velocity_max
# scalars (6,):   mass_min, mass_max, rf_max, bin_hz = sr/N, frame_seconds = hop/sr, half = N/2

@ti.func
def log_real(value, log_in_f32: ti.template()):
    """Natural log; in f32 where the backend has no 64-bit log (SPIR-V GLSL.std.450 Log is
    32-bit only, so vulkan + f64).  Pitch and loudness fractions only place particles, so an
    f32 log (relative error ~6e-8) is ample there."""
    result = ti.cast(0.0, float)            # float = the runtime precision
    if ti.static(log_in_f32):
        result = ti.cast(ti.log(ti.cast(value, ti.f32)), float)
    else:
        result = ti.log(value)
    return result


@ti.func
def pitch_fraction(k, half, log_in_f32: ti.template()):
    """log(1 + k) / log(1 + N/2): 0 at DC, 1 at Nyquist, octaves equally spaced."""
    return log_real(1.0 + k, log_in_f32) / log_real(1.0 + half, log_in_f32)


@ti.kernel
def map_kernel(mapping: ti.template(), emit: ti.template(), log_in_f32: ti.template(),
               frame: ti.types.ndarray(ndim=1), bin_index: ti.types.ndarray(ndim=1),
               rf: ti.types.ndarray(ndim=1), rf_last: ti.types.ndarray(ndim=1),
               unit: ti.types.ndarray(ndim=2), ranges: ti.types.ndarray(ndim=2),
               scalars: ti.types.ndarray(ndim=1),
               out_x: ti.types.ndarray(ndim=2), out_v: ti.types.ndarray(ndim=2),
               out_m: ti.types.ndarray(ndim=1), out_emit: ti.types.ndarray(ndim=1),
               out_tag: ti.types.ndarray(ndim=1)):
    """One thread per particle: (frame, bin, magnitude) → x, v, m, emit time, tag."""
    for i in range(frame.shape[0]):
        k = ti.cast(bin_index[i], float)                 # bin index in the runtime precision
        half = scalars[5]
        rf_max = scalars[2]
        fp = rf[i] / rf_max
        if ti.static(mapping == 0):                      # the paper's table (§4.2)
            fp2 = 1.0
            if rf_last[i] > 0:
                fp2 = rf[i] / rf_last[i]
            for c in ti.static(range(3)):
                out_x[i, c] = remap(unit[i, c], ranges[0, c], ranges[1, c])
            out_v[i, 0] = remap(fp, ranges[2, 0], ranges[3, 0])
            out_v[i, 1] = remap(0.5 * (1.0 + fp - rf_last[i] / rf_max), ranges[2, 1], ranges[3, 1])
            out_v[i, 2] = remap(k / half, ranges[2, 2], ranges[3, 2])
            out_m[i] = remap(fp2, scalars[0], scalars[1])
        else:                                            # spectral: the picture shows the sound
            pitch = pitch_fraction(k, half, log_in_f32)
            speed = 0.0
            if fp > 0:
                speed = 1.0 + (20.0 / SPECTRAL_DYNAMIC_RANGE_DB) * log_real(fp, log_in_f32) / LN10
            out_x[i, 0] = remap(pitch, ranges[0, 0], ranges[1, 0])
            for c in ti.static(range(1, 3)):
                out_x[i, c] = remap(unit[i, c], ranges[0, c], ranges[1, c])
            for c in ti.static(range(3)):
                out_v[i, c] = remap(speed, ranges[2, c], ranges[3, c])
            out_m[i] = remap(1.0 - pitch, scalars[0], scalars[1])
        if ti.static(emit == 1):
            out_emit[i] = frame[i] * scalars[4]          # t = f · hop / sample_rate
        else:
            out_emit[i] = 0.0
        out_tag[i] = k * scalars[3]                      # bin frequency [Hz]


def map_particles_reference(mapping: str, emit: str, frame, bin_index, rf, rf_last, unit,
                            ranges, scalars) -> dict:
    """numpy float64 twin of ``map_kernel`` (same formulas, sequential-free vector form)."""
    frame = np.asarray(frame, np.float64)
    k = np.asarray(bin_index, np.float64)
    rf = np.asarray(rf, np.float64)
    rf_last = np.asarray(rf_last, np.float64)
    unit = np.asarray(unit, np.float64)
    ranges = np.asarray(ranges, np.float64)
    mass_min, mass_max, rf_max, bin_hz, frame_seconds, half = (float(s) for s in scalars)
    fp = rf / rf_max
    x = np.empty((k.size, 3))
    v = np.empty((k.size, 3))
    if mapping == "paper":
        fp2 = np.where(rf_last > 0, rf / np.where(rf_last > 0, rf_last, 1.0), 1.0)
        x[:] = R(unit, ranges[0], ranges[1])
        v[:, 0] = R(fp, ranges[2, 0], ranges[3, 0])
        v[:, 1] = R(0.5 * (1.0 + fp - rf_last / rf_max), ranges[2, 1], ranges[3, 1])
        v[:, 2] = R(k / half, ranges[2, 2], ranges[3, 2])
        m = R(fp2, mass_min, mass_max)
    else:
        pitch = np.log1p(k) / np.log1p(half)
        with np.errstate(divide="ignore"):
            speed = np.where(fp > 0, 1.0 + (20.0 / SPECTRAL_DYNAMIC_RANGE_DB) * np.log10(fp), 0.0)
        x[:, 0] = R(pitch, ranges[0, 0], ranges[1, 0])
        x[:, 1:] = R(unit[:, 1:], ranges[0, 1:], ranges[1, 1:])
        v[:] = R(speed[:, None], ranges[2], ranges[3])
        m = R(1.0 - pitch, mass_min, mass_max)
    emit_time = frame * frame_seconds if emit != "start" else np.zeros(k.size)   # onset/beat: replaced after
    return {"x": x, "v": v, "m": m, "emit_time": emit_time, "tag": k * bin_hz}


def map_particles(mapping: str, emit: str, frame, bin_index, rf, rf_last, unit, ranges, scalars) -> dict:
    """Launch ``map_kernel`` in the runtime's precision; outputs float64 numpy."""
    rt = runtime.current()
    np_real = np.float64 if rt.precision == "f64" else np.float32
    log_in_f32 = rt.precision == "f64" and rt.arch == "vulkan"
    n = int(np.asarray(frame).size)
    out = {"x": np.zeros((n, 3), np_real), "v": np.zeros((n, 3), np_real), "m": np.zeros(n, np_real),
           "emit_time": np.zeros(n, np_real), "tag": np.zeros(n, np_real)}
    map_kernel(_MAPPING_ID[mapping], _EMIT_ID[emit], log_in_f32,
               np.ascontiguousarray(frame, np.int32), np.ascontiguousarray(bin_index, np.int32),
               np.ascontiguousarray(rf, np_real), np.ascontiguousarray(rf_last, np_real),
               np.ascontiguousarray(unit, np_real), np.ascontiguousarray(ranges, np_real),
               np.ascontiguousarray(scalars, np_real),
               out["x"], out["v"], out["m"], out["emit_time"], out["tag"])
    return {key: value.astype(np.float64) for key, value in out.items()}


# --------------------------------------------------------------------------------------
# entry point for the World builder
# --------------------------------------------------------------------------------------

def _vector3(spec, name: str) -> np.ndarray:
    value = np.asarray(getattr(spec, name), np.float64).reshape(-1)
    if value.size != 3 or not np.all(np.isfinite(value)):
        raise ValueError(f"{name} must be 3 finite numbers (got {getattr(spec, name)!r})")
    return value


def check_spec(spec) -> None:
    """ValueError naming the attribute for anything ``audio_particles`` cannot map."""
    count = spec.count
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise ValueError(f"count must be an integer >= 1 (got {count!r})")
    fourier.check_framing(spec.frame_size, spec.hop, getattr(spec, "window", "hann"))
    if spec.mapping not in MAPPINGS:
        raise ValueError(f"mapping must be one of {', '.join(MAPPINGS)} (got {spec.mapping!r})")
    if spec.emit not in EMITS:
        raise ValueError(f"emit must be one of {', '.join(EMITS)} (got {spec.emit!r})")
    for name in ("position_min", "position_max", "velocity_min", "velocity_max"):
        _vector3(spec, name)
    for name in ("mass_min", "mass_max"):
        value = float(getattr(spec, name))
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number (got {getattr(spec, name)!r})")


def audio_particles(samples: np.ndarray, sample_rate: int, spec, seed: int,
                    frame_weight: np.ndarray | None = None, frame_time: np.ndarray | None = None) -> dict:
    """Initial particle states from audio: keys x (n,3), v (n,3), m (n,), emit_time (n,)
    non-decreasing, tag (n,) bin frequency [Hz]; float64; n = spec.count; deterministic for
    ``seed``.  A Taichi runtime must be initialised (the transform and mapping run in it).

    ``frame_weight`` (frames,): the share of the particles each frame gets (emit = "onset" /
    "beat": the trigger's strength on its frame, 0 elsewhere) instead of its energy's share;
    bins within a frame are still drawn by energy.  ``frame_time`` (frames,): the emission time
    of each weighted frame's particles (the trigger's time)."""
    check_spec(spec)
    samples = np.asarray(samples, np.float64).reshape(-1)
    if samples.size == 0 or not np.all(np.isfinite(samples)):
        raise ValueError("samples must be a non-empty array of finite numbers")
    frame_size, hop = int(spec.frame_size), int(spec.hop)
    magnitude = fourier.spectrogram(samples, frame_size, hop, getattr(spec, "window", "hann"))
    rng = np.random.default_rng(seed)
    count = int(spec.count)
    drawn = magnitude
    if frame_weight is not None:
        w = np.asarray(frame_weight, np.float64).reshape(-1)
        if w.size != magnitude.shape[0]:
            raise ValueError(f"frame_weight has {w.size} entries for {magnitude.shape[0]} frames")
        scaled = magnitude / max(float(magnitude.max()), 1e-300)
        energy = np.sum(scaled * scaled, axis=1)
        gain = np.where((w > 0) & (energy > 0), np.sqrt(w / np.where(energy > 0, energy, 1.0)), 0.0)
        drawn = scaled * gain[:, None]            # frame f's energy is now w_f: its share of the draws
    frame, bin_index = select_bins(drawn, count, rng)
    rf = magnitude[frame, bin_index]
    rf_max = float(magnitude.max())
    rf_last = np.concatenate([[rf_max], rf[:-1]])      # LastRF; the first particle compares with RFMax
    unit = rng.random((count, 3))
    ranges = np.stack([_vector3(spec, "position_min"), _vector3(spec, "position_max"),
                       _vector3(spec, "velocity_min"), _vector3(spec, "velocity_max")])
    scalars = np.array([float(spec.mass_min), float(spec.mass_max), rf_max,
                        float(sample_rate) / frame_size, hop / float(sample_rate), frame_size / 2.0])
    out = map_particles(spec.mapping, spec.emit, frame, bin_index, rf, rf_last, unit, ranges, scalars)
    if frame_time is not None:
        out["emit_time"] = np.asarray(frame_time, np.float64)[frame]
    return out
