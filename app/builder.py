"""Scene -> World: the one place where validated scene data becomes simulation input.

Data flows one way: TOML -> ``app.scene`` dataclasses -> here -> ``sim.world.World``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .scene import Scene, SceneError

PITCH_SPREAD = 0.05    # [-] of the slab width: how far a held-back spectral particle may move in pitch


@dataclass
class InitialState:
    x: np.ndarray          # [m] (n, 3)
    v: np.ndarray          # [m/s] (n, 3)
    radius: np.ndarray     # [m] (n,)
    mass: np.ndarray       # [kg] (n,)
    emit_time: np.ndarray  # [s] (n,), non-decreasing
    tag: np.ndarray        # [-] (n,) colour key (audio: bin frequency in Hz)
    fourier_seconds: float = 0.0
    nozzle_lo: np.ndarray | None = None   # [m] (n, 3) where emission may jitter a particle to find room
    nozzle_hi: np.ndarray | None = None   # [m] (n, 3); = x for particles without a nozzle
    streamed: np.ndarray | None = None    # (n,) bool: from an emit = "stream" group or an emitter
    features: dict | None = None          # the sound's features per channel (sim.features), if computed


def solver_mode(scene: Scene, arch: str) -> str:
    """``physics.solver = "auto"``: the coloured parallel Gauss-Seidel on GPU arches; on the
    CPU the paper's cluster order, which measured faster there and converges better per sweep
    (docs/solver.md, docs/benchmarks.md)."""
    if scene.physics.solver != "auto":
        return scene.physics.solver
    return "cluster" if arch == "cpu" else "parallel"


def scene_colliders(scene: Scene) -> tuple:
    """The static colliders the world gets: none with ``physics.stages.colliders = false``."""
    if scene.physics.stages.get("colliders") is False:
        return ()
    return tuple(c.as_dict() for c in scene.colliders)


def world_config(scene: Scene, deterministic: bool, arch: str = "cpu"):
    from sim.world import WorldConfig
    p = scene.physics
    d = scene.domain
    return WorldConfig(
        dt=scene.meta.dt,
        gravity=p.gravity,
        restitution=p.restitution,
        restitution_threshold=p.restitution_threshold,
        solver_iterations=p.solver_iterations,
        collision_iterations=p.collision_iterations,
        contact_relaxation=p.contact_relaxation,
        contact_relaxation_tail=p.contact_relaxation_tail,
        ccd=p.ccd,
        max_push_speed=p.max_push_speed,
        contact_margin=p.contact_margin,
        deterministic=deterministic,
        domain_min=d.min if d else None,
        domain_max=d.max if d else None,
        domain_restitution=d.restitution if d else None,
        colliders=scene_colliders(scene),
        stages=dict(p.stages),
        audio=bool(scene.audio_files),
        solver_mode=solver_mode(scene, arch),
        speculative_reach=p.speculative_reach,
        speculative_shell=p.speculative_shell,
        shock_propagation=p.shock_propagation,
        collision_passes=p.collision_passes,
        contact_slop=p.contact_slop,
    )


def feature_config(analysis):
    """sim.features.FeatureConfig from the scene's ``[audio]`` table."""
    from sim.features import FeatureConfig
    kw = dict(frame_size=analysis.frame_size, hop=analysis.hop, bands=analysis.bands, fmin=analysis.fmin,
              fmax=analysis.fmax, band_edges=analysis.band_edges, attack=analysis.attack, decay=analysis.decay,
              refractory=analysis.refractory)
    if analysis.onset_threshold is not None:
        kw["onset_threshold"] = analysis.onset_threshold
    if analysis.compression is not None:
        kw["compression"] = analysis.compression
    return FeatureConfig(**kw)


