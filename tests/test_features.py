"""sim/features: kernels vs the numpy reference, known answers (clicks, tempi, drums, tones, silence),
the live stream bitwise equal to the offline path, channels, and ``sandbox analyze``.

Runtime: one cpu f32 runtime for the module (``ti.init`` per test would reload every kernel), and
one clip length (6 s at 22.05 kHz) for every offline case, so the STFT and feature kernels are
compiled once; the arch matrix case at the end re-initialises per arch on a tiny clip.

Reference equations (module docstring of sim/features.py): rms = sqrt(Σ s²/N); centroid =
Σ f_k|X_k| / Σ|X_k|; c = log(1 + γ|X|·2/Σw); flux = Σ_k max(0, c_fk − c_(f−1)k); band energy =
(2/(NΣw²)) Σ_{k∈b} |X_k|²; y_f = y_(f−1) + a(x_f − y_(f−1)).
"""
from __future__ import annotations

import functools
import importlib.util
import json

import numpy as np
import pytest
import scipy.signal
import soundfile

from tests.conftest import ARCH_MATRIX, ROOT, runtime_for

SR = 22050
SECONDS = 6.0
N_SAMPLES = int(SR * SECONDS)            # every offline clip has this length (one compile)
U = 2.0 ** -24                           # f32 unit round-off
TOL_S = 0.05                             # ±50 ms for onsets and beats


@pytest.fixture(scope="module")
def rt():
    return runtime_for("cpu", "f32")


@pytest.fixture(scope="module")
def stream(rt):
    """One FeatureStream (default config) for the module, reset before each use."""
    from sim.features import FeatureConfig, FeatureStream
    return FeatureStream(FeatureConfig(), SR, block_frames=16)


# --------------------------------------------------------------------------------------
# signals
# --------------------------------------------------------------------------------------

def click_track(bpm: float, offset: float = 0.25, seed: int = 1, n: int = N_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Noise clicks (64 samples, 10-sample decay) every 60/bpm s from ``offset``; (samples, click times)."""
    rng = np.random.default_rng(seed)
    x = np.zeros(n)
    times = np.arange(offset, n / SR - 0.05, 60.0 / bpm)
    for t in times:
        i = int(round(t * SR))
        x[i:i + 64] += 0.5 * rng.standard_normal(64)[: n - i] * np.exp(-np.arange(64) / 10.0)[: n - i]
    return x, times


def drum_pattern(bpm: float = 110.0, seed: int = 7):
    """Kick (decaying 60 Hz sine) on 1 and 3, snare (noise band-passed 200 Hz – 5 kHz) on 2 and 4,
    hat (noise high-passed above 7 kHz) on every eighth; (samples, {instrument: times})."""
    rng = np.random.default_rng(seed)
    x = np.zeros(N_SAMPLES)
    grid = np.arange(0.2, SECONDS - 0.3, 30.0 / bpm)
    hits = {"kick": grid[0::4], "snare": grid[2::4], "hat": grid}
    n = int(0.25 * SR)
    t = np.arange(n) / SR
    band = scipy.signal.butter(4, [200, 5000], btype="bandpass", fs=SR, output="sos")
    high = scipy.signal.butter(8, 7000, btype="highpass", fs=SR, output="sos")
    sounds = {"kick": lambda: 0.8 * np.sin(2 * np.pi * 60 * t) * np.exp(-t / 0.12),
              "snare": lambda: 0.5 * scipy.signal.sosfilt(band, rng.standard_normal(n) * np.exp(-t / 0.05)),
              "hat": lambda: 0.3 * scipy.signal.sosfilt(high, rng.standard_normal(n) * np.exp(-t / 0.02))}
    for name, times in hits.items():
        for at in times:
            i = int(round(at * SR))
            x[i:i + n] += sounds[name]()[: N_SAMPLES - i]
    return x, hits


@functools.lru_cache(maxsize=None)
def make_assets():
    """assets/make_assets.py as a module (assets/ is no package): its ``drumloop`` plays the grooves below."""
    spec = importlib.util.spec_from_file_location("make_assets", ROOT / "assets" / "make_assets.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SNARES_2_4 = (4, 12, 20, 28)
GROOVES = {                              # (kicks, snares) in sixteenths of a 2-bar pattern; None: the demo loop's
    "drumloop": None,                    # kicks on 1, the "and" of 2, 3 (+ the "and" of 4 in bar 2), snares 2 and 4
    "four_on_the_floor": (tuple(range(0, 32, 4)), SNARES_2_4),
    "kick_1_and_2": ((0, 6, 16, 22), SNARES_2_4),           # kicks on 1 and the "and" of 2, snares 2 and 4
}


def groove(name: str, bpm: float) -> tuple[np.ndarray, np.ndarray]:
    """make_assets.drumloop's instruments (sixteenth hats accented on the "and"s, open hat on the last
    "and") playing pattern ``name`` at ``bpm``, mono, the module's 6 s clip; (samples, beat times)."""
    assets = make_assets()
    kicks, snares = GROOVES[name] or (assets.DRUMLOOP_KICKS, assets.DRUMLOOP_SNARES)
    x = assets.drumloop(SR, bpm, kicks=kicks, snares=snares).mean(axis=1)[:N_SAMPLES]
    return np.pad(x, (0, N_SAMPLES - x.size)), np.arange(0.0, SECONDS, 60.0 / bpm)


