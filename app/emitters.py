"""Scene emitters -> particles with emission times (offline) or per frame (live).

Each ``[[emitters]]`` entry runs a ``sim.nozzles.EmitterClock`` frame by frame with its
parameters of that frame — the scene's value, or a binding's (app.bindings) — and its
triggers: the onsets of its trigger column (``"onset"``: the mix; ``"band:K"``: band K, so a
kick, a snare and a hat can fire separate emitters) or the beats.  The particles it makes are
placed by ``sim.nozzles.place``; ``sim.emission`` later releases each only where there is room.

Colour: ``render.color_by = "emitter"`` draws each particle in its emitter's colour times its
brightness at birth (``<emitter>.brightness``, 1 unless bound).  The per-particle colour key
(``tag``) packs both: tag = palette index + (1 - brightness) / 2, the palette index being
``len(scene.particles) + emitter index`` (particle groups keep their group index, brightness 1).
"""
from __future__ import annotations

import math

import numpy as np

from sim.nozzles import EmitterClock, nozzle_box, place

from .scene import EMITTER_PARAMETERS as PARAMETERS


def scene_value(spec, parameter: str) -> float:
    """An emitter parameter as the scene sets it (brightness is 1: it has no scene key)."""
    return 1.0 if parameter == "brightness" else float(getattr(spec, parameter))


def schedule_frames(scene, features: dict | None, fps: float) -> int:
    """Frames the offline schedule covers: the scene's frames, the sound's length or the
    latest emitter stop, whichever is longest."""
    k = int(scene.meta.frames)
    if features:
        f = next(iter(features.values()))
        k = max(k, int(math.ceil(float(f.times[-1] if len(f.times) else 0.0) * fps)) + 1)
    for e in scene.emitters:
        if e.stop is not None:
            k = max(k, int(math.ceil(e.stop * fps)) + 1)
    return max(k, 1)


def live_triggers(spec, events, t0: float, t1: float, sample_rate: float):
    """Live: the onsets (``sim.features.OnsetEvent``) decided this frame that fire ``spec``,
    at the instant they were decided (inside the frame [t0, t1)): (times, strengths, events)."""
    if spec.emit != "onset":
        return np.zeros(0), np.zeros(0), []
    column = 0 if spec.trigger == "onset" else 1 + int(spec.trigger.split(":")[1])
    chosen = [e for e in events if e.column == column]
    t = np.array([e.decided_at / sample_rate for e in chosen], np.float64)
    t = np.clip(t, t0, np.nextafter(t1, -np.inf))
    return t, np.array([e.strength for e in chosen], np.float64), chosen


def trigger_times(f, emit: str, trigger: str = "onset") -> tuple[np.ndarray, np.ndarray]:
    """(times [s], strengths in (0, 1]) of one channel's features ``f`` for ``emit = "beat"``
    (strength 1) or ``"onset"`` of ``trigger`` ("onset": the mix column; "band:K": band K)."""
    if emit == "beat":
        beats = np.asarray(f.beats, np.float64)
        return beats, np.ones_like(beats)
    if trigger == "onset":
        return np.asarray(f.onsets, np.float64), np.asarray(f.onset_strengths, np.float64)
    k = int(trigger.split(":")[1])
    return np.asarray(f.band_onsets[k], np.float64), np.asarray(f.band_onset_strengths[k], np.float64)