def scene_features(scene: Scene) -> dict | None:
    """The sound's features per channel ("mix", "left", "right"; sim.features), or None when
    nothing in the scene reads them.  A Taichi runtime must be initialised."""
    if not scene.needs_features:
        return None
    from sim.features import analyze_channels

    from .audio import AudioError, load_audio_channels
    a = scene.audio
    try:
        data, rate = load_audio_channels(a.file, min_samples=a.frame_size)
    except AudioError as e:
        raise SceneError(f"{scene.path.name}: audio.file: {e}") from None
    from sim.features import analyze

    from .live import channel_names
    try:
        used = channel_names(scene)
        if used == ["mix"]:        # the usual case: one analysis, not three
            return {"mix": analyze(data.mean(axis=1), rate, feature_config(a))}
        return analyze_channels(data, rate, feature_config(a))
    except ValueError as e:
        raise SceneError(f"{scene.path.name}: audio: {e}") from None


def initial_state(scene: Scene, features: dict | None = None, live: bool = False) -> InitialState:
    """Concatenate every particle group (audio groups run the Fourier stage here; a Taichi
    runtime must already be initialised) and every emitter's schedule, and order particles by
    emission time.  ``features``: ``scene_features(scene)`` (computed here when None and the
    scene needs them).  ``live``: the emitters' particles are not scheduled here but kept as
    ``count`` free slots per emitter at t = inf, filled frame by frame (app.live)."""
    import time
    parts = []          # dicts of x, v, r, m, t, tag, lo, hi (nozzle box), streamed: one per source
    fourier_s = 0.0
    if features is None and scene.needs_features and not live:
        t0 = time.perf_counter()
        features = scene_features(scene)
        fourier_s += time.perf_counter() - t0
    for g in scene.particles:
        if g.audio is not None:
            t0 = time.perf_counter()
            out = _audio_group(scene, g, features)
            fourier_s += time.perf_counter() - t0
            n = out["x"].shape[0]
            lo, hi = _nozzle(g.audio, out["x"])
            parts.append({"x": out["x"], "v": out["v"], "r": np.full(n, g.audio.radius), "m": out["m"],
                          "t": out["emit_time"], "tag": out["tag"], "lo": lo, "hi": hi,
                          "streamed": np.full(n, g.audio.emit == "stream")})
        else:
            n = g.count
            parts.append({"x": g.positions, "v": g.velocities, "r": g.radii, "m": g.masses, "t": np.zeros(n),
                          "tag": np.full(n, float(g.index)), "lo": g.positions, "hi": g.positions,
                          "streamed": np.zeros(n, bool)})
    if scene.emitters:
        from .bindings import BindingSet
        from .emitters import live_slots, offline_particles
        if live:
            emitted = [live_slots(scene)]
        else:
            bindings = BindingSet(scene.bindings, features, scene.meta.fps)
            emitted = offline_particles(scene, features, bindings, scene.meta.fps, scene.meta.seed)
        for e in emitted:       # emitted at t = 0 too, they go through the room check
            parts.append(dict(e, streamed=np.ones(e["t"].size, bool)))
    t = np.concatenate([p["t"] for p in parts])
    if t.size == 0:
        raise SceneError(f"{scene.path.name}: emitters: no particle is ever emitted (no onsets or beats in the "
                         "sound, or every rate and burst is 0)")
    order = np.argsort(t, kind="stable")
    cat = lambda key: np.concatenate([p[key] for p in parts])[order]  # noqa: E731
    return InitialState(cat("x"), cat("v"), cat("r"), cat("m"), t[order], cat("tag"), fourier_s,
                        cat("lo"), cat("hi"), cat("streamed"), features)