def random_audio(seed: int = 11) -> np.ndarray:
    """Noise whose level jumps every ~0.1 s (log-uniform over 60 dB), random clicks, and a silent gap."""
    rng = np.random.default_rng(seed)
    segment = 2205
    level = 10.0 ** rng.uniform(-3, 0, N_SAMPLES // segment + 1)
    x = rng.standard_normal(N_SAMPLES) * np.repeat(level, segment)[:N_SAMPLES] * 0.3
    for i in rng.integers(0, N_SAMPLES - 64, 25):
        x[i:i + 32] += rng.uniform(-1, 1, 32)
    x[int(2.0 * SR):int(2.3 * SR)] = 0.0                    # > one frame of exact zeros
    return x


def f_measure(estimated, reference, tolerance: float = TOL_S) -> float:
    """F = 2PR/(P+R), one-to-one matching within ±tolerance (greedy by distance)."""
    estimated, reference = np.asarray(estimated, float), np.asarray(reference, float)
    if estimated.size == 0 or reference.size == 0:
        return 0.0
    pairs = sorted((abs(e - r), i, j) for i, e in enumerate(estimated) for j, r in enumerate(reference)
                   if abs(e - r) <= tolerance)
    used_e, used_r = set(), set()
    for _, i, j in pairs:
        if i not in used_e and j not in used_r:
            used_e.add(i)
            used_r.add(j)
    hits = len(used_e)
    if hits == 0:
        return 0.0
    precision, recall = hits / estimated.size, hits / reference.size
    return 2 * precision * recall / (precision + recall)


# --------------------------------------------------------------------------------------
# configuration and names
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [("frame_size", 1), ("hop", 0), ("window", "hamming"), ("bands", 0),
                                          ("fmin", -1.0), ("attack", 0.0), ("decay", -1.0), ("refractory", -0.1),
                                          ("tempo_max", 50.0), ("post_max", 3), ("post_avg", 5), ("pre_avg", -1),
                                          ("onset_threshold", float("nan")), ("band_edges", [100.0, 50.0]),
                                          ("compression", -1.0), ("peak_memory", 0.0), ("onset_floor", float("nan"))])
def test_config_validate_names_the_field(field, value):
    from sim.features import FeatureConfig
    with pytest.raises(ValueError, match=field):
        FeatureConfig(**{field: value}).validate()


def test_config_checks_against_the_sample_rate():
    from sim.features import FeatureConfig
    with pytest.raises(ValueError, match="fmax"):
        FeatureConfig(fmax=9000.0).validate(16000)
    with pytest.raises(ValueError, match="fmin"):
        FeatureConfig(fmin=9000.0).validate(16000)
    edges = FeatureConfig().edges(44100)                      # 8 log bands 30 Hz … 16 kHz
    assert edges.size == 9 and edges[0] == 30.0 and abs(edges[-1] - 16000.0) < 1e-9
    np.testing.assert_allclose(np.diff(np.log(edges)), np.log(16000 / 30) / 8)
    assert abs(FeatureConfig().edges(22050)[-1] - 11025.0) < 1e-9    # min(16 kHz, sr/2)
    assert FeatureConfig(band_edges=[0, 100, 1000]).edges(8000).tolist() == [0.0, 100.0, 1000.0]


