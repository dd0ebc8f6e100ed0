"""The interactive viewer in a real GGUI window under Xvfb, driven by xdotool.

Reference behaviour (README): the window opens titled "particle-sandbox - <scene>", `p`
saves a screenshot into the output folder named by scene and frame, space pauses, a left drag
orbits, `r` resets, escape closes it and the command exits 0.  The screenshots show each change.
`sandbox live SCENE --input FILE` drives the same window from sound arriving hop by hop
(app.live's file source at real-time pace): each click fires a burst that appears in it.
"""
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.conftest import ROOT, SCENES, require_arch

pytestmark = pytest.mark.window


@pytest.fixture
def xvfb():
    if not (shutil.which("Xvfb") and shutil.which("xdotool")):
        pytest.skip("Xvfb and xdotool are absent (Debian packages xvfb xdotool)")
    require_arch("vulkan")  # GGUI draws through Vulkan (lavapipe here)
    for n in range(90, 130):
        if not os.path.exists(f"/tmp/.X11-unix/X{n}") and not os.path.exists(f"/tmp/.X{n}-lock"):
            break
    display = f":{n}"
    proc = subprocess.Popen(["Xvfb", display, "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(100):
        if os.path.exists(f"/tmp/.X11-unix/X{n}"):
            break
        time.sleep(0.05)
    yield display
    proc.terminate()
    proc.wait(timeout=10)


class Window:
    """The viewer in a subprocess and xdotool driving its window."""

    def __init__(self, display, tmp_path, size=(320, 240), command=(str(SCENES / "test_small.toml"),)):
        self.env = dict(os.environ, DISPLAY=display, PYTHONPATH=str(ROOT))
        self.out = tmp_path / "shots"
        self.proc = subprocess.Popen([sys.executable, "-m", "app.cli", *command, "--arch", "cpu",
                                      "--frames", "100000", "--out", str(self.out), "--width", str(size[0]),
                                      "--height", str(size[1])], cwd=tmp_path, env=self.env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        found = subprocess.run(["xdotool", "search", "--sync", "--name", "particle-sandbox"], env=self.env,
                               capture_output=True, text=True, timeout=120)
        assert found.returncode == 0, self.proc.stderr.read() if self.proc.poll() is not None else found.stderr
        self.win = found.stdout.split()[0]
        time.sleep(1.0)
        self.xdo("windowactivate", "--sync", self.win)

    def xdo(self, *args):
        subprocess.run(["xdotool", *args], env=self.env, timeout=30)

    def key(self, name):
        self.xdo("key", "--window", self.win, name)

    def shots(self):
        return set(self.out.glob("*.png")) if self.out.exists() else set()

    def shot(self, timeout=240):
        """Press p until a new screenshot appears (the first frames compile the pipeline)."""
        before = self.shots()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.proc.poll() is None:
            self.key("p")
            for _ in range(20):
                time.sleep(0.25)
                new = self.shots() - before
                if new:
                    time.sleep(0.3)              # written whole (one write_bytes)
                    return new.pop()
        raise AssertionError("the p key did not save a screenshot: " + (self.proc.stderr.read()
                                                                         if self.proc.poll() is not None else ""))

    def drag(self, x0, y0, dx, steps=8):
        self.xdo("mousemove", "--window", self.win, str(x0), str(y0))
        time.sleep(0.5)
        self.xdo("mousedown", "1")
        time.sleep(0.5)
        for k in range(1, steps + 1):
            self.xdo("mousemove", "--window", self.win, str(x0 + dx * k // steps), str(y0))
            time.sleep(0.25)
        time.sleep(0.5)
        self.xdo("mouseup", "1")
        time.sleep(0.5)

    def close(self):
        if self.proc.poll() is None:
            self.key("Escape")
        try:
            return self.proc.wait(timeout=120)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


def scene_part(path):
    """The screenshot right of the panel (the panel's figures change every frame)."""
    import imageio.v3 as iio
    img = iio.imread(path).astype(np.int32)
    return img[:, int(img.shape[1] * 0.36):]


def frame_of(path) -> int:
    return int(path.stem.split("_frame_")[1].split("_")[0])


def test_orbit_pause_reset_and_screenshots_show_each_change(xvfb, tmp_path):
    w = Window(xvfb, tmp_path)
    try:
        w.shot()                                   # running: the pipeline is compiled
        w.key("space")                             # pause
        time.sleep(1.0)
        paused_a = w.shot()
        time.sleep(1.5)
        paused_b = w.shot()
        assert frame_of(paused_a) == frame_of(paused_b) > 0, (paused_a, paused_b)
        assert np.abs(scene_part(paused_a) - scene_part(paused_b)).max() <= 1      # nothing moved
        w.drag(200, 120, 80)                       # orbit
        orbited = w.shot()
        assert frame_of(orbited) == frame_of(paused_b)
        assert np.abs(scene_part(orbited) - scene_part(paused_b)).mean() > 2.0
        w.key("r")                                 # reset: frame 0 again, the camera stays
        deadline = time.monotonic() + 300
        reset = w.shot(timeout=300)
        while frame_of(reset) != 0 and time.monotonic() < deadline:
            reset = w.shot(timeout=300)
        assert frame_of(reset) == 0
        assert np.abs(scene_part(reset) - scene_part(orbited)).mean() > 0.5   # the block back up
        assert w.close() == 0, w.proc.stderr.read()
    finally:
        w.close()


def test_window_opens_takes_screenshot_and_closes_on_escape(xvfb, tmp_path):
    w = Window(xvfb, tmp_path, size=(96, 72))
    try:
        shot = w.shot()
        assert shot.parent == tmp_path / "shots" and shot.name.startswith("test_small_frame_")
        assert w.close() == 0, w.proc.stderr.read()
    finally:
        w.close()
    import imageio.v3 as iio
    img = iio.imread(shot)
    assert img.shape == (72, 96, 3)
    assert img.reshape(-1, 3).astype(float).var(axis=0).sum() > 50.0


def test_live_input_drives_the_window(xvfb, tmp_path):
    # Reference: the clicks at 1.0, 1.4 and 1.8 s of the file each fire a burst of the onset
    # emitter (tests/test_audio_reactive.py: within 2 hops + one frame of the hop holding it);
    # before the first click the window shows no particle, after the last the bursts are on screen.
    import re

    from tests.test_audio_reactive import ONSET_EMITTER, SR, click_track, write_scene
    clicks = np.array([1.0, 1.4, 1.8])
    audio = click_track(tmp_path / "clicks.wav", times=clicks, seconds=3.0)
    scene = write_scene(tmp_path, ONSET_EMITTER, audio)
    w = Window(xvfb, tmp_path, command=("live", str(scene.path), "--input", str(audio)))
    try:
        w.key("space")                 # pause at once: the sound is read only while frames advance
        before = w.shot()
        first_click_frame = int(clicks[0] * scene.meta.fps)
        assert frame_of(before) < first_click_frame, before
        w.key("space")
        after = w.shot()
        deadline = time.monotonic() + 300
        while frame_of(after) < (clicks[-1] + 0.5) * scene.meta.fps and time.monotonic() < deadline:
            time.sleep(1.0)
            after = w.shot()
        assert frame_of(after) >= (clicks[-1] + 0.5) * scene.meta.fps, after
        changed = np.abs(scene_part(after) - scene_part(before)).max(axis=-1) > 40
        assert changed.sum() > 30, changed.sum()          # the bursts' particles, not noise
        assert w.close() == 0, w.proc.stderr.read()
    finally:
        w.close()
    line = w.proc.stdout.read()
    m = re.search(r"live, (\d+) frames, (\d+) particles, burst latency <= ([\d.]+) ms", line)
    assert m, line
    bound_ms = 1e3 * (2 * scene.audio.hop / SR + 1 / scene.meta.fps)
    assert int(m.group(2)) >= clicks.size and float(m.group(3)) <= bound_ms + 0.05, (line, bound_ms)   # printed to 0.1 ms


def test_a_reset_in_the_live_window_keeps_reading_the_same_source(tmp_path):
    # Reference: `r` rebuilds the scene (app.viewer.Viewer.rebuild); a live session stays live,
    # its new driver reading on from where the source was, so the sound does not stop at a reset.
    # Offscreen GGUI window (show_window=False): Vulkan (lavapipe here), no display needed.
    require_arch("vulkan")
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app.live import FileSource, LiveDriver, load_live_scene
    from app.session import Session
    from app.viewer import Viewer
    from tests.test_audio_reactive import ONSET_EMITTER, click_track, write_scene
    audio = click_track(tmp_path / "clicks.wav")
    scene = write_scene(tmp_path, ONSET_EMITTER, audio)
    session = Session(scene, render=False, live=True)
    source = FileSource(audio, realtime=False)
    session.live = LiveDriver(session, source)
    window = ti.ui.Window("live reset", (64, 48), show_window=False, vsync=False)
    viewer = Viewer(scene, window, session, tmp_path / "shots", load_live_scene)
    for _ in range(3):
        assert viewer.frame([], set(), (0.9, 0.5), 1 / 30)
    read = source.position
    assert read == round(3 / scene.meta.fps * source.sample_rate)       # 3 frames of sound
    assert viewer.frame(["r"], set(), (0.9, 0.5), 1 / 30)                 # reset, then one frame
    assert viewer.session is not session and viewer.session.frame_index == 1
    assert viewer.session.live is not None and viewer.session.live.source is source
    assert source.position == read + round(1 / scene.meta.fps * source.sample_rate)
    window.destroy()


def test_reset_after_a_numerical_failure_runs_the_scene_again(tmp_path):
    # Reference: a NumericalError in a frame stops the simulation with its message in the panel
    # ("numerical failure, paused (r resets)"); `r` rebuilds the scene (Viewer.rebuild), clears
    # that message and lets the new run go on, so the next frame advances it.
    # Offscreen GGUI window (show_window=False): Vulkan (lavapipe here), no display needed.
    require_arch("vulkan")
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app.scene import load_scene
    from app.session import Session
    from app.viewer import Viewer
    from sim.world import NumericalError
    scene = load_scene(ROOT / "scenes" / "test_small.toml")
    session = Session(scene, render=False)

    def fail():
        raise NumericalError(3, 0, "dynamics", "position not finite")
    session.advance_frame = fail
    window = ti.ui.Window("numerical reset", (64, 48), show_window=False, vsync=False)
    viewer = Viewer(scene, window, session, tmp_path / "shots", load_scene)
    assert viewer.frame([], set(), (0.9, 0.5), 1 / 30)
    assert viewer.message.startswith("numerical") and viewer.paused
    assert viewer.frame([], set(), (0.9, 0.5), 1 / 30)                 # stopped: nothing runs
    assert viewer.frame(["r"], set(), (0.9, 0.5), 1 / 30)              # reset, then one frame
    assert viewer.message == "" and not viewer.paused
    assert viewer.session is not session and viewer.session.frame_index == 1
    window.destroy()


def test_the_software_window_shows_its_frame_and_draws_again_only_what_changed(tmp_path):
    # Reference: where the window uses the software renderer (app.viewer.ImagePresenter; "auto" on
    # lavapipe), the window's pixels are the renderer's 8-bit frame, exactly (outside the panel);
    # the colours and occlusion grid are redone only when the state or the colours change (a step,
    # a push), the frame only when that or the camera does, and a paused window with the camera
    # still shows the last frame again.  Offscreen GGUI window (show_window=False), lavapipe here.
    require_arch("vulkan")
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app.scene import load_scene
    from app.session import Session
    from app.viewer import PANEL, PREVIEW_MIN, Viewer, window_renderer
    scene = load_scene(ROOT / "scenes" / "test_small.toml")
    session = Session(scene, render=False)
    w, h = 160, 120
    window = ti.ui.Window("software window", (w, h), show_window=False, vsync=False)
    viewer = Viewer(scene, window, session, tmp_path / "shots", load_scene, renderer="software")
    assert viewer.renderer_kind == "software" and viewer.presenter is not None

    def shown():
        img = window.get_image_buffer_as_numpy()                 # (w, h, 4) in [0, 1], row 0 at the bottom
        return np.round(img[:, ::-1, :3].transpose(1, 0, 2) * 255).astype(np.int16)

    assert viewer.frame([], set(), (0.9, 0.5), 1 / 30)           # a step: everything drawn
    assert viewer.redraws == [1, 1, 0]
    right = int(np.ceil((PANEL[0] + PANEL[2]) * w)) + 1          # right of the panel
    frame = viewer.session.renderer.frame.astype(np.int16)
    assert frame[:, right:].std() > 0                              # particles and walls, not a blank image
    np.testing.assert_array_equal(shown()[:, right:], frame[:, right:])
    assert viewer.frame([" "], set(), (0.9, 0.5), 1 / 30)          # pause: no step, nothing changed
    assert viewer.paused and viewer.redraws == [1, 1, 0]
    assert viewer.frame([], set(), (0.9, 0.5), 1 / 30)
    assert viewer.redraws == [1, 1, 0]
    np.testing.assert_array_equal(shown()[:, right:], frame[:, right:])
    assert viewer.frame([], {"d"}, (0.9, 0.5), 1 / 30)             # the camera moves: a new frame only
    assert viewer.redraws == [1, 2, 0]                              # (a small window: no half-size frame)
    assert (viewer.session.renderer.frame.astype(np.int16) != frame).any()
    assert viewer.frame(["."], set(), (0.9, 0.5), 1 / 30)          # one step while paused: all again
    assert viewer.redraws == [2, 3, 0]
    window.destroy()
    # a window of PREVIEW_MIN or more: while the camera moves, half-size frames; once it stops, the
    # full frame, shown exactly; a screenshot taken while moving is the full frame of that view
    big = ti.ui.Window("software window, large", PREVIEW_MIN, show_window=False, vsync=False)
    viewer = Viewer(scene, big, Session(scene, render=False, reuse_runtime=True), tmp_path / "shots", load_scene,
                    renderer="software")
    assert viewer.frame([" "], set(), (0.9, 0.5), 1 / 30) and viewer.redraws == [1, 1, 0]
    for k in range(1, 3):
        assert viewer.frame([], {"d"}, (0.9, 0.5), 1 / 30) and viewer.redraws == [1, 1, k]
    assert viewer.preview[0].width == PREVIEW_MIN[0] // 2
    kept = viewer.session.renderer, viewer.preview
    assert viewer.frame(["r"], {"d"}, (0.9, 0.5), 1 / 30)          # a reset reuses the World: and both renderers
    assert viewer.session.reused and viewer.session.renderer is kept[0] and viewer.preview is kept[1]
    assert viewer.redraws == [2, 2, 2]                              # recoloured; a first frame after a reset is full
    assert viewer.frame([], {"d"}, (0.9, 0.5), 1 / 30) and viewer.redraws == [2, 2, 3]
    shot = viewer.screenshot()
    assert viewer.redraws == [2, 3, 3]                              # the full frame of the moved view
    assert viewer.frame([], set(), (0.9, 0.5), 1 / 30) and viewer.redraws == [2, 3, 3]   # it stopped: shown
    img = big.get_image_buffer_as_numpy()
    full = viewer.session.renderer.frame.astype(np.int16)
    right = int(np.ceil((PANEL[0] + PANEL[2]) * PREVIEW_MIN[0])) + 1
    np.testing.assert_array_equal(np.round(img[:, ::-1, :3].transpose(1, 0, 2) * 255).astype(np.int16)[:, right:],
                                  full[:, right:])
    assert shot.exists()
    big.destroy()
    assert window_renderer("ggui") == "ggui" and window_renderer("software") == "software"
    with pytest.raises(ValueError):
        window_renderer("opengl")


def test_a_reload_that_needs_a_new_world_starts_taichi_again_in_a_new_window(tmp_path):
    # Reference: a saved scene that the running World cannot take (here the domain's box taken
    # away, then back: the walls are compiled in) is built in a new Taichi program (Viewer.rebuild with a
    # Restart), where the offline cache serves the kernels of a structure it has seen; a World
    # built beside the old one in the same program compiles every kernel again.  The window goes
    # before the program (GGUI reads the fields of the program it was made in) and a new one of
    # the same size shows the new scene, titled by it, with the camera kept.  Twice in a row,
    # GGUI's own renderer drawing each (its staging caches outlive a reset and are emptied:
    # app.viewer.forget_ggui_buffers).  Offscreen GGUI windows (show_window=False), lavapipe here.
    require_arch("vulkan")
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app.scene import load_scene
    from app.session import Session
    from app.viewer import PANEL, Restart, Viewer
    small = (ROOT / "scenes" / "test_small.toml").read_text()
    path = tmp_path / "small.toml"
    path.write_text(small)
    scene = load_scene(path)
    restart = Restart(arch="cpu", precision="f32", show_window=False)
    size = (64, 48)
    session = Session(scene, render=False, headroom=True)   # (it starts Taichi: the window comes after)
    viewer = Viewer(scene, restart.window(scene, size), session, tmp_path / "shots", load_scene,
                    renderer="ggui", restart=restart)
    assert viewer.frame([], set(), (0.9, 0.5), 1 / 30)
    camera = viewer.input.camera
    off = small.replace("seed = 7", "seed = 8").replace("[domain]\nmin = [-0.5, 0.0, -0.5]\nmax = [0.5, 1.0, 0.5]\n", "")
    assert "[domain]" not in off and "seed = 8" in off
    for text, walls in ((off, False), (small, True)):
        program, shown = ti.lang.impl.get_runtime().prog, viewer.window
        time.sleep(0.05)                                  # a new modification time
        path.write_text(text)
        deadline = time.monotonic() + 10
        while not viewer.reload_if_saved(time.monotonic()):
            assert time.monotonic() < deadline, "the save was not seen"
            time.sleep(0.05)
        assert "new Taichi program" in viewer.note and viewer.message == "", (viewer.note, viewer.message)
        assert ti.lang.impl.get_runtime().prog is not program and viewer.window is not shown
        assert viewer.window.get_window_shape() == size and viewer.input.camera is camera
        s = viewer.session
        assert not s.reused and s.scene is viewer.scene and s.world.cfg.has_domain == walls
        n = s.world.particle_total
        assert n == 729
        np.testing.assert_array_equal(s.world.arrays()["x"][:n], s.initial.x.astype(np.float32))
        assert viewer.frame([], set(), (0.9, 0.5), 1 / 30) and s.frame_index == 1
        img = viewer.window.get_image_buffer_as_numpy()[int(np.ceil((PANEL[0] + PANEL[2]) * size[0])) + 1:]
        assert img[..., :3].std() > 0                     # particles and walls drawn, not a blank window
    viewer.window.destroy()


def test_a_reload_asks_for_a_new_program_where_the_scene_changes_precision_or_arch(tmp_path):
    # Reference: the running program has one precision and arch (sim.runtime.init); a saved scene
    # that names others is built in a new one (Viewer.rebuild via Restart.wants_new_program),
    # unless the command line fixed them, as a new launch with the same command would.
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    from app.scene import load_scene
    from app.viewer import Restart
    small = (ROOT / "scenes" / "test_small.toml").read_text()
    scenes = {}
    for name, text in (("same", small), ("f64", small.replace('precision = "f32"', 'precision = "f64"')),
                       ("auto", small.replace("[scene]", '[scene]\narch = "auto"')),
                       ("vulkan", small.replace("[scene]", '[scene]\narch = "vulkan"'))):
        (tmp_path / f"{name}.toml").write_text(text)
        scenes[name] = load_scene(tmp_path / f"{name}.toml")
    assert scenes["f64"].meta.precision == "f64" and scenes["vulkan"].meta.arch == "vulkan"
    free = Restart()
    assert [free.wants_new_program(scenes[k]) for k in ("same", "f64", "auto", "vulkan")] == [False, True, False, True]
    fixed = Restart(arch="cpu", precision="f32")
    assert not any(fixed.wants_new_program(s) for s in scenes.values())