def _nozzle(spec, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box an audio particle may be emitted in when its spawn point is taken: the spawn
    slab position_min..position_max, except that with mapping = "spectral" axis 0 is pitch,
    so there it stays within PITCH_SPREAD of the slab's width of its own point (the fountain's
    kick drum draws ~600 particles in one bin within 4 steps; a column of +-2 r passes ~20 a
    step, one of +-5 % of the slab ~80)."""
    lo = np.broadcast_to(np.asarray(spec.position_min, np.float64), x.shape).copy()
    hi = np.broadcast_to(np.asarray(spec.position_max, np.float64), x.shape).copy()
    if spec.mapping == "spectral":
        spread = PITCH_SPREAD * (spec.position_max[0] - spec.position_min[0])
        lo[:, 0] = np.maximum(lo[:, 0], x[:, 0] - spread)
        hi[:, 0] = np.minimum(hi[:, 0], x[:, 0] + spread)
    return lo, hi


def _audio_group(scene: Scene, g, features: dict | None = None) -> dict:
    from sim.params import audio_particles

    from .audio import AudioError, load_audio
    try:
        samples, rate = load_audio(g.audio.file, min_samples=g.audio.frame_size)
    except AudioError as e:
        raise SceneError(f"{scene.path.name}: particles[{g.index}].file: {e}") from None
    weight = frame_time = None
    if g.audio.emit in ("onset", "beat"):
        weight, frame_time = _trigger_frames(scene, g, features, samples.size, rate)
    try:
        return audio_particles(samples, rate, g.audio, seed=scene.meta.seed + 7919 * g.index,
                               frame_weight=weight, frame_time=frame_time)
    except ValueError as e:  # e.g. a silent clip, a frame larger than the clip
        raise SceneError(f"{scene.path.name}: particles[{g.index}]: {e}") from None


def _trigger_frames(scene: Scene, g, features: dict, n_samples: int, rate: int):
    """emit = "onset" | "beat" for an audio group: each trigger (the mix's onsets, or the
    beats) gets the spectrum frame of the group's framing that holds it, weighted by the
    onset's strength (1 for beats); the particles are drawn from those frames (a burst per
    trigger, its size following the strength) and emitted at the trigger's time."""
    from sim import fourier

    from .emitters import trigger_times
    times, strength = trigger_times(features["mix"], g.audio.emit)
    frames = fourier.frame_count(n_samples, g.audio.frame_size, g.audio.hop)
    if times.size == 0:
        raise SceneError(f"{scene.path.name}: particles[{g.index}].emit: the sound has no "
                         f"{'onsets' if g.audio.emit == 'onset' else 'beats'} to emit at")
    # frame whose window starts at the trigger (its attack is inside the window)
    index = np.clip(np.floor(times * rate / g.audio.hop).astype(np.int64), 0, frames - 1)
    weight = np.zeros(frames)
    frame_time = np.full(frames, np.inf)
    np.add.at(weight, index, np.maximum(strength, 1e-6))
    frame_time[index] = times                       # two triggers in one frame: the later time
    return weight, frame_time


def _deterministic(scene: Scene, deterministic: bool | None, arch: str) -> bool:
    if deterministic is not None:
        return deterministic
    return scene.physics.deterministic if scene.physics.deterministic is not None else (arch == "cpu")


def _recheck_from(init: InitialState) -> int | None:
    """The first streamed particle (an emit = "stream" group or an emitter): from it on, the
    particles live at t = 0 are released again at step 0 with the room check (the stream's first
    frame); None where nothing streams."""
    first = np.flatnonzero(init.streamed)
    return int(first[0]) if first.size else None


def _nozzles(init: InitialState, capacity: int) -> tuple:
    """The emission nozzle boxes (lo, hi) padded to the World's slots (None where unset)."""
    from sim.world import padded
    return tuple(None if a is None else padded(a, capacity) for a in (init.nozzle_lo, init.nozzle_hi))


COLLIDER_SLOTS = 16     # static surfaces (the domain's walls one of them) a window's World has room for


def build_world(scene: Scene, deterministic: bool | None = None, live: bool = False, headroom: bool = False):
    """Initialise nothing: the caller has run ``sim.runtime.init``.  Returns (world, initial).
    ``live``: emitters get free slots that app.live fills as the sound arrives.  ``headroom``:
    slots for more particles than the scene has (``sim.world.headroom_capacity``) and the
    fields a step under gravity needs also where the scene has none (``World(any_gravity)``),
    so that a reload with more of them, or with gravity turned on, can keep the World (the
    window).  A scene that binds ``physics.gravity`` gets those fields too (its gravity may
    leave zero), and room for colliders (``COLLIDER_SLOTS``) whose number a reload may change."""
    from sim.runtime import current
    from sim.world import World, headroom_capacity
    rt = current()
    det = _deterministic(scene, deterministic, rt.arch)
    init = initial_state(scene, live=live)
    n = init.x.shape[0]
    world = World(world_config(scene, det, rt.arch), init.x, init.v, init.radius, init.mass, init.emit_time, init.tag,
                  capacity=headroom_capacity(n) if headroom and not live else n,
                  any_gravity=headroom or scene.binds_gravity, collider_slots=COLLIDER_SLOTS if headroom else 0)
    if "emission" in world.enabled:
        # emitted particles enter where there is room (sim.emission): a stream's nozzle is its
        # spawn slab, and its first frame (live at t = 0) is released with the same check
        from sim.emission import Emitter
        world.emitter = Emitter.for_world(world, *_nozzles(init, world.capacity), recheck_from=_recheck_from(init))
        world.live_slots_from = int(np.searchsorted(init.emit_time, np.inf)) if live else None
    return world, init