def test_value_names_and_errors(rt):
    from sim.features import analyze
    x, _ = click_track(120)
    f = analyze(x, SR)
    for name in ("rms", "centroid", "flux", "onset", "beat", "beat_phase", "band:0", "band_raw:7", "band_onset:3",
                 "band_flux:2"):
        v = f.value(name)
        assert v.shape == (f.frames,) and v.dtype == np.float64 and np.all(np.isfinite(v)), name
    np.testing.assert_array_equal(f.value("band:2"), f.band_smooth[:, 2])
    np.testing.assert_array_equal(f.value("band_raw:2"), f.band_energy[:, 2])
    assert f.value("beat").sum() == f.beats.size and set(np.unique(f.value("beat"))) <= {0.0, 1.0}
    onset = f.value("onset")
    np.testing.assert_array_equal(np.flatnonzero(onset), f.onset_frames)
    assert np.all((onset >= 0) & (onset <= 1))
    assert np.all((f.beat_phase >= 0) & (f.beat_phase < 1))
    with pytest.raises(KeyError, match="loudness"):
        f.value("loudness")
    with pytest.raises(ValueError, match="band:8"):
        f.value("band:8")
    with pytest.raises(ValueError, match="band_onset:x"):
        f.value("band_onset:x")
    doc = f.to_json()
    json.dumps(doc)
    assert doc["tempo_bpm"] == f.tempo_bpm and len(doc["band_onsets"]) == 8 and len(doc["rms"]) == f.frames


# --------------------------------------------------------------------------------------
# kernels vs the numpy reference
# --------------------------------------------------------------------------------------