def triggers(spec, features: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """(times [s], strengths in [0, 1]) that fire ``spec`` (empty for start / stream)."""
    if spec.emit not in ("onset", "beat") or not features:
        return np.zeros(0), np.zeros(0)
    return trigger_times(features[spec.channel], spec.emit, spec.trigger)


def parameter_series(spec, bindings, frames: int) -> dict:
    """Per-frame value of each emitter parameter (bound, else the scene's constant)."""
    out = {}
    for p in PARAMETERS:
        bound = bindings.series(f"{spec.name}.{p}", frames) if bindings is not None else None
        out[p] = np.full(frames, scene_value(spec, p)) if bound is None else bound
    return out


def particles_for(spec, times: np.ndarray, params: dict, fps: float, palette_index: int,
                  rng: np.random.Generator, frame_offset: int = 0) -> dict:
    """Particles of ``spec`` emitted at ``times`` with the parameters of their frames
    (``params[p][k - frame_offset]`` for frame k; live passes this frame's only)."""
    n = times.size
    k = np.clip(np.floor(times * fps).astype(np.int64) - frame_offset, 0, len(params["speed"]) - 1)
    speed = np.maximum(params["speed"][k], 0.0)
    spread = np.clip(params["spread"][k], 0.0, 180.0)
    brightness = np.clip(params["brightness"][k], 0.0, 1.0)
    x, v = place(spec.nozzle, spec.position, spec.size, spec.direction, spread, speed, rng.random((n, 5)))
    lo, hi = nozzle_box(spec.nozzle, spec.position, spec.size, spec.direction, spec.radius)
    return {"x": x, "v": v, "r": np.full(n, spec.radius), "m": np.full(n, spec.mass), "t": times.astype(np.float64),
            "tag": palette_index + 0.5 * (1.0 - brightness),
            "lo": np.broadcast_to(lo, (n, 3)).copy(), "hi": np.broadcast_to(hi, (n, 3)).copy()}


def offline_particles(scene, features: dict | None, bindings, fps: float, seed: int) -> list[dict]:
    """Every emitter's particles over the schedule, one dict per emitter (see particles_for)."""
    frames = schedule_frames(scene, features, fps)
    out = []
    for spec in scene.emitters:
        clock = EmitterClock(spec.emit, spec.count, spec.start, spec.stop)
        params = parameter_series(spec, bindings, frames)
        trig, strength = triggers(spec, features)
        frame_of = np.floor(trig * fps).astype(np.int64)
        times = []
        for k in range(frames):                     # frames, not particles
            inside = frame_of == k
            times.append(clock.frame(k / fps, (k + 1) / fps, params["rate"][k], params["burst"][k],
                                     trig[inside], strength[inside]))
            if clock.left <= 0:
                break
        t = np.concatenate(times) if times else np.zeros(0)
        rng = np.random.default_rng([seed, 104729, spec.index])
        out.append(particles_for(spec, t, params, fps, len(scene.particles) + spec.index, rng))
    return out


def palette(scene) -> np.ndarray:
    """(groups + emitters, 3) linear RGB: groups a fixed set of hues, emitters their colour."""
    base = np.array([[0.35, 0.62, 0.95], [0.95, 0.55, 0.25], [0.45, 0.85, 0.45], [0.85, 0.40, 0.75],
                     [0.95, 0.85, 0.35], [0.40, 0.85, 0.85]])
    rows = [base[i % len(base)] for i in range(len(scene.particles))]
    rows += [np.asarray(e.color, np.float64) for e in scene.emitters]
    return np.asarray(rows, np.float64).reshape(-1, 3)


def live_slots(scene) -> dict:
    """Free slots for live emission: each emitter's ``count`` particles parked at its nozzle
    at t = inf (never due) with its radius, mass and colour; app.live overwrites them."""
    parts = []
    for spec in scene.emitters:
        n = spec.count
        lo, hi = nozzle_box(spec.nozzle, spec.position, spec.size, spec.direction, spec.radius)
        parts.append({"x": np.tile(np.asarray(spec.position, np.float64), (n, 1)), "v": np.zeros((n, 3)),
                      "r": np.full(n, spec.radius), "m": np.full(n, spec.mass), "t": np.full(n, np.inf),
                      "tag": np.full(n, float(len(scene.particles) + spec.index)),
                      "lo": np.tile(lo, (n, 1)), "hi": np.tile(hi, (n, 1))})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
