"""World: allocates every field once, builds the stage plan, steps the pipeline.

A step is the paper's pipeline, stage by stage, each timed:

    emission -> integrate_velocities (Eq. 3) -> broad_phase -> narrow_phase (DCD/CCD)
    -> clusters -> collision_impulses (Eq. 9-10) -> contact_impulses (Eq. 11)
    -> integrate_positions (Eq. 4, walls at time of impact)

The plan is derived from the configuration: a stage the scene does not need is neither
compiled nor run, and ``plan`` records why each stage is on or off.
"""

import dataclasses
import functools
import time
from dataclasses import dataclass, field

import numpy as np
import taichi as ti

from . import dynamics
from .health import HealthProbe
from .model import Model, State
from .clusters import HISTOGRAM_BINS, ClusterEvents
from .emission import due_count
from .impulses import closes_or_overlaps, gauss_seidel_tail
from .runtime import current

LOG_ROWS = 64   # steps of cluster events kept on the device between two copies to the host
COLLISION_SWEEPS = 4   # auto cap on the collision sweeps, x solver_iterations (WorldConfig.collision_sweeps)


class NumericalError(RuntimeError):
    """A non-finite value or blow-up, with the step, particle and stage where it appeared."""

    def __init__(self, step: int, particle: int, stage: str, detail: str):
        self.step, self.particle, self.stage, self.detail = step, particle, stage, detail
        super().__init__(f"numerical failure at step {step}, particle {particle}, stage {stage}: {detail}")


@dataclass(frozen=True)
class WorldConfig:
    """Everything a world needs, in SI units; built from a scene by ``app.builder``."""
    dt: float                                   # [s] step size h
    gravity: tuple = (0.0, -9.81, 0.0)          # [m/s^2]
    restitution: float = 0.5                    # [-] particle-particle
    restitution_threshold: float = -1.0         # [m/s]; <0: auto = 2 |g| h (+ tiny floor)
    solver_iterations: int = 8                  # Eq. 11 and push-out sweeps a step
    collision_iterations: int = 0               # cap on the collision sweeps; 0: auto (collision_sweeps)
    contact_relaxation: float = 1.6             # Eq. 11's omega (projected SOR), 0 < omega < 2; 1: Gauss-Seidel
    contact_relaxation_tail: int = 2            # the last sweeps of Eq. 11 a step at omega 1 (relaxation_tail)
    ccd: str = "auto"                           # auto | on | off
    max_push_speed: float = -1.0                # [m/s]; <0: auto (0.01 r_min / h)
    contact_slop: float = -1.0                  # [m] penetration left alone; <0: auto (0.005 r_min)
    contact_margin: float = 0.0                 # [m]
    deterministic: bool = True
    domain_min: tuple | None = None             # [m]
    domain_max: tuple | None = None             # [m]
    domain_restitution: float | None = None     # None: restitution
    colliders: tuple = ()                       # static collider specs (dicts)
    stages: dict = field(default_factory=dict)  # explicit on/off overrides
    audio: bool = False                         # initial state came from audio (fourier ran)
    speed_limit: float = 1e6                    # [m/s] beyond this a step is a blow-up
    solver_mode: str = "parallel"               # parallel | cluster | sequential (sim.impulses.MODES)
    contact_capacity: int = 0                   # initial contact buffer; 0: auto (grows on overflow)
    speculative_reach: float = 1.0              # [-] f: collider-approach reach (sim.narrow_phase)
    speculative_shell: float = 0.5              # [-] pairs closer than shell * r_min are contacts
    shock_propagation: bool = True              # bottom-up support pass after the contact sweeps (sim.shock)
    collision_passes: int = 0                   # detect + collision solve rounds per step; 0: auto (World.passes)
    incremental_recheck: bool = True            # a recheck detects only what the last pass changed (NarrowPhase.detect)
    skip_inert_steps: bool = True               # no cluster build or solve in a step with no live contact (World._gate)
    skip_calm_detection: bool = True            # no detection either in a step proved inert without it (sim.calm)

    def contact_velocities(self) -> bool:
        """The contact stage solves Eq. 11 on velocities (under gravity, or asked for with
        ``stages.contact_impulses = true``); else it is the push-out on positions alone."""
        return float(np.linalg.norm(self.gravity)) > 0 or self.stages.get("contact_impulses") is True

    def collision_sweeps(self) -> int:
        """The most collision sweeps (Eq. 9-10) a pass may take.  They stop at the first sweep
        that applies no impulse, so the cap only bounds how far an impact travels through a
        cluster in one step: in key order about one layer of a stack a sweep.  Auto (0):
        ``COLLISION_SWEEPS`` x ``solver_iterations``.  Measured (docs/benchmarks.md "Where the
        deep overlaps come from"): a 22-layer block (fall_10k) landing with a cap of 8 was not
        stopped within the step, turned into a disordered heap and reached 1.35 r deepest
        overlap at 40 ms a step; with 32, 3.75 % r at 18 ms."""
        if self.collision_iterations > 0:
            return int(self.collision_iterations)
        return COLLISION_SWEEPS * int(self.solver_iterations)

    def relaxation(self) -> float:
        """The over-relaxation omega of the Eq. 11 sweeps (projected SOR: each update's step
        scaled by omega; the same converged impulses for 0 < omega < 2; 1 is plain
        Gauss-Seidel).  The default, 1.6 with the last two sweeps at 1 (``relaxation_tail``),
        measured (docs/benchmarks.md, "SOR with a Gauss-Seidel tail", three seeds a scene, same
        sweeps): the worst frame's deepest overlap of a collapsing dam 0.54-0.62x Gauss-Seidel's,
        of a jittered landing 0.40-0.54x, of the fountain 0.69-0.80x, at 0.99-1.06x the time; the
        dam's energy follows a 256-sweep run's closer.  Without the tail, 1.4 and above left a
        pile at rest 1,700x more restless and a lattice block's landing 3.3x deeper; with it,
        the lattice lands as with Gauss-Seidel and the pile rests at 2.8e-7 of its peak
        kinetic energy.  1.8 (tail 2) broke the lattice landing (0.77 r)."""
        w = float(self.contact_relaxation)
        if not 0 < w < 2:
            raise ValueError(f"contact_relaxation must lie in (0, 2) (got {self.contact_relaxation!r})")
        return w

    def relaxation_tail(self) -> int:
        """How many of a step's ``solver_iterations`` Eq. 11 sweeps, the last ones, run at
        omega 1 (plain Gauss-Seidel) when ``contact_relaxation`` is not 1 (0: all relaxed;
        at least ``solver_iterations``: none).  Over-relaxed sweeps carry an impulse through
        a deep cluster in fewer sweeps; the plain ones after them damp the overshoot SOR leaves
        in a cluster at rest (docs/benchmarks.md, "SOR with a Gauss-Seidel tail")."""
        t = int(self.contact_relaxation_tail)
        if t < 0:
            raise ValueError(f"contact_relaxation_tail must be >= 0 (got {self.contact_relaxation_tail!r})")
        return gauss_seidel_tail(self.relaxation(), t, self.solver_iterations)

    def passes(self) -> int:
        """Collision passes a step may take (``World._stage_collision_impulses``: the recheck;
        a step stops at the first pass that applies no impulse).  Auto (0): 8 without gravity,
        1 with.  Measured (docs/benchmarks.md "Recheck from the effective start", same VM, f64):
        an elastic gas at ~0.5 r a step (no gravity, and no contact stage to catch what a pass
        misses) takes ~6 passes a step: its steps over 10 % r overlap go 299 -> 4 of 300 (2 ->
        8 passes; deepest 1.10 -> 0.28 r) for 3.5x the step.  Under gravity a pass re-detects the whole
        scene: a dam break's collapse paid 2.25x for 8 passes and gained nothing (its overlaps
        are the contact solve's, not missed collisions), while the mid-air impact of two blocks
        went 0.46 -> 0.087 r at the same cost per step and the fountain 1.35 -> 0.51 r deepest
        per frame for 1.5x: scenes with sparse fast impacts ask for it with
        ``physics.collision_passes``.  (Those figures predate the incremental recheck, which
        detects again only the pairs of particles the last pass changed: the fountain's step
        0.85-0.87x, a dam's 0.99x, docs/benchmarks.md "The incremental recheck".)"""
        if self.collision_passes > 0:
            return int(self.collision_passes)
        return 1 if float(np.linalg.norm(self.gravity)) > 0 else 8

    @property
    def has_domain(self) -> bool:
        return self.domain_min is not None

    def auto_threshold(self) -> float:
        g = float(np.linalg.norm(self.gravity))
        return self.restitution_threshold if self.restitution_threshold >= 0 else 2.0 * g * self.dt + 1e-9