def test_kernels_match_numpy_reference_on_random_audio(rt):
    # The reference runs in float64 on the kernel's own |X| (f32 values, exactly widened) and the
    # f32-rounded samples, so only the feature arithmetic differs.  Bounds, u = 2^-24, sums of n
    # non-negative terms: |fl(Σ) − Σ| ≤ n·u·Σ (+ one u per rounded factor in each term):
    #   rms        relative ≤ (N/2 + 2)u      (N + 1 roundings in Σs², halved by the sqrt, + sqrt)
    #   centroid   relative ≤ (2 bins + 8)u   (numerator: bins + 3 roundings, denominator: bins)
    #   band energy relative ≤ (n_b + 3)u      (n_b squares summed, one scale)
    #   flux       absolute ≤ n·(8u(1 + c_max)) + n·u·flux   (the flux is log Π r, r = x/x_prev of the rising
    #              bins, x = 1 + γa: x and x_prev carry ≤ 3u each and the ratio 1u, so log r is off by ≤ 7u; each
    #              product rounds once more (1u of log p), and each log of a product (one per column and frame,
    #              more only past 2^100) ≤ u(1 + log p): within 8u(1 + c) a term plus n·u·flux; a bin on the edge
    #              of rising, counted or not, is off by less than that; the same as the 4u(1 + c) of each of
    #              two logs c − c_prev, the form before last)
    #   band_smooth absolute ≤ tol(energy) + 4u·max x / a_min   (each step rounds 3×; errors decay as (1 − a))
    from sim import features
    x = random_audio()
    cfg = features.FeatureConfig()
    plan = features.FeaturePlan.build(cfg, SR)
    got = features.analyze(x, SR, cfg)
    from sim import fourier
    transform = fourier.transform_for(x.size, cfg.frame_size, cfg.hop, cfg.window)
    magnitude = transform.magnitudes()                       # the kernels' |X| (the same run's fields)
    x32 = x.astype(np.float32).astype(np.float64)
    ref = features.features_reference(x32, SR, cfg, magnitudes=magnitude)
    n, bins = cfg.frame_size, cfg.frame_size // 2 + 1
    np.testing.assert_allclose(got.rms, ref["rms"], rtol=(n / 2 + 2) * U, atol=0)
    np.testing.assert_allclose(got.centroid, ref["centroid"], rtol=(2 * bins + 8) * U, atol=0)
    assert np.any(ref["centroid"] == 0) and np.all(got.centroid[ref["centroid"] == 0] == 0)   # the silent gap
    widths = plan.column_hi[1:] - plan.column_lo[1:]
    np.testing.assert_allclose(got.band_energy, ref["band_energy"], rtol=float((widths.max() + 3) * U), atol=0)
    c_max = float(np.log1p(cfg.compression * magnitude.max() * plan.amplitude_scale))
    flux_tol = bins * 8 * U * (1 + c_max) + bins * U * ref["flux"]
    assert np.all(np.abs(got.flux - ref["flux"]) <= flux_tol)
    band_tol = widths * 8 * U * (1 + c_max) + widths * U * ref["band_onset"]
    assert np.all(np.abs(got.band_onset - ref["band_onset"]) <= band_tol)
    energy_tol = (widths.max() + 3) * U * ref["band_energy"].max(axis=0)
    smooth_tol = energy_tol + 4 * U * ref["band_energy"].max(axis=0) / plan.decay_coef
    assert np.all(np.abs(got.band_smooth - ref["band_smooth"]) <= smooth_tol)
    np.testing.assert_array_equal(got.onset_strength, got.flux)
    # peak picking: the reference's plain loops on the kernel's own columns pick the same frames
    frames, strengths = features.pick_reference(got.flux, plan)
    assert frames.size >= 10
    np.testing.assert_array_equal(got.onset_frames, frames)
    np.testing.assert_allclose(got.onset_strengths, strengths, rtol=1e-5)
    np.testing.assert_allclose(got.onsets, plan.frame_times(frames))
    for b in range(plan.bands):
        frames, strengths = features.pick_reference(got.band_onset[:, b], plan)
        np.testing.assert_array_equal(got.band_onset_frames[b], frames)
        np.testing.assert_allclose(got.band_onset_strengths[b], strengths, rtol=1e-5)
    assert got.tempo_bpm == 0.0 or cfg.tempo_min <= got.tempo_bpm <= cfg.tempo_max
    # whole pipeline against numpy's own STFT: within the STFT's f32 error (≤ 1e-5, tests/test_fourier.py)
    full = features.features_reference(x, SR, cfg)
    np.testing.assert_allclose(got.band_energy, full["band_energy"], rtol=0, atol=3e-5 * full["band_energy"].max())
    np.testing.assert_allclose(got.centroid, full["centroid"], rtol=0, atol=1e-3 * SR / 2)


# --------------------------------------------------------------------------------------
# known answers
# --------------------------------------------------------------------------------------

def test_click_track_onsets_at_the_clicks(rt):
    from sim.features import analyze
    for offset in (0.25, 0.2731):                      # on and off the hop grid
        x, clicks = click_track(120, offset)
        f = analyze(x, SR)
        assert f_measure(f.onsets, clicks) >= 0.9, (offset, f.onsets, clicks)
        assert np.all(f.onset_strengths > 0) and np.all(f.onset_strengths <= 1)
        # frame times are frame centres: each click is reported within N/(4 sr) + half a hop
        err = np.abs(f.onsets[:, None] - clicks[None, :]).min(axis=1)
        assert err.max() <= (1024 / 4 + 256) / SR


def test_beat_programme_in_blocks_equals_the_frame_by_frame_loop():
    # The DP's frames within round(P/2) of each other never link, so blocks of them are independent:
    # the blocked form must give the loop's scores and links exactly (same sums, same first argmax).
    from sim.features import beat_programme, beat_programme_reference
    rng = np.random.default_rng(8)
    for trial in range(60):
        n, period = int(rng.integers(2, 900)), float(rng.uniform(1.0, 60.0))
        local = np.abs(rng.standard_normal(n)) ** rng.uniform(0.5, 3.0)
        if trial % 5 == 0:
            local[: n // 3] = 0.0                                     # links start at the first strong frame
        got, ref = beat_programme(local, period), beat_programme_reference(local, period)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]), (n, period)


