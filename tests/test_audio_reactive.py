"""Sound-driven scenes through the pipeline users run (Session / World / CLI).

References: a click at time t_c is an onset reported within ±N/(4 sr) + one hop of t_c
(sim.features: frame centres, ±50 ms is the issue's bound); an onset emitter schedules its
burst at the onset's time, and sim.emission releases a due particle at the first step whose
midpoint passes it, so a burst with room leaves in the frame that holds its onset or, when the
onset lies in a frame's last half step, the next one ("within one frame").  A bound
``physics.gravity`` is app.bindings' series for that frame, applied before the frame's steps.
The live path reads the same audio hop by hop; it fires a burst when its onset is decided,
at most 2 hops (the look-ahead) after the hop that holds it arrived, and the world releases it
by the end of that frame: latency <= 2 hops + one frame.
"""
from __future__ import annotations

import textwrap

import numpy as np
import pytest
import soundfile

from tests.conftest import runtime_for

SR = 22050
CLICKS = np.array([0.30, 0.75, 1.10, 1.62])          # [s], irregular: no tempo to lean on


def click_track(path, times=CLICKS, seconds=2.0, stereo=False):
    x = np.zeros(int(SR * seconds))
    burst = np.exp(-np.arange(200) / 30.0) * np.random.default_rng(1).standard_normal(200)
    for t in times:
        i = int(round(t * SR))
        x[i:i + burst.size] += 0.8 * burst
    data = np.stack([x, 0.2 * x], axis=1) if stereo else x
    soundfile.write(path, data, SR, subtype="FLOAT")
    return path


def write_scene(tmp_path, body: str, audio) -> "Scene":
    from app.scene import load_scene
    text = textwrap.dedent(f"""
    [scene]
    name = "clicks"
    fps = 30
    substeps = 2
    frames = 60
    arch = "cpu"
    [physics]
    gravity = [0, -9.81, 0]
    [domain]
    min = [-1, 0, -1]
    max = [1, 2, 1]
    [audio]
    file = "{audio.name}"
    frame_size = 512
    hop = 256
    bands = 4
    """) + textwrap.dedent(body)
    path = tmp_path / "clicks.toml"
    path.write_text(text)
    return load_scene(path)


ONSET_EMITTER = """
[[emitters]]
name = "pop"
emit = "onset"
nozzle = "disc"
position = [0, 0.3, 0]
size = 0.3
direction = [0, 1, 0]
spread = 20
speed = 2.0
burst = 12
count = 200
radius = 0.02
"""


def live_counts(session, frames):
    counts = [session.world.state.count()]
    for _ in range(frames):
        session.advance_frame()
        counts.append(session.world.state.count())
    return np.array(counts)


def test_onset_bursts_leave_within_one_frame_of_their_clicks(tmp_path):
    runtime_for("cpu", "f32")
    from app.session import Session
    scene = write_scene(tmp_path, ONSET_EMITTER, click_track(tmp_path / "clicks.wav"))
    session = Session(scene, render=False)
    f = session.initial.features["mix"]
    assert f.onsets.size == CLICKS.size
    np.testing.assert_allclose(f.onsets, CLICKS, atol=0.05)
    frames = 60
    counts = live_counts(session, frames)              # counts[k]: live after frame k's steps
    grew = np.flatnonzero(np.diff(counts) > 0)         # frame index whose steps released particles
    expected = np.floor(f.onsets * scene.meta.fps).astype(int)
    for k in expected:
        assert np.any((grew == k) | (grew == k + 1)), (k, grew)
    # nothing leaves at any other time: every release is one of the bursts
    assert set(grew.tolist()) <= set(expected.tolist()) | set((expected + 1).tolist())
    # burst size follows the strength: round(12 s), at least one; all released (room in the disc)
    sizes = np.maximum(1, np.rint(12 * f.onset_strengths)).astype(int)
    assert counts[-1] == sizes.sum()


