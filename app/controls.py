"""The window's input handling as plain objects: an orbit camera, the key and mouse mapping,
and the scene file watcher.  None of it needs a display or Taichi, so the tests feed them
synthetic events (tests/test_controls.py); app.viewer only translates GGUI's events into these.

Mouse: left drag orbits, right drag pans, middle drag (or Alt + left) zooms; Shift + left
pushes the particles under the cursor away, Ctrl + left attracts them.  Keys: see ``HELP``.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

import numpy as np

HELP = (
    ("left drag", "orbit"),
    ("right drag", "pan"),
    ("middle drag / Alt+left", "zoom"),
    ("Shift+left", "push particles under the cursor"),
    ("Ctrl+left", "attract particles to the cursor"),
    ("W A S D", "move forward / left / back / right"),
    ("Q E", "move down / up"),
    ("- =", "zoom out / in"),
    ("space", "pause / resume"),
    (".", "step one frame (paused)"),
    ("r", "reset the scene"),
    ("p", "screenshot into the output folder"),
    ("c", "next colour mode"),
    ("h", "this help"),
    ("escape", "quit"),
)

MOVE_KEYS = {"w": (1, 0, 0), "s": (-1, 0, 0), "d": (0, 1, 0), "a": (0, -1, 0), "e": (0, 0, 1), "q": (0, 0, -1)}
PITCH_LIMIT = math.radians(89.0)


@dataclass
class OrbitCamera:
    """Eye on a sphere around ``target``: yaw about +y, pitch above the horizon [rad]."""
    target: np.ndarray
    distance: float
    yaw: float
    pitch: float
    fov: float = 45.0                       # [deg] vertical
    up: tuple = (0.0, 1.0, 0.0)
    min_distance: float = 1e-3

    @classmethod
    def from_eye_target(cls, eye, target, up=(0.0, 1.0, 0.0), fov=45.0) -> "OrbitCamera":
        eye, target = np.asarray(eye, float), np.asarray(target, float)
        d = eye - target
        dist = float(np.linalg.norm(d))
        if dist < 1e-12:
            d, dist = np.array([0.0, 0.0, 1.0]), 1.0
        pitch = math.asin(max(-1.0, min(1.0, d[1] / dist)))
        yaw = math.atan2(d[0], d[2])
        return cls(target=target.copy(), distance=dist, yaw=yaw, pitch=min(max(pitch, -PITCH_LIMIT), PITCH_LIMIT),
                   fov=float(fov), up=tuple(up), min_distance=1e-3 * dist)

    def offset(self) -> np.ndarray:
        cp = math.cos(self.pitch)
        return self.distance * np.array([cp * math.sin(self.yaw), math.sin(self.pitch), cp * math.cos(self.yaw)])

    def eye(self) -> np.ndarray:
        return self.target + self.offset()

    def basis(self):
        """Unit (forward, right, up) of the view."""
        f = -self.offset() / self.distance
        r = np.cross(f, [0.0, 1.0, 0.0])
        r /= np.linalg.norm(r)
        return f, r, np.cross(r, f)

    def as_tuple(self):
        """(eye, target, up, fov): what both renderers take."""
        return tuple(self.eye()), tuple(self.target), self.up, self.fov

    def orbit(self, dx: float, dy: float) -> None:
        """Drag by (dx, dy) window fractions: a full width turns half a circle."""
        self.yaw -= math.pi * dx
        self.pitch = min(max(self.pitch - math.pi * dy, -PITCH_LIMIT), PITCH_LIMIT)

    def pan(self, dx: float, dy: float, aspect: float = 1.0) -> None:
        """Move target and eye so the point under the cursor follows it (at the target's depth)."""
        _, r, u = self.basis()
        h = 2.0 * self.distance * math.tan(math.radians(self.fov) / 2)
        self.target = self.target - r * (dx * h * aspect) - u * (dy * h)

    def zoom(self, factor: float) -> None:
        self.distance = max(self.distance * float(factor), self.min_distance)

    def move(self, forward: float, right: float, up: float) -> None:
        """Fly target and eye together (WASD QE), in units of the distance."""
        f, r, _ = self.basis()
        self.target = self.target + self.distance * (forward * f + right * r + up * np.array([0.0, 1.0, 0.0]))

    def ray(self, u: float, v: float, aspect: float):
        """Origin and unit direction of the ray through window point (u, v) in [0, 1]^2, v up."""
        f, r, up = self.basis()
        th = math.tan(math.radians(self.fov) / 2)
        d = f + (2 * u - 1) * th * aspect * r + (2 * v - 1) * th * up
        return self.eye(), d / np.linalg.norm(d)


@dataclass
class Actions:
    """What one frame of input asks for."""
    quit: bool = False
    toggle_pause: bool = False
    step: bool = False
    reset: bool = False
    screenshot: bool = False
    toggle_help: bool = False
    next_color: bool = False
    push: int = 0                  # +1 push away, -1 attract, 0 none
    cursor: tuple = (0.5, 0.5)


# key -> the Actions flag it sets
ACTION_KEYS = {"Escape": "quit", " ": "toggle_pause", ".": "step", "r": "reset", "p": "screenshot",
               "h": "toggle_help", "c": "next_color"}


@dataclass
class InputState:
    """Turns key presses, held keys and the cursor into camera moves and ``Actions``.

    ``frame(presses, held, cursor, dt, over_panel)``: ``presses`` are the keys pressed since the
    last frame (GGUI names: "a", " ", "Escape", "LMB", ...), ``held`` the keys and buttons down
    now, ``cursor`` the window point (u, v) in [0, 1]^2 with v up, ``dt`` the frame's seconds,
    ``over_panel`` whether a drag that starts now starts on the panel (then it is the panel's)."""
    camera: OrbitCamera
    aspect: float = 1.0
    move_speed: float = 0.6        # distances per second
    zoom_step: float = 1.15
    _last: tuple | None = None
    _drag: str | None = None       # "orbit" | "pan" | "zoom" | "push" | "attract" | "panel"
    log: list = field(default_factory=list)

    def frame(self, presses, held, cursor, dt: float = 1 / 60, over_panel: bool = False) -> Actions:
        act = Actions(cursor=tuple(cursor))
        held = set(held)
        for key in presses:
            k = key.lower() if len(key) == 1 else key
            if k in ACTION_KEYS:
                setattr(act, ACTION_KEYS[k], True)
            elif k == "-":
                self.camera.zoom(self.zoom_step)
            elif k in ("=", "+"):
                self.camera.zoom(1.0 / self.zoom_step)
        fwd = right = up = 0.0
        for k, (a, b, c) in MOVE_KEYS.items():
            if k in held or k.upper() in held:
                fwd, right, up = fwd + a, right + b, up + c
        if fwd or right or up:
            step = self.move_speed * dt
            self.camera.move(fwd * step, right * step, up * step)
        self._mouse(held, tuple(cursor), over_panel, act)
        return act

    def _mouse(self, held, cursor, over_panel, act) -> None:
        buttons = {b for b in ("LMB", "MMB", "RMB") if b in held}
        if not buttons:
            self._drag, self._last = None, None
            return
        if self._drag is None:                       # a drag starts: its kind is fixed until release
            if over_panel:
                self._drag = "panel"
            elif "LMB" in buttons and "Shift" in held:
                self._drag = "push"
            elif "LMB" in buttons and "Control" in held:
                self._drag = "attract"
            elif "MMB" in buttons or ("LMB" in buttons and "Alt" in held):
                self._drag = "zoom"
            elif "RMB" in buttons:
                self._drag = "pan"
            else:
                self._drag = "orbit"
            self._last = cursor
        dx, dy = cursor[0] - self._last[0], cursor[1] - self._last[1]
        self._last = cursor
        if self._drag == "orbit":
            self.camera.orbit(dx, dy)
        elif self._drag == "pan":
            self.camera.pan(dx, dy, self.aspect)
        elif self._drag == "zoom":
            self.camera.zoom(math.exp(-2.0 * dy))
        elif self._drag == "push":
            act.push = 1
        elif self._drag == "attract":
            act.push = -1


class SceneWatcher:
    """Polls a scene file's modification time and size; ``changed(now)`` is True once per save
    (checked at most every ``poll_s`` seconds; a file that vanished counts when it returns)."""

    def __init__(self, path, poll_s: float = 0.25, stat=os.stat):
        self.path, self.poll_s, self._stat = path, float(poll_s), stat
        self._seen = self._signature()
        self._next = 0.0

    def _signature(self):
        try:
            st = self._stat(self.path)
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size)

    def changed(self, now: float) -> bool:
        if now < self._next:
            return False
        self._next = now + self.poll_s
        sig = self._signature()
        if sig is None or sig == self._seen:
            return False
        self._seen = sig
        return True