def load_into_world(world, scene: Scene, deterministic: bool | None = None,
                    live: bool = False) -> InitialState | None:
    """Load ``scene`` into ``world`` in place of a new World, when the new
    world would hold nothing but other values in the same fields: returns the scene's initial
    state once loaded, None (``world`` untouched) when it needs a new World.  A new World
    allocates new fields, for which Taichi compiles every kernel again (~12 s on the 2-core VM
    with a warm cache, docs/benchmarks.md); loading takes field writes.

    What a World derives at build from more than plain field values, and so must not change:
    its capacity (every field's size: the scene may have fewer particles, ``World.takes``, the
    rest of the slots never live), whether anything is emitted after t = 0 (the stage plan),
    whether the grid is dense or hashed (from the radii and the domain), whether there is a
    domain, how many colliders (up to its room for them, the window's: ``COLLIDER_SLOTS``) and
    whether a hull test is compiled in (``Colliders.fits``) and the configuration (the stage
    plan, the shock pass) apart from the settings it takes between runs
    (``World.RECONFIGURABLE``), the restitution and gravity (a kernel argument, as the
    panel's slider moves it; also on or off, where the World has the shock pass's fields
    or needs none: ``World.takes_gravity``, ``build_world(headroom=True)``).  Radii and what follows from
    them (the grid's cell floor, the contact margin, the push-out cap and slop, the shock band:
    kernel arguments), mass, colour tags, positions, velocities, the emission schedule (times,
    spawn points, nozzle boxes: ``Emitter.load``, where its candidates fit the emitter's
    buffers) and the restitution (a kernel argument, the walls' and colliders' values in their
    field), the domain's box and the colliders' placements (fields of the grid and of
    ``sim.colliders``) are plain writes.  A live session's slots are filled as the sound
    arrives (app.live): a new World.
    Gravity and restitution go back to the scene's values (the panel may have moved them), as
    does the set of enabled stages (the panel may have toggled some)."""
    from sim.runtime import current
    from sim.world import World

    from .controls import same_value
    rt = current()
    cfg = world_config(scene, _deterministic(scene, deterministic, rt.arch), rt.arch)
    kept = {k: getattr(world.cfg, k) for k in World.RECONFIGURABLE + ("restitution",)}
    if world.takes_gravity(cfg.gravity):     # (on or off: World.takes_gravity)
        kept["gravity"] = world.cfg.gravity
    for k in ("domain_min", "domain_max", "domain_restitution", "colliders"):   # where they fit: World.takes
        kept[k] = getattr(world.cfg, k)
    if not same_value(dataclasses.replace(cfg, **kept), world.cfg) or live or getattr(world, "live_slots_from", None):
        return None
    init = initial_state(scene, live=live)
    if not world.takes(init.radius, init.emit_time, cfg):
        return None
    emitter = getattr(world, "emitter", None)
    if emitter is not None:     # the schedule first: where it does not fit, the world stays untouched
        from sim.emission import tolerance_for
        from sim.world import padded, padded_schedule
        real = np.float64 if rt.precision == "f64" else np.float32
        rounded = lambda a: padded(np.asarray(a).astype(real).astype(np.float64), world.capacity)  # noqa: E731  as the fields hold them
        radius = rounded(init.radius)
        if not emitter.load(padded_schedule(init.emit_time, world.capacity), rounded(init.x), radius,
                            tolerance_for(cfg, radius), *_nozzles(init, world.capacity), _recheck_from(init), h=cfg.dt):
            return None
    world.load_particles(init.radius, init.mass, init.emit_time, init.tag)   # (the emitter's times too: shared)
    world.rewind(init.x, init.v)
    changes = {k: getattr(cfg, k) for k in World.RECONFIGURABLE if getattr(cfg, k) != kept[k]}
    if changes:
        world.reconfigure(**changes)
    world.adopt(cfg, init.x)
    return init


