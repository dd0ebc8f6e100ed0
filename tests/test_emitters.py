"""Nozzle emitters and bindings: the clock, the placement, the binding series and the scene keys.

References: a stream of rate ρ over [0, T) holds floor(ρT + 1/2) particles, the k-th at
(k + 1/2)/ρ (the running count ∫ρ dt crossing k + 1/2); a burst of size B and strength s holds
max(1, round(B s)) particles at the trigger's time; a cone of half-angle θ about d holds every
direction with d·v/|v| >= cos θ; bindings follow value_k = offset + scale * s_k with the
one-pole recursion of app.bindings.  Tolerances: the clock's times are float64 sums of a few
hundred terms (1e-12 s); placement is float64 trigonometry (1e-12 relative).
"""
from __future__ import annotations

import math
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest

from app.bindings import BindingSet, LiveBindings, one_pole, physics_parameters, smoothing_factor
from app.scene import SceneError, parse_scene
from sim.nozzles import EmitterClock, nozzle_box, place


def run_clock(clock, frames, fps, rate=None, burst=0.0, triggers=(), strengths=()):
    trig = np.asarray(triggers, float)
    strengths = np.asarray(strengths, float) if len(strengths) else np.ones_like(trig)
    out = []
    for k in range(frames):
        inside = np.floor(trig * fps) == k
        r = rate[k] if rate is not None else 0.0
        out.append(clock.frame(k / fps, (k + 1) / fps, r, burst, trig[inside], strengths[inside]))
    return np.concatenate(out)


def test_stream_clock_follows_a_constant_rate_exactly():
    fps, frames, rho = 30.0, 90, 47.0
    t = run_clock(EmitterClock("stream", 10**6), frames, fps, np.full(frames, rho))
    T = frames / fps
    assert t.size == math.floor(rho * T + 0.5)
    np.testing.assert_allclose(t, (np.arange(t.size) + 0.5) / rho, atol=1e-12)


def test_stream_clock_integrates_a_changing_rate_and_carries_fractions():
    fps, frames = 24.0, 200
    rng = np.random.default_rng(3)
    rate = rng.uniform(0.0, 40.0, frames)           # many frames emit less than one particle
    t = run_clock(EmitterClock("stream", 10**6), frames, fps, rate)
    running = np.concatenate([[0.0], np.cumsum(rate / fps)])
    assert t.size == math.floor(running[-1] + 0.5)
    assert np.all(np.diff(t) >= 0)
    # the k-th particle leaves when the running count crosses k + 1/2
    count_at = np.interp(t, np.arange(frames + 1) / fps, running)
    np.testing.assert_allclose(count_at, np.arange(t.size) + 0.5, atol=1e-9)


def test_stream_clock_respects_start_stop_and_count():
    fps = 30.0
    t = run_clock(EmitterClock("stream", 10**6, start=0.5, stop=1.5), 90, fps, np.full(90, 20.0))
    assert t.min() >= 0.5 and t.max() < 1.5 and t.size == 20
    t = run_clock(EmitterClock("stream", 7), 90, fps, np.full(90, 20.0))
    assert t.size == 7


def test_bursts_follow_the_strength_and_land_on_their_triggers():
    fps = 30.0
    trig = [0.25, 0.5, 1.0, 1.01]
    strength = [1.0, 0.5, 0.01, 0.0]
    t = run_clock(EmitterClock("onset", 10**6), 60, fps, None, 40.0, trig, strength)
    sizes = [int(np.sum(t == x)) for x in trig]
    assert sizes == [40, 20, 1, 1]                  # at least one particle per trigger
    t = run_clock(EmitterClock("beat", 50), 60, fps, None, 40.0, trig)
    assert t.size == 50 and np.sum(t == 0.25) == 40


def test_start_emits_the_burst_once_at_the_start_time():
    t = run_clock(EmitterClock("start", 100, start=0.2), 30, 30.0, None, 60.0)
    assert t.size == 60 and np.all(t == 0.2)


