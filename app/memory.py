"""Memory a scene needs, estimated before anything is allocated (issue 13 item 4).

``estimate(scene, ...)`` adds up, from the scene alone (no Taichi runtime, no field):

* particles: the per-particle fields a ``sim.world.World`` allocates (model, state, the
  replay backup, grid, narrow phase, clusters, solver, shock pass, emitter), counted from
  their declarations in ``sim/`` — ``PARTICLE_FIELDS`` below lists them;
* contacts: the per-contact fields at the expected capacity, ``max(1024, 8 n)``
  (``sim.world.World._allocate_contacts``; the buffer doubles if a step overflows it);
* grid: the cell tables, ``2 * next_pow2(n)`` slots per level (``sim.broad_phase.Grid``);
* frames: the renderer's image, depth and owner buffers and one uint8 frame;
* host: the numpy arrays the scene and the build hold (positions, velocities, radii, masses,
  emission times, nozzle boxes), and the Taichi runtime itself (``RUNTIME_BYTES``).

The field counts come from the declarations; the runtime's own share (``RUNTIME_BYTES``) is
the intercept of the measured peak RSS (``resource.getrusage``) of real runs.  Measured on
8k, 125k and 512k particles the estimate is 3-6 % above the peak (docs/reliability.md).  It
assumes the initial contact capacity: a packing with more than 8 contacts per particle grows the
buffer (``contacts.contact_grows`` in run.json) by ~130 bytes (f32) per extra contact slot.  ``check`` refuses a
scene whose estimate exceeds the memory the machine has available (``/proc/meminfo``
``MemAvailable``) with exit 2, naming the estimate.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

# Per-particle device fields, in (count of reals, bytes of integers) per particle, as declared
# in sim/ (a real is 4 bytes in f32, 8 in f64).  Keep in step with the modules named.
PARTICLE_FIELDS = {
    "model": (4, 4),               # sim.model.Model: radius, mass, inv_mass, emit_time; tag f32
    "state": (10, 4),              # sim.model.State: x, v, v_impact (3 each), impact_toi
    "backup": (6, 0),              # sim.world.World: _backup_x, _backup_v (replay of a failed frame)
    "grid": (5, 40),               # sim.broad_phase.Grid: extent, mid (3), no_reach; level, cell, cell_q (2x3), entries (2)
    "narrow_phase": (4, 36),       # sim.narrow_phase: approach (3), reach; owner_list (8), owner_end
    "clusters": (0, 20),           # sim.clusters.Clusters: cluster, contact_start, fill, key_start, label_size
    "solver": (4, 4),              # sim.impulses: label_toi, particle_push (3); previous_key_start
    "slabs": (0, 10),              # sim.slabs.SlabOrder: label_big, particle_slab; per 64: bounds, moments
}
SHOCK_FIELDS = (0, 12)             # sim.shock.ShockPass (under gravity, or bound to it): band, order, label_grounded
EMITTER_FIELDS = (9, 4)            # sim.emission.Emitter (particles enter over time): spawn_x, box lo/hi; near
RENDER_PARTICLE_BYTES = 16         # app.render.Renderer: particle_color (3 f32), particle_seen (i32)
# Per-contact device fields: (reals, integer bytes) per contact slot.
CONTACT_FIELDS = {
    "contacts": (5, 8),            # sim.contacts.Contacts: normal (3), gap, toi; a, b
    "clusters": (0, 56),           # contact_list (2), key_rank, order, label, sort key/value, mark, root,
                                   # start, contact_count, size; radix histogram + scan (~1 each)
    "colouring": (0, 16),          # sim.impulses.ContactColouring: colour, colour_next, priority, colour_contact
    "contact_impulses": (5, 4),    # contact_impulse, previous_normal (3), previous_impulse; previous_b
    "push_out": (1, 0),            # contact_push
    "slabs": (0, 8),               # sim.slabs.SlabOrder: slab_contact, order_task (block counts ~0.25)
}
CONTACTS_PER_PARTICLE = 8          # sim.world.World._init_detection: capacity max(1024, 8 n)
GRID_BYTES_PER_SLOT = 24           # cell_count, cell_start, cell_cursor, 2 levels, i32
FRAME_BYTES_PER_PIXEL = 8 + 56 + 3 + 3   # key (depth, owner: i64); the walls' cache (distance, 3 colour
#   parts, grid cell and weights: 14 x 4 bytes); the uint8 frame and its copy
HOST_BYTES_PER_PARTICLE = 8 * (3 + 3 + 1 + 1) * 2 + 8 * (1 + 1 + 3 + 3) + 8 * 3 * 2
"""numpy, float64: the scene's x, v, r, m and the build's copies of them; emission time, tag,
nozzle lo/hi; the final state's x, v as float64 (state.npz)."""
RUNTIME_BYTES = 260 << 20          # the interpreter, numpy, Taichi, LLVM and the kernels: the intercept of the
                                   # measured peak RSS over 8k, 125k, 512k particles (docs/reliability.md)


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