def test_a_bound_gravity_follows_the_binding_each_frame(tmp_path):
    runtime_for("cpu", "f32")
    from app.bindings import BindingSet
    from app.session import Session
    body = ONSET_EMITTER + """
    [[bindings]]
    feature = "rms"
    target = "physics.gravity"
    scale = 2.0
    offset = 0.5
    smoothing = 0.05
    """
    scene = write_scene(tmp_path, body, click_track(tmp_path / "clicks.wav"))
    session = Session(scene, render=False)
    series = BindingSet(scene.bindings, session.initial.features, scene.meta.fps).series("physics.gravity", 20)
    for k in range(20):
        session.advance_frame()
        np.testing.assert_allclose(session.world.gravity, np.array([0.0, -9.81, 0.0]) * series[k], rtol=1e-12)
    assert series.max() > series.min() + 0.5           # the clicks move it


def test_brightness_binding_sets_the_colour_key_of_each_particle(tmp_path):
    runtime_for("cpu", "f32")
    from app.session import Session
    body = ONSET_EMITTER + """
    [[bindings]]
    feature = "rms"
    target = "pop.brightness"
    smoothing = 0
    """
    scene = write_scene(tmp_path, body, click_track(tmp_path / "clicks.wav"))
    session = Session(scene, render=False)
    tag = session.initial.tag
    # tag = palette index (no particle groups: 0) + (1 - brightness) / 2, brightness in [0, 1]
    assert np.all((tag >= 0) & (tag <= 0.5)) and np.ptp(tag) > 0.01


COLOR_BINDINGS = """
[[bindings]]
feature = "rms"
target = "render.color"
scale = 0.8
offset = 0.2
[[bindings]]
feature = "centroid"
target = "render.color.hue"
scale = 0.5
"""


def test_render_color_bindings_grade_every_particle_colour_each_frame(tmp_path):
    # Reference: the colour drawn at frame k is clamp(M_k c) with c the palette's colour and
    # M_k = app.palettes.color_grade(gain_k, hue_k), gain_k and hue_k app.bindings' series of
    # render.color and render.color.hue at frame k.  f32 kernel: |error| <= a few ulp of 1.
    runtime_for("cpu", "f32")
    from app.bindings import BindingSet
    from app.palettes import color_grade, grade_numpy
    from app.session import Session
    body = ONSET_EMITTER.replace('name = "pop"', 'name = "pop"\ncolor = [0.9, 0.3, 0.1]') + COLOR_BINDINGS
    body += '[render]\nwidth = 32\nheight = 24\ncolor_by = "emitter"\n'
    scene = write_scene(tmp_path, body, click_track(tmp_path / "clicks.wav"))
    session = Session(scene, width=32, height=24)
    bindings = BindingSet(scene.bindings, session.initial.features, scene.meta.fps)
    gain, hue = bindings.series("render.color", 40), bindings.series("render.color.hue", 40)
    w, colors, drawn = session.world, session.colors, 0
    for k in range(1, 40):
        session.advance_frame()
        session.draw_frame()
        n = w.state.count()
        if n == 0:
            continue
        graded = colors.particle_color.to_numpy()[:n]
        colors.color(w.state, w.model, "emitter", session._color_scale)       # the palette alone
        plain = colors.particle_color.to_numpy()[:n]
        np.testing.assert_allclose(graded, grade_numpy(plain, color_grade(gain[k], hue[k])), atol=4e-7)
        drawn += 1
    assert drawn > 10
    assert np.ptp(gain) > 0.5 and np.ptp(hue) > 0.1        # the clicks move both