@pytest.mark.parametrize("nozzle", ["point", "disc", "box"])
def test_place_keeps_points_in_the_nozzle_and_directions_in_the_cone(nozzle):
    rng = np.random.default_rng(11)
    d = np.array([1.0, 2.0, -0.5])
    d /= np.linalg.norm(d)
    pos, size, spread, speed = np.array([0.3, 1.0, -0.2]), np.array([0.2, 0.1, 0.05]), 25.0, 3.5
    x, v = place(nozzle, pos, size, d, spread, speed, rng.random((4000, 5)))
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), speed, rtol=1e-12)
    cos = v @ d / speed
    assert cos.min() >= math.cos(math.radians(spread)) - 1e-12
    assert cos.max() > math.cos(math.radians(1.0))          # the cone is filled, axis included
    rel = x - pos
    if nozzle == "point":
        assert np.all(rel == 0)
    elif nozzle == "disc":
        assert np.abs(rel @ d).max() < 1e-12                # in the disc's plane
        assert np.linalg.norm(rel, axis=1).max() <= size[0] * (1 + 1e-12)
        # uniform over the area: half the points inside radius R / sqrt(2)
        inner = np.mean(np.linalg.norm(rel, axis=1) < size[0] / math.sqrt(2))
        assert abs(inner - 0.5) < 4 * math.sqrt(0.25 / 4000)
    else:
        assert np.all(np.abs(rel) <= size * (1 + 1e-12))
    lo, hi = nozzle_box(nozzle, pos, size, d, 0.01)
    assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)


def fake_features(times, values):
    values = {k: np.asarray(v, float) for k, v in values.items()}
    return SimpleNamespace(times=np.asarray(times, float), value=lambda name: values[name], beats=np.array([0.5, 1.0]))


def binding(feature="rms", target="physics.gravity", **kw):
    d = dict(index=0, feature=feature, target=target, scale=1.0, offset=0.0, smoothing=0.0, channel="mix",
             normalize=True)
    d.update(kw)
    return SimpleNamespace(**d)


def test_binding_series_is_offset_plus_scale_times_the_normalised_smoothed_feature():
    hop_t = np.arange(200) * 0.01
    rms = 0.5 + 0.4 * np.sin(hop_t * 3.0)
    f = {"mix": fake_features(hop_t, {"rms": rms})}
    fps, frames = 30.0, 50
    b = binding(scale=2.0, offset=-1.0, smoothing=0.1)
    got = BindingSet([b], f, fps).series("physics.gravity", frames)
    t = np.arange(frames) / fps
    n = np.interp(t, hop_t, rms) / rms.max()
    a = 1.0 - math.exp(-1.0 / (fps * 0.1))
    s = np.empty(frames)
    s[0] = n[0]
    for k in range(1, frames):
        s[k] = s[k - 1] + a * (n[k] - s[k - 1])
    np.testing.assert_allclose(got, -1.0 + 2.0 * s, rtol=1e-12)
    assert BindingSet([b], f, fps).series("physics.restitution", frames) is None
    # two bindings on one target add
    two = BindingSet([b, binding(scale=1.0, smoothing=0.0, normalize=False)], f, fps).series("physics.gravity", frames)
    np.testing.assert_allclose(two, got + np.interp(t, hop_t, rms), rtol=1e-12)


def test_live_bindings_follow_the_same_recursion():
    fps = 30.0
    values = np.linspace(0.1, 1.0, 20)
    live = LiveBindings([binding(smoothing=0.2, normalize=False, scale=3.0)], fps)
    got = [live.frame({"mix": {"rms": x}})["physics.gravity"] for x in values]
    np.testing.assert_allclose(got, 3.0 * one_pole(values, smoothing_factor(0.2, fps)), rtol=1e-12)


