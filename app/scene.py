"""Scene files: TOML -> validated, frozen dataclasses with defaults and units.

Every user mistake raises ``SceneError`` whose one-line message names the file and the key
path, e.g. ``drop.toml: particles[0].radius: must be > 0 (got -1.0)``.  The CLI turns it
into exit status 2.  Paths inside a scene are relative to the scene file.

Units: metres, seconds, kilograms; angles in degrees.
"""
from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


class SceneError(ValueError):
    """A scene (or its inputs) is invalid; ``str()`` is one line naming file and key (a key or
    value holding a line break or another control character is shown escaped, e.g. ``\\r``)."""

    def __init__(self, message: str):
        super().__init__(one_line(message))


def one_line(text: str) -> str:
    """``text`` with every line break and other non-printable character escaped (``\\r``)."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in str(text))


# ---------------------------------------------------------------------------- dataclasses

Vec3 = tuple[float, float, float]

STAGE_NAMES = ("collisions", "ccd", "clusters", "collision_impulses", "contact_impulses", "colliders")


@dataclass(frozen=True)
class SceneMeta:
    name: str = "scene"
    seed: int = 0
    fps: float = 60.0                 # [1/s] frames per second of the output
    substeps: int = 4                 # simulation steps per frame: h = 1 / (fps * substeps)
    frames: int = 120                 # default frame count of `sandbox run`
    arch: str = "auto"                # cpu | cuda | vulkan | auto
    precision: str = "f32"            # f32 | f64

    @property
    def dt(self) -> float:
        """[s] step size h."""
        return 1.0 / (self.fps * self.substeps)


@dataclass(frozen=True)
class Physics:
    gravity: Vec3 = (0.0, -9.81, 0.0)     # [m/s^2]
    restitution: float = 0.5              # [-] particle-particle and default wall restitution
    restitution_threshold: float = -1.0   # [m/s] below this approach speed no bounce; <0: auto (2|g|h)
    solver_iterations: int = 8            # Gauss-Seidel sweeps per step (Eq. 11 and push-out)
    collision_iterations: int = 0         # cap on the collision sweeps a pass; 0: auto (4 x solver_iterations)
    contact_relaxation: float = 1.6       # Eq. 11's over-relaxation omega (0, 1.9]; 1: Gauss-Seidel
    contact_relaxation_tail: int = 2      # the last Eq. 11 sweeps a step at omega 1
    ccd: str = "auto"                     # auto | on | off
    max_push_speed: float = -1.0          # [m/s] cap on penetration push-out; <0: auto
    contact_margin: float = 0.0           # [m] extra distance at which pairs become contacts
    deterministic: bool | None = None     # None: on for cpu
    solver: str = "auto"                  # auto | parallel | cluster | sequential (sim.impulses)
    speculative_reach: float = 1.0        # [-] f: near a collider, pairs within f h (s_a + s_b) are contacts
    speculative_shell: float = 0.5        # [-] pairs with a gap under shell * r_min are contacts (first shell)
    shock_propagation: bool = True        # bottom-up support pass after the contact sweeps (sim.shock)
    collision_passes: int = 0             # detect + collision solve rounds per step; 0: auto (8 without gravity, else 1)
    contact_slop: float = -1.0            # [m] overlap left alone by the push-out; <0: auto (0.5 % r)
    stages: dict = field(default_factory=dict)   # explicit on/off per stage


@dataclass(frozen=True)
class Domain:
    min: Vec3
    max: Vec3
    restitution: float | None = None      # None: physics.restitution


@dataclass(frozen=True)
class ParticleGroup:
    """Particles of one ``[[particles]]`` entry, already expanded to arrays (list, block)
    or to be computed from audio at build time (audio)."""
    kind: str                             # list | block | audio
    index: int                            # position in the file, for messages
    positions: np.ndarray | None = None   # [m] (n, 3)
    velocities: np.ndarray | None = None  # [m/s] (n, 3)
    radii: np.ndarray | None = None       # [m] (n,)
    masses: np.ndarray | None = None      # [kg] (n,)
    audio: "AudioSpec | None" = None

    @property
    def count(self) -> int:
        if self.audio is not None:
            return self.audio.count
        return int(self.positions.shape[0])


@dataclass(frozen=True)
class AudioSpec:
    file: Path
    count: int = 5000
    frame_size: int = 1024
    hop: int = 512
    window: str = "hann"
    mapping: str = "spectral"             # paper | spectral
    emit: str = "start"                   # start | stream | onset | beat
    radius: float = 0.02
    position_min: Vec3 = (-1.0, 0.0, -1.0)
    position_max: Vec3 = (1.0, 1.0, 1.0)
    velocity_min: Vec3 = (-1.0, 0.0, -1.0)
    velocity_max: Vec3 = (1.0, 3.0, 1.0)
    mass_min: float = 0.5
    mass_max: float = 2.0


# features a binding or an emitter trigger may read (sim.features.Features.value); "band:K",
# "band_raw:K", "band_onset:K" and "band_flux:K" take a band index K < the band count
FEATURES = ("rms", "centroid", "flux", "onset", "beat", "beat_phase")
BAND_FEATURES = ("band", "band_raw", "band_onset", "band_flux")
CHANNELS = ("mix", "left", "right")
EMITTER_PARAMETERS = ("rate", "speed", "spread", "burst", "brightness")   # "<emitter>.<parameter>"
PHYSICS_TARGETS = ("physics.gravity", "physics.gravity.x", "physics.gravity.y", "physics.gravity.z",
                   "physics.restitution")
# the colour of every drawn particle, per frame (app.palettes.color_grade): render.color multiplies
# it (1: as its palette draws it), render.color.hue turns its hue round the grey axis [turns]
RENDER_TARGETS = ("render.color", "render.color.hue")
NOZZLES = ("point", "disc", "box")
EMITTER_MODES = ("start", "stream", "onset", "beat")


@dataclass(frozen=True)
class AudioAnalysis:
    """``[audio]``: the scene's sound and how it is analysed (sim.features).  Without the
    table, the first audio particle group's file and framing are used."""
    file: Path
    frame_size: int = 1024
    hop: int = 512
    bands: int = 8                        # log-spaced bands between fmin and fmax
    band_edges: tuple | None = None       # [Hz] explicit edges (bands + 1, increasing); overrides the above
    fmin: float = 30.0                    # [Hz]
    fmax: float | None = None             # [Hz] None: min(16 kHz, Nyquist)
    attack: float = 0.01                  # [s] band smoothing time constant when rising
    decay: float = 0.2                    # [s] ... when falling
    onset_threshold: float | None = None  # None: sim.features' default
    refractory: float = 0.1               # [s] least time between two onsets of one column
    compression: float | None = None      # gamma of the log compression before the flux; None: sim.features' default

    @property
    def band_count(self) -> int:
        return len(self.band_edges) - 1 if self.band_edges else self.bands


