"""The window's input handling as plain objects fed synthetic events (no display, no Taichi):
app.controls' orbit camera, key / mouse mapping, scene watcher, reload decision, screenshot names."""
import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

from tests.conftest import SCENES
from app.controls import InputState, OrbitCamera, SceneWatcher, screenshot_path, try_reload


def camera():
    return OrbitCamera.from_eye_target((0.0, 1.0, 3.0), (0.0, 1.0, 0.0), fov=45.0)


def test_camera_round_trips_eye_and_target():
    cam = OrbitCamera.from_eye_target((1.0, 2.0, 3.0), (0.5, 0.2, -0.4))
    assert np.allclose(cam.eye(), (1.0, 2.0, 3.0), atol=1e-12)
    eye, target, up, fov = cam.as_tuple()
    assert np.allclose(target, (0.5, 0.2, -0.4)) and up == (0.0, 1.0, 0.0)


def test_orbit_turns_about_the_target_keeping_the_distance():
    cam = camera()
    cam.orbit(0.5, 0.0)                   # half a width: a quarter turn (pi / 2) about +y
    assert math.isclose(cam.yaw, -math.pi / 2, abs_tol=1e-12)
    assert np.allclose(cam.eye(), (-3.0, 1.0, 0.0), atol=1e-12)
    assert math.isclose(np.linalg.norm(cam.eye() - cam.target), 3.0)
    cam.orbit(0.0, -10.0)                 # far past the pole: pitch stops at 89 degrees
    assert math.isclose(cam.pitch, math.radians(89.0))


def test_pan_moves_target_and_eye_in_the_view_plane():
    cam = camera()
    before_eye, before_target = cam.eye(), cam.target.copy()
    cam.pan(0.1, 0.0, aspect=2.0)
    shift = cam.target - before_target
    f, r, u = cam.basis()
    h = 2 * 3.0 * math.tan(math.radians(45.0) / 2)
    assert np.allclose(shift, -r * 0.1 * h * 2.0)          # a drag to the right moves the scene right
    assert np.allclose(cam.eye() - before_eye, shift)
    assert abs(shift @ f) < 1e-12


def test_zoom_and_fly_keys():
    cam = camera()
    inp = InputState(cam)
    inp.frame(["="], set(), (0.5, 0.5))
    assert math.isclose(cam.distance, 3.0 / 1.15)
    inp.frame(["-"], set(), (0.5, 0.5))
    assert math.isclose(cam.distance, 3.0)
    t0 = cam.target.copy()
    inp.frame([], {"w"}, (0.5, 0.5), dt=0.5)               # forward: along -z here
    assert np.allclose(cam.target - t0, (0.0, 0.0, -0.6 * 0.5 * 3.0))
    t1 = cam.target.copy()
    inp.frame([], {"e", "d"}, (0.5, 0.5), dt=0.5)          # up and right together
    assert np.allclose(cam.target - t1, (0.9, 0.9, 0.0))


def test_cursor_ray_through_the_centre_is_the_view_direction():
    cam = camera()
    o, d = cam.ray(0.5, 0.5, 16 / 9)
    assert np.allclose(o, cam.eye()) and np.allclose(d, cam.basis()[0])
    _, d_top = cam.ray(0.5, 1.0, 16 / 9)                  # top edge: half the vertical fov up
    assert math.isclose(math.degrees(math.acos(d_top @ cam.basis()[0])), 22.5, abs_tol=1e-9)


@pytest.mark.parametrize("key, flag", [(" ", "toggle_pause"), (".", "step"), ("r", "reset"), ("p", "screenshot"),
                                       ("h", "toggle_help"), ("c", "next_color"), ("Escape", "quit"),
                                       ("R", "reset")])
def test_keys_map_to_one_action(key, flag):
    act = InputState(camera()).frame([key], set(), (0.5, 0.5))
    on = {k for k, v in vars(act).items() if v is True}
    assert on == {flag}


def test_left_drag_orbits_and_release_ends_the_drag():
    cam = camera()
    inp = InputState(cam)
    inp.frame([], {"LMB"}, (0.5, 0.5))                     # press: the drag starts, nothing moves
    assert cam.yaw == 0.0
    inp.frame([], {"LMB"}, (0.6, 0.5))
    assert math.isclose(cam.yaw, -0.1 * math.pi)
    inp.frame([], set(), (0.9, 0.5))                       # released: moving the cursor does nothing
    inp.frame([], set(), (0.1, 0.5))
    assert math.isclose(cam.yaw, -0.1 * math.pi)