MIN_SAMPLE_RATE = 1000    # [Hz] below this a file holds no sound the spectrum or the features can use


def check_inputs(scene: Scene) -> dict:
    """What the build would reject in the scene's inputs, checked before anything is allocated
    (``sandbox validate`` and ``run`` call it): every audio file is opened and decoded (a text
    file named .wav, 0 bytes, NaN samples, silence, fewer samples than one analysis frame, a
    sample rate under MIN_SAMPLE_RATE) and the features' settings are checked against its
    sample rate.  Raises ``SceneError`` naming the file and the key; returns, per audio file,
    its sample rate, frames and channels (for ``validate`` to print)."""
    from .audio import AudioError, load_audio, load_audio_channels
    keys = [(f"particles[{g.index}].file", g.audio.file, g.audio.frame_size, load_audio) for g in scene.particles
            if g.audio is not None]
    if scene.audio is not None and scene.audio.file not in [k[1] for k in keys]:   # an [audio] table's own file
        keys.insert(0, ("audio.file", scene.audio.file, scene.audio.frame_size, load_audio_channels))
    found = {}
    for key, path, frame_size, loader in keys:
        try:        # as the build reads it: the features per channel, an audio group's mono mix
            data, rate = loader(path, min_samples=frame_size)
        except AudioError as e:
            raise SceneError(f"{scene.path.name}: {key}: {e}") from None
        except MemoryError:
            raise SceneError(f"{scene.path.name}: {key}: {path}: too large to decode in memory") from None
        if rate < MIN_SAMPLE_RATE:
            raise SceneError(f"{scene.path.name}: {key}: {path}: sample rate {rate} Hz is below "
                             f"{MIN_SAMPLE_RATE} Hz: not a sound the spectrum can use")
        found[str(path)] = {"sample_rate": rate, "frames": int(data.shape[0])}
        if path == getattr(scene.audio, "file", None) and scene.needs_features:
            try:
                feature_config(scene.audio).validate(rate)
            except ValueError as e:
                raise SceneError(f"{scene.path.name}: audio: {e}") from None
    return found


def radius_range(scene: Scene) -> tuple[float, float]:
    """[m] smallest and largest particle radius of the scene (groups and emitters)."""
    radii = [float(g.audio.radius) for g in scene.particles if g.audio is not None]
    radii += [float(x) for g in scene.particles if g.radii is not None for x in (g.radii.min(), g.radii.max())]
    radii += [float(e.radius) for e in scene.emitters]
    return min(radii), max(radii)


def resolved_config(scene: Scene, arch: str | None = None, precision: str | None = None,
                    deterministic: bool | None = None) -> dict:
    """The configuration a run of ``scene`` resolves to, every derived value included
    (sim.world.resolved_settings), without a Taichi runtime: ``validate`` prints it.  With
    arch "auto" the values are those of the cpu arch (the solver mode and determinism follow
    the arch found at run time; run.json records the one used)."""
    from sim.world import resolved_settings
    arch = arch or scene.meta.arch
    resolved_arch = "cpu" if arch == "auto" else arch
    det = scene.physics.deterministic if scene.physics.deterministic is not None else resolved_arch == "cpu"
    if deterministic is not None:
        det = deterministic
    cfg = world_config(scene, det, resolved_arch)
    r_min, r_max = radius_range(scene)
    emits = bool(scene.emitters) or any(g.audio is not None and g.audio.emit != "start" for g in scene.particles)
    doc = {"arch": arch if arch != "auto" else "auto (values for cpu)", "precision": precision or scene.meta.precision,
           "particles": scene.particle_count}
    doc.update(resolved_settings(cfg, scene.particle_count, r_min, r_max, emits))
    return doc
