"""Emission: particles enter the world over time, only where there is room.

Particles are stored in emission order and the live ones are the prefix ``[0, particle_count)``
(``sim.model``), so emitting is raising ``particle_count``.  A particle is *due* once its
emission time has passed (t_emit <= t + h/2, the rule of the first version); a due particle is
*released* only if, at some trial position, it overlaps no live particle and no particle
released before it in the same step by more than the tolerance:

    |x_j - x_i| >= r_j + r_i - tol        for every live i and every i released this step

Trial 0 is the particle's scheduled spawn point; trials 1 .. T-1 are deterministic jittered
points inside its nozzle box (``box_lo .. box_hi``; a box of zero size, the default, means
"this point only").  A due particle with no free trial waits, and so do the ones stored after
it (FIFO: holding one back holds back the queue behind it, so the live set stays a prefix and
the scene's order is kept).  Emission never moves a live particle; at most ``batch``
particles are examined per step (the nozzle's release rate).

One kernel per step, four parallel stages (``_release``), no host read:

1. (one thread) the candidates: the first ``min(due - count, batch)`` particles after the
   live prefix, their trial positions, and the box they can reach;
2. (per live particle) the live particles inside that box: the only ones a trial can touch;
3. (per trial) is any of those within ``r_i + r_j - tol``?  (an any-of: the answer does not
   depend on the order the threads commit, so the result is deterministic);
4. (one thread) in FIFO order each candidate takes its first free trial that also clears the
   candidates released before it; the first candidate with none stops the release.  The
   kernel writes the new ``particle_count`` and the number left waiting.

The reference is ``release_reference`` (numpy, the same rule in plain loops).
"""

import numpy as np
import taichi as ti

from .runtime import data_oriented
from .hashing import hash_u32

TRIALS_WITH_NOZZLE = 32         # spawn point + 31 jittered points inside the nozzle box
BATCH_MIN = 16                  # candidates examined per step: the schedule's busiest step,
BATCH_MAX = 128                 # within these bounds (the cost is batch * trials * nearby live)


@ti.func
def jitter_unit(j, t, axis):
    """Deterministic u in [0, 1) for particle j, trial t, axis (24 bits of the hash)."""
    key = ti.cast(j, ti.u32) * ti.u32(2654435761) + ti.cast(t * 3 + axis, ti.u32) * ti.u32(0x9E3779B9)
    return ti.cast(hash_u32(key) >> ti.u32(8), ti.f64) * (1.0 / 16777216.0)


@ti.func
def overlaps(a, ra, b, rb, tol):
    """True when spheres (a, ra) and (b, rb) overlap by more than tol."""
    reach = ra + rb - tol
    d = a - b
    return reach > 0 and d.dot(d) < reach * reach


def tolerance_for(cfg, radius) -> float:
    """[m] how far a released particle may overlap another: the contact slop of ``cfg`` (a
    WorldConfig), 0.5 % of the smallest radius unless configured."""
    return float(cfg.contact_slop) if cfg.contact_slop >= 0 else 0.005 * float(np.min(radius))


def due_count(emit_time: np.ndarray, time: float) -> int:
    """Particles of a schedule ordered by emission time whose time is at most ``time``
    (``time`` = 0: those live from the start)."""
    return int(np.searchsorted(emit_time, time, side="right"))


def _max_due_per_step(emit_time: np.ndarray, h: float) -> int:
    """Most particles the schedule makes due in one step of length h (slots kept for live
    emission, at t = inf, are not counted)."""
    finite = emit_time[np.isfinite(emit_time)]
    if finite.size == 0:
        return BATCH_MAX
    steps = int(np.ceil(finite[-1] / h)) + 2
    due = np.searchsorted(emit_time, (np.arange(steps) + 0.5) * h, side="right")
    return int(np.max(np.diff(due, prepend=0)))