@pytest.mark.parametrize("bpm", [60.0, 90.0, 120.0, 150.0])
def test_tempo_and_beats_of_click_tracks(rt, bpm):
    from sim.features import analyze
    x, clicks = click_track(bpm, 0.31)
    f = analyze(x, SR)
    assert abs(f.tempo_bpm / bpm - 1) <= 0.02, f.tempo_bpm
    assert f_measure(f.beats, clicks) >= 0.9, (f.beats, clicks)
    assert np.abs(f.beats[:, None] - clicks[None, :]).min(axis=1).max() <= TOL_S
    # phase rises from 0 at each beat to ~1 just before the next
    at_beats = f.beat_phase[f.beat_frames[1:-1]]
    assert np.all(at_beats < 0.1)


@pytest.mark.parametrize("name, bpm", [("drumloop", 92.0), ("drumloop", 112.0), ("drumloop", 128.0),
                                       ("four_on_the_floor", 124.0), ("kick_1_and_2", 96.0)])
def test_tempo_and_beats_of_grooves(rt, name, bpm):
    # Before the pulse comb and the octave choice these read 183.5, 74.7, 64.0, 62.0 and 192.0 BPM: the kick on
    # the "and" of 2 and the snare-to-accented-hat pairs make r(1.5 beats) and r(½ beat) beat r(1 beat), and the
    # snare backbeat (the kicks barely show in log-compressed flux) makes 2 beats the most periodic lag.
    from sim.features import analyze
    x, beats = groove(name, bpm)
    f = analyze(x, SR)
    assert abs(f.tempo_bpm / bpm - 1) <= 0.02, f.tempo_bpm
    assert f_measure(f.beats, beats) >= 0.9, (f.beats, beats)


def test_drum_pattern_each_instrument_in_its_band(rt):
    # 8 bands 30 Hz … 11.025 kHz at 22.05 kHz: band 0 = 30–63 Hz (kick), 5 = 1.2–2.5 kHz (snare), 7 = 5.3–11 kHz (hat)
    from sim.features import analyze
    x, hits = drum_pattern()
    f = analyze(x, SR)
    assert f.band_edges[1] < 65 < f.band_edges[2] and f.band_edges[5] < 2000 < f.band_edges[6] and f.band_edges[7] < 7000
    for name, band in (("kick", 0), ("snare", 5), ("hat", 7)):
        score = f_measure(f.band_onsets[band], hits[name])
        assert score >= 0.9, (name, band, score, f.band_onsets[band], hits[name])
    assert f_measure(f.band_onsets[0], hits["snare"]) == 0.0      # the kick band does not hear the snare
    assert f_measure(f.onsets, hits["hat"]) >= 0.9                 # the mix: every eighth
    assert abs(f.tempo_bpm / 110.0 - 1) <= 0.02 or abs(f.tempo_bpm / 220.0 - 1) <= 0.02


@pytest.mark.parametrize("freq", [440.0, 3000.0])
def test_tone_lands_in_its_band_and_sets_the_centroid(rt, freq):
    # A sine of amplitude A: band energy = A²/2 (Parseval, the scale 2/(NΣw²)) in the band holding its
    # Hann main lobe (± 2 bins, all inside here), centroid = the tone's frequency within one bin.
    from sim.features import analyze
    amplitude = 0.5
    x = amplitude * np.sin(2 * np.pi * freq * np.arange(N_SAMPLES) / SR)
    f = analyze(x, SR)
    inner = slice(1, -2)                                  # not the zero-padded last frames
    band = int(np.searchsorted(f.band_edges, freq, side="right") - 1)
    assert np.all(np.argmax(f.band_energy[inner], axis=1) == band)
    np.testing.assert_allclose(f.band_energy[inner, band], amplitude ** 2 / 2, rtol=0.01)
    assert np.all(np.abs(f.centroid[inner] - freq) <= SR / 1024)
    np.testing.assert_allclose(f.rms[inner], amplitude / np.sqrt(2), rtol=0.01)
    assert f.band_smooth[-3, band] == pytest.approx(amplitude ** 2 / 2, rel=0.02)   # the envelope settles on it
    # onsets only where the tone starts and where the clip cuts it off (the zero-padded last frames)
    assert np.all((f.onset_frames <= 1) | (f.onset_frames >= f.frames - 2)), f.onset_frames
    assert f.tempo_bpm == 0.0 and f.beats.size == 0 and np.all(f.beat_phase == 0)   # a held tone has no beat