def test_live_render_color_follows_the_sound_as_it_arrives(tmp_path):
    # Reference: live, a normalised binding divides by the peak so far (app.bindings.LiveBindings):
    # before the first click (0.30 s) rms is 0, so the gain is the offset exactly; in the frame
    # whose hops first hold the click the rms is its own peak, so the gain is offset + scale.
    runtime_for("cpu", "f32")
    from app.live import FileSource, LiveDriver
    from app.palettes import color_grade
    from app.session import Session
    body = ONSET_EMITTER + COLOR_BINDINGS[: COLOR_BINDINGS.index("[[bindings]]", 5)]     # render.color only
    audio = click_track(tmp_path / "clicks.wav")
    scene = write_scene(tmp_path, body, audio)
    session = Session(scene, render=False, live=True)
    session.live = LiveDriver(session, FileSource(audio, realtime=False))
    assert session.color_grade is None                  # nothing heard yet: nothing to apply
    gains = []
    for _ in range(12):
        session.advance_frame()
        gains.append(session.color_grade[0, 0])           # hue unbound: the grade is gain * I
    first = int(np.ceil(0.30 * scene.meta.fps))        # frames 0 .. first-2 end before the click
    assert np.allclose(gains[: first - 1], 0.2, atol=1e-12)
    assert any(np.isclose(g, 1.0, atol=1e-12) for g in gains[first - 1: first + 2]), gains
    np.testing.assert_allclose(session.color_grade, color_grade(gains[-1]), atol=1e-12)


def test_audio_group_emits_its_spectrum_on_onsets(tmp_path):
    runtime_for("cpu", "f32")
    from app.builder import initial_state
    audio = click_track(tmp_path / "clicks.wav")
    body = f"""
    [[particles]]
    kind = "audio"
    file = "{audio.name}"
    count = 300
    frame_size = 512
    hop = 256
    emit = "onset"
    position_min = [-0.5, 0.2, -0.5]
    position_max = [0.5, 0.4, 0.5]
    """
    scene = write_scene(tmp_path, body, audio)
    init = initial_state(scene)
    f = init.features["mix"]
    times = np.unique(init.emit_time)
    np.testing.assert_allclose(times, f.onsets, atol=1e-12)          # every particle at an onset's time
    share = np.array([np.sum(init.emit_time == t) for t in times]) / 300
    np.testing.assert_allclose(share, f.onset_strengths / f.onset_strengths.sum(), atol=2 / 300)


def test_live_from_a_file_fires_the_same_bursts_within_the_latency_bound(tmp_path):
    runtime_for("cpu", "f32")
    from app.live import FileSource, LiveDriver
    from app.session import Session
    audio = click_track(tmp_path / "clicks.wav")
    scene = write_scene(tmp_path, ONSET_EMITTER, audio)
    session = Session(scene, render=False, live=True)
    source = FileSource(audio, realtime=False)
    session.live = LiveDriver(session, source)
    frames = 60
    counts = live_counts(session, frames)
    bursts = session.live.bursts
    offline = Session(scene, render=False).initial.features["mix"]
    assert [b["onset_time"] for b in bursts] == pytest.approx(offline.onsets.tolist(), abs=1e-12)
    hop, frame_size = scene.audio.hop, scene.audio.frame_size
    bound = (2 * hop) / SR + 1.0 / scene.meta.fps
    lat = session.live.latencies()
    assert lat.size == CLICKS.size and np.all(lat <= bound + 1e-9), (lat, bound)
    sizes = np.maximum(1, np.rint(12 * offline.onset_strengths)).astype(int)
    assert counts[-1] == sizes.sum()