@dataclass(frozen=True)
class Estimate:
    particles: int
    contact_capacity: int
    parts: dict                    # name -> bytes

    @property
    def total(self) -> int:
        return int(sum(self.parts.values()))

    def line(self) -> str:
        big = sorted(self.parts.items(), key=lambda kv: -kv[1])[:3]
        return f"{human(self.total)} ({', '.join(f'{k} {human(v)}' for k, v in big)})"


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} TiB"  # pragma: no cover


def _bytes(fields, real: int) -> int:
    return sum(r * real + i for r, i in (fields.values() if isinstance(fields, dict) else [fields]))


def estimate(scene, width: int | None = None, height: int | None = None, precision: str | None = None,
             render: bool = True) -> Estimate:
    """Bytes the scene needs at its expected capacities (a plain function of the scene)."""
    n = int(scene.particle_count)
    real = 8 if (precision or scene.meta.precision) == "f64" else 4
    emits = bool(scene.emitters) or any(g.audio is not None and g.audio.emit != "start" for g in scene.particles)
    gravity = any(c != 0 for c in scene.physics.gravity) or scene.binds_gravity   # (app.builder.build_world)
    detection = n > 1 or bool(scene.colliders)
    per_particle = _bytes(PARTICLE_FIELDS["model"], real) + _bytes(PARTICLE_FIELDS["state"], real) \
        + _bytes(PARTICLE_FIELDS["backup"], real)
    contacts = 0
    grid = 0
    if detection:
        per_particle += sum(_bytes(PARTICLE_FIELDS[k], real) for k in ("grid", "narrow_phase", "clusters", "solver"))
        per_particle += _bytes(SHOCK_FIELDS, real) if gravity else 0
        capacity = max(1024, CONTACTS_PER_PARTICLE * n)
        contacts = capacity * _bytes(CONTACT_FIELDS, real)
        grid = GRID_BYTES_PER_SLOT * 2 * max(4096, 2 * _next_pow2(n))
    else:
        capacity = 0
    per_particle += _bytes(EMITTER_FIELDS, real) if emits else 0
    parts = {"particles": n * per_particle, "contacts": contacts, "grid": grid,
             "host": n * HOST_BYTES_PER_PARTICLE, "runtime": RUNTIME_BYTES}
    if render:
        w = width or scene.render.width
        h = height or scene.render.height
        parts["frames"] = w * h * FRAME_BYTES_PER_PIXEL + n * RENDER_PARTICLE_BYTES
    return Estimate(n, capacity, {k: int(v) for k, v in parts.items()})


def available_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo (None where there is none: not Linux).  The
    environment variable SANDBOX_MEMORY_AVAILABLE (bytes) overrides it (tests, containers
    whose limit /proc does not show)."""
    override = os.environ.get("SANDBOX_MEMORY_AVAILABLE")
    if override:
        try:
            return int(float(override))
        except ValueError:
            return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


class OutOfMemory(Exception):
    """The scene needs more memory than the machine has available (exit 2)."""


def check(scene, est: Estimate) -> None:
    avail = available_bytes()
    if avail is not None and est.total > avail:
        raise OutOfMemory(f"{scene.path.name}: needs about {est.line()} for {est.particles} particles, "
                          f"more than the {human(avail)} this machine has available (MemAvailable)")