def test_silence_gives_nothing_and_no_nan(rt):
    from sim.features import analyze
    f = analyze(np.zeros(N_SAMPLES), SR)
    assert f.onsets.size == 0 and all(b.size == 0 for b in f.band_onsets) and f.beats.size == 0
    assert f.tempo_bpm == 0.0
    for name in ("rms", "centroid", "flux", "band_energy", "band_smooth", "band_onset", "beat_phase"):
        v = getattr(f, name)
        assert np.all(v == 0), name
    quiet = analyze(1e-5 * np.random.default_rng(0).standard_normal(N_SAMPLES), SR)   # −100 dBFS hiss
    assert quiet.onsets.size == 0 and all(np.isfinite(quiet.value(k)).all() for k in ("rms", "centroid", "flux"))


# --------------------------------------------------------------------------------------
# the live path
# --------------------------------------------------------------------------------------

ROW_FIELDS = ("rms", "centroid", "flux", "band_energy", "band_smooth", "band_onset", "onset_strength", "times")


def assert_same_features(offline, live):
    for name in ROW_FIELDS:
        a, b = getattr(offline, name), getattr(live, name)
        assert a.shape == b.shape and np.array_equal(a, b), name
    assert np.array_equal(offline.onset_frames, live.onset_frames)
    assert np.array_equal(offline.onset_strengths, live.onset_strengths)
    assert np.array_equal(offline.onsets, live.onsets)
    for b in range(offline.bands):
        assert np.array_equal(offline.band_onset_frames[b], live.band_onset_frames[b]), b
        assert np.array_equal(offline.band_onset_strengths[b], live.band_onset_strengths[b]), b


def feed(stream, x, sizes):
    """Push ``x`` in chunks of the given sizes (cycled); the rows returned, concatenated."""
    stream.reset()
    rows, i, k = [], 0, 0
    while i < x.size:
        rows.append(stream.push(x[i:i + sizes[k % len(sizes)]]))
        i += sizes[k % len(sizes)]
        k += 1
    rows.append(stream.finish())
    return rows


def test_stream_equals_analyze_bitwise(rt, stream):
    # Same kernels, same per-frame arithmetic and serial order: equality is exact, not approximate.
    from sim.features import analyze
    x, hits = drum_pattern()
    offline = analyze(x, SR)
    rng = np.random.default_rng(4)
    for sizes in ([200], [5000, 1, 777], list(rng.integers(1, 3000, 40)), [x.size]):   # [512]: the latency test
        rows = feed(stream, x, sizes)
        live = stream.features()
        assert_same_features(offline, live)
        flux = np.concatenate([r.flux for r in rows])          # what push/finish returned, in order
        frames = np.concatenate([r.frames for r in rows])
        assert np.array_equal(frames, np.arange(offline.frames)) and np.array_equal(flux, offline.flux)
    # (the 6 s clip ends mid-hop: its last frame is zero-padded at finish); a clip shorter than a frame:
    short = x[int(0.2 * SR):int(0.2 * SR) + 700]
    feed(stream, short, [333])
    assert_same_features(analyze(short, SR), stream.features())


def test_stream_equals_analyze_bitwise_when_hops_do_not_align(rt):
    # hop = 100 samples: frame starts are not multiples of a SIMD width in either path, and the last
    # frames are partial; the rms, FFT and feature loops must still sum alike (same trip counts).
    from sim.features import FeatureConfig, FeatureStream, analyze
    cfg = FeatureConfig(frame_size=256, hop=100, bands=4, fmin=50.0)
    x, _ = click_track(120, 0.31, n=int(1.5 * SR) + 37)
    offline = analyze(x, SR, cfg)
    live = FeatureStream(cfg, SR, block_frames=5)
    for sizes in ([333], [1, 2000, 77]):
        feed(live, x, sizes)
        assert_same_features(offline, live.features())