@dataclass(frozen=True)
class EmitterSpec:
    """``[[emitters]]``: a nozzle that releases particles over time (app.emitters schedules
    them, sim.emission releases each only where there is room)."""
    name: str
    index: int
    emit: str = "stream"                  # start | stream | onset | beat
    trigger: str = "onset"                # emit = "onset": "onset" (the mix) or "band:K"
    channel: str = "mix"                  # which channel's onsets / beats trigger it
    nozzle: str = "disc"                  # point | disc | box
    position: Vec3 = (0.0, 0.0, 0.0)      # [m] nozzle centre
    size: Vec3 = (0.1, 0.1, 0.1)          # [m] disc: size[0] is its radius; box: half extents
    direction: Vec3 = (0.0, 1.0, 0.0)     # [-] unit after loading; the disc's normal
    spread: float = 10.0                  # [deg] half-angle of the cone of directions
    speed: float = 3.0                    # [m/s]
    rate: float = 100.0                   # [1/s] particles per second (emit = "stream")
    burst: float = 50.0                   # particles per burst of strength 1 (onset, beat); start: all at once
    count: int = 2000                     # most particles it ever releases (allocated up front)
    start: float = 0.0                    # [s]
    stop: float | None = None             # [s] None: the run's end
    radius: float = 0.02                  # [m]
    density: float = 1000.0               # [kg/m^3]
    color: Vec3 = (1.0, 1.0, 1.0)         # linear RGB in [0, 1] (render.color_by = "emitter")

    @property
    def mass(self) -> float:
        return self.density * 4.0 / 3.0 * math.pi * self.radius ** 3


@dataclass(frozen=True)
class Binding:
    """``[[bindings]]``: parameter(t) = offset + scale * smooth(feature(t)), per frame."""
    index: int
    feature: str
    target: str
    scale: float = 1.0
    offset: float = 0.0
    smoothing: float = 0.0                # [s] one-pole time constant over frames; 0: none
    channel: str = "mix"
    normalize: bool = True                # feature / its peak over the sound (live: peak so far)


@dataclass(frozen=True)
class Collider:
    shape: str                            # plane | box | sphere | capsule | convex
    restitution: float | None = None
    static: bool = True
    point: Vec3 | None = None             # plane
    normal: Vec3 | None = None            # plane (normalised here)
    center: Vec3 | None = None            # box, sphere
    half_extents: Vec3 | None = None      # box
    rotation: Vec3 | None = None          # box: Euler angles XYZ [deg]
    radius: float | None = None           # sphere, capsule
    a: Vec3 | None = None                 # capsule end
    b: Vec3 | None = None                 # capsule end
    points: tuple | None = None           # convex: hull of these points

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass(frozen=True)
class Camera:
    eye: Vec3 | None = None               # None: framed from the domain
    target: Vec3 | None = None
    up: Vec3 = (0.0, 1.0, 0.0)
    fov: float = 45.0                     # [deg] vertical


@dataclass(frozen=True)
class Render:
    width: int = 640
    height: int = 480
    camera: Camera = Camera()
    color_by: str = "speed"               # speed | cluster | mass | frequency | emitter
    background: Vec3 = (0.08, 0.09, 0.11)


@dataclass(frozen=True)
class Output:
    dir: Path | None = None
    png: bool = True
    video: Path | None = None
    audio: bool | None = None             # mux the scene's audio into the video; None: when it has audio


@dataclass(frozen=True)
class Scene:
    path: Path
    meta: SceneMeta
    physics: Physics
    domain: Domain | None
    particles: tuple
    colliders: tuple
    render: Render
    output: Output
    audio: AudioAnalysis | None = None    # the sound features are computed from (None: no features)
    emitters: tuple = ()
    bindings: tuple = ()

    @property
    def particle_count(self) -> int:
        return sum(g.count for g in self.particles) + sum(e.count for e in self.emitters)

    @property
    def audio_files(self) -> list[Path]:
        files = [g.audio.file for g in self.particles if g.audio is not None]
        if self.audio is not None and self.audio.file not in files:
            files.insert(0, self.audio.file)
        return files

    @property
    def binds_gravity(self) -> bool:
        """A binding drives ``physics.gravity`` (or one of its components): the gravity may
        leave zero during the run (app.builder.build_world allocates for it)."""
        return any(b.target.startswith("physics.gravity") for b in self.bindings)

    @property
    def needs_features(self) -> bool:
        """Onset/beat emission or a binding: the sound's features are computed at build."""
        return bool(self.bindings) or any(e.emit in ("onset", "beat") for e in self.emitters) or \
            any(g.audio is not None and g.audio.emit in ("onset", "beat") for g in self.particles)


# ---------------------------------------------------------------------------- validation helpers

_MISSING = object()