def test_modifiers_choose_push_attract_pan_zoom():
    for held, expect in ((({"LMB", "Shift"}), 1), (({"LMB", "Control"}), -1)):
        act = InputState(camera()).frame([], held, (0.3, 0.7))
        assert act.push == expect and act.cursor == (0.3, 0.7)
    cam = camera()
    inp = InputState(cam)
    inp.frame([], {"RMB"}, (0.5, 0.5))
    inp.frame([], {"RMB"}, (0.5, 0.6))
    assert cam.target[1] < 1.0 and cam.yaw == 0.0           # pan, no orbit
    cam = camera()
    inp = InputState(cam)
    inp.frame([], {"MMB"}, (0.5, 0.5))
    inp.frame([], {"MMB"}, (0.5, 0.6))
    assert math.isclose(cam.distance, 3.0 * math.exp(-0.2))   # drag up zooms in


def test_a_drag_that_starts_on_the_panel_belongs_to_the_panel():
    cam = camera()
    inp = InputState(cam)
    inp.frame([], {"LMB"}, (0.1, 0.9), over_panel=True)
    inp.frame([], {"LMB"}, (0.6, 0.5), over_panel=False)     # dragged off the panel: still the panel's
    assert cam.yaw == 0.0 and cam.pitch == camera().pitch


def test_watcher_fires_once_per_save_and_polls_at_its_period():
    st = {"mtime": 1, "size": 10}
    stat = lambda p: SimpleNamespace(st_mtime_ns=st["mtime"], st_size=st["size"])
    w = SceneWatcher("scene.toml", poll_s=0.25, stat=stat)
    assert not w.changed(0.0)
    st["mtime"] = 2
    assert not w.changed(0.1)             # before the next poll
    assert w.changed(0.3)
    assert not w.changed(0.6)             # the same save: once
    st["size"] = 11                       # same mtime (coarse clocks), other size: a save
    assert w.changed(0.9)


def test_watcher_ignores_a_vanished_file_until_it_returns():
    state = {"exists": True, "mtime": 1}

    def stat(p):
        if not state["exists"]:
            raise FileNotFoundError(p)
        return SimpleNamespace(st_mtime_ns=state["mtime"], st_size=5)
    w = SceneWatcher("s.toml", poll_s=0.0, stat=stat)
    state["exists"] = False               # editors that save by delete + rename
    assert not w.changed(1.0)
    state.update(exists=True, mtime=2)
    assert w.changed(2.0)


def test_reload_of_a_bad_edit_gives_the_exit_2_message(tmp_path, capsys):
    from app.cli import main
    from app.scene import load_scene
    good = tmp_path / "s.toml"
    good.write_text((SCENES / "test_small.toml").read_text())
    scene, err = try_reload(good, load_scene)
    assert err is None and scene.meta.name == "test_small"
    good.write_text(good.read_text().replace("radius = 0.02", "radius = -1.0"))
    scene, err = try_reload(good, load_scene)
    assert scene is None
    assert main(["validate", str(good)]) == 2
    assert err == capsys.readouterr().err.strip()          # the very line `sandbox` prints
    assert "radius" in err and "s.toml" in err


def test_screenshot_names_follow_scene_and_frame_and_never_overwrite(tmp_path):
    p = screenshot_path(tmp_path, "drop", 42)
    assert os.path.basename(p) == "drop_frame_00042.png"
    open(p, "wb").close()
    assert os.path.basename(screenshot_path(tmp_path, "drop", 42)) == "drop_frame_00042_2.png"


def test_reload_plan_applies_parameter_edits_live_and_rebuilds_otherwise(tmp_path):
    from app.controls import reload_plan
    from app.scene import load_scene
    text = (SCENES / "test_small.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text)
    old = load_scene(path)
    path.write_text(text.replace("restitution = 0.5", "restitution = 0.9").replace('color_by = "speed"',
                                                                                   'color_by = "mass"'))
    assert reload_plan(old, load_scene(path)) == "live"
    path.write_text(text.replace("spacing = 0.05", "spacing = 0.06"))     # other particles: new fields
    assert reload_plan(old, load_scene(path)) == "rebuild"
    path.write_text(text.replace("width = 96", "width = 100"))
    assert reload_plan(old, load_scene(path)) == "rebuild"
