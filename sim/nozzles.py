"""Nozzle emitters: when particles are born and where, before ``sim.emission`` lets each in.

An emitter releases particles over time from a nozzle:

* **when** (``EmitterClock``, per frame [t0, t1)): ``"stream"`` emits at rate ρ(t) particles
  per second — the k-th particle at the instant the running count ∫ρ dt reaches k + ½, so a
  rate that changes per frame (a binding) is followed exactly, fractions carried between
  frames; ``"onset"`` / ``"beat"`` emit a burst of round(B · s) particles (at least one) at
  each trigger time (s: the onset's strength in [0, 1], 1 for beats; B: the burst size);
  ``"start"`` emits B particles at the start time.  Nothing before ``start``, after ``stop``,
  or beyond ``count`` in all.
* **where** (``place``): point, disc (radius ``size[0]``, normal = the direction) or box
  (half extents ``size``); directions uniform in the cone of half-angle ``spread`` about
  the direction (cos θ uniform in [cos spread, 1]), at ``speed``.

``sim.emission`` then releases a due particle only where it overlaps nobody, trying its spawn
point and jittered points in the nozzle's bounding box (``nozzle_box``), so a burst larger than
the nozzle can hold leaves it over a few steps instead of inside itself.

Everything here is numpy on a frame's handful of new particles (no per-particle Python loop);
the same clock runs offline (every frame at build) and live (each frame as audio arrives), so a
live run emits what the offline one would for the same triggers and rates.
"""
from __future__ import annotations

import math

import numpy as np


def _basis(direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, a, b): d the unit direction, a and b unit vectors completing a right-handed frame."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(d, helper)
    a /= np.linalg.norm(a)
    return d, a, np.cross(d, a)


def place(nozzle: str, position, size, direction, spread_deg, speed, u: np.ndarray):
    """Spawn points and velocities for n particles from uniform numbers ``u`` (n, 5).

    ``spread_deg`` and ``speed`` are scalars or (n,) arrays (a bound parameter per particle).
    Returns x (n, 3) [m], v (n, 3) [m/s]."""
    u = np.asarray(u, np.float64).reshape(-1, 5)
    n = u.shape[0]
    d, a, b = _basis(direction)
    p = np.asarray(position, np.float64)
    size = np.asarray(size, np.float64)
    if nozzle == "point":
        x = np.broadcast_to(p, (n, 3)).copy()
    elif nozzle == "disc":                     # uniform on the disc: radius sqrt(u) R
        rho = size[0] * np.sqrt(u[:, 0])
        phi = 2.0 * math.pi * u[:, 1]
        x = p + (rho * np.cos(phi))[:, None] * a + (rho * np.sin(phi))[:, None] * b
    elif nozzle == "box":
        x = p + (2.0 * u[:, :3] - 1.0) * size
    else:
        raise ValueError(f"nozzle must be point, disc or box (got {nozzle!r})")
    cos_max = np.cos(np.radians(np.clip(np.asarray(spread_deg, np.float64), 0.0, 180.0)))
    cos_t = 1.0 - u[:, 3] * (1.0 - cos_max)     # uniform in solid angle inside the cone
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    psi = 2.0 * math.pi * u[:, 4]
    dirs = cos_t[:, None] * d + (sin_t * np.cos(psi))[:, None] * a + (sin_t * np.sin(psi))[:, None] * b
    v = dirs * np.asarray(speed, np.float64).reshape(-1, 1)
    return x, v


def nozzle_box(nozzle: str, position, size, direction, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned box emission may jitter a held-back particle in: the nozzle's bounds,
    widened by one particle diameter along the direction (so a full nozzle can stack a second
    layer in front of itself instead of waiting)."""
    p = np.asarray(position, np.float64)
    d, a, b = _basis(direction)
    if nozzle == "point":
        half = np.zeros(3)
    elif nozzle == "disc":
        half = size[0] * np.sqrt(np.maximum(0.0, 1.0 - d * d))   # a disc's extent per axis
    else:
        half = np.asarray(size, np.float64)
    lo = p - half + np.minimum(0.0, 2.0 * radius * d)
    hi = p + half + np.maximum(0.0, 2.0 * radius * d)
    return lo, hi


class EmitterClock:
    """Emission times of one emitter, frame by frame (offline and live alike)."""

    def __init__(self, mode: str, count: int, start: float = 0.0, stop: float | None = None):
        if mode not in ("start", "stream", "onset", "beat"):
            raise ValueError(f"emit must be start, stream, onset or beat (got {mode!r})")
        self.mode = mode
        self.count = int(count)
        self.start = float(start)
        self.stop = math.inf if stop is None else float(stop)
        self.emitted = 0
        self.carry = 0.0              # particles owed by the rate integral, fraction kept
        self.started = False

    @property
    def left(self) -> int:
        return self.count - self.emitted

    def frame(self, t0: float, t1: float, rate: float = 0.0, burst: float = 0.0,
              triggers=(), strengths=()) -> np.ndarray:
        """Emission times in [t0, t1) (sorted, float64).  ``rate`` [1/s] holds over the frame;
        ``triggers`` are onset/beat times [s] inside the frame with their ``strengths``."""
        lo, hi = max(t0, self.start), min(t1, self.stop)
        times = np.zeros(0)
        if self.left <= 0 or hi <= lo and not (self.mode == "start" and t0 <= self.start < t1):
            return times
        if self.mode == "start":
            if not self.started and t0 <= self.start < t1:
                self.started = True
                times = np.full(min(self.left, max(1, int(round(burst)))), self.start)
        elif self.mode == "stream":
            owed = self.carry + max(rate, 0.0) * (hi - lo)       # running count at hi, from lo
            k = int(math.floor(owed + 0.5))                       # particles whose k + 1/2 falls inside
            if k > 0:
                marks = np.arange(k, dtype=np.float64) + 0.5 - self.carry
                times = lo + marks / max(rate, 1e-300)
                times = np.clip(times, lo, np.nextafter(hi, -math.inf))
            self.carry = owed - k
        else:
            trig = np.asarray(triggers, np.float64).reshape(-1)
            s = np.ones_like(trig) if len(strengths) == 0 else np.asarray(strengths, np.float64).reshape(-1)
            inside = (trig >= lo) & (trig < hi)
            sizes = np.maximum(1, np.rint(max(burst, 0.0) * np.clip(s[inside], 0.0, 1.0))).astype(np.int64)
            if burst <= 0:
                sizes[:] = 0
            times = np.repeat(trig[inside], sizes)
        times = times[: self.left]
        self.emitted += times.size
        return times
