"""Bindings: any audio feature drives any numeric scene parameter, evaluated per frame.

For a binding ``feature -> target`` and video frame k at time t_k = k / fps:

    f_k     = the feature at t_k (linear interpolation between hops; sim.features)
    n_k     = f_k / peak |f| over the sound      (normalize = true; live: the peak so far)
    s_k     = s_(k-1) + a (n_k - s_(k-1)),  a = 1 - exp(-1 / (fps * smoothing))   (a = 1: none)
    value_k = offset + scale * s_k

Bindings on the same target add.  Targets: ``<emitter>.rate|speed|spread|burst|brightness``
set that emitter parameter (app.emitters); ``physics.gravity`` multiplies the scene's gravity
vector, ``physics.gravity.x|y|z`` sets one component, ``physics.restitution`` sets the
particle restitution (clamped to [0, 1]) — applied by the session before each frame's steps;
``render.color`` multiplies the colour of every particle drawn in the frame (1: its palette's
colour; at most 0 below) and ``render.color.hue`` turns its hue round the grey axis by the value
in turns (app.palettes.color_grade) — applied by the session when it draws the frame.

Offline the whole series is computed once at build (``BindingSet.series``); live, ``Live``
keeps the same recursion one frame at a time from the features known so far.
"""
from __future__ import annotations

import math

import numpy as np

from .scene import PHYSICS_TARGETS, RENDER_TARGETS  # noqa: F401 -- the targets a scene may bind, re-exported


def smoothing_factor(smoothing: float, fps: float) -> float:
    """a of the one-pole smoother for a time constant [s] at ``fps`` frames per second."""
    if smoothing <= 0:
        return 1.0
    return 1.0 - math.exp(-1.0 / (fps * smoothing))


def feature_at(features, name: str, times: np.ndarray) -> np.ndarray:
    """The feature ``name`` of ``features`` (sim.features.Features) at ``times`` [s]."""
    values = np.asarray(features.value(name), np.float64)
    hop_times = np.asarray(features.times, np.float64)
    if values.size == 0:
        return np.zeros_like(np.asarray(times, np.float64))
    if name == "beat":                 # an impulse per beat: the frame that holds a beat sees 1
        return _impulses_at(np.asarray(features.beats, np.float64), times)
    return np.interp(times, hop_times, values)


def _impulses_at(events: np.ndarray, times: np.ndarray) -> np.ndarray:
    """1 for a frame [t_k, t_k+1) that holds an event, else 0 (frames of equal length)."""
    times = np.asarray(times, np.float64)
    out = np.zeros(times.size)
    if times.size < 2 or events.size == 0:
        return out
    dt = times[1] - times[0]
    k = np.floor((events - times[0]) / dt).astype(np.int64)
    k = k[(k >= 0) & (k < times.size)]
    out[k] = 1.0
    return out


def normalise(values: np.ndarray) -> np.ndarray:
    peak = float(np.max(np.abs(values))) if values.size else 0.0
    return values / peak if peak > 0 else values


def one_pole(values: np.ndarray, a: float) -> np.ndarray:
    out = np.empty_like(values)
    s = values[0] if values.size else 0.0
    for k, x in enumerate(values):        # frames, not particles: a few hundred per run
        s = s + a * (x - s)
        out[k] = s
    return out


class BindingSet:
    """Every binding of a scene, as per-frame series of each bound target."""

    def __init__(self, bindings, features_by_channel: dict | None, fps: float):
        self.bindings = tuple(bindings)
        self.features = features_by_channel or {}
        self.fps = float(fps)

    @property
    def targets(self) -> set[str]:
        return {b.target for b in self.bindings}

    def series(self, target: str, frames: int) -> np.ndarray | None:
        """value_k for k = 0 .. frames-1 of ``target`` (None: nothing bound to it)."""
        bound = [b for b in self.bindings if b.target == target]
        if not bound:
            return None
        times = np.arange(int(frames), dtype=np.float64) / self.fps
        total = np.zeros(times.size)
        for b in bound:
            f = self.features[b.channel]
            values = feature_at(f, b.feature, times)
            if b.normalize:
                # the peak over the whole sound, not over the frames sampled
                peak = float(np.max(np.abs(f.value(b.feature)))) if b.feature != "beat" else 1.0
                values = values / peak if peak > 0 else values
            total += b.offset + b.scale * one_pole(values, smoothing_factor(b.smoothing, self.fps))
        return total


class LiveBindings:
    """The same bindings, one frame at a time, from the feature rows known so far."""

    def __init__(self, bindings, fps: float):
        self.bindings = tuple(bindings)
        self.fps = float(fps)
        self.state = [None] * len(self.bindings)
        self.peak = [0.0] * len(self.bindings)

    @property
    def targets(self) -> set[str]:
        return {b.target for b in self.bindings}

    def frame(self, latest: dict) -> dict:
        """``latest[channel][feature]``: the newest value of each feature; returns target -> value."""
        out: dict[str, float] = {}
        for i, b in enumerate(self.bindings):
            x = float(latest.get(b.channel, {}).get(b.feature, 0.0))
            if b.normalize:
                self.peak[i] = max(self.peak[i], abs(x))
                x = x / self.peak[i] if self.peak[i] > 0 else x
            s = x if self.state[i] is None else self.state[i] + smoothing_factor(b.smoothing, self.fps) * (x - self.state[i])
            self.state[i] = s
            out[b.target] = out.get(b.target, 0.0) + b.offset + b.scale * s
        return out


def physics_parameters(scene, values: dict) -> dict:
    """Gravity and restitution for one frame from the bound values (absent: the scene's)."""
    g = np.asarray(scene.physics.gravity, np.float64).copy()
    if "physics.gravity" in values:
        g = g * values["physics.gravity"]
    for axis, c in enumerate("xyz"):
        key = f"physics.gravity.{c}"
        if key in values:
            g[axis] = values[key]
    out = {"gravity": tuple(float(c) for c in g)}
    if "physics.restitution" in values:
        out["restitution"] = float(min(1.0, max(0.0, values["physics.restitution"])))
    return out


def render_grade(values: dict):
    """The colour matrix of one frame from the bound values (app.palettes.color_grade); None when
    neither ``render.color`` nor ``render.color.hue`` is bound (nothing to apply)."""
    if not any(t in values for t in RENDER_TARGETS):
        return None
    from .palettes import color_grade
    return color_grade(gain=values.get("render.color", 1.0), hue=values.get("render.color.hue", 0.0))