@dataclass
class Stage:
    name: str
    enabled: bool
    reason: str


GATED = ("clusters", "collision_impulses", "contact_impulses")   # skipped in an inert step (World._found)
PIPELINE = ("emission", "integrate_velocities", "broad_phase", "narrow_phase", "clusters",
            "collision_impulses", "contact_impulses", "integrate_positions")


def build_plan(cfg: WorldConfig, particle_count: int, emits: bool) -> list[Stage]:
    """Which stages this scene needs, and why (explicit ``stages`` overrides last)."""
    g = float(np.linalg.norm(cfg.gravity))
    want_collisions = cfg.stages.get("collisions", particle_count > 1 or bool(cfg.colliders))
    plan = [
        Stage("emission", emits, "particles enter over time, where there is room" if emits else "all particles start at t = 0"),
        Stage("integrate_velocities", True, "Eq. 3: gravity" if g > 0 else "Eq. 3 (no gravity: v unchanged)"),
    ]
    det = bool(want_collisions)
    why_det = "pairs can touch" if det else "single particle and no colliders, or stages.collisions = false"
    plan += [
        Stage("broad_phase", det, why_det),
        Stage("narrow_phase", det, why_det),
        Stage("clusters", det and cfg.stages.get("clusters", True), why_det),
        Stage("collision_impulses", det and cfg.stages.get("collision_impulses", True),
              why_det if not det else f"Eq. 9-10; up to {cfg.passes()} detect + solve pass(es) a step "
              "(a recheck only after a pass that applied an impulse)"),
        # Without gravity the stage runs the push-out alone by default (positions only: the
        # kinetic energy and momentum are untouched).  Eq. 11 there, measured on an elastic
        # gas (e = 1, f64, bench/bench_contact_accuracy.py gas 300), halved the mean overlap
        # (0.15 -> 0.08 r) but lost 0.24 % of the kinetic energy in 300 steps (off: 4e-16)
        # (docs/benchmarks.md); stages.contact_impulses = true turns it on, = false turns the
        # stage off.
        Stage("contact_impulses", det and cfg.stages.get("contact_impulses", True),
              why_det if not det else
              ("Eq. 11 non-penetration + push-out; resting contact (shock pass on grounded clusters)"
               if cfg.contact_velocities() else
               "no gravity: push-out of overlaps on positions only (stages.contact_impulses = true adds Eq. 11)")),
        Stage("integrate_positions", True,
              "Eq. 4 with domain walls at time of impact" if cfg.has_domain else "Eq. 4 (unbounded)"),
    ]
    return plan


@ti.kernel
def _penetration(contacts: ti.template(), model: ti.template(), step: ti.template(), frame: ti.template(),
                 serial: ti.template()):
    """Penetration at the start of the step (= end of the previous one) over the stored
    contacts, on the device: step[0] = max depth / radius, step[1] = sum of depth / radius,
    step[2] = overlapping contacts; ``frame`` accumulates the same since the last report.
    Radius: the smaller of the pair's (the particle's for a collider contact).  ``serial``:
    one thread (``sim.runtime.serial_loops``; the sums are then in contact order)."""
    for d in ti.static(range(3)):
        step[d] = 0.0
    ti.loop_config(serialize=serial)
    for k in range(ti.min(contacts.contact_count[None], contacts.capacity)):
        gap = contacts.contact_gap[k]
        if gap < 0:
            a = contacts.contact_a[k]
            b = contacts.contact_b[k]
            r = model.particle_radius[a]
            if b >= 0:
                r = ti.min(r, model.particle_radius[b])
            frac = ti.cast(-gap / r, ti.f64)
            ti.atomic_max(step[0], frac)
            ti.atomic_add(step[1], frac)
            ti.atomic_add(step[2], 1.0)
            ti.atomic_max(frame[0], frac)
            ti.atomic_add(frame[1], frac)
            ti.atomic_add(frame[2], 1.0)


@ti.kernel
def _gate_kernel(contacts: ti.template(), state: ti.template(), held: ti.template(), h: ti.f64,
                 gate: ti.template(), serial: ti.template(), scan: ti.i32) -> ti.i64:
    """gate[0] = contacts found by the detection (may exceed the capacity: overflow);
    gate[1] = 1 when the step has anything to solve: a stored contact is *live* under the
    step's velocities, ``gap + h min(v_ab.n, 0) < 0`` (it closes within the step or already
    overlaps: ``GaussSeidel.mark_live``'s test), or the last stored contact impulses are not
    all zero (``held``: they would warm-start this step).  Every writer of gate[1] stores 1.
    Returns 2 gate[0] + gate[1]: the host's one read, as the kernel's return value (a
    ``to_numpy`` of the two values cost ~0.25 ms on the 2-core VM, once per detection).
    ``scan`` 0: the count alone (gate[1] is then ``held`` only), for a recheck's detection,
    which reads no liveness (a runtime flag: one compiled kernel).  Where ``held`` is 1 (a
    resting pile, a dam, a pool: warm-start impulses) gate[1] is 1 whatever the contacts, so
    they are not scanned."""
    gate[0] = contacts.contact_count[None]
    gate[1] = held[None]
    hh = ti.cast(h, contacts.contact_gap.dtype)
    ti.loop_config(serialize=serial)
    for k in range(ti.min(contacts.contact_count[None], contacts.capacity) * scan * (1 - held[None])):
        if closes_or_overlaps(state, contacts, k, hh):
            gate[1] = 1
    return ti.cast(gate[0], ti.i64) * 2 + gate[1]


@ti.kernel
def _log_clusters(clusters: ti.template(), log: ti.template(), row: ti.i32):
    """Row ``row`` of the device-side cluster event log: count, largest, log2 size histogram,
    and (last, for the slab hint, not an event) the most contacts of a cluster."""
    log[row, 0] = clusters.cluster_count[None]
    log[row, 1] = clusters.cluster_largest[None]
    log[row, 2 + HISTOGRAM_BINS] = clusters.cluster_most_contacts[None]
    for b in range(HISTOGRAM_BINS):
        log[row, 2 + b] = clusters.cluster_size_histogram[b]


