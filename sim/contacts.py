"""Preallocated contact buffer shared by narrow phase, clusters and impulse solvers.

Convention (all stages rely on it):

* ``contact_a[k]`` is a particle index; ``contact_b[k]`` is a particle index ``>= 0`` or
  ``-(c + 1)`` for static collider ``c`` (infinite mass).
* ``contact_normal[k]`` is a unit vector pointing from ``b`` towards ``a``; the relative
  normal velocity is ``(v_a - v_b) . n`` and the pair approaches while it is ``< 0``.
* ``contact_gap[k]`` is the signed distance between the surfaces at the start of the step
  [m]: negative means penetration.
* ``contact_toi[k]`` is the fraction of the step, in ``[0, 1]``, at which the surfaces first
  touch under the step's velocities (0 when already touching or penetrating).

The narrow phase writes contacts without atomics (count, scan, write: sim/narrow_phase.py);
past the capacity it never writes out of bounds, but ``contact_count`` still says how many it
found, so ``overflowed()`` reports it and the caller grows the buffer (a new ``Contacts``) and
redoes the step.  Contacts are never dropped silently.
"""

import taichi as ti

from .runtime import data_oriented


@data_oriented
class Contacts:
    def __init__(self, capacity: int, real):
        self.capacity = int(capacity)
        self.real = real
        self.contact_a = ti.field(ti.i32, self.capacity)              # particle index, (capacity,)
        self.contact_b = ti.field(ti.i32, self.capacity)              # particle or -(collider+1)
        self.contact_normal = ti.Vector.field(3, real, self.capacity)  # unit, b -> a, (capacity, 3)
        self.contact_gap = ti.field(real, self.capacity)              # [m] signed, <0 penetration
        self.contact_toi = ti.field(real, self.capacity)              # [-] fraction of step in [0,1]
        self.contact_count = ti.field(ti.i32, ())                     # contacts found this step

    def pushed(self) -> int:
        """Contacts found by the last detection (may exceed the capacity)."""
        return int(self.contact_count[None])

    def count(self) -> int:
        """Contacts stored (at most the capacity)."""
        return min(self.pushed(), self.capacity)

    def overflowed(self) -> bool:
        return self.pushed() > self.capacity