def test_stream_onset_latency_is_at_most_two_hops_and_a_frame(rt, stream):
    from sim.features import analyze
    x, clicks = click_track(120, 0.2731)
    feed(stream, x, [512])                                    # one hop per push, as a live input would
    assert_same_features(analyze(x, SR), stream.features())
    events = [e for e in stream.events if e.column == 0]
    assert f_measure([e.time for e in events], clicks) >= 0.9
    click_samples = np.round(clicks * SR).astype(int)
    for e in events:
        nearest = click_samples[np.argmin(np.abs(click_samples - e.time * SR))]
        latency = e.decided_at - nearest
        assert 0 <= latency <= 2 * 512 + 1024, (e, latency)
    # live tempo (autocorrelation of the last 8 s, causal) and predicted beats
    live = stream.features()
    assert abs(live.tempo_bpm / 120.0 - 1) <= 0.02
    later = live.beats[live.beats > 3.0]
    assert later.size >= 4 and np.abs(later[:, None] - clicks[None, :]).min(axis=1).max() <= TOL_S


def test_stream_tempo_and_beats_of_a_groove(rt, stream):
    # the live estimate (estimate_tempo on the last 8 s, every 1 s) on the demo groove at its 112 BPM
    x, beats = groove("drumloop", 112.0)
    feed(stream, x, [4096])
    live = stream.features()
    assert abs(live.tempo_bpm / 112.0 - 1) <= 0.02, live.tempo_bpm
    later = live.beats[(live.beats > 3.0) & (live.beats < SECONDS - 0.05)]
    assert later.size >= 4 and np.abs(later[:, None] - beats[None, :]).min(axis=1).max() <= TOL_S, later


# --------------------------------------------------------------------------------------
# channels
# --------------------------------------------------------------------------------------

def test_channels_left_right_and_mix(rt):
    from sim.features import analyze, analyze_channels
    left, _ = click_track(120)
    right = 0.5 * np.sin(2 * np.pi * 440.0 * np.arange(N_SAMPLES) / SR)
    result = analyze_channels(np.stack([left, right], axis=1), SR)
    assert set(result) == {"mix", "left", "right"}
    assert result["left"].onsets.size > 5 and result["right"].onsets.size <= 2       # the tone: its start and its cut-off end
    assert not np.array_equal(result["left"].centroid, result["right"].centroid)
    assert_same_features(analyze((left + right) / 2, SR), result["mix"])
    assert_same_features(analyze(left, SR), result["left"])
    mono = analyze_channels(left[:, None], SR)
    assert mono["mix"] is mono["left"] is mono["right"]


def test_load_audio_channels(tmp_path):
    from app.audio import AudioError, load_audio, load_audio_channels
    rng = np.random.default_rng(2)
    stereo = rng.uniform(-0.9, 0.9, (1000, 2))
    soundfile.write(tmp_path / "s.wav", stereo, 8000, subtype="DOUBLE")
    data, rate = load_audio_channels(tmp_path / "s.wav")
    assert rate == 8000 and data.shape == (1000, 2) and data.dtype == np.float64
    np.testing.assert_array_equal(data, stereo)
    np.testing.assert_allclose(load_audio(tmp_path / "s.wav")[0], data.mean(axis=1), rtol=0, atol=2.0 ** -52)
    soundfile.write(tmp_path / "loud.wav", 2.0 * stereo, 8000, subtype="DOUBLE")   # scaled by the file's peak
    np.testing.assert_allclose(load_audio_channels(tmp_path / "loud.wav")[0], stereo / np.abs(stereo).max(), atol=1e-15)
    soundfile.write(tmp_path / "zero.wav", np.zeros((100, 2)), 8000)
    (tmp_path / "junk.wav").write_text("not audio")
    for name, problem in (("missing.wav", "file not found"), ("zero.wav", "silent"), ("junk.wav", "not a readable")):
        with pytest.raises(AudioError, match=problem) as err:
            load_audio_channels(tmp_path / name)
        assert str(err.value).startswith(str(tmp_path / name)) and "\n" not in str(err.value)
    with pytest.raises(AudioError, match="too short"):
        load_audio_channels(tmp_path / "s.wav", min_samples=2000)


# --------------------------------------------------------------------------------------
# sandbox analyze
# --------------------------------------------------------------------------------------