@ti.kernel
def _copy_xv(src_x: ti.template(), src_v: ti.template(), dst_x: ti.template(), dst_v: ti.template(), n: ti.i32):
    for i in range(n):
        dst_x[i] = src_x[i]
        dst_v[i] = src_v[i]


class World:
    """Model + State + stage plan for one scene; fields are allocated here, once."""

    def __init__(self, cfg: WorldConfig, x, v, radius, mass, emit_time=None, tag=None, capacity: int | None = None,
                 any_gravity: bool = False, collider_slots: int = 0):
        """``capacity``: slots for this many particles (default: the scene's ``n``).  Slots past
        ``n`` are never live (emission time inf) and cost no step work: they are headroom for a
        scene with more particles loaded later (``load_particles``; the window's reload).
        ``any_gravity``: allocate what a step under gravity needs (the shock pass) also where
        ``cfg`` has none, so that gravity may be turned on later (``set_parameters``; the
        window's slider and reload).  ``collider_slots``: room for that many static surfaces
        (the domain's walls count as one) of any kind, their number read from a field
        (``sim.colliders.Colliders``), so that a reload may add or remove colliders; 0: the
        scene's count and kinds are compiled in."""
        rt = current()
        self.cfg = cfg
        self.any_gravity = bool(any_gravity)
        self.collider_slots = int(collider_slots)
        self.runtime = rt
        x = np.asarray(x, np.float64).reshape(-1, 3)
        n = x.shape[0]
        if n == 0:
            raise ValueError("a world needs at least one particle")
        emit_time = np.zeros(n) if emit_time is None else np.asarray(emit_time, np.float64)
        if np.any(emit_time[1:] < emit_time[:-1]):       # (inf - inf would warn in np.diff: live slots)
            raise ValueError("particles must be ordered by emission time")
        cap = n if capacity is None else int(capacity)
        if cap < n:
            raise ValueError(f"capacity {cap} is below the scene's {n} particles")
        self.capacity = cap
        self.particle_total = n         # the scene's particles (the rest of the capacity is headroom)
        self.emit_time = padded_schedule(emit_time, cap)
        self.model = Model(cap, rt.real)
        self.state = State(cap, rt.real)
        self.model.load(padded(radius, cap), padded(mass, cap), self.emit_time, None if tag is None else padded(tag, cap))
        initial = due_count(self.emit_time, 0.0)
        self.state.load(padded(x, cap), padded(v, cap), initial)
        self.health_probe = HealthProbe(rt.real)
        self._backup_x = ti.Vector.field(3, rt.real, cap)   # [m] snapshot for replaying a failed frame
        self._backup_v = ti.Vector.field(3, rt.real, cap)   # [m/s]
        self.plan = build_plan(cfg, n, emits=initial < n)
        self._plan_args = (n, initial < n)     # (build_plan's; the plan's reasons follow gravity on or off)
        self.enabled = self.planned
        self.h = float(cfg.dt)
        self.gravity = tuple(float(c) for c in cfg.gravity)
        self.restitution = float(cfg.restitution)       # particle-particle; set_parameters changes both
        self.threshold = cfg.auto_threshold()
        self.wall_restitution = wall_restitution(cfg)
        self.step_index = 0
        self.time = 0.0
        self.stage_seconds = {s: 0.0 for s in PIPELINE if s in self.enabled}   # excluding first calls
        self.stage_counts = {s: 0 for s in self.stage_seconds}
        self.stage_first_call_s = {}   # first call of each stage: kernel compile / cache load
        # the paper's "cluster events" (Fig. 2), one entry per step (columns of equal length)
        self.cluster_events = ClusterEvents(cap)
        self._log_rows = 0          # rows of cluster_log not yet copied to cluster_events
        self._log_steps = []
        self.profile = False        # sync after every stage (sandbox bench, run --profile)
        self._take_radii(np.asarray(radius, np.float64))
        self.inert = False          # this step has nothing to solve (``_found``)
        self.inert_steps = 0        # steps whose clusters and solves were skipped
        self.detections_skipped = 0  # inert steps whose broad and narrow phases were skipped too (sim.calm)
        self.collision_passes_run = 0   # collision passes solved (a step's first + its rechecks)
        self._collision_sweeps = 0  # the last step's first-pass sweeps; None: on the device still
        self._gated = False         # the inert gate applies (``_init_detection``)
        self._init_detection(cap, np.asarray(radius, np.float64))
        self.position_limit = position_limit(cfg, x)

    # ------------------------------------------------------------------ detection + solver buffers

    def _init_detection(self, n: int, radius: np.ndarray) -> None:
        """Grid, colliders, contact buffer, clusters and solver: allocated once, here (the
        contact buffer is replaced by a bigger one if a step overflows it)."""
        self.contacts = None
        self.clusters = None
        self.colliders = None
        self.contact_max = 0
        self.contact_grows = 0
        if "broad_phase" not in self.enabled:
            return
        from .broad_phase import Grid
        from .colliders import Colliders
        from .narrow_phase import NarrowPhase
        cfg, real = self.cfg, self.runtime.real
        specs = collider_specs(cfg)
        self.colliders = Colliders(specs, real, slots=self.collider_slots) if specs or self.collider_slots else None
        self.grid = Grid(n, real, cfg.domain_min, cfg.domain_max, cell_size_hint=self.cell_size_floor)
        self.narrow = NarrowPhase(real, n)
        self.penetration_step = ti.field(ti.f64, 3)    # max, sum, count of depth / r: last step
        self.penetration_frame = ti.field(ti.f64, 3)   # the same accumulated since the last report
        self.cluster_log = ti.field(ti.i32, (LOG_ROWS, 3 + HISTOGRAM_BINS))
        self._gate = ti.field(ti.i32, 2)               # contacts found, live (``_gate_kernel``)
        self._calm_proof = None
        self._set_gate()
        self._skip_detection = False    # this step's broad and narrow phases are skipped (calm)
        self._allocate_contacts(cfg.contact_capacity or max(1024, 8 * n))
        self.shock = None
        g = np.asarray(cfg.gravity, np.float64)
        self.up = (0.0, 1.0, 0.0)      # (the shock pass's; follows gravity where it is not zero)
        if cfg.shock_propagation and "contact_impulses" in self.enabled and (np.linalg.norm(g) > 0 or self.any_gravity):
            from .shock import ShockPass
            self.shock = ShockPass(n, real, serial=self.runtime.arch == "cpu")
            if np.linalg.norm(g) > 0:
                self.up = tuple(-g / np.linalg.norm(g))

    def _take_radii(self, radius: np.ndarray) -> None:
        """What the World derives from the scene's radii (at build, and for a scene loaded into
        it: ``load_particles``): none of it is compiled into a kernel."""
        r_min, r_max = float(radius.min()), float(radius.max())
        self.min_radius, self.max_radius = r_min, r_max
        d = radius_settings(self.cfg, r_min, r_max, self.planned)
        self.margin, self.cell_size_floor, self.slop = d["contact_margin"], d["cell_size"], d["contact_slop"]
        self.max_push_speed, self.band_width = d["max_push_speed"], d["band_width"]
        if getattr(self, "grid", None) is not None:
            self.grid.cell_size_min = self.cell_size_floor
        if getattr(self, "_calm_proof", None) is not None:
            self._calm_proof.margin, self._calm_proof.radius_max = self.margin, r_max

    def _set_gate(self) -> None:
        """The inert gate and the calm proof from ``cfg`` (at build and on ``reconfigure``)."""
        cfg = self.cfg
        # the gate applies where a solve would follow (clusters alone, e.g. for their
        # statistics, are built every step)
        self._gated = cfg.skip_inert_steps and bool({"collision_impulses", "contact_impulses"} & self.enabled)
        # calm steps (sim.calm): proved inert from the last inert detection, not detected again;
        # not where particles enter (the emitter places them against the last grid)
        self.calm = None
        if self._gated and cfg.skip_calm_detection and "emission" not in self.enabled:
            if self._calm_proof is None:                  # allocated once, kept while switched off
                from .calm import CalmProof
                self._calm_proof = CalmProof(self.runtime.real, self.margin, self.max_radius)
            self.calm = self._calm_proof
            self.calm.clear()

    def _allocate_contacts(self, capacity: int) -> None:
        from .clusters import Clusters
        from .contacts import Contacts
        from .impulses import ImpulseSolver
        real = self.runtime.real
        capacity = int(capacity)
        old = getattr(self, "solver", None)
        self.contacts = Contacts(capacity, real)
        self.clusters = Clusters(self.capacity, capacity, deterministic=self.cfg.deterministic)
        self.solver = ImpulseSolver(self.capacity, capacity, real)
        if old is not None:     # a grown buffer: last step's impulses still warm-start the next
            self.solver.contact_impulses.take_previous(old.contact_impulses)

    @property
    def particle_cluster(self):
        """Cluster label per particle (for colouring), or None without a cluster stage."""
        return self.clusters.particle_cluster if "clusters" in self.enabled else None

    # ------------------------------------------------------------------ stages

    def _stage_emission(self):
        # due particles enter where there is room, else wait (sim.emission); app.builder
        # attaches an emitter with the scene's nozzles, a bare World gets spawn points only
        if getattr(self, "emitter", None) is None:
            from .emission import Emitter
            self.emitter = Emitter.for_world(self)
        self.emitter.release(self.state, self.model, self.time, self.h, self.step_index)

    def _stage_integrate_velocities(self):
        dynamics.integrate_velocities(self.state, self.model, self.gravity, self.h)

    def _stage_broad_phase(self):
        # a calm step (sim.calm): proved inert without a detection, so none is made; a recheck
        # pass never gets here with a proof (a live step ends it)
        self._skip_detection = self.calm is not None and \
            self.calm.holds(self.state, self.model, self.colliders, self.h)
        if self._skip_detection:
            return
        cfg = self.cfg
        self.narrow.prepare(self.state, self.model, self.colliders, self.h, cfg.speculative_reach,
                            cfg.speculative_shell)
        self.grid.build(self.state, self.model, self.h, self.margin, reach=self.narrow.particle_reach)

    def _detect(self, incremental: bool = False):
        # a step's first detection remembers what it saw where a recheck may follow it
        remember = self.cfg.incremental_recheck and self.cfg.passes() > 1
        self.narrow.detect(self.state, self.model, self.grid, self.colliders, self.contacts, self.h,
                           self.cfg.ccd, self.margin, reach=self.cfg.speculative_reach,
                           shell=self.cfg.speculative_shell, incremental=incremental, remember=remember)

    def _found(self, live: bool = True) -> tuple:
        """Contacts the last detection found, and whether any is live (1) or the step is
        inert (0), in one host read (``live`` False: the count alone, the second value then
        meaningless; a recheck pass reads no more).

        *Inert*: no stored contact closes within the step or overlaps, and the last stored
        contact impulses are all zero.  Then every operation of the clusters, collision and
        contact stages is a no-op (``GaussSeidel.mark_live``: collisions, Eq. 11, the shock
        pass and the push-out all act only through a live contact), so the World skips them:
        the same bits, and a block in free fall pays for detection only.  The skipped
        stages leave no clusters (``cluster_count`` 0: no particle touches or approaches
        another), every impact time 0, and last stored impulses as they were (all zero)."""
        held = self.solver.contact_impulses.held
        packed = int(_gate_kernel(self.contacts, self.state, held, self.h, self._gate, self.grid.serial, int(live)))
        return packed >> 1, packed & 1      # the step's one read here

    def _stage_narrow_phase(self, report: bool = True):
        if self._skip_detection and report:
            # proved inert: no contact is live, none overlaps (penetration 0); the contact
            # buffer keeps the last detection's set, which nothing reads in an inert step
            self.inert = True
            self.detections_skipped += 1
            self.penetration_step.fill(0)
            return
        # a recheck (report False) keeps the contacts of the particles its pass left unchanged
        self._detect(incremental=not report and self.cfg.incremental_recheck)
        pushed, live = self._found(live=report)
        if pushed > self.contacts.capacity:
            # never drop contacts: a bigger buffer (and the buffers sized from it), then detect again
            # (in full: the new buffer holds no last detection)
            self.contact_grows += 1
            self._allocate_contacts(2 * pushed)
            self._detect()
            pushed, live = self._found(live=report)
            if pushed > self.contacts.capacity:  # pragma: no cover - the grown buffer holds them
                raise RuntimeError(f"contact buffer overflow after growing ({pushed} > {self.contacts.capacity})")
        self.contact_max = max(self.contact_max, pushed)
        self.contact_last = pushed
        if report:      # the step's first detection: a recheck pass never makes it inert, and
            # it sees the same positions (its penetration is counted once)
            self.inert = self._gated and live == 0
            _penetration(self.contacts, self.model, self.penetration_step, self.penetration_frame, self.grid.serial)
            if self.calm is not None:
                if self.inert:      # the next steps may be proved inert from this one
                    self.calm.start(self.state, self.model, self.colliders, self.contacts, self.h)
                else:
                    self.calm.clear()

    def _live_bound(self) -> int:
        """An upper bound of the live particle count known on the host: the particles due by the
        end of the step (emission releases only due ones and may hold some back, on the device;
        live emission writes its slots' times into the shared schedule first).  The clusters are
        built over it: a particle past the live prefix has no contact, so it joins no cluster and
        counts in no statistic, and the step reads no count back."""
        return min(self.capacity, due_count(self.emit_time, self.time + self.h))

    def _stage_clusters(self):
        if self.inert:
            self.inert_steps += 1
            self.clusters.clear(self._live_bound())
            return
        self.clusters.build(self.contacts, self._live_bound(), stored=min(self.contact_last, self.contacts.capacity))

    def _stage_collision_impulses(self):
        """Collision impulses, then (``collision_passes`` > 1) the recheck: where the solve
        applied an impulse, the velocities changed, and a pair that was no contact under the
        step-start velocities may now close within the step (a particle bounced back into a
        neighbour, the second layer of a block that hit another).  Detection runs again
        from the same positions with the solved velocities, and the collisions are solved
        again on the new contact set (its already-solved contacts cost one sweep) until a
        pass applies nothing or the passes are used up.  The recheck's time counts here.

        How many passes: ``WorldConfig.passes`` (what each costs and buys, measured)."""
        if self.inert:
            self._collision_sweeps = 0
            self.solver.collision_impulses.no_impact(self.state)
            return
        rest = self.colliders.collider_restitution if self.colliders is not None else None
        passes = self.cfg.passes()
        iterations = self.cfg.collision_sweeps()
        for p in range(passes):
            if p > 0:
                # detect from where each particle's second leg starts (CollisionImpulses.shift_to_effective)
                self.solver.collision_impulses.shift_to_effective(self.state, self.clusters, self.narrow.particle_start,
                                                                  self.h)
                self._stage_broad_phase()
                self._stage_narrow_phase(report=False)
                self._stage_clusters()
                self.solver.collision_impulses.restore(self.state)
            self.collision_passes_run += 1
            # the sweeps used decide whether another pass runs and how a recheck ends; a step of
            # one pass has no use for them, so they stay on the device (``collision_sweeps``)
            sweeps = self.solver.solve_collisions(
                self.state, self.model, self.contacts, self.clusters, rest, h=self.h,
                iterations=iterations, restitution=self.restitution, threshold=self.threshold,
                mode=self.cfg.solver_mode, first=p == 0, last=False, read=passes > 1)
            if p == 0:
                self._collision_sweeps = sweeps
            if sweeps is None:
                break
            # a sweep that hit nothing ends the sweeps: fewer than 2 sweeps = no impulse (with
            # one iteration allowed, a single sweep may have hit: recheck then)
            converged = sweeps < 2 and not (iterations == 1 and sweeps == 1)
            if converged:
                break
        if p > 0:       # a recheck: impact times as its last detection tested them, if it converged
            self.solver.collision_impulses.finish_recheck(self.state, self.clusters, self.narrow.particle_start,
                                                          int(converged))
        else:
            self.solver.collision_impulses.finish(self.state, self.clusters)

    def _stage_contact_impulses(self):
        if self.inert:
            return
        shock = None
        if self.shock is not None and any(self.gravity):       # under gravity only (sim.shock)
            shock = functools.partial(self.shock.velocities, h=self.h, up=self.up, band_width=self.band_width)
        self.solver.solve_contacts(self.state, self.model, self.contacts, self.clusters, h=self.h,
                                   iterations=self.cfg.solver_iterations, max_push_speed=self.max_push_speed,
                                   slop=self.slop, mode=self.cfg.solver_mode, shock=shock,
                                   velocities=self.cfg.contact_velocities(), relaxation=self.cfg.relaxation(),
                                   tail=self.cfg.relaxation_tail())

    def _stage_integrate_positions(self):
        if self.cfg.has_domain:
            dynamics.integrate_positions_box(self.state, self.model, self.cfg.domain_min, self.cfg.domain_max,
                                             self.wall_restitution, self.threshold, self.h)
        else:
            dynamics.integrate_positions_free(self.state, self.h)

    def set_parameters(self, gravity=None, restitution=None) -> None:
        """Change gravity [m/s^2] and the particle restitution between steps (bindings, live
        controls): both are kernel arguments, so nothing recompiles.  The walls' restitution
        keeps the value the world was built with; the shock pass follows gravity's direction
        while gravity is not zero.  ``cfg.gravity`` follows too, and with it what a step does
        under gravity and without (``WorldConfig.contact_velocities``, ``passes``; the shock
        pass runs under gravity only): turning gravity on or off also sets the restitution
        threshold from it (``auto_threshold``) and the plan's reasons.  Turning it on needs the
        shock pass's fields where the plan has one (``takes_gravity``)."""
        if gravity is not None:
            g = tuple(float(c) for c in gravity)
            if len(g) != 3 or not all(np.isfinite(g)):
                raise ValueError(f"gravity must be 3 finite numbers (got {gravity!r})")
            if not self.takes_gravity(g):
                raise ValueError("this World was built without gravity and without the shock pass's fields: "
                                 "build it with any_gravity=True to turn gravity on")
            flips = any(g) != any(self.gravity)
            self.gravity = g
            self.cfg = dataclasses.replace(self.cfg, gravity=g)
            norm = float(np.linalg.norm(g))
            if getattr(self, "shock", None) is not None and norm > 0:
                self.up = tuple(-np.asarray(g) / norm)
            if flips:
                self.threshold = self.cfg.auto_threshold()
                self.plan = build_plan(self.cfg, *self._plan_args)
        if restitution is not None:
            e = float(restitution)
            if not 0.0 <= e <= 1.0:
                raise ValueError(f"restitution must lie in [0, 1] (got {restitution!r})")
            self.restitution = e

    # Settings a built world takes between runs: all are kernel arguments or host-side flags,
    # so nothing recompiles (a solver mode compiles its own kernels on first use; turning the
    # calm proof on in a World built without it allocates its few fields once).
    # A new World compiles every kernel again for its fields (~30 s on the 2-core VM), which is
    # what a sweep over settings cannot afford (app.bench_sweep).
    RECONFIGURABLE = ("dt", "solver_iterations", "collision_iterations", "contact_relaxation", "solver_mode", "ccd",
                      "contact_relaxation_tail", "speculative_reach",
                      "speculative_shell", "collision_passes", "incremental_recheck", "skip_inert_steps",
                      "skip_calm_detection")

    def reconfigure(self, **changes) -> None:
        """Replace the settings in ``RECONFIGURABLE`` (ValueError for any other key); the values
        derived from them when the scene left them on auto follow: the restitution threshold
        (2 |g| h) and the push-out speed cap (0.01 r_min / h)."""
        bad = sorted(set(changes) - set(self.RECONFIGURABLE))
        if bad:
            raise ValueError(f"not reconfigurable without a new world: {', '.join(bad)}")
        self.cfg = dataclasses.replace(self.cfg, **changes)
        self.h = float(self.cfg.dt)
        self.threshold = self.cfg.auto_threshold()
        self.time = self.step_index * self.h
        self._end_calm()
        if self.contacts is not None and {"skip_inert_steps", "skip_calm_detection"} & set(changes):
            self._set_gate()
        if self.contacts is not None and self.cfg.max_push_speed < 0:
            self.max_push_speed = radius_settings(self.cfg, self.min_radius, self.max_radius,
                                                  self.planned)["max_push_speed"]

    def rewind(self, x, v) -> None:
        """Start again at step 0 from positions ``x`` and velocities ``v`` (the particles due at
        t = 0 live, as at build: every particle where nothing is emitted later), without
        warm-start impulses, recorded cluster events or timings."""
        self.flush_events()
        self.state.load(padded(x, self.capacity), padded(v, self.capacity), due_count(self.emit_time, 0.0))
        self.state.particle_v_impact.fill(0)
        self.state.particle_impact_toi.fill(0)
        self.step_index, self.time = 0, 0.0
        self.inert_steps = 0
        self.detections_skipped = 0
        self._end_calm()
        self.collision_passes_run = 0
        self.cluster_events.keep_before(0)
        if self.contacts is not None:
            self.solver.forget()
            self.penetration_frame.fill(0)
            self.contact_max = 0
        self._last_momentum = None
        self.reset_timers()

    def takes_gravity(self, gravity) -> bool:
        """Whether this World can step under ``gravity``: always where it is zero or gravity is
        on now; turning it on needs the shock pass's fields where the plan runs one (gravity
        at build, or ``any_gravity``)."""
        if not any(float(c) for c in gravity) or any(self.gravity):
            return True
        wants_shock = self.cfg.shock_propagation and "contact_impulses" in self.planned and self.contacts is not None
        return not wants_shock or self.shock is not None

    @property
    def collision_sweeps(self) -> int:
        """Sweeps the last step's first collision pass used (0 for an inert step).  A step of one
        pass leaves the count on the device; it is read here, when asked, not in the step."""
        if self._collision_sweeps is None:
            self._collision_sweeps = self.solver.sweeps_used()
        return self._collision_sweeps

    @property
    def planned(self) -> set:
        """The stages the plan built (``enabled`` may have fewer: the panel's toggles)."""
        return {s.name for s in self.plan if s.enabled}

    def takes(self, radius, emit_time, cfg: WorldConfig | None = None) -> bool:
        """Whether ``load_particles`` (and ``adopt(cfg)``) can take a scene of these radii and
        emission times into this World's fields: at most ``capacity`` particles, emitted later
        where this World's were (the stage plan), gravity it can step under (``takes_gravity``),
        a domain where this World has one, colliders
        that fit its collider fields (``Colliders.fits``) and a grid that stays dense or hashed
        (a compile-time choice).  ``cfg``: the scene's (default: this World's)."""
        cfg = self.cfg if cfg is None else cfg
        radius = np.asarray(radius, np.float64).reshape(-1)
        n = radius.size
        if not 0 < n <= self.capacity or (due_count(np.asarray(emit_time, np.float64), 0.0) < n) != \
                ("emission" in self.planned) or cfg.has_domain != self.cfg.has_domain:
            return False
        if not self.takes_gravity(cfg.gravity):
            return False
        if self.contacts is None:
            return True
        specs = collider_specs(cfg)
        if not (self.colliders.fits(specs) if self.colliders is not None else not specs):
            return False
        from .broad_phase import Grid
        floor = radius_settings(cfg, float(radius.min()), float(radius.max()), self.planned)["cell_size"]
        return Grid.chooses_hashed(self.capacity, cfg.domain_min, cfg.domain_max, floor) == self.grid.hashed

    def load_particles(self, radius, mass, emit_time, tag=None) -> None:
        """A scene's particles (``takes`` them) in place of this World's: radii, masses, emission
        times and colour tags by field writes, and what the World derives from the radii.  Then
        ``rewind`` with their positions and velocities (``app.builder.load_into_world``)."""
        radius = np.asarray(radius, np.float64).reshape(-1)
        cap = self.capacity
        self.particle_total = radius.size
        self.emit_time[:] = padded_schedule(emit_time, cap)     # in place: an emitter shares it
        self.model.load(padded(radius, cap), padded(mass, cap), self.emit_time,
                        None if tag is None else padded(tag, cap))
        self._take_radii(radius)

    def adopt(self, cfg: WorldConfig, x) -> None:
        """Take ``cfg`` for a scene loaded into this World in place of a new one (app.builder.
        load_into_world, after ``rewind`` and ``reconfigure``): ``cfg`` may differ from the
        built one only in ``RECONFIGURABLE`` settings, the restitution, gravity (also on or
        off, ``takes_gravity``) and the domain and colliders where they fit (``takes``), so the
        stage plan and every field stay.  Gravity (and the restitution threshold it sets), the
        restitution (the particles', the walls' and each collider's, as at build), the domain
        and colliders and the enabled stages go back to ``cfg``'s (live controls may have moved
        them); the blow-up limit follows the new positions ``x``."""
        self.cfg = cfg
        self.set_parameters(gravity=cfg.gravity, restitution=cfg.restitution)
        self.threshold = cfg.auto_threshold()           # (2 |g| h where left on auto)
        self.wall_restitution = wall_restitution(cfg)
        if self.colliders is not None:          # the domain's walls and the colliders (``takes``)
            self.colliders.load(collider_specs(cfg))
        if getattr(self, "grid", None) is not None:
            self.grid.set_domain(cfg.domain_min, cfg.domain_max)
        self.enabled = self.planned
        self.inert = False
        self.position_limit = position_limit(cfg, x)

    def _end_calm(self) -> None:
        """Positions or the step set from outside a step (rewind, restore, load_state,
        reconfigure): the next step detects.  Velocity writes need nothing (the bounds read them)."""
        if getattr(self, "calm", None) is not None:
            self.calm.clear()

    # ------------------------------------------------------------------ stepping

    def step(self, check: bool = False) -> None:
        """One step of length h.  With ``check`` every stage is followed by a finiteness
        check, so a failure names its stage (used to replay a failed frame).

        The step launches its kernels without waiting for them; with ``profile`` it syncs
        after every stage so the per-stage times are the stages' own (``sandbox bench``,
        ``run --profile``).  The cpu backend runs a kernel to its end when launched, so its
        stage times are real either way; on cuda / vulkan an unsynced stage time is its
        launch time only (``stage_ms_synced`` in run.json says which)."""
        for name in PIPELINE:
            if name not in self.enabled:
                continue
            t0 = time.perf_counter()
            getattr(self, "_stage_" + name)()
            if self.profile:
                ti.sync()
            dt = time.perf_counter() - t0
            if self.inert and name in GATED and name not in self.stage_first_call_s:
                pass            # skipped before it ever ran: its first real call (compiles) is to come
            elif name in self.stage_first_call_s:
                self.stage_seconds[name] += dt
                self.stage_counts[name] += 1
            else:
                self.stage_first_call_s[name] = dt
            if check:
                self._check(name)
        if "clusters" in self.enabled:
            _log_clusters(self.clusters, self.cluster_log, self._log_rows)
            self._log_steps.append(self.step_index)
            self._log_rows += 1
            if self._log_rows == LOG_ROWS:
                self.flush_events()
        self.step_index += 1
        self.time = self.step_index * self.h

    def flush_events(self) -> None:
        """Copy the device-side cluster events of the steps since the last copy to
        ``cluster_events`` (one host read; ``advance`` calls it once per frame)."""
        if not self._log_rows:
            return
        rows = self.cluster_log.to_numpy()[: self._log_rows]
        self.cluster_events.extend(self._log_steps, rows[:, : 2 + HISTOGRAM_BINS])
        self._log_rows = 0
        self._log_steps = []
        if getattr(self, "solver", None) is not None:
            self.solver.gauss_seidel.note_most_contacts(int(rows[:, 2 + HISTOGRAM_BINS].max()))

    def _check(self, stage: str) -> None:
        bad = self.health_probe.first_bad_particle(self.state, self.position_limit, self.cfg.speed_limit)
        if bad >= 0:
            x = self.state.particle_x[bad].to_numpy()
            v = self.state.particle_v[bad].to_numpy()
            what = "non-finite value" if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))) else "blow-up"
            raise NumericalError(self.step_index, bad, stage,
                                 f"{what} (x = {x.tolist()}, v = {v.tolist()})")

    def advance(self, steps: int) -> None:
        """Run ``steps`` steps, checking health once at the end; on failure replay the
        steps from a snapshot with a check after every stage to name the culprit."""
        snap = self.snapshot()
        for _ in range(steps):
            self.step()
        self.flush_events()
        if self.health_probe.first_bad_particle(self.state, self.position_limit, self.cfg.speed_limit) >= 0:
            self.restore(snap)
            for _ in range(steps):
                self.step(check=True)
            self._check("integrate_positions")  # replay did not reproduce: report at the end

    def snapshot(self):
        """Keep x and v on the device (preallocated backup fields) plus the counters."""
        self.flush_events()
        _copy_xv(self.state.particle_x, self.state.particle_v, self._backup_x, self._backup_v,
                 self.state.particle_count[None])
        return (self.state.count(), self.step_index)

    def restore(self, snap) -> None:
        count, step = snap
        _copy_xv(self._backup_x, self._backup_v, self.state.particle_x, self.state.particle_v, count)
        self.state.particle_count[None] = count
        self._end_calm()
        self.step_index = step
        self.time = step * self.h
        self._log_rows, self._log_steps = 0, []                            # pending rows: replayed
        self.cluster_events.keep_before(step)                              # replayed steps log again

    # ------------------------------------------------------------------ reporting

    def health(self) -> dict:
        """Health figures now (sim.health), plus the change of linear momentum since the last
        call (``momentum_change``) and the axes that gravity does not act along
        (``momentum_free_axes``): along those, only walls and colliders change the momentum, so
        a frame without collider contact must keep it to rounding."""
        lo = self.cfg.domain_min
        slack = (self.slop if self.contacts is not None else 0.0) + 1e-6 * self.max_radius
        doc = self.health_probe.measure(self.state, self.model, self.gravity, lo, self.cfg.domain_max, slack)
        p = np.asarray(doc["linear_momentum"])
        last = getattr(self, "_last_momentum", None)
        doc["momentum_change"] = [0.0, 0.0, 0.0] if last is None else (p - last).tolist()
        doc["momentum_free_axes"] = [k for k in range(3) if self.gravity[k] == 0.0]
        self._last_momentum = p
        return doc

    def stage_ms(self) -> dict:
        """Mean milliseconds per step for each stage that ran (first calls, which compile,
        excluded: see ``stage_first_call_s``)."""
        return {k: 1e3 * s / max(1, self.stage_counts[k]) for k, s in self.stage_seconds.items()}

    def reset_timers(self) -> None:
        """Forget the timings so far (first calls stay recorded as such)."""
        self.stage_seconds = {k: 0.0 for k in self.stage_seconds}
        self.stage_counts = {k: 0 for k in self.stage_seconds}

    def contact_report(self) -> dict:
        """Contacts of the latest step and penetration (depth / radius) at its start, i.e. at
        the end of the step before; ``penetration_frame_max`` / ``_mean``: the deepest and the
        mean over every step since the last call (two host reads)."""
        if self.contacts is None:
            return {"contacts": 0, "contacts_max": 0, "contact_capacity": 0, "contact_overflow": False,
                    "contact_grows": 0, "penetration_max": 0.0, "penetration_mean": 0.0,
                    "penetration_frame_max": 0.0, "penetration_frame_mean": 0.0, "overlapping_contacts": 0,
                    "inert_steps": 0, "detections_skipped": 0, "collision_passes": 0}
        p = self.penetration_step.to_numpy()
        f = self.penetration_frame.to_numpy()
        self.penetration_frame.fill(0)
        doc = {"contacts": int(getattr(self, "contact_last", 0)), "contacts_max": int(self.contact_max),
               "contact_capacity": self.contacts.capacity,
               "contact_overflow": False,          # overflow grows the buffer and redoes detection
               "contact_grows": self.contact_grows,
               "penetration_max": float(p[0]), "penetration_mean": float(p[1] / p[2]) if p[2] > 0 else 0.0,
               "penetration_frame_max": float(f[0]), "penetration_frame_mean": float(f[1] / f[2]) if f[2] > 0 else 0.0,
               "overlapping_contacts": int(p[2]),
               "inert_steps": int(self.inert_steps),    # steps without clusters or solves (_found)
               "detections_skipped": int(self.detections_skipped),   # of those, proved without detection (sim.calm)
               "collision_passes": int(self.collision_passes_run)}   # the steps' passes (first + rechecks)
        return doc

    def cluster_report(self) -> dict:
        if "clusters" not in self.enabled:
            return {"cluster_count": 0, "cluster_largest": 0, "cluster_size_histogram_log2": []}
        return self.clusters.statistics()

    def plan_report(self) -> list[dict]:
        return [{"stage": s.name, "enabled": s.enabled, "reason": s.reason} for s in self.plan]

    def arrays(self) -> dict:
        """Live particles as float64 numpy arrays (x, v, m, r)."""
        n = self.state.count()
        return {
            "x": self.state.particle_x.to_numpy()[:n].astype(np.float64),
            "v": self.state.particle_v.to_numpy()[:n].astype(np.float64),
            "m": self.model.particle_mass.to_numpy()[:n].astype(np.float64),
            "r": self.model.particle_radius.to_numpy()[:n].astype(np.float64),
        }

    # ------------------------------------------------------------------ checkpoints

    def _checkpoint_fields(self) -> dict:
        """Every field whose value carries from one step to the next, by name: the state
        (positions, velocities, impact bookkeeping, live count = the emission cursor) and the
        warm-start impulses of the contact solver (sim.impulses.ContactImpulses, keyed by
        contact).  Static data (radius, mass, emission times, spawn points) is rebuilt from the
        scene.  Fields renamed in sim/ are adjusted here, in one place."""
        st = self.state
        fields = {"particle_x": st.particle_x, "particle_v": st.particle_v,
                  "particle_v_impact": st.particle_v_impact, "particle_impact_toi": st.particle_impact_toi,
                  "particle_count": st.particle_count}
        if self.contacts is not None:
            ci = self.solver.contact_impulses
            fields.update({"contact_impulse": ci.contact_impulse, "previous_key_start": ci.previous_key_start,
                           "previous_b": ci.previous_b, "previous_normal": ci.previous_normal,
                           "previous_impulse": ci.previous_impulse, "previous_particles": ci.previous_particles,
                           "previous_held": ci.held})
        return fields

    def save_state(self) -> dict:
        """The world's full dynamic state as numpy arrays (a checkpoint; ``load_state`` restores
        it into a world built from the same scene, and the steps that follow are bitwise those
        of the uninterrupted run in deterministic mode)."""
        self.flush_events()
        doc = {f"field/{k}": f.to_numpy() for k, f in self._checkpoint_fields().items()}
        doc.update({
            "step_index": np.int64(self.step_index),
            "contact_capacity": np.int64(self.contacts.capacity if self.contacts is not None else 0),
            "contact_grows": np.int64(self.contact_grows), "contact_max": np.int64(self.contact_max),
            "has_previous": np.bool_(self.contacts is not None and self.solver.contact_impulses.has_previous),
            "gravity": np.asarray(self.gravity, np.float64), "restitution": np.float64(self.restitution),
            "emit_time": np.asarray(self.emit_time, np.float64),
        })
        return doc

    def load_state(self, doc: dict) -> None:
        """Restore ``save_state``'s arrays (ValueError when they do not fit this world)."""
        capacity = int(doc["contact_capacity"])
        if self.contacts is not None and capacity != self.contacts.capacity:
            self._allocate_contacts(capacity)       # the run had grown its contact buffer
        for k, f in self._checkpoint_fields().items():
            a = np.asarray(doc[f"field/{k}"])
            want = tuple(f.shape) + ((f.n,) if isinstance(f, ti.MatrixField) else ())
            if a.shape != want:
                raise ValueError(f"checkpoint field {k} has shape {a.shape}, this world's is {want}")
            f.from_numpy(a)
        self._end_calm()
        self.step_index = int(doc["step_index"])
        self.time = self.step_index * self.h
        self.contact_grows, self.contact_max = int(doc["contact_grows"]), int(doc["contact_max"])
        if self.contacts is not None:
            self.solver.contact_impulses.has_previous = bool(doc["has_previous"])
        self.set_parameters(gravity=doc["gravity"], restitution=float(doc["restitution"]))
        self.emit_time[:] = doc["emit_time"]
        if getattr(self, "emitter", None) is not None:
            self.emitter.emit_time[:] = doc["emit_time"]
        self._log_rows, self._log_steps = 0, []


