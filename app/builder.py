"""Scene -> World: the one place where validated scene data becomes simulation input.

Data flows one way: TOML -> ``app.scene`` dataclasses -> here -> ``sim.world.World``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import Scene, SceneError


@dataclass
class InitialState:
    x: np.ndarray          # [m] (n, 3)
    v: np.ndarray          # [m/s] (n, 3)
    radius: np.ndarray     # [m] (n,)
    mass: np.ndarray       # [kg] (n,)
    emit_time: np.ndarray  # [s] (n,), non-decreasing
    tag: np.ndarray        # [-] (n,) colour key (audio: bin frequency in Hz)
    fourier_seconds: float = 0.0


def solver_mode(scene: Scene, arch: str) -> str:
    """``physics.solver = "auto"``: the coloured parallel Gauss-Seidel on GPU arches; on the
    CPU the paper's cluster order, which measured faster there and converges better per sweep
    (docs/solver.md, docs/benchmarks.md)."""
    if scene.physics.solver != "auto":
        return scene.physics.solver
    return "cluster" if arch == "cpu" else "parallel"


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
        ccd=p.ccd,
        max_push_speed=p.max_push_speed,
        contact_margin=p.contact_margin,
        deterministic=deterministic,
        domain_min=d.min if d else None,
        domain_max=d.max if d else None,
        domain_restitution=d.restitution if d else None,
        colliders=tuple(c.as_dict() for c in scene.colliders),
        stages=dict(p.stages),
        audio=bool(scene.audio_files),
        solver_mode=solver_mode(scene, arch),
        speculative_reach=p.speculative_reach,
        speculative_shell=p.speculative_shell,
        shock_propagation=p.shock_propagation,
        contact_slop=p.contact_slop,
    )


def initial_state(scene: Scene) -> InitialState:
    """Concatenate every particle group (audio groups run the Fourier stage here; a Taichi
    runtime must already be initialised) and order particles by emission time."""
    import time
    xs, vs, rs, ms, ts, tags = [], [], [], [], [], []
    fourier_s = 0.0
    for g in scene.particles:
        if g.audio is not None:
            t0 = time.perf_counter()
            out = _audio_group(scene, g)
            fourier_s += time.perf_counter() - t0
            n = out["x"].shape[0]
            xs.append(out["x"])
            vs.append(out["v"])
            ms.append(out["m"])
            rs.append(np.full(n, g.audio.radius))
            ts.append(out["emit_time"])
            tags.append(out["tag"])
        else:
            n = g.count
            xs.append(g.positions)
            vs.append(g.velocities)
            rs.append(g.radii)
            ms.append(g.masses)
            ts.append(np.zeros(n))
            tags.append(np.full(n, float(g.index)))
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    cat = lambda parts: np.concatenate(parts)[order]  # noqa: E731
    return InitialState(cat(xs), cat(vs), cat(rs), cat(ms), t[order], cat(tags), fourier_s)


def _audio_group(scene: Scene, g) -> dict:
    from sim.params import audio_particles

    from .audio import AudioError, load_audio
    try:
        samples, rate = load_audio(g.audio.file, min_samples=g.audio.frame_size)
    except AudioError as e:
        raise SceneError(f"{scene.path.name}: particles[{g.index}].file: {e}") from None
    try:
        return audio_particles(samples, rate, g.audio, seed=scene.meta.seed + 7919 * g.index)
    except ValueError as e:  # e.g. a silent clip, a frame larger than the clip
        raise SceneError(f"{scene.path.name}: particles[{g.index}]: {e}") from None


def build_world(scene: Scene, deterministic: bool | None = None):
    """Initialise nothing: the caller has run ``sim.runtime.init``.  Returns (world, initial)."""
    from sim.runtime import current
    from sim.world import World
    rt = current()
    det = scene.physics.deterministic if scene.physics.deterministic is not None else (rt.arch == "cpu")
    if deterministic is not None:
        det = deterministic
    init = initial_state(scene)
    world = World(world_config(scene, det, rt.arch), init.x, init.v, init.radius, init.mass, init.emit_time, init.tag)
    return world, init
