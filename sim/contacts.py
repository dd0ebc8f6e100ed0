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

An incremental recheck (``NarrowPhase.detect(incremental=True)``) first keeps the contacts
whose particles did not change since the last detection (``keep_pass``: a stable
compaction, in buffer order), then appends those of the changed particles.
"""

import taichi as ti

from .runtime import data_oriented, serial_loops
from .scan import Counts, PrefixScan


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
        self.keeps = False                                            # keep_pass's buffers allocated (allocate_keep)

    def allocate_keep(self) -> None:
        """The buffers of ``keep_pass`` (once; a World that rechecks incrementally)."""
        if self.keeps:
            return
        c, real = self.capacity, self.real
        self.keep_flag = ti.field(ti.i32, c)                 # 1: both particles unchanged
        self.keep_start = ti.field(ti.i32, c)                # its index among the kept
        self.kept_a = ti.field(ti.i32, c)                    # the kept contacts, compacted
        self.kept_b = ti.field(ti.i32, c)
        self.kept_normal = ti.Vector.field(3, real, c)
        self.kept_gap = ti.field(real, c)
        self.kept_toi = ti.field(real, c)
        self.keep_serial = serial_loops(c)
        self.keep_scan = PrefixScan(c, serial=self.keep_serial)
        self._keep_counts = Counts(self.keep_flag, self.keep_start)
        self.keeps = True

    @ti.func
    def keep_pass(self, dirty: ti.template(), on):
        """Where ``on`` (a runtime flag: off, no contact is touched): keep the stored contacts
        whose particles are all unchanged (``dirty[i] == 0``; a collider contact: its
        particle), in buffer order, at the front of the buffer; ``contact_count`` <- how many.
        Top-level loops, for the caller's kernel (``NarrowPhase``); after ``allocate_keep``."""
        m = ti.min(self.contact_count[None], self.capacity) * on
        ti.loop_config(serialize=self.keep_serial)
        for k in range(m):
            keep = 1
            if dirty[self.contact_a[k]] != 0:
                keep = 0
            b = self.contact_b[k]
            if b >= 0:
                if dirty[b] != 0:
                    keep = 0
            self.keep_flag[k] = keep
        self.keep_scan.exclusive_in_kernel(self._keep_counts, 0, m, 0)
        ti.loop_config(serialize=self.keep_serial)
        for k in range(m):
            if self.keep_flag[k] != 0:
                d = self.keep_start[k]
                self.kept_a[d] = self.contact_a[k]
                self.kept_b[d] = self.contact_b[k]
                self.kept_normal[d] = self.contact_normal[k]
                self.kept_gap[d] = self.contact_gap[k]
                self.kept_toi[d] = self.contact_toi[k]
        ti.loop_config(serialize=self.keep_serial)
        for k in range(self.keep_scan.total[0] * on):
            self.contact_a[k] = self.kept_a[k]
            self.contact_b[k] = self.kept_b[k]
            self.contact_normal[k] = self.kept_normal[k]
            self.contact_gap[k] = self.kept_gap[k]
            self.contact_toi[k] = self.kept_toi[k]
        if on != 0:
            self.contact_count[None] = self.keep_scan.total[0]

    def pushed(self) -> int:
        """Contacts found by the last detection (may exceed the capacity)."""
        return int(self.contact_count[None])

    def count(self) -> int:
        """Contacts stored (at most the capacity)."""
        return min(self.pushed(), self.capacity)

    def overflowed(self) -> bool:
        return self.pushed() > self.capacity