LIVE_PHYSICS = ("gravity", "restitution", "solver_iterations")   # what a running world takes
LIVE_RENDER = ("color_by", "camera")


def reload_plan(old, new) -> str:
    """"live" when ``new`` differs from ``old`` only in what the running world and renderer take
    without new fields (physics.gravity / restitution / solver_iterations, render.color_by /
    camera): applied in place in milliseconds.  "rebuild" otherwise: a new World, whose kernels
    Taichi compiles again for its new fields (tens of seconds, docs/benchmarks.md)."""
    physics = dataclasses.replace(new.physics, **{k: getattr(old.physics, k) for k in LIVE_PHYSICS})
    render = dataclasses.replace(new.render, **{k: getattr(old.render, k) for k in LIVE_RENDER})
    rest = dataclasses.replace(new, physics=old.physics, render=old.render)
    return "live" if same_value(physics, old.physics) and same_value(render, old.render) and \
        same_value(rest, old) else "rebuild"


def same_value(a, b) -> bool:
    """Deep equality of scene values: dataclasses field by field, sequences item by item, numpy
    arrays by value (``==`` on a dataclass holding arrays is ambiguous)."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(same_value(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.shape(a) == np.shape(b) and bool(np.array_equal(a, b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    return bool(a == b)


def try_reload(path, load):
    """(scene, None) when ``load(path)`` accepts the file, else (None, the one-line message that
    ``sandbox`` prints with exit status 2)."""
    from .scene import SceneError
    try:
        return load(path), None
    except SceneError as e:
        return None, str(e)


def screenshot_path(folder, scene_name: str, frame: int, exists=os.path.exists):
    """FOLDER/<scene>_frame_<NNNNN>.png, with _2, _3, ... when a shot of that frame exists."""
    base = os.path.join(str(folder), f"{scene_name}_frame_{frame:05d}")
    path, k = base + ".png", 2
    while exists(path):
        path, k = f"{base}_{k}.png", k + 1
    return path