@data_oriented
class Emitter:
    """Preallocated candidate buffers plus each particle's spawn point and nozzle box."""

    def __init__(self, capacity: int, real, emit_time, spawn_x, radius, tolerance: float,
                 box_lo=None, box_hi=None, recheck_from: int | None = None, batch: int | None = None,
                 h: float = 0.0):
        n = self.capacity = int(capacity)
        self.real = real
        self.emit_time = np.asarray(emit_time, np.float64).reshape(n)
        plan = self._plan(self.emit_time, spawn_x, radius, tolerance, box_lo, box_hi, recheck_from, batch, h)
        self.trial_slots = plan["batch"] * plan["trials"]      # what the candidate buffers hold
        self.spawn_x = ti.Vector.field(3, real, n)                          # [m] scheduled spawn point, (capacity, 3)
        self.box_lo = ti.Vector.field(3, real, n)                           # [m] nozzle box, (capacity, 3)
        self.box_hi = ti.Vector.field(3, real, n)                           # [m] (capacity, 3)
        self.trial_x = ti.Vector.field(3, real, self.trial_slots)           # [m] (batch * trials, 3)
        self.trial_blocked = ti.field(ti.i32, self.trial_slots)             # 1: a live particle is there
        self.near = ti.field(ti.i32, n)                                     # live particles a trial can touch
        self.near_count = ti.field(ti.i32, ())
        self.candidate_count = ti.field(ti.i32, ())
        self.waiting = ti.field(ti.i32, ())                                 # due but held back, after the step
        self.reach_lo = ti.Vector.field(3, real, ())                        # [m] box the trials can touch
        self.reach_hi = ti.Vector.field(3, real, ())
        self._take(plan)

    def load(self, emit_time, spawn_x, radius, tolerance: float, box_lo=None, box_hi=None,
             recheck_from: int | None = None, batch: int | None = None, h: float = 0.0) -> bool:
        """Take another schedule of the same capacity (a scene loaded into the running World,
        ``app.builder.load_into_world``) by field writes, as a new Emitter built from it would
        hold it: True.  False, and nothing changed, where its candidates (batch x trials) would
        not fit the buffers this one was built with: then it needs a new Emitter, whose fields
        Taichi would compile every kernel for again.  Batch, trials, tolerance and r_max are
        kernel arguments, so a smaller batch or fewer trials need no new kernel."""
        emit_time = np.asarray(emit_time, np.float64).reshape(self.capacity)
        plan = self._plan(emit_time, spawn_x, radius, tolerance, box_lo, box_hi, recheck_from, batch, h)
        if plan["batch"] * plan["trials"] > self.trial_slots:
            return False
        self.emit_time[:] = emit_time             # in place: the World shares this array
        self._take(plan)
        return True

    def _plan(self, emit_time, spawn_x, radius, tolerance, box_lo, box_hi, recheck_from, batch, h) -> dict:
        """Everything the emitter derives from a schedule on the host: spawn points, nozzle
        boxes, trials, the step-0 recheck, the particles live from the start and the batch."""
        n = self.capacity
        spawn_x = np.asarray(spawn_x, np.float64).reshape(n, 3)
        box_lo = spawn_x if box_lo is None else np.asarray(box_lo, np.float64).reshape(n, 3)
        box_hi = spawn_x if box_hi is None else np.asarray(box_hi, np.float64).reshape(n, 3)
        if batch is None:
            batch = min(BATCH_MAX, _max_due_per_step(emit_time, h)) if h > 0 else BATCH_MAX
        return {"spawn_x": spawn_x, "box_lo": np.minimum(box_lo, spawn_x), "box_hi": np.maximum(box_hi, spawn_x),
                "tolerance": float(tolerance),                              # [m]
                "r_max": float(np.max(radius)),                             # [m]
                "trials": TRIALS_WITH_NOZZLE if np.any(box_hi > box_lo) else 1,
                # particles live from t = 0 at index >= recheck_from are released again at step 0, with
                # the room check (a stream's first frame); None: those live from the start stay live
                "recheck_from": n if recheck_from is None else int(recheck_from),
                "initial": due_count(emit_time, 0.0),                       # live from the start (t_emit <= 0)
                "batch": int(min(n, max(BATCH_MIN, batch)))}

    def _take(self, plan: dict) -> None:
        np_real = np.float64 if self.real == ti.f64 else np.float32
        for key in ("tolerance", "r_max", "trials", "recheck_from", "initial", "batch"):
            setattr(self, key, plan[key])
        for key in ("spawn_x", "box_lo", "box_hi"):
            getattr(self, key).from_numpy(plan[key].astype(np_real))

    @classmethod
    def for_world(cls, world, box_lo=None, box_hi=None, recheck_from=None):
        """An emitter for ``world`` (its spawn points are the positions it was built with, and
        its tolerance the contact slop: 0.5 % of the smallest radius unless configured)."""
        radius = world.model.particle_radius.to_numpy().astype(np.float64)
        return cls(world.capacity, world.runtime.real, world.emit_time, world.state.particle_x.to_numpy(),
                   radius, tolerance_for(world.cfg, radius), box_lo, box_hi, recheck_from, h=world.h)

    def due(self, time: float, h: float) -> int:
        """Particles whose emission time has passed at the step starting at ``time``."""
        return due_count(self.emit_time, time + 0.5 * h)

    def release(self, state, model, time: float, h: float, step_index: int) -> None:
        """Release the due particles that have room (device only: no host read)."""
        if step_index == 0 and self.recheck_from < self.initial:
            state.particle_count[None] = min(self.recheck_from, self.initial)
        self._release(state, model, self.due(time, h), self.batch, self.trials, self.tolerance, self.r_max)

    def schedule(self, state, model, start: int, particles: dict) -> None:
        """Live emission: give slots ``start .. start + n`` (kept at t = inf until now) their
        particles — spawn point ``x``, velocity ``v``, radius ``r``, mass ``m``, colour ``tag``,
        time ``t`` (non-decreasing, not before the slot before them), nozzle box ``lo``/``hi``.
        One kernel launch per frame; nothing is read back."""
        t = np.asarray(particles["t"], np.float64)
        n = t.size
        if n == 0:
            return
        if start < 0 or start + n > self.capacity:
            raise ValueError(f"live emission needs slots {start}..{start + n} of {self.capacity}")
        if np.any(np.diff(t) < 0) or (start > 0 and t[0] < self.emit_time[start - 1]):
            raise ValueError("live emission times must not decrease")
        np_real = np.float64 if state.real == ti.f64 else np.float32
        arr = lambda key, shape: np.ascontiguousarray(np.asarray(particles[key], np.float64).reshape(shape), np_real)  # noqa: E731
        m = np.asarray(particles["m"], np.float64)
        inv = np.where(m > 0, 1.0 / np.where(m > 0, m, 1.0), 0.0)
        self.emit_time[start:start + n] = t
        self._schedule(state, model, start, arr("x", (n, 3)), arr("v", (n, 3)), arr("r", (n,)),
                       np.ascontiguousarray(m, np_real), np.ascontiguousarray(inv, np_real),
                       np.ascontiguousarray(particles["tag"], np.float32), np.ascontiguousarray(t, np_real),
                       arr("lo", (n, 3)), arr("hi", (n, 3)))

    @ti.kernel
    def _schedule(self, state: ti.template(), model: ti.template(), start: ti.i32, x: ti.types.ndarray(ndim=2),
                  v: ti.types.ndarray(ndim=2), r: ti.types.ndarray(ndim=1), m: ti.types.ndarray(ndim=1),
                  inv: ti.types.ndarray(ndim=1), tag: ti.types.ndarray(ndim=1), t: ti.types.ndarray(ndim=1),
                  lo: ti.types.ndarray(ndim=2), hi: ti.types.ndarray(ndim=2)):
        for q in range(t.shape[0]):
            j = start + q
            for k in ti.static(range(3)):
                self.spawn_x[j][k] = x[q, k]
                self.box_lo[j][k] = ti.min(lo[q, k], x[q, k])
                self.box_hi[j][k] = ti.max(hi[q, k], x[q, k])
                state.particle_x[j][k] = x[q, k]
                state.particle_v[j][k] = v[q, k]
            model.particle_radius[j] = r[q]
            model.particle_mass[j] = m[q]
            model.particle_inv_mass[j] = inv[q]
            model.particle_tag[j] = tag[q]
            model.particle_emit_time[j] = t[q]

    def waiting_count(self) -> int:
        """Particles due but held back at the end of the latest step (one host read)."""
        return int(self.waiting[None])

    @ti.func
    def _trial_position(self, j, t, trials):
        """Trial t of particle j: t = 0 its spawn point s; t > 0 a hashed point in the nozzle
        box shrunk towards s by f = t / (T - 1), [s - f (s - lo), s + f (hi - s)], so the
        nearer points are tried first and the last trial may use the whole box."""
        s = self.spawn_x[j]
        p = s
        if t > 0:
            f = ti.cast(t, float) / ti.cast(trials - 1, float)
            lo = s - f * (s - self.box_lo[j])
            hi = s + f * (self.box_hi[j] - s)
            for k in ti.static(range(3)):
                p[k] = lo[k] + ti.cast(jitter_unit(j, t, k), float) * (hi[k] - lo[k])
        return p

    @ti.kernel
    def _release(self, state: ti.template(), model: ti.template(), due: ti.i32, batch: ti.i32,
                 trials: ti.i32, tol: ti.f64, r_max: ti.f64):
        # 1. candidates, their trial positions and the box they reach (one thread)
        for _ in range(1):
            count = state.particle_count[None]
            nc = ti.max(0, ti.min(due - count, batch))
            self.candidate_count[None] = nc
            self.near_count[None] = 0
            lo = ti.Vector([1e30, 1e30, 1e30], ti.f64)
            hi = -lo
            for q in range(nc * trials):
                j = count + q // trials
                p = self._trial_position(j, q % trials, trials)
                self.trial_x[q] = p
                self.trial_blocked[q] = 0
                r = ti.cast(model.particle_radius[j], ti.f64) + r_max
                lo = ti.min(lo, ti.cast(p, ti.f64) - r)
                hi = ti.max(hi, ti.cast(p, ti.f64) + r)
            self.reach_lo[None] = ti.cast(lo, float)
            self.reach_hi[None] = ti.cast(hi, float)
        # 2. live particles inside that box (their order in `near` varies; the set does not)
        for i in range(state.particle_count[None]):
            if self.candidate_count[None] > 0:
                x = state.particle_x[i]
                lo = self.reach_lo[None]
                hi = self.reach_hi[None]
                inside = True
                for k in ti.static(range(3)):
                    if x[k] < lo[k] or x[k] > hi[k]:
                        inside = False
                if inside:
                    self.near[ti.atomic_add(self.near_count[None], 1)] = i
        # 3. each trial against those live particles: blocked if any overlaps it
        for q in range(self.candidate_count[None] * trials):
            j = state.particle_count[None] + q // trials
            p = self.trial_x[q]
            r = model.particle_radius[j]
            for k in range(self.near_count[None]):
                i = self.near[k]
                if overlaps(p, r, state.particle_x[i], model.particle_radius[i], tol):
                    self.trial_blocked[q] = 1
                    break
        # 4. FIFO: each candidate takes its first free trial clear of those released before it
        for _ in range(1):
            count = state.particle_count[None]
            released = 0
            for c in range(self.candidate_count[None]):
                j = count + c
                r = model.particle_radius[j]
                placed = -1
                for t in range(trials):
                    q = c * trials + t
                    if placed < 0 and self.trial_blocked[q] == 0:
                        free = True
                        for a in range(released):
                            if overlaps(self.trial_x[q], r, state.particle_x[count + a],
                                        model.particle_radius[count + a], tol):
                                free = False
                                break
                        if free:
                            placed = t
                if placed < 0:
                    break
                state.particle_x[j] = self.trial_x[c * trials + placed]
                released += 1
            state.particle_count[None] = count + released
            self.waiting[None] = ti.max(0, due - count - released)


def release_reference(x, radius, count: int, due: int, batch: int, tol: float, trial_x) -> tuple[int, np.ndarray]:
    """numpy reference of one release: ``trial_x`` (candidates, trials, 3) are the candidates'
    trial positions in FIFO order.  Returns (new count, positions of all particles)."""
    x = np.array(x, np.float64)
    radius = np.asarray(radius, np.float64)
    nc = max(0, min(due - count, batch))
    released = 0
    for c in range(nc):
        j = count + c
        placed = None
        for p in trial_x[c]:
            others = np.arange(count + released)             # live particles and those released now
            reach = radius[j] + radius[others] - tol
            d2 = np.sum((x[others] - p) ** 2, axis=1)
            if not np.any((reach > 0) & (d2 < reach * reach)):
                placed = p
                break
        if placed is None:
            break
        x[j] = placed
        released += 1
    return count + released, x
