"""A simulation session: runtime + world + renderer + camera for one scene.

The window viewer, the headless exporter and the bench all drive a ``Session``; none of
them touches physics.
"""
from __future__ import annotations

import time

import numpy as np

from .builder import build_world, load_into_world
from .render import OcclusionGrid, ParticleColors, Renderer, default_camera, grid_box
from .scene import Scene


class NeedsNewWorld(Exception):
    """``Session(reuse=..., new_world=False)``: the reused World cannot take the scene."""


class Session:
    def __init__(self, scene: Scene, arch: str | None = None, precision: str | None = None,
                 threads: int | None = None, render: bool = True, deterministic: bool | None = None,
                 width: int | None = None, height: int | None = None, live: bool = False,
                 renderer: str = "software", window=None, reuse_runtime: bool = False, reuse=None,
                 headroom: bool = False, new_world: bool = True):
        """``renderer``: "software" (app.render, any arch, no display), "ggui" (app.ggui_render:
        Taichi GGUI, needs Vulkan; offscreen unless ``window``, a ti.ui.Window, is given) or
        "auto" (ggui on a hardware Vulkan device, else software: on lavapipe, Vulkan on the CPU,
        GGUI is the slower of the two).  ``reuse_runtime``: build in the running
        Taichi runtime instead of starting one (the window reloads a scene so: ``ti.init`` would
        drop the window's fields).  ``reuse``: a Session of this runtime whose World takes this
        scene by field writes where it can (app.builder.load_into_world: as many particles as
        its capacity or fewer, and the same structure), so no kernel compiles again; ``reused``
        says whether it did.  The old session must not step after that: the world is this one's
        now.  ``headroom``: a World built here gets slots for more particles than the scene has
        (app.builder.build_world), for later reloads (the window).  ``new_world`` False: where
        ``reuse``'s World cannot take the scene, raise ``NeedsNewWorld`` before anything is built
        (the window then starts Taichi again: app.viewer.Viewer.rebuild)."""
        from sim import runtime
        t0 = time.perf_counter()
        self.scene = scene
        self.runtime = (runtime.current() if reuse_runtime or reuse is not None else
                        runtime.init(arch or scene.meta.arch, precision or scene.meta.precision, threads=threads))
        init = None
        if reuse is not None:
            init = load_into_world(reuse.world, scene, deterministic=deterministic, live=live)
        self.reused = init is not None
        if reuse is not None and not self.reused and not new_world:
            raise NeedsNewWorld(scene.path)
        if self.reused:
            self.world, self.initial = reuse.world, init
        else:
            self.world, self.initial = build_world(scene, deterministic=deterministic, live=live, headroom=headroom)
        cfg = self.world.cfg              # what the renderers draw besides the particles (domain min, max,
        self.geometry = (cfg.domain_min, cfg.domain_max, cfg.colliders)   # colliders): this scene's
        self.live = None                  # an app.live.LiveDriver feeds it, when live
        self.build_seconds = time.perf_counter() - t0
        self.frame_index = 0
        self.steps_per_frame = scene.meta.substeps   # the window's panel may change it (h stays)
        self.renderer = None
        self.colors = self.grid = self.renderer_kind = None
        r = scene.render
        self.color_by = r.color_by            # the window's panel may change it
        if render:
            self.renderer = self._make_renderer(renderer, width or r.width, height or r.height, window)
        cam = r.camera
        eye, target = cam.eye, cam.target
        if eye is None or target is None:
            d_eye, d_target = default_camera(self.world.cfg.domain_min, self.world.cfg.domain_max,
                                             self.initial.x, cam.fov)
            eye = eye if eye is not None else d_eye
            target = target if target is not None else d_target
        self.camera = (tuple(eye), tuple(target), tuple(cam.up), cam.fov)
        self._color_scale = self._initial_color_scale()
        if self.colors is not None and r.color_by == "emitter":
            from .emitters import palette
            self.colors.set_palette(palette(scene))
        self._bound_series = self._bound_targets()
        from .bindings import PHYSICS_TARGETS
        self._physics_bound = any(t in PHYSICS_TARGETS for t in self._bound_series)
        # the colour matrix of the frame drawn (render.color*; None: none); live: app.live sets it
        self.color_grade = None if live else self.grade_at(0)
        lo = self.world.cfg.domain_min
        pts = self.initial.x if lo is None else np.array([lo, self.world.cfg.domain_max])
        self.scene_radius = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) + 1.0

    def _grid_box(self) -> tuple:
        """What the occlusion grid is built from: its box and the particles' median radius."""
        w = self.world
        lo, hi = grid_box(w.cfg.domain_min, w.cfg.domain_max, self.initial.x)
        return tuple(lo), tuple(hi), float(np.median(self.initial.radius))

    def _make_renderer(self, kind: str, width: int, height: int, window):
        w, r = self.world, self.scene.render
        self.colors = ParticleColors(w.capacity)
        lo, hi, radius = self._grid_box()
        self.grid = OcclusionGrid(w.capacity, lo, hi, radius)
        if kind == "auto":        # GGUI on a Vulkan GPU; on lavapipe it is ~10x slower (docs/benchmarks.md)
            from .viewer import gpu_device_nodes, vulkan_device
            kind = "ggui" if gpu_device_nodes() and vulkan_device() == "gpu" else "software"
        self.renderer_kind = kind
        if kind == "ggui":
            from .ggui_render import GGUIRenderer
            out = GGUIRenderer(w.capacity, width, height, r.background, self.colors, self.grid, window=window)
        elif kind == "software":
            out = Renderer(w.capacity, width, height, r.background, self.colors, self.grid)
        else:
            raise ValueError(f"renderer must be ggui, software or auto (got {kind!r})")
        out.set_scene(*self.geometry)
        return out

    def _initial_color_scale(self) -> tuple[float, float]:
        """Fixed per scene, so colours mean the same in every frame."""
        by = self.color_by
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

    def _bound_targets(self) -> dict:
        """Per-frame series of the bound physics and render targets (app.bindings), empty without any
        (emitter targets are scheduled at build)."""
        from .bindings import PHYSICS_TARGETS, RENDER_TARGETS, BindingSet
        from .emitters import schedule_frames
        scene = self.scene
        wanted = PHYSICS_TARGETS + RENDER_TARGETS
        if self.initial.features is None or not any(b.target in wanted for b in scene.bindings):
            return {}
        features = self.initial.features
        frames = schedule_frames(scene, features, scene.meta.fps)
        bindings = BindingSet(scene.bindings, features, scene.meta.fps)
        return {t: bindings.series(t, frames) for t in bindings.targets if t in wanted}

    def _bound_at(self, frame: int, targets) -> dict:
        """The bound values of ``targets`` at frame ``frame`` (after the sound: the last value)."""
        return {t: float(v[min(frame, v.size - 1)]) for t, v in self._bound_series.items() if t in targets}

    def physics_at(self, frame: int) -> dict:
        """Gravity and restitution the bindings give frame ``frame``."""
        from .bindings import PHYSICS_TARGETS, physics_parameters
        return physics_parameters(self.scene, self._bound_at(frame, PHYSICS_TARGETS))

    def grade_at(self, frame: int):
        """The colour matrix the bindings give frame ``frame`` (None: render.color is not bound)."""
        from .bindings import RENDER_TARGETS, render_grade
        return render_grade(self._bound_at(frame, RENDER_TARGETS))

    @property
    def substeps(self) -> int:
        return self.steps_per_frame

    def attach_renderer(self, kind: str, window=None, reuse=None) -> None:
        """Replace the renderer (the window attaches its own GGUI one to a session built elsewhere).
        ``reuse``: the session this one reused the world of (``Session(reuse=...)``): its renderer,
        colours and occlusion grid are taken over when they would be built the same (same world,
        kind, window or size and background; the grid takes the new scene's box and radii), so
        their kernels do not compile again."""
        r = self.scene.render
        w, h = (window.get_window_shape() if window is not None else (r.width, r.height))
        old = reuse.renderer if reuse is not None else None
        if old is not None and reuse.world is self.world and reuse.renderer_kind == kind \
                and (kind != "ggui" or getattr(old, "window", None) is window) and (old.width, old.height) == (w, h) \
                and tuple(reuse.scene.render.background) == tuple(r.background):
            self.renderer, self.colors, self.grid, self.renderer_kind = old, reuse.colors, reuse.grid, kind
            self.grid.set_layout(*self._grid_box())       # the new scene's box and radii
            from .controls import same_value
            if not same_value(self.geometry, reuse.geometry):
                old.set_scene(*self.geometry)
        else:
            self.renderer = self._make_renderer(kind, w, h, window)
        if self.color_by == "emitter":
            self.set_color_by("emitter")

    def advance_frame(self) -> None:
        if self.live is not None:
            self.live.before_frame(self)      # sound so far -> bindings, emitters (app.live)
        elif self._physics_bound:
            self.world.set_parameters(**self.physics_at(self.frame_index))
        self.world.advance(self.substeps)
        self.frame_index += 1
        if self.live is not None:
            self.live.after_frame(self)
        elif self._bound_series:
            self.color_grade = self.grade_at(self.frame_index)     # the frame drawn next: t = k / fps

    def set_color_by(self, mode: str) -> None:
        """Change the colour mode (the window's panel); the scale of each mode is fixed per scene."""
        if mode == "emitter":
            from .emitters import palette
            self.colors.set_palette(palette(self.scene))
        self.color_by = mode
        self._color_scale = self._initial_color_scale()

    def draw_frame(self) -> None:
        """Colour, occlusion and render the current state into the renderer (no host copy)."""
        self.shade_state()
        self.render_view()

    def shade_state(self) -> None:
        """What the frame's look takes from the state: the particles' colours and the occlusion grid."""
        w = self.world
        labels = getattr(w, "particle_cluster", None)
        self.colors.color(w.state, w.model, self.color_by, self._color_scale, labels, self.color_grade)
        self.grid.update(w.state, w.model)

    def render_view(self, renderer=None) -> None:
        """The frame from the camera (colours and grid as ``shade_state`` left them), by
        ``renderer`` (default: the session's own)."""
        w = self.world
        (renderer or self.renderer).render(w.state, w.model, self.camera, self.scene_radius)

    def preview_renderer(self, width: int, height: int):
        """A software renderer of another size sharing this session's colours and occlusion grid
        (the window's frame while the camera moves: app.viewer.Viewer.draw)."""
        w = self.world
        out = Renderer(w.capacity, width, height, self.scene.render.background, self.colors, self.grid)
        out.set_scene(*self.geometry)
        return out

    def draw(self) -> np.ndarray:
        """Render the current state; returns (height, width, 3) uint8."""
        self.draw_frame()
        return self.renderer.to_uint8()