def test_physics_parameters_scale_or_set_gravity():
    scene = SimpleNamespace(physics=SimpleNamespace(gravity=(0.0, -9.81, 0.0)))
    assert physics_parameters(scene, {"physics.gravity": 0.5})["gravity"] == (0.0, -4.905, 0.0)
    out = physics_parameters(scene, {"physics.gravity.x": 2.0, "physics.restitution": 1.7})
    assert out["gravity"] == (2.0, -9.81, 0.0) and out["restitution"] == 1.0


SCENE = """
[scene]
fps = 30
[domain]
min = [-1, 0, -1]
max = [1, 2, 1]
[audio]
file = "{audio}"
bands = 4
[[emitters]]
name = "kick"
emit = "onset"
trigger = "band:0"
position = [0, 0.2, 0]
size = 0.1
{extra}
"""


@pytest.mark.parametrize("extra, key, words", [
    ('[[bindings]]\nfeature = "band:4"\ntarget = "kick.rate"', "bindings[0].feature", "band index"),
    ('[[bindings]]\nfeature = "loudness"\ntarget = "kick.rate"', "bindings[0].feature", "unknown feature"),
    ('[[bindings]]\nfeature = "rms"\ntarget = "snare.rate"', "bindings[0].target", "unknown target"),
    ('[[bindings]]\nfeature = "rms"\ntarget = "kick.colour"', "bindings[0].target", "unknown target"),
    ('[[bindings]]\nfeature = "rms"\ntarget = "render.colour"', "bindings[0].target", "render.color.hue"),
    ('[[bindings]]\nfeature = "rms"\ntarget = "render.background"', "bindings[0].target", "unknown target"),
    ('[[bindings]]\nfeature = "rms"\ntarget = "kick.rate"\nchannel = "centre"', "bindings[0].channel", "must be one of"),
    ('[[emitters]]\nname = "kick"\nposition = [0, 0.5, 0]', "emitters[1].name", "already used"),
    ('[[emitters]]\nname = "hat"\nposition = [0, 0.5, 0]\nnozzle = "cone"', "emitters[1].nozzle", "must be one of"),
    ('[[emitters]]\nname = "hat"\nposition = [0, 0.5, 0]\ndirection = [0, 0, 0]', "emitters[1].direction", "zero"),
    ('[[emitters]]\nname = "hat"\nposition = [0, 5, 0]', "emitters[1].position", "not inside the domain"),
    ('[[emitters]]\nname = "hat"\nposition = [0, 0.5, 0]\nemit = "onset"\ntrigger = "band:9"',
     "emitters[1].trigger", "band:K"),
])
def test_bad_emitter_and_binding_keys_name_the_key(tmp_path, extra, key, words):
    audio = (tmp_path / "a.wav")
    audio.write_bytes(b"x")                     # parsing only checks the file exists
    text = SCENE.format(audio=audio.name, extra=extra)      # beside the scene: relative, as a user writes it
    with pytest.raises(SceneError) as err:
        parse_scene(textwrap.dedent(text), tmp_path / "s.toml")
    msg = str(err.value)
    assert msg.startswith("s.toml: ") and key in msg and words in msg and "\n" not in msg


def test_onset_emitter_without_a_sound_is_refused(tmp_path):
    text = """
    [[emitters]]
    name = "kick"
    emit = "onset"
    position = [0, 0.2, 0]
    """
    with pytest.raises(SceneError, match=r"s.toml: audio: missing: emitters\[0\].emit needs the scene's sound"):
        parse_scene(textwrap.dedent(text), tmp_path / "s.toml")


def test_a_scene_of_emitters_only_parses(tmp_path):
    text = """
    [[emitters]]
    name = "jet"
    position = [0, 0.2, 0]
    rate = 50
    count = 100
    """
    scene = parse_scene(textwrap.dedent(text), tmp_path / "s.toml")
    assert scene.particle_count == 100 and not scene.needs_features