JSON_KEYS = ("duration_s", "sample_rate", "channels", "tempo_bpm", "beats", "onsets", "onset_strengths", "band_edges_hz",
             "bands", "band_onsets", "rms", "centroid_hz", "times_s", "hop", "frame_size")


def test_cli_analyze_writes_json_and_plot(rt, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from app.cli import main
    x, hits = drum_pattern()
    path = tmp_path / "drums.wav"
    soundfile.write(path, np.stack([x, 0.5 * x], axis=1) / np.abs(x).max() * 0.9, SR, subtype="FLOAT")
    out, png = tmp_path / "f.json", tmp_path / "f.png"
    assert main(["analyze", str(path), "--json", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "drums.wav" in printed and "BPM" in printed and "onsets" in printed
    doc = json.loads(out.read_text())
    for key in JSON_KEYS:
        assert key in doc, key
    frames = len(doc["times_s"])
    assert doc["sample_rate"] == SR and doc["channels"] == 2 and doc["duration_s"] == pytest.approx(SECONDS)
    assert doc["hop"] == 512 and doc["frame_size"] == 1024 and len(doc["band_edges_hz"]) == 9
    assert len(doc["bands"]) == 8 and all(len(b) == frames for b in doc["bands"]) and len(doc["rms"]) == frames
    assert len(doc["band_onsets"]) == 8 and f_measure(doc["onsets"], hits["hat"]) >= 0.9
    assert not list(tmp_path.glob(".*.tmp"))                   # the temporary file was renamed
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert main(["analyze", str(path), "--bands", "4", "--hop", "256", "--frame-size", "512", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["hop"] == 256 and doc["frame_size"] == 512 and len(doc["bands"]) == 4


def test_cli_analyze_bad_input_exits_2_with_one_line(tmp_path, capsys):
    from app.cli import main
    junk = tmp_path / "junk.wav"
    junk.write_text("RIFF but not really")
    cases = [([str(junk)], f"{junk}: not a readable audio file"),
             ([str(tmp_path / "none.wav")], f"{tmp_path / 'none.wav'}: file not found"),
             ([str(junk), "--hop", "0"], "sandbox: --hop: must be > 0"),
             ([str(junk), "--json", str(tmp_path / "no" / "f.json")], "cannot write")]
    for argv, message in cases:
        assert main(["analyze", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err and "Traceback" not in err, err


# --------------------------------------------------------------------------------------
# the other arches of the matrix (vulkan here, cuda on a GPU; cpu is every test above): reference and
# stream on a tiny clip
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("arch", [a for a in ARCH_MATRIX if a != "cpu"])
def test_kernels_on_the_other_arches(arch):
    # f32 on each arch; the same bounds as above, loosened to 4× for the GPU's own log/sqrt.
    runtime_for(arch, "f32")
    from sim import features, fourier
    rng = np.random.default_rng(3)
    x = rng.standard_normal(6000) * np.repeat(rng.uniform(0, 1, 60) ** 3, 100) * 0.5
    cfg = features.FeatureConfig(frame_size=256, hop=128, bands=4, fmin=50.0)
    sr = 8000
    got = features.analyze(x, sr, cfg)
    magnitude = fourier.transform_for(x.size, 256, 128, "hann").magnitudes()
    ref = features.features_reference(x.astype(np.float32).astype(np.float64), sr, cfg, magnitudes=magnitude)
    bins = 129
    np.testing.assert_allclose(got.rms, ref["rms"], rtol=4 * (256 / 2 + 2) * U)
    np.testing.assert_allclose(got.centroid, ref["centroid"], rtol=4 * (2 * bins + 8) * U)
    np.testing.assert_allclose(got.band_energy, ref["band_energy"], rtol=4 * (bins + 3) * U)
    np.testing.assert_allclose(got.flux, ref["flux"], rtol=0, atol=4 * bins * 8 * U * 6 + 4 * bins * U * ref["flux"].max())
    plan = features.FeaturePlan.build(cfg, sr)
    np.testing.assert_array_equal(got.onset_frames, features.pick_reference(got.flux, plan)[0])
    live = features.FeatureStream(cfg, sr, block_frames=4)
    for i in range(0, x.size, 300):
        live.push(x[i:i + 300])
    live.finish()
    assert_same_features(got, live.features())