class _Reader:
    """Reads one TOML table, tracking its key path and rejecting unknown keys."""

    def __init__(self, ctx: "_Ctx", table: Any, path: str, allowed: tuple[str, ...]):
        self.ctx, self.path = ctx, path
        if not isinstance(table, dict):
            ctx.fail(path, f"must be a table (got {_show(table)})")
        for key in table:
            if key not in allowed:
                ctx.fail(self.key(key), f"unknown key (expected one of: {', '.join(allowed)})")
        self.table = table

    def key(self, k: str) -> str:
        return f"{self.path}.{k}" if self.path else k

    def has(self, k: str) -> bool:
        return k in self.table

    def raw(self, k: str, default=_MISSING):
        if k not in self.table:
            if default is _MISSING:
                self.ctx.fail(self.key(k), "missing required key")
            return default
        return self.table[k]

    def number(self, k, default=_MISSING, *, gt=None, ge=None, le=None, integer=False):
        v = self.raw(k, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            self.ctx.fail(self.key(k), f"must be {'an integer' if integer else 'a number'} (got {_show(v)})")
        if isinstance(v, int) and abs(v) > 2**63:     # TOML integers are 64-bit; tomllib reads any size
            self.ctx.fail(self.key(k), f"must fit in 64 bits (got {_show(v)})")
        if not math.isfinite(v):
            self.ctx.fail(self.key(k), f"must be finite (got {v})")
        if le is None and abs(v) > MAX_MAGNITUDE:
            self.ctx.fail(self.key(k), f"must be within +-{MAX_MAGNITUDE:g}: not a physical value (got {v:g})")
        if gt is not None and not v > gt:
            self.ctx.fail(self.key(k), f"must be > {gt} (got {v})")
        if ge is not None and not v >= ge:
            self.ctx.fail(self.key(k), f"must be >= {ge} (got {v})")
        if le is not None and not v <= le:
            self.ctx.fail(self.key(k), f"must be <= {le} (got {v})")
        return int(v) if integer else float(v)

    def boolean(self, k, default=_MISSING):
        v = self.raw(k, default)
        if not isinstance(v, bool):
            self.ctx.fail(self.key(k), f"must be true or false (got {_show(v)})")
        return v

    def string(self, k, default=_MISSING, choices: tuple[str, ...] | None = None):
        v = self.raw(k, default)
        if not isinstance(v, str):
            self.ctx.fail(self.key(k), f"must be a string (got {_show(v)})")
        if choices and v not in choices:
            self.ctx.fail(self.key(k), f"must be one of {', '.join(repr(c) for c in choices)} (got {v!r})")
        return v

    def vec3(self, k, default=_MISSING, *, positive=False, bound=None) -> Vec3:
        """3 finite numbers, each within +-``bound`` (default MAX_COORDINATE)."""
        v = self.raw(k, default)
        if v is default and default is not _MISSING:
            return v
        vec = _as_vec3(self.ctx, self.key(k), v)
        bound = MAX_COORDINATE if bound is None else bound
        if max(abs(c) for c in vec) > bound:
            self.ctx.fail(self.key(k), f"components must lie within +-{bound:g} (got {list(vec)})")
        if positive and min(vec) <= 0:
            self.ctx.fail(self.key(k), f"components must be > 0 (got {list(vec)})")
        return vec

    def array(self, k, shape_tail: tuple[int, ...], default=_MISSING, bound=None) -> np.ndarray:
        """Finite numbers of shape (n, *shape_tail), each within +-``bound`` (default MAX_COORDINATE)."""
        v = self.raw(k, default)
        if v is default and default is not _MISSING:
            return v
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            self.ctx.fail(self.key(k), "must be an array of numbers")
        want = "(n, 3)" if shape_tail == (3,) else "(n,)"
        if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or a.shape[0] == 0:
            self.ctx.fail(self.key(k), f"must be a non-empty array of shape {want} (got shape {a.shape})")
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            self.ctx.fail(f"{self.key(k)}[{bad[0][0]}]", "must be finite")
        bound = MAX_COORDINATE if bound is None else bound
        bad = np.argwhere(np.abs(a) > bound)
        if bad.size:
            self.ctx.fail(f"{self.key(k)}[{bad[0][0]}]", f"must lie within +-{bound:g} (got {a[tuple(bad[0])]:g})")
        return a


def _show(v) -> str:
    try:
        s = repr(v)
    except ValueError:             # an int past Python's int-string limit
        return f"<{type(v).__name__} of ~{v.bit_length() * 0.30103:.0f} digits>" if isinstance(v, int) else "<value>"
    s = " ".join(s.split())        # one line, whatever the string held
    return s if len(s) <= 40 else s[:37] + "..."


def _as_vec3(ctx, path, v) -> Vec3:
    if (not isinstance(v, list) or len(v) != 3
            or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in v)):
        ctx.fail(path, f"must be 3 numbers [x, y, z] (got {_show(v)})")
    if any(isinstance(c, int) and abs(c) > 2**63 for c in v):
        ctx.fail(path, f"components must fit in 64 bits (got {_show(v)})")
    if not all(math.isfinite(c) for c in v):
        ctx.fail(path, f"must be finite (got {v})")
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass
class _Ctx:
    file: Path
    allow_outside_paths: bool = False     # --allow-outside-paths: asset paths may leave the scene's tree

    def fail(self, key: str, problem: str):
        raise SceneError(f"{self.file.name}: {key}: {problem}")


def scene_root(scene_path: Path) -> Path:
    """The folder tree a scene's asset paths must stay in: the scene file's folder, or, for a
    scene inside a project's ``scenes/`` folder (``scenes/x.toml``, ``scenes/bench/y.toml``),
    the project folder holding ``scenes/`` and ``assets/`` (the shipped scenes say
    ``../assets/drums.ogg``)."""
    folder = Path(scene_path).resolve().parent
    for f in (folder, *folder.parents):
        if f.name == "scenes":
            return f.parent
    return folder