def padded(a, capacity: int) -> np.ndarray:
    """Per-particle rows ``a`` (n rows) filled to ``capacity`` rows with copies of the last one:
    the never-live headroom slots hold a real particle's values, so min / max over the slots
    are the scene's."""
    a = np.asarray(a)
    if a.shape[0] == capacity:
        return a
    if a.shape[0] > capacity:
        raise ValueError(f"{a.shape[0]} particles do not fit a capacity of {capacity}")
    return np.concatenate([a, np.repeat(a[-1:], capacity - a.shape[0], axis=0)])


def padded_schedule(emit_time, capacity: int) -> np.ndarray:
    """Emission times filled to ``capacity`` with inf: headroom slots are never due."""
    t = np.asarray(emit_time, np.float64).reshape(-1)
    if t.size > capacity:
        raise ValueError(f"{t.size} particles do not fit a capacity of {capacity}")
    return np.concatenate([t, np.full(capacity - t.size, np.inf)])


def headroom_capacity(n: int) -> int:
    """Slots a World built for reloading (the window) gets for a scene of ``n`` particles: room
    for a third more, rounded up to a power of two where that stays within the same grid
    budget (``sim.broad_phase``), and never across ``SERIAL_PARTICLES`` (the light loops' thread
    choice is compiled in)."""
    from .broad_phase import _next_pow2
    from .runtime import SERIAL_PARTICLES
    cap = _next_pow2(n)
    if cap < n + n // 3:
        cap = _next_pow2(n + n // 3)
    if n <= SERIAL_PARTICLES < cap:
        cap = SERIAL_PARTICLES
    return cap


def collider_specs(cfg: WorldConfig) -> list:
    """The static surfaces of ``cfg`` as ``sim.colliders`` specs: the domain's walls first
    (collider 0), then the colliders, each with its restitution."""
    specs = []
    if cfg.has_domain:
        specs.append({"shape": "domain", "min": cfg.domain_min, "max": cfg.domain_max,
                      "restitution": wall_restitution(cfg)})
    return specs + [dict(c, restitution=collider_restitution(cfg, c)) for c in cfg.colliders]


def wall_restitution(cfg: WorldConfig) -> float:
    """The domain walls' restitution: the domain's own, else the particles'."""
    return float(cfg.restitution if cfg.domain_restitution is None else cfg.domain_restitution)


def collider_restitution(cfg: WorldConfig, spec: dict) -> float:
    """A static collider's restitution: its own, else the particles'."""
    return float(cfg.restitution if spec.get("restitution") is None else spec["restitution"])


def position_limit(cfg: WorldConfig, x) -> float:
    """[m] beyond this |x| a step is a blow-up (NumericalError): a million times the scene's
    size (the domain's, else the span of the positions) plus its offset from the origin."""
    span = np.ptp(x, axis=0).max() if cfg.domain_min is None else \
        float(np.max(np.subtract(cfg.domain_max, cfg.domain_min)))
    return 1e6 * max(1.0, float(span) + float(np.abs(x).max()))


def smallest_cell(cfg: WorldConfig, radius_max: float, margin: float, enabled) -> float:
    """[m] The grid's cell-size floor: twice the extent every particle of the largest radius
    has at rest, ``r (1 + shell / 2) + margin / 2`` (``sim.broad_phase``; the first-shell
    reach adds ``shell r / 2``).  The grid is dense where the domain box at this size fits its
    cell budget: with the floor at ``2 r + margin`` the 100k block's box did not fit by 2 %,
    went hashed, and its pair scan took 5.7x as long (docs/benchmarks.md)."""
    shell = cfg.speculative_shell if "narrow_phase" in enabled else 0.0
    return 2.0 * radius_max * (1.0 + 0.5 * shell) + margin


def radius_settings(cfg: WorldConfig, radius_min: float, radius_max: float, enabled) -> dict:
    """[m], [m/s] What a world derives from its radii (``World._take_radii``): the contact
    margin, the grid's cell-size floor, the contact slop, the push-out speed cap and the shock
    pass's layer height, each from ``cfg`` where set, else from the radii."""
    margin = cfg.contact_margin if cfg.contact_margin > 0 else 0.02 * radius_max
    return {
        "contact_margin": float(margin),
        "cell_size": float(smallest_cell(cfg, radius_max, margin, enabled)),
        # measured on a 24k close-packed pile (docs/solver.md): a push of 0.05 r a step with no
        # slop keeps the pile jittering; 0.01 r a step and a slop of 0.5 % r let it rest
        "contact_slop": float(cfg.contact_slop if cfg.contact_slop >= 0 else 0.005 * radius_min),
        "max_push_speed": float(cfg.max_push_speed if cfg.max_push_speed >= 0 else 0.01 * radius_min / cfg.dt),
        "band_width": 0.25 * radius_min,
    }


def resolved_settings(cfg: WorldConfig, particle_count: int, radius_min: float, radius_max: float,
                      emits: bool) -> dict:
    """Every value a world derives from its configuration, without allocating it (``sandbox
    validate`` prints it, run.json records it under ``resolved_config``): the restitution
    threshold, contact margin, grid cell size, slop, push-out speed cap, contact capacity and
    the stage plan.  The radii's share is ``radius_settings``, as the World takes it;
    tests/test_reliability.py checks that a built world holds these values."""
    plan = build_plan(cfg, particle_count, emits)
    d = radius_settings(cfg, radius_min, radius_max, {s.name for s in plan if s.enabled})
    return {
        "dt": float(cfg.dt),
        "restitution_threshold": float(cfg.auto_threshold()),
        "restitution_threshold_auto": cfg.restitution_threshold < 0,
        **{k: d[k] for k in ("contact_margin", "cell_size", "contact_slop", "max_push_speed")},
        "contact_capacity": int(cfg.contact_capacity or max(1024, 8 * particle_count)),
        "ccd": cfg.ccd,
        "solver_mode": cfg.solver_mode,
        "solver_iterations": int(cfg.solver_iterations),
        "collision_iterations": cfg.collision_sweeps(),
        "contact_relaxation": cfg.relaxation(),
        "contact_relaxation_tail": cfg.relaxation_tail(),
        "collision_passes": cfg.passes(),
        "deterministic": bool(cfg.deterministic),
        "shock_propagation": bool(cfg.shock_propagation and any(s.name == "contact_impulses" and s.enabled
                                                                 for s in plan) and any(cfg.gravity)),
        "colliders": len(cfg.colliders),
        "stages": [{"stage": s.name, "enabled": s.enabled, "reason": s.reason} for s in plan],
    }