def test_live_without_an_input_device_is_a_clear_exit_2(tmp_path, capsys, monkeypatch):
    import builtins

    from app.cli import main
    real_import = builtins.__import__

    def no_sounddevice(name, *a, **k):
        if name == "sounddevice":
            raise ImportError("No module named 'sounddevice'")
        return real_import(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", no_sounddevice)
    scene = write_scene(tmp_path, ONSET_EMITTER, click_track(tmp_path / "clicks.wav"))
    code = main(["live", str(scene.path), "--headless", "--frames", "2", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no audio input here" in err[0] and "--input FILE" in err[0]


def test_live_on_this_machine_without_a_microphone_is_a_clear_exit_2(tmp_path, capsys):
    # the real DeviceSource: sounddevice missing, PortAudio missing, or no default input device
    # each end in one line and exit 2 (a machine with a microphone would start; skip there)
    try:
        import sounddevice
        sounddevice.check_input_settings()
        pytest.skip("this machine has an audio input device")
    except Exception:  # noqa: BLE001 -- ImportError, OSError (no PortAudio), PortAudioError (no device)
        pass
    from app.cli import main
    scene = write_scene(tmp_path, ONSET_EMITTER, click_track(tmp_path / "clicks.wav"))
    code = main(["live", str(scene.path), "--headless", "--frames", "2", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--input FILE" in err[0], err


def test_sandbox_live_from_a_file_writes_its_frames(tmp_path, capsys):
    import json

    from app.cli import main
    audio = click_track(tmp_path / "clicks.wav")
    scene = write_scene(tmp_path, ONSET_EMITTER, audio)
    out = tmp_path / "o"
    code = main(["live", str(scene.path), "--input", str(audio), "--fast", "--headless", "--frames", "15",
                 "--out", str(out), "--width", "64", "--height", "48", "--arch", "cpu"])
    printed = capsys.readouterr().out
    assert code == 0 and "burst latency" in printed
    doc = json.loads((out / "run.json").read_text())
    assert doc["frames"] == 15 and (out / "frame_00014.png").is_file()
    assert doc["live_particles"] > 0                # the clicks at 0.30 s fired (15 frames = 0.5 s)


def test_a_binding_reads_the_channel_it_names(tmp_path):
    # right = 0.2 x left, so with normalize = false the right channel's RMS is 0.2 x the left's
    # (RMS is linear in the amplitude; f32 kernels: 1e-5 relative)
    runtime_for("cpu", "f32")
    from app.bindings import BindingSet
    from app.builder import scene_features
    body = ONSET_EMITTER + """
    [[bindings]]
    feature = "rms"
    target = "pop.speed"
    channel = "left"
    normalize = false
    [[bindings]]
    feature = "rms"
    target = "pop.rate"
    channel = "right"
    normalize = false
    """
    scene = write_scene(tmp_path, body, click_track(tmp_path / "clicks.wav", stereo=True))
    features = scene_features(scene)
    assert set(features) == {"mix", "left", "right"}
    b = BindingSet(scene.bindings, features, scene.meta.fps)
    left, right = b.series("pop.speed", 50), b.series("pop.rate", 50)
    loud = left > 1e-3 * left.max()
    np.testing.assert_allclose(right[loud], 0.2 * left[loud], rtol=1e-4)


def test_a_burst_larger_than_its_nozzle_never_spawns_particles_into_each_other(tmp_path):
    # 150 particles of r = 2 cm on one onset from a disc of radius 6 cm (room for ~9 at a time):
    # sim.emission releases each only where it overlaps nobody by more than the slop (0.5 % r),
    # so the burst leaves over several steps; the deepest overlap of a particle released in a
    # frame with any live particle, at the end of that frame, stays within 10 % r (the accuracy
    # issue's bound for emitters; overlaps from later impacts are the contact solver's, not tested here)
    runtime_for("cpu", "f32")
    from app.session import Session
    # aimed sideways and fast enough that the spray clears the nozzle (a slow upward fountain
    # falls back onto its own nozzle and is rightly held back: it would leave at ~2 a step)
    body = ONSET_EMITTER.replace("burst = 12", "burst = 150").replace("size = 0.3", "size = 0.06") \
        .replace("speed = 2.0", "speed = 3.0").replace("direction = [0, 1, 0]", "direction = [1, 1, 0]") \
        .replace("position = [0, 0.3, 0]", "position = [-0.6, 0.3, 0]")
    scene = write_scene(tmp_path, body, click_track(tmp_path / "clicks.wav", times=[0.2]))
    session = Session(scene, render=False)
    deepest, before = 0.0, 0
    for _ in range(40):
        session.advance_frame()
        n = session.world.state.count()
        x = session.world.state.particle_x.to_numpy()[:n].astype(np.float64)
        if n > before and n > 1:
            d = np.linalg.norm(x[before:n, None] - x[None], axis=2)
            d[np.arange(n - before), np.arange(before, n)] = np.inf     # not with itself
            deepest = max(deepest, float((2 * 0.02 - d.min()) / 0.02))
        before = n
    assert session.world.state.count() == 150
    assert deepest <= 0.10, deepest
