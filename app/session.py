"""A simulation session: runtime + world + renderer + camera for one scene.

The window viewer, the headless exporter and the bench all drive a ``Session``; none of
them touches physics.
"""
from __future__ import annotations

import time

import numpy as np

from .builder import build_world
from .render import Renderer, default_camera
from .scene import Scene


class Session:
    def __init__(self, scene: Scene, arch: str | None = None, precision: str | None = None,
                 threads: int | None = None, render: bool = True, deterministic: bool | None = None,
                 width: int | None = None, height: int | None = None, live: bool = False):
        from sim import runtime
        t0 = time.perf_counter()
        self.scene = scene
        self.runtime = runtime.init(arch or scene.meta.arch, precision or scene.meta.precision, threads=threads)
        self.world, self.initial = build_world(scene, deterministic=deterministic, live=live)
        self.live = None                  # an app.live.LiveDriver feeds it, when live
        self.build_seconds = time.perf_counter() - t0
        self.frame_index = 0
        self.renderer = None
        r = scene.render
        if render:
            self.renderer = Renderer(self.world.capacity, width or r.width, height or r.height, r.background)
            self.renderer.set_scene(self.world.cfg.domain_min, self.world.cfg.domain_max, self.world.cfg.colliders)
        cam = r.camera
        eye, target = cam.eye, cam.target
        if eye is None or target is None:
            d_eye, d_target = default_camera(self.world.cfg.domain_min, self.world.cfg.domain_max,
                                             self.initial.x, cam.fov)
            eye = eye if eye is not None else d_eye
            target = target if target is not None else d_target
        self.camera = (tuple(eye), tuple(target), tuple(cam.up), cam.fov)
        self._color_scale = self._initial_color_scale()
        if self.renderer is not None and r.color_by == "emitter":
            from .emitters import palette
            self.renderer.set_palette(palette(scene))
        self._physics_series = self._bound_physics()
        lo = self.world.cfg.domain_min
        pts = self.initial.x if lo is None else np.array([lo, self.world.cfg.domain_max])
        self.scene_radius = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) + 1.0

    def _initial_color_scale(self) -> tuple[float, float]:
        """Fixed per scene, so colours mean the same in every frame."""
        by = self.scene.render.color_by
        init = self.initial
        if by == "mass":
            return float(init.mass.min()), float(init.mass.max())
        if by == "frequency" and self.initial.fourier_seconds > 0:   # audio tags are Hz: log scale
            f = np.log(np.maximum(init.tag, 1e-6))
            return float(f.min()), float(max(f.max(), f.min() + 1e-9))
        if by in ("frequency", "cluster"):
            return float(init.tag.min()), float(max(init.tag.max(), init.tag.min() + 1e-9))
        g = float(np.linalg.norm(self.world.gravity))
        cfg = self.world.cfg
        height = (cfg.domain_max[1] - cfg.domain_min[1]) if cfg.has_domain else float(np.ptp(init.x[:, 1]))
        v0 = float(np.linalg.norm(init.v, axis=1).max())
        return 0.0, max(v0, float(np.sqrt(2 * g * max(height, 0.0))), 1e-6)

    def _bound_physics(self) -> dict:
        """Per-frame series of the bound physics targets (app.bindings), empty without any."""
        from .bindings import PHYSICS_TARGETS, BindingSet
        from .emitters import schedule_frames
        scene = self.scene
        if self.initial.features is None or not any(b.target in PHYSICS_TARGETS for b in scene.bindings):
            return {}
        features = self.initial.features
        frames = schedule_frames(scene, features, scene.meta.fps)
        bindings = BindingSet(scene.bindings, features, scene.meta.fps)
        return {t: bindings.series(t, frames) for t in bindings.targets if t in PHYSICS_TARGETS}

    def physics_at(self, frame: int) -> dict:
        """Gravity and restitution the bindings give frame ``frame`` (after the sound: its last value)."""
        from .bindings import physics_parameters
        values = {t: float(v[min(frame, v.size - 1)]) for t, v in self._physics_series.items()}
        return physics_parameters(self.scene, values)

    @property
    def substeps(self) -> int:
        return self.scene.meta.substeps

    def advance_frame(self) -> None:
        if self.live is not None:
            self.live.before_frame(self)      # sound so far -> bindings, emitters (app.live)
        elif self._physics_series:
            self.world.set_parameters(**self.physics_at(self.frame_index))
        self.world.advance(self.substeps)
        self.frame_index += 1
        if self.live is not None:
            self.live.after_frame(self)

    def draw(self) -> np.ndarray:
        """Render the current state; returns (height, width, 3) uint8."""
        w = self.world
        labels = getattr(w, "particle_cluster", None)
        self.renderer.color(w.state, w.model, self.scene.render.color_by, self._color_scale, labels)
        self.renderer.render(w.state, w.model, self.camera, self.scene_radius)
        return self.renderer.to_uint8()
