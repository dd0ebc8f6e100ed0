"""sim/params: R, bin selection, paper/spectral mappings, emission, and the entry point."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import tomllib
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import ROOT, runtime_for


def make_spec(**kw):
    spec = {"count": 500, "frame_size": 256, "hop": 128, "window": "hann", "mapping": "spectral", "emit": "stream",
                "position_min": [-1.0, 0.0, -0.5], "position_max": [1.0, 0.5, 0.5],
                "velocity_min": [-1.0, 2.0, -1.0], "velocity_max": [1.0, 6.0, 1.0], "mass_min": 0.5, "mass_max": 2.0}
    spec.update(kw)
    return SimpleNamespace(**spec)


def ensure_cpu_f64():
    """Init cpu/f64 only when another test left a different runtime (init resets fields)."""
    from sim import runtime
    try:
        rt = runtime.current()
        if rt.arch == "cpu" and rt.precision == "f64":
            return rt
    except RuntimeError:
        pass
    return runtime_for("cpu", "f64")


def test_R_is_the_clamped_linear_map():
    # R(f, lo, hi) = lo + clamp(f, 0, 1)·(hi − lo)
    from sim.params import R
    np.testing.assert_array_equal(R([-1.0, 0.0, 0.25, 1.0, 7.0], 2.0, 6.0), [2.0, 2.0, 3.0, 6.0, 6.0])
    np.testing.assert_array_equal(R([0.0, 0.5, 1.0], 6.0, 2.0), [6.0, 4.0, 2.0])   # reversed range


def random_mapping_inputs(rng, n, half=512):
    frame = np.sort(rng.integers(0, 40, n))
    bin_index = rng.integers(0, half + 1, n)
    rf = rng.uniform(1e-3, 30.0, n)
    rf[rng.integers(0, n)] = 30.0
    rf_last = np.r_[30.0, rf[:-1]]
    unit = rng.random((n, 3))
    ranges = np.array([[-1.0, 0.0, -0.3], [1.0, 0.2, 0.3], [-2.0, 1.0, -0.5], [2.0, 8.0, 0.5]])
    scalars = np.array([0.25, 4.0, 30.0, 44100 / (2 * half), 512 / 44100, float(half)])
    return frame, bin_index, rf, rf_last, unit, ranges, scalars


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_map_kernel_matches_numpy_reference(arch, precision):
    # Reference: map_particles_reference (float64, same formulas).  Each output is R of a
    # quantity computed in ≤ ~8 roundings from inputs rounded once to the working precision,
    # so |Δ| ≤ 16·eps·(|lo| + |hi|) (logs/divisions of [0,1]-scaled values stay O(eps)).
    # vulkan + f64 takes its logs in f32 (no 64-bit log in SPIR-V): eps = 2^-23 there.
    rt = runtime_for(arch, precision)
    eps = 2.0 ** -23 if arch == "vulkan" else rt.eps
    from sim import params
    rng = np.random.default_rng(17)
    n = 300 if arch == "vulkan" else 5000
    inputs = random_mapping_inputs(rng, n)
    for mapping in params.MAPPINGS:
        for emit in params.EMITS:
            got = params.map_particles(mapping, emit, *inputs)
            ref = params.map_particles_reference(mapping, emit, *inputs)
            for key in ("x", "v", "m", "emit_time", "tag"):
                scale = np.max(np.abs(ref[key])) + 1.0
                np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=16 * eps * scale,
                                           err_msg=f"{mapping}/{emit}/{key}")


def test_select_bins_gives_each_frame_its_energy_share():
    # Stratified draw: frame f receives n_f with |n_f − count·E_f/E| < 2; zero-energy bins never.
    from sim.params import select_bins
    rng = np.random.default_rng(4)
    magnitude = rng.random((60, 33)) * (rng.random((60, 1)) < 0.7)      # ~30 % silent frames
    magnitude[:, 5] = 0.0
    count = 2000
    frame, bin_index = select_bins(magnitude, count, np.random.default_rng(9))
    energy = (magnitude ** 2).sum(axis=1)
    n_f = np.bincount(frame, minlength=60)
    assert n_f.sum() == count
    assert np.all(np.abs(n_f - count * energy / energy.sum()) < 2)
    assert np.all(magnitude[frame, bin_index] > 0) and not np.any(bin_index == 5)
    assert np.all(np.diff(frame) >= 0)                                   # emission order
    again = select_bins(magnitude, count, np.random.default_rng(9))
    np.testing.assert_array_equal(again[0], frame)
    np.testing.assert_array_equal(again[1], bin_index)
    with pytest.raises(ValueError, match="silent"):
        select_bins(np.zeros((3, 5)), 10, rng)


def in_range(values, lo, hi):
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    return np.all((values >= lo) & (values <= hi))


vector3 = st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), count=st.integers(1, 400),
       tones=st.lists(st.floats(20.0, 3900.0), min_size=0, max_size=4), noise=st.floats(0.0, 1.0),
       mapping=st.sampled_from(["paper", "spectral"]), emit=st.sampled_from(["start", "stream"]),
       pmin=vector3, pmax=vector3, vmin=vector3, vmax=vector3,
       mass=st.tuples(st.floats(0.01, 10.0), st.floats(0.01, 10.0)))
def test_every_mapped_output_lies_in_its_configured_range(seed, count, tones, noise, mapping, emit,
                                                          pmin, pmax, vmin, vmax, mass):
    # Property: x ∈ [PosMin, PosMax], v ∈ [VMin, VMax] per axis, m ∈ [MassMin, MassMax],
    # emit_time ∈ [0, (frames − 1)·hop/sr] non-decreasing, tag ∈ [0, sr/2]; f64 runtime.
    ensure_cpu_f64()
    from sim import fourier, params
    sr, n = 8000, 2048
    rng = np.random.default_rng(seed)
    t = np.arange(n) / sr
    x = noise * rng.uniform(-1, 1, n) + sum(np.sin(2 * np.pi * f * t) for f in tones)
    if not np.any(x):
        x[n // 2] = 1.0              # (x[0] alone would sit on the Hann window's zero)
    spec = make_spec(count=count, mapping=mapping, emit=emit, position_min=pmin, position_max=pmax,
                     velocity_min=vmin, velocity_max=vmax, mass_min=mass[0], mass_max=mass[1])
    out = params.audio_particles(x, sr, spec, seed)
    assert set(out) == {"x", "v", "m", "emit_time", "tag"}
    assert out["x"].shape == (count, 3) and out["v"].shape == (count, 3) and out["m"].shape == (count,)
    assert all(a.dtype == np.float64 for a in out.values())
    assert in_range(out["x"], np.array(pmin), np.array(pmax))
    assert in_range(out["v"], np.array(vmin), np.array(vmax))
    assert in_range(out["m"], mass[0], mass[1])
    last = (fourier.frame_count(n, 256, 128) - 1) * 128 / sr
    assert in_range(out["emit_time"], 0.0, last if emit == "stream" else 0.0)
    assert np.all(np.diff(out["emit_time"]) >= 0)
    assert in_range(out["tag"], 0.0, sr / 2)


def test_stream_emission_times_follow_the_frames_and_start_is_zero():
    # stream: t = f·hop/sr for the particle's frame f; start: t = 0 (the paper).
    ensure_cpu_f64()
    from sim import params
    sr = 8000
    x = np.zeros(8000)
    x[4000:4256] = np.sin(np.arange(256))                      # sound only around 0.5 s
    out = params.audio_particles(x, sr, make_spec(count=300, emit="stream"), 1)
    frames = out["emit_time"] * sr / 128
    np.testing.assert_allclose(frames, np.round(frames), rtol=0, atol=1e-9)
    assert frames.min() >= (4000 - 256) // 128 and frames.max() <= 4256 // 128
    out = params.audio_particles(x, sr, make_spec(count=300, emit="start"), 1)
    np.testing.assert_array_equal(out["emit_time"], 0.0)


def test_deterministic_for_a_seed():
    ensure_cpu_f64()
    from sim import params
    x = np.random.default_rng(0).uniform(-1, 1, 4000)
    a = params.audio_particles(x, 8000, make_spec(mapping="paper"), 5)
    b = params.audio_particles(x, 8000, make_spec(mapping="paper"), 5)
    c = params.audio_particles(x, 8000, make_spec(mapping="paper"), 6)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["x"], c["x"])


def test_paper_mapping_follows_the_table():
    # fp = rf/RFMax → v_x = R(fp); fp2 = rf/LastRF → m = R(fp2); v_z = R(k/(N/2)).
    ensure_cpu_f64()
    from sim import fourier, params
    rng = np.random.default_rng(8)
    x = rng.uniform(-1, 1, 3000)
    spec = make_spec(mapping="paper", count=400)
    out = params.audio_particles(x, 8000, spec, 2)
    mag = fourier.spectrum_reference(x, 256, 128)
    k = np.round(out["tag"] * 256 / 8000).astype(int)
    rf_max = np.abs(mag).max()
    fp = (out["v"][:, 0] + 1.0) / 2.0                                  # invert R on [-1, 1]
    assert np.all(fp > 0) and np.all(fp <= 1.0 + 1e-12)
    rf = fp * rf_max                                                   # must be a magnitude of bin k
    assert np.all(np.min(np.abs(np.abs(mag[:, k]) - rf[None, :]), axis=0) <= 1e-9 * rf_max)
    fp2 = np.r_[rf[0] / rf_max, rf[1:] / rf[:-1]]
    np.testing.assert_allclose(out["m"], params.R(fp2, 0.5, 2.0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["v"][:, 2], params.R(k / 128, -1.0, 1.0), rtol=0, atol=1e-12)


def test_spectral_picture_shows_the_chord():
    # chord.wav = C4 + E4 + G4: energy-weighted draws land within the Hann main lobe
    # (±2 bins) of the three notes for ≥ 90 % of the particles, and x follows log-frequency.
    ensure_cpu_f64()
    from app.audio import load_audio
    from sim import params
    x, sr = load_audio(ROOT / "assets" / "chord.wav")
    spec = make_spec(count=3000, frame_size=2048, hop=1024)
    out = params.audio_particles(x, sr, spec, 3)
    bin_hz = sr / 2048
    near = np.zeros(3000, bool)
    for f in (261.63, 329.63, 392.00):
        near |= np.abs(out["tag"] - f) <= 2 * bin_hz
    assert near.mean() >= 0.9
    k = out["tag"] / bin_hz
    np.testing.assert_allclose(out["x"][:, 0], params.R(np.log1p(k) / np.log1p(1024), -1.0, 1.0),
                               rtol=0, atol=1e-12)


def test_fountain_scene_particles_fit_its_domain():
    ensure_cpu_f64()
    from app.audio import load_audio
    from sim import params
    path = ROOT / "scenes" / "fountain.toml"
    scene = tomllib.loads(path.read_text())
    block = scene["particles"][0]
    assert block["kind"] == "audio" and block["emit"] == "stream"
    spec = SimpleNamespace(**{k: v for k, v in block.items() if k not in {"kind", "file", "radius"}})
    samples, sr = load_audio((path.parent / block["file"]).resolve())
    out = params.audio_particles(samples, sr, spec, scene["scene"]["seed"])
    lo = np.array(scene["domain"]["min"]) + block["radius"]
    hi = np.array(scene["domain"]["max"]) - block["radius"]
    assert out["x"].shape == (block["count"], 3)
    assert np.all(out["x"] >= lo) and np.all(out["x"] <= hi)
    assert out["emit_time"].max() <= samples.size / sr <= scene["scene"]["frames"] / scene["scene"]["fps"]


@pytest.mark.parametrize("change, match", [({"count": 0}, "count"), ({"mapping": "fancy"}, "mapping"),
                                           ({"emit": "later"}, "emit"), ({"hop": 0}, "hop"),
                                           ({"position_min": [0, 0]}, "position_min"),
                                           ({"mass_min": -1.0}, "mass_min")])
def test_bad_spec_is_rejected(change, match):
    ensure_cpu_f64()
    from sim import params
    with pytest.raises(ValueError, match=match):
        params.audio_particles(np.ones(1000), 8000, make_spec(**change), 0)