def _asset_path(ctx: _Ctx, key: str, name: str, base: Path) -> Path:
    """An asset (audio) path of the scene: relative to the scene file, inside the scene's
    tree (``scene_root``) unless --allow-outside-paths, and a regular file."""
    if "\0" in name or not name.strip():
        ctx.fail(key, f"must be a file name (got {_show(name)})")
    given = Path(name)
    if given.is_absolute() and not ctx.allow_outside_paths:
        ctx.fail(key, f"absolute path '{name}' refused: asset paths are relative to the scene file "
                      "(--allow-outside-paths allows it)")
    problem = None
    try:
        path = (base / given).resolve()
        root = scene_root(ctx.file)
    except (OSError, RuntimeError, ValueError) as e:     # a symlink loop (RuntimeError on 3.10), NUL
        ctx.fail(key, f"cannot resolve {_show(name)}: {e}")
    if not (path == root or root in path.parents) and not ctx.allow_outside_paths:
        ctx.fail(key, f"'{name}' leaves the scene's folder tree {root} (--allow-outside-paths allows it)")
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        problem = f"no such audio file '{name}'"
    except OSError as e:            # ENAMETOOLONG, ELOOP, EACCES, ...
        problem = f"cannot open {_show(name)}: {e.strerror or e}"
    if problem:
        ctx.fail(key, problem)
    if stat.S_ISDIR(mode):
        ctx.fail(key, f"'{name}' is a directory, not an audio file")
    if not stat.S_ISREG(mode):
        kind = ("a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode)
                else "a fifo" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a file")
        ctx.fail(key, f"'{name}' is {kind}, not a regular file: audio must be a regular file")
    return path


# ---------------------------------------------------------------------------- sections

# Limits checked at validation, with the reason in the message (issue 13: a value past them
# used to fail later, as a ZeroDivisionError, an allocation failure or a run that never ends).
MAX_FPS = 10_000.0             # [1/s] frames per second
MAX_SUBSTEPS = 10_000          # steps per frame
MIN_STEP, MAX_STEP = 1e-7, 1.0  # [s] step size h: below, f32 time stops advancing; above, nothing is resolved
MAX_FRAMES = 10_000_000        # frames of a run (46 h of video at 60 fps)
MAX_SPEED = 1e6                # [m/s] initial speeds: sim.world's blow-up speed (WorldConfig.speed_limit)
MAX_COORDINATE = 1e9           # [m] positions, domain and collider geometry (every 3-vector, every array)
MAX_MAGNITUDE = 1e15           # any other number without a bound of its own
MIN_RADIUS = 1e-6              # [m] particle radius (a smaller one has no mass in f32)

def _meta(ctx: _Ctx, t) -> SceneMeta:
    r = _Reader(ctx, t, "scene", ("name", "seed", "fps", "substeps", "frames", "arch", "precision"))
    d = SceneMeta()
    meta = SceneMeta(
        name=r.string("name", d.name),
        seed=r.number("seed", d.seed, ge=0, le=2**63 - 1, integer=True),
        fps=r.number("fps", d.fps, gt=0, le=MAX_FPS),
        substeps=r.number("substeps", d.substeps, ge=1, le=MAX_SUBSTEPS, integer=True),
        frames=r.number("frames", d.frames, ge=0, le=MAX_FRAMES, integer=True),
        arch=r.string("arch", d.arch, ("auto", "cpu", "cuda", "vulkan")),
        precision=r.string("precision", d.precision, ("f32", "f64")),
    )
    if not MIN_STEP <= meta.dt <= MAX_STEP:
        ctx.fail("scene.fps", f"gives a step h = 1 / (fps * substeps) = {meta.dt:.3g} s, outside "
                              f"[{MIN_STEP:g}, {MAX_STEP:g}] s (fps {meta.fps:g}, substeps {meta.substeps})")
    return meta


def _physics(ctx: _Ctx, t) -> Physics:
    r = _Reader(ctx, t, "physics", ("gravity", "restitution", "restitution_threshold", "solver_iterations",
                                    "ccd", "max_push_speed", "contact_margin", "deterministic", "solver", "stages",
                                    "speculative_reach", "speculative_shell", "shock_propagation",
                                    "contact_slop", "collision_passes", "collision_iterations",
                                    "contact_relaxation", "contact_relaxation_tail"))
    d = Physics()
    stages = {}
    if r.has("stages"):
        s = _Reader(ctx, r.raw("stages"), "physics.stages", STAGE_NAMES)
        stages = {k: s.boolean(k) for k in s.table}
    ccd = r.string("ccd", d.ccd, ("auto", "on", "off"))
    if "ccd" in stages:            # the same switch as physics.ccd = "on" | "off"
        want = "on" if stages["ccd"] else "off"
        if r.has("ccd") and ccd not in ("auto", want):
            ctx.fail("physics.stages.ccd", f"= {str(stages['ccd']).lower()} contradicts physics.ccd = {ccd!r}")
        ccd = want
    gravity = r.vec3("gravity", d.gravity)
    if stages.get("clusters") is False and (stages.get("collision_impulses", True)    # contact impulses are
                                            or stages.get("contact_impulses", any(gravity))):  # on under gravity
        ctx.fail("physics.stages.clusters", "= false is refused: the impulse solvers work cluster by cluster "
                 "(without clusters no impulse would be applied); to solve no contacts, set "
                 "stages.collision_impulses = false and stages.contact_impulses = false as well")
    det = r.raw("deterministic", None)
    if det is not None:
        det = r.boolean("deterministic")
    return Physics(
        gravity=gravity,
        restitution=r.number("restitution", d.restitution, ge=0, le=1),
        restitution_threshold=r.number("restitution_threshold", d.restitution_threshold),
        solver_iterations=r.number("solver_iterations", d.solver_iterations, ge=1, le=10_000, integer=True),
        ccd=ccd,
        max_push_speed=r.number("max_push_speed", d.max_push_speed),
        contact_margin=r.number("contact_margin", d.contact_margin, ge=0),
        deterministic=det,
        solver=r.string("solver", d.solver, ("auto", "parallel", "cluster", "sequential")),
        speculative_reach=r.number("speculative_reach", d.speculative_reach, ge=0, le=1),
        speculative_shell=r.number("speculative_shell", d.speculative_shell, ge=0, le=1),
        shock_propagation=r.boolean("shock_propagation", d.shock_propagation),
        collision_passes=r.number("collision_passes", d.collision_passes, ge=0, le=16, integer=True),
        collision_iterations=r.number("collision_iterations", d.collision_iterations, ge=0, le=10_000, integer=True),
        contact_relaxation=r.number("contact_relaxation", d.contact_relaxation, gt=0, le=1.9),
        contact_relaxation_tail=r.number("contact_relaxation_tail", d.contact_relaxation_tail, ge=0, le=10_000,
                                         integer=True),
        contact_slop=r.number("contact_slop", d.contact_slop),
        stages=stages,
    )


def _domain(ctx: _Ctx, t) -> Domain:
    r = _Reader(ctx, t, "domain", ("min", "max", "restitution"))
    lo, hi = r.vec3("min"), r.vec3("max")
    for ax in range(3):
        if not hi[ax] > lo[ax]:
            ctx.fail("domain.max", f"must be greater than domain.min on every axis (got min {list(lo)}, max {list(hi)})")
    rest = r.raw("restitution", None)
    if rest is not None:
        rest = r.number("restitution", ge=0, le=1)
    return Domain(lo, hi, rest)


def _per_particle(r: _Reader, n: int, single: str, many: str, what: str) -> np.ndarray:
    if r.has(single) and r.has(many):
        r.ctx.fail(r.key(many), f"give either {single} or {many}, not both")
    if r.has(many):
        a = r.array(many, ())
        if a.shape[0] != n:
            r.ctx.fail(r.key(many), f"must have one entry per position ({n}), got {a.shape[0]}")
        bad = np.flatnonzero(a <= 0)
        if bad.size:
            r.ctx.fail(f"{r.key(many)}[{bad[0]}]", f"{what} must be > 0 (got {a[bad[0]]})")
        bad = np.flatnonzero(a < MIN_RADIUS) if what == "radius" else bad
        if bad.size:
            r.ctx.fail(f"{r.key(many)}[{bad[0]}]", f"radius must be >= {MIN_RADIUS:g} m (got {a[bad[0]]:g})")
        return a
    if not r.has(single):
        r.ctx.fail(r.key(single), "missing required key")
    v = _radius(r, single, _MISSING) if what == "radius" else r.number(single, gt=0)
    return np.full(n, v)


def _radius(r: _Reader, key: str, default) -> float:
    """A particle radius: > 0 and at least MIN_RADIUS (a smaller one has no mass in f32)."""
    v = r.number(key, default, gt=0)
    if v < MIN_RADIUS:
        r.ctx.fail(r.key(key), f"must be >= {MIN_RADIUS:g} m (got {v:g})")
    return v


def _particles_list(ctx, r: _Reader, i: int) -> ParticleGroup:
    x = r.array("positions", (3,))
    n = x.shape[0]
    v = r.array("velocities", (3,), None, bound=MAX_SPEED)
    if v is None:
        v = np.zeros((n, 3))
    elif v.shape[0] != n:
        ctx.fail(r.key("velocities"), f"must have one entry per position ({n}), got {v.shape[0]}")
    radii = _per_particle(r, n, "radius", "radii", "radius")
    masses = _per_particle(r, n, "mass", "masses", "mass")
    return ParticleGroup("list", i, x, v, radii, masses)


MAX_BLOCK_PARTICLES = 50_000_000


def _close_packed(lo, hi, spacing: float) -> np.ndarray:
    """Face-centred cubic (ABC-stacked close-packed) points with nearest-neighbour distance
    ``spacing`` inside [lo, hi]: triangular layers in x-z, stacked along y every
    spacing sqrt(2/3), each layer shifted by (spacing/2, spacing/(2 sqrt 3)) from the last."""
    s = spacing
    dz, dy = s * math.sqrt(3.0) / 2.0, s * math.sqrt(2.0 / 3.0)
    ny = int(math.floor((hi[1] - lo[1]) / dy + 1e-9)) + 1
    nz = int(math.floor((hi[2] - lo[2]) / dz + 1e-9)) + 1
    points = []
    for k in range(ny):
        sx, sz = (k % 3) * 0.5 * s, (k % 3) * s / (2.0 * math.sqrt(3.0))
        for j in range(nz):
            z = lo[2] + sz + j * dz
            x0 = lo[0] + (sx + 0.5 * s * (j % 2)) % s
            xs = np.arange(x0, hi[0] + 1e-9 * s, s)
            if z <= hi[2] + 1e-9 * s and xs.size:
                points.append(np.column_stack([xs, np.full(xs.size, lo[1] + k * dy), np.full(xs.size, z)]))
    return np.concatenate(points) if points else np.zeros((0, 3))


def _particles_block(ctx, r: _Reader, i: int, seed: int) -> ParticleGroup:
    lo, hi = r.vec3("min"), r.vec3("max")
    spacing = r.number("spacing", gt=0)
    for ax in range(3):
        if not hi[ax] >= lo[ax]:
            ctx.fail(r.key("max"), f"must be >= min on every axis (got min {list(lo)}, max {list(hi)})")
    radius = _radius(r, "radius", 0.5 * spacing)
    jitter = r.number("jitter", 0.0, ge=0, le=0.5)
    density = r.number("density", 1000.0, gt=0)
    vel = r.vec3("velocity", (0.0, 0.0, 0.0), bound=MAX_SPEED)
    per_axis = [math.floor((hi[ax] - lo[ax]) / spacing + 1e-9) + 1.0 for ax in range(3)]   # floats: may be 1e300
    if math.prod(per_axis) > MAX_BLOCK_PARTICLES:
        total = math.prod(per_axis)
        ctx.fail(r.key("spacing"), f"gives {f'{total:.3g}' if math.isfinite(total) else 'more than 1e308'} particles "
                 f"({' x '.join(f'{c:.3g}' for c in per_axis)}), more than {MAX_BLOCK_PARTICLES}")
    counts = [int(c) for c in per_axis]
    n = counts[0] * counts[1] * counts[2]
    lattice = r.string("lattice", "cubic", choices=("cubic", "hexagonal"))
    if lattice == "cubic":
        axes = [lo[ax] + spacing * np.arange(counts[ax]) for ax in range(3)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        x = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    else:
        x = _close_packed(lo, hi, spacing)
        n = x.shape[0]
        if n > MAX_BLOCK_PARTICLES:
            ctx.fail(r.key("spacing"), f"gives {n} particles, more than {MAX_BLOCK_PARTICLES}")
    if jitter > 0:
        rng = np.random.default_rng([seed, i])
        x = x + rng.uniform(-jitter, jitter, x.shape) * spacing
    mass = density * 4.0 / 3.0 * math.pi * radius ** 3
    return ParticleGroup("block", i, x, np.tile(np.asarray(vel), (n, 1)), np.full(n, radius), np.full(n, mass))


def _particles_audio(ctx, r: _Reader, i: int, base: Path) -> ParticleGroup:
    d = AudioSpec(file=Path())
    path = _asset_path(ctx, r.key("file"), r.string("file"), base)
    frame_size = r.number("frame_size", d.frame_size, ge=2, integer=True)
    hop = r.number("hop", d.hop, ge=1, integer=True)
    spec = AudioSpec(
        file=path,
        count=r.number("count", d.count, ge=1, le=MAX_BLOCK_PARTICLES, integer=True),
        frame_size=frame_size,
        hop=hop,
        window=r.string("window", d.window, ("hann", "rect")),
        mapping=r.string("mapping", d.mapping, ("paper", "spectral")),
        emit=r.string("emit", d.emit, ("start", "stream", "onset", "beat")),
        radius=_radius(r, "radius", d.radius),
        position_min=r.vec3("position_min", d.position_min),
        position_max=r.vec3("position_max", d.position_max),
        velocity_min=r.vec3("velocity_min", d.velocity_min, bound=MAX_SPEED),
        velocity_max=r.vec3("velocity_max", d.velocity_max, bound=MAX_SPEED),
        mass_min=r.number("mass_min", d.mass_min, gt=0),
        mass_max=r.number("mass_max", d.mass_max, gt=0),
    )
    for lo_key, hi_key in (("position_min", "position_max"), ("velocity_min", "velocity_max")):
        lo, hi = getattr(spec, lo_key), getattr(spec, hi_key)
        if any(h < l for l, h in zip(lo, hi)):
            ctx.fail(r.key(hi_key), f"must be >= {lo_key} on every axis (got {list(lo)} and {list(hi)})")
    if spec.mass_max < spec.mass_min:
        ctx.fail(r.key("mass_max"), f"must be >= mass_min (got {spec.mass_min} and {spec.mass_max})")
    return ParticleGroup("audio", i, audio=spec)


_PARTICLE_KEYS = {
    "list": ("kind", "positions", "velocities", "radius", "radii", "mass", "masses"),
    "block": ("kind", "min", "max", "spacing", "jitter", "radius", "density", "velocity", "lattice"),
    "audio": ("kind", "file", "count", "frame_size", "hop", "window", "mapping", "emit", "radius",
              "position_min", "position_max", "velocity_min", "velocity_max", "mass_min", "mass_max"),
}


def _tables(ctx, entries, name: str):
    """(index, key path, table) for each entry of an array of tables ``[[name]]``."""
    if not isinstance(entries, list):
        ctx.fail(name, f"must be an array of tables ([[{name}]])")
    for i, t in enumerate(entries):
        path = f"{name}[{i}]"
        if not isinstance(t, dict):
            ctx.fail(path, "must be a table")
        yield i, path, t


def _particles(ctx, entries, base: Path, seed: int) -> tuple:
    groups = []
    for i, path, t in _tables(ctx, entries, "particles"):
        kind = t.get("kind", _MISSING)
        if kind is _MISSING:
            ctx.fail(f"{path}.kind", "missing required key (one of 'list', 'block', 'audio')")
        if not isinstance(kind, str) or kind not in _PARTICLE_KEYS:     # (a list is unhashable)
            ctx.fail(f"{path}.kind", f"must be one of 'list', 'block', 'audio' (got {_show(kind)})")
        r = _Reader(ctx, t, path, _PARTICLE_KEYS[kind])
        if kind == "list":
            groups.append(_particles_list(ctx, r, i))
        elif kind == "block":
            groups.append(_particles_block(ctx, r, i, seed))
        else:
            groups.append(_particles_audio(ctx, r, i, base))
    return tuple(groups)


_COLLIDER_KEYS = {
    "plane": ("point", "normal"),
    "box": ("center", "half_extents", "rotation"),
    "sphere": ("center", "radius"),
    "capsule": ("a", "b", "radius"),
    "convex": ("points",),
}


def _colliders(ctx, entries) -> tuple:
    out = []
    for i, path, t in _tables(ctx, entries, "colliders"):
        shape = t.get("shape", _MISSING)
        if not isinstance(shape, str) or shape not in _COLLIDER_KEYS:   # (a list is unhashable)
            ctx.fail(f"{path}.shape", f"must be one of {', '.join(repr(s) for s in _COLLIDER_KEYS)} (got "
                     f"{'nothing' if shape is _MISSING else _show(shape)})")
        r = _Reader(ctx, t, path, ("shape", "restitution", "static") + _COLLIDER_KEYS[shape])
        rest = r.number("restitution", ge=0, le=1) if r.has("restitution") else None
        static = r.boolean("static", True)
        if not static:
            ctx.fail(r.key("static"), "only static colliders are supported (got false)")
        kw: dict[str, Any] = {}
        if shape == "plane":
            kw["point"] = r.vec3("point")
            nrm = np.asarray(r.vec3("normal"))
            ln = float(np.linalg.norm(nrm))
            if ln < 1e-12:
                ctx.fail(r.key("normal"), "must not be zero")
            kw["normal"] = tuple(float(c) for c in nrm / ln)
        elif shape == "box":
            kw["center"] = r.vec3("center")
            kw["half_extents"] = r.vec3("half_extents", positive=True)
            kw["rotation"] = r.vec3("rotation", (0.0, 0.0, 0.0))
        elif shape == "sphere":
            kw["center"] = r.vec3("center")
            kw["radius"] = r.number("radius", gt=0)
        elif shape == "capsule":
            kw["a"], kw["b"] = r.vec3("a"), r.vec3("b")
            kw["radius"] = r.number("radius", gt=0)
        else:
            pts = r.array("points", (3,))
            if pts.shape[0] < 4:
                ctx.fail(r.key("points"), f"needs at least 4 points for a 3-D hull (got {pts.shape[0]})")
            centred = pts - pts.mean(axis=0)
            if np.linalg.matrix_rank(centred, tol=1e-9 * max(1.0, float(np.abs(centred).max()))) < 3:
                ctx.fail(r.key("points"), "are coplanar: the hull has no volume")
            kw["points"] = tuple(tuple(float(c) for c in p) for p in pts)
        out.append(Collider(shape=shape, restitution=rest, static=static, **kw))
    return tuple(out)


def _render(ctx, t) -> Render:
    r = _Reader(ctx, t, "render", ("width", "height", "camera", "color_by", "background"))
    d = Render()
    cam = Camera()
    if r.has("camera"):
        c = _Reader(ctx, r.raw("camera"), "render.camera", ("eye", "target", "up", "fov"))
        cam = Camera(eye=c.vec3("eye", None), target=c.vec3("target", None), up=c.vec3("up", cam.up),
                     fov=c.number("fov", cam.fov, gt=0, le=170))
        if cam.eye is not None and cam.target is not None and np.allclose(cam.eye, cam.target):
            ctx.fail("render.camera.target", "must differ from render.camera.eye")
    bg = r.vec3("background", d.background)
    if any(not 0 <= c <= 1 for c in bg):
        ctx.fail("render.background", f"components must lie in [0, 1] (got {list(bg)})")
    return Render(
        width=r.number("width", d.width, ge=16, le=8192, integer=True),
        height=r.number("height", d.height, ge=16, le=8192, integer=True),
        camera=cam,
        color_by=r.string("color_by", d.color_by, ("speed", "cluster", "mass", "frequency", "emitter")),
        background=bg,
    )


def _output(ctx, t, base: Path) -> Output:
    r = _Reader(ctx, t, "output", ("dir", "png", "video", "audio"))
    d = r.string("dir", None) if r.has("dir") else None
    video = r.string("video", None) if r.has("video") else None
    if video is not None and not video.lower().endswith((".mp4", ".mkv", ".mov", ".webm")):
        ctx.fail("output.video", f"must end in .mp4, .mkv, .mov or .webm (got {video!r})")
    return Output(
        dir=(base / d) if d else None,
        png=r.boolean("png", True),
        video=Path(video) if video else None,
        audio=r.boolean("audio") if r.has("audio") else None,
    )


def _check_inside(ctx, domain: Domain, groups) -> None:
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    for g in groups:
        if g.positions is None:
            if g.audio is not None:
                a = g.audio
                if any(a.position_min[k] - a.radius < lo[k] or a.position_max[k] + a.radius > hi[k]
                       for k in range(3)):
                    ctx.fail(f"particles[{g.index}].position_min",
                             f"position range {list(a.position_min)}..{list(a.position_max)} (radius {a.radius}) "
                             f"is not inside the domain {list(domain.min)}..{list(domain.max)}")
            continue
        r = g.radii[:, None]
        bad = np.flatnonzero(np.any((g.positions - r < lo) | (g.positions + r > hi), axis=1))
        if bad.size:
            k = int(bad[0])
            key = "positions" if g.kind == "list" else "min"
            sub = f"[{k}]" if g.kind == "list" else ""
            ctx.fail(f"particles[{g.index}].{key}{sub}",
                     f"particle at {g.positions[k].round(6).tolist()} with radius {g.radii[k]:g} is outside "
                     f"the domain {list(domain.min)}..{list(domain.max)}")


# ---------------------------------------------------------------------------- sound: features, emitters, bindings

def _audio(ctx, t, base: Path) -> AudioAnalysis:
    r = _Reader(ctx, t, "audio", ("file", "frame_size", "hop", "bands", "band_edges", "fmin", "fmax", "attack",
                                  "decay", "onset_threshold", "refractory", "compression"))
    d = AudioAnalysis(file=Path())
    path = _asset_path(ctx, "audio.file", r.string("file"), base)
    edges = None
    if r.has("band_edges"):
        e = r.array("band_edges", ())
        if e.size < 2 or np.any(np.diff(e) <= 0) or e[0] < 0:
            ctx.fail("audio.band_edges", f"must be >= 2 increasing frequencies >= 0 Hz (got {e.tolist()})")
        edges = tuple(float(c) for c in e)
    fmin = r.number("fmin", d.fmin, gt=0)
    fmax = r.number("fmax", None, gt=0) if r.has("fmax") else None
    if fmax is not None and fmax <= fmin:
        ctx.fail("audio.fmax", f"must be > audio.fmin (got {fmin} and {fmax})")
    return AudioAnalysis(
        file=path,
        frame_size=r.number("frame_size", d.frame_size, ge=16, le=65536, integer=True),
        hop=r.number("hop", d.hop, ge=1, le=65536, integer=True),
        bands=r.number("bands", d.bands, ge=1, le=64, integer=True),
        band_edges=edges, fmin=fmin, fmax=fmax,
        attack=r.number("attack", d.attack, ge=0, le=60),
        decay=r.number("decay", d.decay, ge=0, le=60),
        onset_threshold=r.number("onset_threshold", None, ge=0) if r.has("onset_threshold") else None,
        refractory=r.number("refractory", d.refractory, ge=0, le=60),
        compression=r.number("compression", None, ge=0, le=1e6) if r.has("compression") else None,
    )


def _audio_from_groups(groups) -> AudioAnalysis | None:
    for g in groups:
        if g.audio is not None:
            return AudioAnalysis(file=g.audio.file, frame_size=g.audio.frame_size, hop=g.audio.hop)
    return None


def _emitters(ctx, entries) -> tuple:
    out, names = [], set()
    for i, path, t in _tables(ctx, entries, "emitters"):
        r = _Reader(ctx, t, path, ("name", "emit", "trigger", "channel", "nozzle", "position", "size", "direction",
                                   "spread", "speed", "rate", "burst", "count", "start", "stop", "radius", "density",
                                   "color"))
        d = EmitterSpec(name="", index=i)
        name = r.string("name")
        if not name.isidentifier():
            ctx.fail(r.key("name"), f"must be a name of letters, digits and _ (got {name!r}): bindings say '<name>.rate'")
        if name in names or name == "physics":
            ctx.fail(r.key("name"), f"{name!r} is already used")
        names.add(name)
        size = r.raw("size", d.size)
        if isinstance(size, (int, float)) and not isinstance(size, bool):
            size = [float(size)] * 3
            r.table = dict(r.table, size=size)
        size = r.vec3("size", d.size)
        if min(size) < 0:
            ctx.fail(r.key("size"), f"must be >= 0 (got {list(size)})")
        direction = np.asarray(r.vec3("direction", d.direction))
        norm = float(np.linalg.norm(direction))
        if norm < 1e-12:
            ctx.fail(r.key("direction"), "must not be zero")
        start = r.number("start", d.start, ge=0)
        stop = r.number("stop", None, ge=0) if r.has("stop") else None
        if stop is not None and stop < start:
            ctx.fail(r.key("stop"), f"must be >= start (got {start} and {stop})")
        color = r.vec3("color", d.color)
        if any(not 0 <= c <= 1 for c in color):
            ctx.fail(r.key("color"), f"components must lie in [0, 1] (got {list(color)})")
        out.append(EmitterSpec(
            name=name, index=i,
            emit=r.string("emit", d.emit, EMITTER_MODES),
            trigger=r.string("trigger", d.trigger),
            channel=r.string("channel", d.channel, CHANNELS),
            nozzle=r.string("nozzle", d.nozzle, NOZZLES),
            position=r.vec3("position"), size=size,
            direction=tuple(float(c) for c in direction / norm),
            spread=r.number("spread", d.spread, ge=0, le=180),
            speed=r.number("speed", d.speed, ge=0, le=1e4),
            rate=r.number("rate", d.rate, ge=0, le=1e7),
            burst=r.number("burst", d.burst, ge=0, le=1e7),
            count=r.number("count", d.count, ge=1, le=MAX_BLOCK_PARTICLES, integer=True),
            start=start, stop=stop,
            radius=_radius(r, "radius", d.radius),
            density=r.number("density", d.density, gt=0),
            color=color,
        ))
    return tuple(out)


def _check_emitters_inside(ctx, domain: Domain, emitters) -> None:
    from sim.nozzles import nozzle_box
    lo, hi = np.asarray(domain.min), np.asarray(domain.max)
    for e in emitters:
        n_lo, n_hi = nozzle_box(e.nozzle, e.position, e.size, e.direction, 0.0)
        if np.any(n_lo - e.radius < lo) or np.any(n_hi + e.radius > hi):
            ctx.fail(f"emitters[{e.index}].position", f"nozzle at {list(e.position)} (size {list(e.size)}, radius "
                     f"{e.radius:g}) is not inside the domain {list(domain.min)}..{list(domain.max)}")


def _bindings(ctx, entries, emitters) -> tuple:
    out = []
    names = {e.name for e in emitters}
    for i, path, t in _tables(ctx, entries, "bindings"):
        r = _Reader(ctx, t, path, ("feature", "target", "scale", "offset", "smoothing", "channel", "normalize"))
        target = r.string("target")
        if target not in PHYSICS_TARGETS + RENDER_TARGETS:
            head, _, tail = target.partition(".")
            if head not in names or tail not in EMITTER_PARAMETERS:
                known = ", ".join(PHYSICS_TARGETS + RENDER_TARGETS + tuple(f"{n}.{p}" for n in sorted(names) for p in EMITTER_PARAMETERS))
                ctx.fail(r.key("target"), f"unknown target {target!r} (known: {known})")
        out.append(Binding(index=i, feature=r.string("feature"), target=target,
                           scale=r.number("scale", 1.0), offset=r.number("offset", 0.0),
                           smoothing=r.number("smoothing", 0.0, ge=0, le=60),
                           channel=r.string("channel", "mix", CHANNELS),
                           normalize=r.boolean("normalize", True)))
    return tuple(out)


def feature_problem(name: str, bands: int) -> str | None:
    """Why ``name`` is not a feature a binding or trigger can read (None: it is)."""
    if name in FEATURES:
        return None
    head, sep, tail = name.partition(":")
    if sep and head in BAND_FEATURES:
        if tail.isdigit() and int(tail) < bands:
            return None
        return f"band index must be 0 .. {bands - 1} (audio.bands = {bands}; got {tail!r})"
    return (f"unknown feature {name!r} (known: {', '.join(FEATURES)}, "
            f"{', '.join(b + ':K' for b in BAND_FEATURES)})")


def _check_features(ctx, scene: Scene) -> None:
    if not scene.needs_features:
        return
    if scene.audio is None:
        what = (f"bindings[{scene.bindings[0].index}]" if scene.bindings else
                next(f"emitters[{e.index}].emit" for e in scene.emitters if e.emit in ("onset", "beat")))
        ctx.fail("audio", f"missing: {what} needs the scene's sound ([audio] file = ...)")
    bands = scene.audio.band_count
    for b in scene.bindings:
        problem = feature_problem(b.feature, bands)
        if problem:
            ctx.fail(f"bindings[{b.index}].feature", problem)
    for e in scene.emitters:
        if e.emit == "onset" and e.trigger != "onset":
            head, _, tail = e.trigger.partition(":")
            if head != "band" or feature_problem(e.trigger, bands):
                ctx.fail(f"emitters[{e.index}].trigger", f"must be 'onset' or 'band:K' with K < {bands} "
                         f"(got {e.trigger!r})")


# ---------------------------------------------------------------------------- entry points

TOP_KEYS = ("scene", "physics", "domain", "particles", "colliders", "render", "output", "audio", "emitters",
            "bindings")


def parse_scene(text: str, path: Path, allow_outside_paths: bool = False) -> Scene:
    """Validate a scene's text (``path`` names it in messages and anchors its relative paths);
    raises ``SceneError`` with a one-line message."""
    path = Path(path)
    try:
        return _parse_scene(text, path, allow_outside_paths)
    except RecursionError:         # arrays or tables nested hundreds deep (tomllib, numpy recurse)
        raise SceneError(f"{path.name}: nested too deep (arrays or tables nested hundreds of levels)") from None
    except MemoryError:
        raise SceneError(f"{path.name}: too large to hold in memory") from None


def _parse_scene(text: str, path: Path, allow_outside_paths: bool) -> Scene:
    ctx = _Ctx(path, allow_outside_paths)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path.name}: TOML syntax error: {' '.join(str(e).split())}") from None
    except ValueError as e:        # an integer of thousands of digits (Python's int-string limit)
        raise SceneError(f"{path.name}: TOML value error: {' '.join(str(e).split())[:120]}") from None
    top = _Reader(ctx, data, "", TOP_KEYS)
    base = path.resolve().parent
    meta = _meta(ctx, top.raw("scene", {}))
    physics = _physics(ctx, top.raw("physics", {}))
    domain = _domain(ctx, top.raw("domain")) if top.has("domain") else None
    if not top.has("particles") and not top.has("emitters"):
        ctx.fail("particles", "missing: a scene needs at least one [[particles]] or [[emitters]] entry")
    groups = _particles(ctx, top.raw("particles", []), base, meta.seed)
    emitters = _emitters(ctx, top.raw("emitters", []))
    if not groups and not emitters:
        ctx.fail("particles", "is empty: a scene needs at least one [[particles]] or [[emitters]] entry")
    colliders = _colliders(ctx, top.raw("colliders", []))
    if domain is not None:
        _check_inside(ctx, domain, groups)
        _check_emitters_inside(ctx, domain, emitters)
    audio = _audio(ctx, top.raw("audio"), base) if top.has("audio") else _audio_from_groups(groups)
    bindings = _bindings(ctx, top.raw("bindings", []), emitters)
    scene = Scene(path=path, meta=meta, physics=physics, domain=domain, particles=groups,
                  colliders=colliders, render=_render(ctx, top.raw("render", {})),
                  output=_output(ctx, top.raw("output", {}), base), audio=audio, emitters=emitters,
                  bindings=bindings)
    _check_features(ctx, scene)
    return scene


MAX_SCENE_BYTES = 64 << 20     # a scene file is text; a bigger one is a mistake (a device, a log)


def load_scene(path: str | Path, allow_outside_paths: bool = False) -> Scene:
    """Read and validate a scene file; raises ``SceneError`` with a one-line message.
    ``allow_outside_paths``: asset paths may be absolute or leave the scene's folder tree."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise SceneError(f"{path.name}: no such scene file ({path})") from None
    except OSError as e:
        raise SceneError(f"{path.name}: cannot read ({e.strerror or e})") from None
    if stat.S_ISDIR(mode):
        raise SceneError(f"{path.name}: is a directory, not a scene file")
    if not stat.S_ISREG(mode):
        raise SceneError(f"{path.name}: is not a regular file (a device, fifo or socket), not a scene file")
    if os.stat(path).st_size > MAX_SCENE_BYTES:
        raise SceneError(f"{path.name}: is larger than {MAX_SCENE_BYTES >> 20} MiB: not a scene file")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{path.name}: cannot read ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SceneError(f"{path.name}: not a UTF-8 text file") from None
    return parse_scene(text, path, allow_outside_paths)
