"""Model (static per-particle data, allocated once) and State (what a step changes).

Shapes and units are given where each field is declared.  Every field is allocated once,
when a world is built, sized to ``capacity`` (all particles the scene will ever hold,
emitted ones included).  Particles ``[0, particle_count)`` are live; emission only raises
``particle_count`` (particles are stored in order of emission time).
"""

import numpy as np
import taichi as ti

from .runtime import data_oriented


@data_oriented
class Model:
    """Static per-particle data: radius, mass, inverse mass, emission time."""

    def __init__(self, capacity: int, real):
        self.capacity = int(capacity)
        self.real = real
        self.particle_radius = ti.field(real, self.capacity)      # [m], (capacity,)
        self.particle_mass = ti.field(real, self.capacity)        # [kg], (capacity,)
        self.particle_inv_mass = ti.field(real, self.capacity)    # [1/kg], (capacity,); 0 = immovable
        self.particle_emit_time = ti.field(real, self.capacity)   # [s], (capacity,), non-decreasing
        self.particle_tag = ti.field(ti.f32, self.capacity)       # [-], (capacity,) colour key (e.g. frequency)

    def load(self, radius: np.ndarray, mass: np.ndarray, emit_time: np.ndarray | None = None,
             tag: np.ndarray | None = None) -> None:
        n = self.capacity
        np_real = np.float64 if self.real == ti.f64 else np.float32
        radius = np.asarray(radius, np.float64).reshape(n)
        mass = np.asarray(mass, np.float64).reshape(n)
        inv = np.where(np.isfinite(mass) & (mass > 0), 1.0 / np.where(mass > 0, mass, 1.0), 0.0)
        self.particle_radius.from_numpy(radius.astype(np_real))
        self.particle_mass.from_numpy(mass.astype(np_real))
        self.particle_inv_mass.from_numpy(inv.astype(np_real))
        et = np.zeros(n) if emit_time is None else np.asarray(emit_time, np.float64).reshape(n)
        self.particle_emit_time.from_numpy(et.astype(np_real))
        tg = np.zeros(n) if tag is None else np.asarray(tag, np.float64).reshape(n)
        self.particle_tag.from_numpy(tg.astype(np.float32))


@data_oriented
class State:
    """What a step changes: positions, velocities and the live particle count."""

    def __init__(self, capacity: int, real):
        self.capacity = int(capacity)
        self.real = real
        self.particle_x = ti.Vector.field(3, real, self.capacity)   # [m], (capacity, 3)
        self.particle_v = ti.Vector.field(3, real, self.capacity)   # [m/s], (capacity, 3)
        self.particle_count = ti.field(ti.i32, ())                  # live particles [0, count)
        # Time-of-impact bookkeeping written by the collision solver and read by the
        # position update, so a fast particle bounces from where it hit:
        #   x_end = x + h * (s * v_impact + (1 - s) * v),  s = particle_impact_toi
        self.particle_v_impact = ti.Vector.field(3, real, self.capacity)  # [m/s] velocity before impulses
        self.particle_impact_toi = ti.field(real, self.capacity)          # [-] s in [0,1]; 0 = no impact

    def load(self, x: np.ndarray, v: np.ndarray, count: int) -> None:
        np_real = np.float64 if self.real == ti.f64 else np.float32
        self.particle_x.from_numpy(np.asarray(x, np.float64).reshape(self.capacity, 3).astype(np_real))
        self.particle_v.from_numpy(np.asarray(v, np.float64).reshape(self.capacity, 3).astype(np_real))
        self.particle_count[None] = int(count)

    def count(self) -> int:
        return int(self.particle_count[None])
