"""Interactive GGUI window: the sandbox.

On a Vulkan GPU, GGUI draws the particles from the device fields (app.ggui_render:
``scene.particles`` with per-particle radius and colour), no host copy of the frame.  Where
Vulkan is Mesa's lavapipe (the CPU), GGUI's particles cost ~8 us each to rasterise (2.6 fps at
100k), so the window shows the software renderer's frame instead (``renderer="auto"``, the
default; ``ImagePresenter``), and draws it again only where something it shows changed: the
state (a step, a push, a reset or reload), the colours, or the camera, at half size while the
camera moves (docs/benchmarks.md, "The window on lavapipe").  Input goes through the plain
objects of app.controls (orbit camera, key / mouse mapping, scene file watcher), which the tests
drive with synthetic events; this module only translates GGUI's events and draws the panel.

Keys and mouse: app.controls.HELP (press h in the window).  The panel shows fps, simulated time,
particle / contact / cluster counts, per-stage milliseconds and the health figures, and changes
live: restitution and gravity (World.set_parameters: kernel arguments), solver iterations (a
launch argument), steps per frame (the step h stays the scene's: more steps per frame run the
simulation faster than real time), the colour mode, the push strength and the stages the plan
built (switching one off skips its launcher; a stage the plan left out has no buffers and needs
the scene file's ``physics.stages`` and a reload).  Saving the scene file reloads it in place;
a bad edit shows the exit-2 message and keeps the last good scene running.
"""
from __future__ import annotations

import dataclasses
import functools
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .controls import HELP, InputState, OrbitCamera, SceneWatcher, reload_plan, same_value, screenshot_path, try_reload
from .render import COLOR_MODES

PANEL = (0.005, 0.01, 0.34, 0.80)       # x, y, width, height as window fractions (y down)
TOGGLEABLE = ("collision_impulses", "contact_impulses", "integrate_velocities")
HELD_KEYS = ("w", "a", "s", "d", "q", "e", "LMB", "MMB", "RMB", "Shift", "Control", "Alt")
STATS_PERIOD_S = 0.25                   # host reads of the figures, at most this often
PREVIEW_MIN = (480, 270)                # a moving camera's half-size frame only in windows this large


_PROBE = ("import taichi as ti, sys; ti.init(arch=ti.vulkan, log_level=ti.ERROR)\n"
          "if ti.lang.impl.current_cfg().arch != ti.vulkan: sys.exit(7)\n"
          "maps = open('/proc/self/maps').read() if sys.platform.startswith('linux') else ''\n"
          "sys.exit(8 if 'libvulkan_lvp' in maps else 0)")


@functools.lru_cache(maxsize=None)
def vulkan_device() -> str | None:
    """"gpu" where a hardware Vulkan device starts here, "cpu" where only Mesa's lavapipe (Vulkan
    on the CPU) does, None where none does (probed in a subprocess: a broken driver can abort)."""
    try:
        rc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, timeout=120).returncode
    except (OSError, subprocess.TimeoutExpired):
        return None
    return {0: "gpu", 8: "cpu"}.get(rc)


def gpu_device_nodes() -> bool:
    """Whether this machine has a GPU device node at all (/dev/dri/renderD*, /dev/nvidia*): without
    one, Vulkan can only be lavapipe, and ``auto`` skips the probe's subprocess."""
    import glob
    return bool(glob.glob("/dev/dri/renderD*") or glob.glob("/dev/nvidia[0-9]*"))


def vulkan_available() -> bool:
    """Whether a Vulkan device (lavapipe included) starts here."""
    return vulkan_device() is not None


def window_renderer(kind: str) -> str:
    """The renderer a window uses for ``kind``: "auto" is GGUI on a Vulkan GPU, the software
    renderer where Vulkan runs on the CPU (lavapipe)."""
    if kind not in ("ggui", "software", "auto"):
        raise ValueError(f"renderer must be ggui, software or auto (got {kind!r})")
    if kind == "auto":
        return "ggui" if gpu_device_nodes() and vulkan_device() == "gpu" else "software"
    return kind


@functools.lru_cache(maxsize=None)
def _pack_kernel():
    """One kernel for every presenter (the window's and its half-size twin's): compiled once."""
    import taichi as ti

    def pack(src, dst):
        # (height, width, 3) sRGB, row 0 at the top -> GGUI's RGBA8 staging: (width, height), row 0 at the bottom
        h = src.shape[0]
        for y, x in ti.ndrange(src.shape[0], src.shape[1]):
            r = ti.cast(src[y, x, 0], ti.u32)
            g = ti.cast(src[y, x, 1], ti.u32)
            b = ti.cast(src[y, x, 2], ti.u32)
            dst[x, h - 1 - y] = r | (g << 8) | (b << 16) | ti.u32(0xFF000000)

    # annotations as objects: this module's are strings (from __future__ import annotations)
    pack.__annotations__ = {"src": ti.types.ndarray(dtype=ti.u8, ndim=3), "dst": ti.types.ndarray(dtype=ti.u32, ndim=2)}
    return ti.kernel(pack)


class ImagePresenter:
    """Shows an 8-bit frame (the software renderer's) on a GGUI window's canvas.

    GGUI's ``canvas.set_image`` of a numpy uint8 image costs ~16 ms at 960 x 540 on lavapipe (its
    conversion kernel visits every pixel once per channel); here one kernel packs the frame into
    GGUI's RGBA8 staging layout and the canvas takes it as it is (~6 ms with the pack).  Taichi
    1.7.4's internals (``Canvas.canvas``, ``ui.utils.get_field_info``); elsewhere the public call."""

    def __init__(self, window, width: int, height: int):
        self.canvas = window.get_canvas()
        self.packed = np.zeros((int(width), int(height)), np.uint32)
        try:
            from taichi.ui.utils import get_field_info
            self._info = get_field_info
            self._raw = self.canvas.canvas
            self._pack = _pack_kernel()
        except (ImportError, AttributeError):      # pragma: no cover - another Taichi
            self._raw = None

    def present(self, frame: np.ndarray) -> None:
        if self._raw is None or frame.shape[:2] != self.packed.shape[::-1]:   # pragma: no cover
            self.canvas.set_image(np.ascontiguousarray(frame.transpose(1, 0, 2)[:, ::-1]))
            return
        self._pack(frame, self.packed)
        self._raw.set_image(self._info(self.packed))


def forget_ggui_buffers() -> None:
    """Empty GGUI's module-level staging caches (Taichi 1.7.4's ``taichi.ui.staging_buffer`` and
    ``taichi.ui.scene``: VBOs, index / transform / depth arrays and images, keyed by the field or
    window they were made for).  They outlive a ``ti.reset``: a field of the next program made at a
    freed one's address finds the freed program's buffer (measured: ``scene.particles`` crashed on
    the second or third restart without this)."""
    import importlib
    for module in ("taichi.ui.staging_buffer", "taichi.ui.scene"):
        try:
            m = importlib.import_module(module)
        except ImportError:                        # pragma: no cover - another Taichi
            continue
        for name, value in vars(m).items():
            if name.endswith("_cache") and isinstance(value, dict):   # vbo_field_cache, image_field_cache, ...
                value.clear()


@dataclasses.dataclass(frozen=True)
class Restart:
    """How a viewer that owns its window starts Taichi again for a reload that needs a new World
    or another precision or arch (``Viewer.rebuild``): the run's arch, precision and threads
    (None: the new scene's, as a new launch would take them) and how its window is made.  A World
    built in the running program allocates new fields, and the offline cache keys a kernel by
    the fields it reads, so the cache serves it only where the same history of worlds happened in
    an earlier process (else every kernel compiles: 42 s for test_small on the 2-core VM).  In a
    new program the World's fields have the keys of any first World of that structure, and the
    cache serves every structure compiled once before (6-8 s; docs/benchmarks.md)."""
    arch: str | None = None
    precision: str | None = None
    threads: int | None = None
    show_window: bool = True
    fps_limit: int = 120

    def wants_new_program(self, scene) -> bool:
        """Whether ``scene`` asks for another precision or arch than the running program's (and
        the command line named none): only a new program can take it."""
        from sim.runtime import current
        rt = current()
        arch = self.arch or scene.meta.arch
        return (self.precision or scene.meta.precision) != rt.precision or arch not in ("auto", rt.arch)

    def window(self, scene, size):
        import taichi as ti
        return ti.ui.Window(f"particle-sandbox - {scene.meta.name}", tuple(size), vsync=False,
                            fps_limit=self.fps_limit, show_window=self.show_window)


def over_panel(cursor, panel=PANEL) -> bool:
    """Whether window point (u, v) (v up) lies on the panel (placed with y down)."""
    x, y, w, h = panel
    u, v = cursor
    return x <= u <= x + w and y <= 1.0 - v <= y + h


class Viewer:
    """One window, the session it shows and the state of its controls."""

    def __init__(self, scene, window, session, out_dir: Path, load, renderer: str = "auto",
                 restart: Restart | None = None):
        """``restart``: the viewer owns ``window`` and may replace it, with the Taichi program,
        for a reload that needs a new World (``rebuild``); None: such a World is built in the
        running program (the caller keeps its window)."""
        self.scene, self.window, self.session = scene, window, session
        self.restart = restart
        self.renderer_kind = window_renderer(renderer)
        self.presenter = None
        self._edits = 0                # pushes: state changes that are no step
        self._drawn = (None, None)     # (what the colours and grid showed, what the frame showed)
        self.redraws = [0, 0, 0]       # frames that recoloured / rendered / rendered at half size (software)
        self.preview = None            # (renderer, presenter) of the half-size frame while the camera moves
        self._last_camera = None
        self.out_dir = Path(out_dir)
        self.load = load
        self.gui = window.get_gui()
        self.paused = False
        self.help = False
        self.message = ""              # the last reload / numerical error, shown in red
        self.note = ""                 # the last screenshot / reload, shown in the panel
        self.push_speed = 1.0          # [m/s per frame at the cursor]
        self.watcher = SceneWatcher(scene.path)
        self.stats = {}
        self._stats_at = -1.0
        self._frame_t = time.perf_counter()
        self.draw_ms = 0.0
        self.sim_ms = 0.0
        self.fps = 0.0
        self._attach(session, keep_camera=False)

    # ------------------------------------------------------------------ session

    def _attach(self, session, keep_camera: bool, old=None) -> None:
        self.session = session
        session.attach_renderer(self.renderer_kind, self.window, reuse=old if session.reused else None)
        w, h = self.window.get_window_shape()
        if self.renderer_kind == "software":
            r = session.renderer
            if self.presenter is None or self.presenter.packed.shape != (r.width, r.height):
                self.presenter = ImagePresenter(self.window, r.width, r.height)
        self._drawn = (None, None)     # a new session: everything drawn again
        if old is None or session.renderer is not old.renderer:   # a reused renderer keeps its half-size twin
            self.preview = None
        elif self.preview is not None and not same_value(session.geometry, old.geometry):
            self.preview.set_scene(*session.geometry)
        self._last_camera = None
        if not keep_camera:
            self.input = InputState(OrbitCamera.from_eye_target(*session.camera[:2], up=session.camera[2],
                                                                fov=session.camera[3]), aspect=w / h)
        self.input.aspect = w / h
        self.stats, self._stats_at = {}, -1.0

    def rebuild(self, scene) -> None:
        """A new session for ``scene`` (reload, reset); the camera stays.  Where the running World
        takes the scene by field writes (no more particles than its capacity, the same structure:
        app.builder.load_into_world) it is reused, with the renderer, so nothing compiles again.
        Else a new World: with ``restart``, in a new Taichi program and window (``_restarted``),
        otherwise in the running program.  A live session stays live: a new driver (app.live)
        reads on from the same source."""
        from .session import NeedsNewWorld, Session
        old = self.session
        live = old.live.source if old.live is not None else None
        try:
            if self.restart is not None and self.restart.wants_new_program(scene):
                raise NeedsNewWorld(scene.path)
            session = Session(scene, render=False, reuse_runtime=True, live=live is not None, reuse=old,
                              headroom=True, new_world=self.restart is None)
        except NeedsNewWorld:
            session, scene = self._restarted(scene, live)
            old = None
        if live is not None:
            from .live import LiveDriver
            session.live = LiveDriver(session, live)
        if old is not None and scene is self.scene:
            session.steps_per_frame = old.steps_per_frame
        self.scene = scene
        self._attach(session, keep_camera=True, old=old)

    def _restarted(self, scene, live):
        """(session, scene): ``scene`` built in a new Taichi program, shown in a new window of the
        same size (the title names the new scene).  The window goes first: GGUI reads the fields
        of the program it was made in, so a window made before ``ti.reset`` draws from freed
        memory.  Where the new scene fails to build, the last good one is built instead, with
        the message in the panel."""
        from .session import Session
        size = self.window.get_window_shape()
        self.presenter = self.preview = None
        self.session = None
        self.window.destroy()
        forget_ggui_buffers()
        r = self.restart
        try:
            session = Session(scene, arch=r.arch, precision=r.precision, threads=r.threads, render=False,
                              live=live is not None, headroom=True)
        except Exception as e:                     # noqa: BLE001 - the window must come back
            self.message = f"reload failed, last good scene kept: {e}"
            scene = self.scene
            session = Session(scene, arch=r.arch, precision=r.precision, threads=r.threads, render=False,
                              live=live is not None, headroom=True)
        self.window = r.window(scene, size)
        self.gui = self.window.get_gui()
        return session, scene

    def apply_live(self, scene) -> None:
        """A reload that changes only live parameters (app.controls.reload_plan): into the running world."""
        s, w, old = self.session, self.session.world, self.scene
        w.set_parameters(gravity=scene.physics.gravity, restitution=scene.physics.restitution)
        w.cfg = dataclasses.replace(w.cfg, solver_iterations=scene.physics.solver_iterations)
        if scene.render.color_by != old.render.color_by:
            s.set_color_by(scene.render.color_by)
        if scene.render.camera != old.render.camera and scene.render.camera.eye is not None \
                and scene.render.camera.target is not None:
            c = scene.render.camera
            self.input.camera = OrbitCamera.from_eye_target(c.eye, c.target, up=c.up, fov=c.fov)
        self.scene = s.scene = scene

    def reload_if_saved(self, now: float) -> bool:
        if not self.watcher.changed(now):
            return False
        t0 = time.perf_counter()
        scene, error = try_reload(self.scene.path, self.load)
        if scene is None:
            self.message = f"reload refused, last good scene kept: {error}"
            print(f"sandbox: {error}", file=sys.stderr)
            return False
        how = reload_plan(self.scene, scene)
        self.message = ""
        if how == "live":
            self.apply_live(scene)
        else:
            window = self.window
            self.rebuild(scene)
            if self.scene is not scene:            # (``_restarted``: it failed to build; the message says why)
                print(f"sandbox: {self.message}", file=sys.stderr)
                return True
            how = ("same world" if self.session.reused else
                   "new world, new Taichi program" if self.window is not window else "new world")
        self.note = f"reloaded {scene.path.name} ({how}) in {time.perf_counter() - t0:.2f} s"
        print(f"sandbox: {self.note}", file=sys.stderr)
        return True

    # ------------------------------------------------------------------ a frame

    def events(self):
        import taichi as ti
        presses = [e.key for e in self.window.get_events(ti.ui.PRESS)]
        held = {k for k in HELD_KEYS if self.window.is_pressed(k)}
        return presses, held, tuple(self.window.get_cursor_pos())

    def frame(self, presses, held, cursor, dt) -> bool:
        """One frame: input, reload, simulation, drawing.  False when the window should close."""
        from sim.interaction import push_particles
        from sim.world import NumericalError
        act = self.input.frame(presses, held, cursor, dt, over_panel(cursor))
        if act.quit:
            return False
        if act.toggle_pause:
            self.paused = not self.paused
        if act.toggle_help:
            self.help = not self.help
        if act.next_color:
            s = self.session
            s.set_color_by(COLOR_MODES[(COLOR_MODES.index(s.color_by) + 1) % len(COLOR_MODES)])
        if act.reset:
            self.rebuild(self.scene)
            self.note = "reset"
            if self.message.startswith("numerical"):   # the failure paused it: the new run goes on
                self.message, self.paused = "", False
        self.reload_if_saved(time.monotonic())
        s = self.session
        s.camera = self.input.camera.as_tuple()
        if act.push:
            o, d = self.input.camera.ray(*act.cursor, self.input.aspect)
            push_particles(s.world.state, o, d, 0.06 * s.scene_radius, act.push * self.push_speed)
        if (not self.paused or act.step) and not self.message.startswith("numerical"):
            t0 = time.perf_counter()
            try:
                s.advance_frame()
            except NumericalError as e:
                self.message = f"numerical failure, paused (r resets): {e}"
                self.paused = True
            self.sim_ms = 1e3 * (time.perf_counter() - t0)
        if act.push:
            self._edits += 1
        t0 = time.perf_counter()
        self.draw()
        self.panel()
        self.draw_ms = 1e3 * (time.perf_counter() - t0)
        if act.screenshot:
            self.screenshot()
        return True

    def draw(self) -> None:
        """The frame into the window.  GGUI's renderer submits its particles every frame; the
        software renderer recolours and rebuilds its occlusion grid only when the state or the
        colours changed, renders only when that or the camera did, and shows its last frame
        otherwise (a paused window, the camera still, costs the presentation only).  While the
        camera moves (a new view each frame) a window of at least ``PREVIEW_MIN`` pixels shows a
        half-resolution frame, and the full one once the camera stops."""
        s = self.session
        if self.presenter is None:
            s.draw_frame()
            return
        state, cam = self._keys()
        moving = cam != self._last_camera and self._last_camera is not None
        self._last_camera = cam
        if state != self._drawn[0]:
            s.shade_state()
            self.redraws[0] += 1
            self._drawn = (state, self._drawn[1])
        r = s.renderer
        if moving and r.width * r.height >= PREVIEW_MIN[0] * PREVIEW_MIN[1]:
            if self.preview is None:
                self.preview = (s.preview_renderer(r.width // 2, r.height // 2),
                                ImagePresenter(self.window, r.width // 2, r.height // 2))
            s.render_view(self.preview[0])
            self.redraws[2] += 1
            self.preview[1].present(self.preview[0].frame)
            return
        self.full_frame(state, cam)
        self.presenter.present(r.frame)

    def _keys(self) -> tuple:
        """(what the colours and grid depend on, the camera): a frame is drawn again when they change."""
        s, w = self.session, self.session.world
        grade = None if s.color_grade is None else np.asarray(s.color_grade).tobytes()
        state = (id(s), id(w), w.step_index, s.frame_index, self._edits, s.color_by, grade)
        return state, tuple(map(tuple, s.camera[:3])) + tuple(s.camera[3:])

    def full_frame(self, state=None, cam=None) -> None:
        """The renderer's full frame of the current view (rendered if it is not)."""
        if state is None:
            state, cam = self._keys()
        view = (state, cam)
        if view != self._drawn[1]:
            self.session.render_view()
            self.redraws[1] += 1
            self._drawn = (state, view)

    def screenshot(self) -> Path:
        from .export import png_bytes
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = Path(screenshot_path(self.out_dir, self.scene.path.stem, self.session.frame_index))
        if self.presenter is not None:
            self.full_frame()               # the camera may be moving: the window showed a half-size frame
        path.write_bytes(png_bytes(self.session.renderer.to_uint8()))
        self.note = f"saved {path}"
        print(f"sandbox: {self.note}", file=sys.stderr)
        return path

    # ------------------------------------------------------------------ panel

    def _read_stats(self) -> dict:
        now = time.monotonic()
        if now - self._stats_at >= STATS_PERIOD_S or not self.stats:
            w = self.session.world
            self.stats = {"health": w.health(), "contacts": w.contact_report(), "clusters": w.cluster_report(),
                          "stage_ms": w.stage_ms(), "count": w.state.count()}
            self._stats_at = now
        return self.stats

    def panel(self) -> None:
        s, w = self.session, self.session.world
        st = self._read_stats()
        h, c, cl = st["health"], st["contacts"], st["clusters"]
        with self.gui.sub_window("particle-sandbox", *PANEL) as g:
            g.text(f"{self.scene.meta.name}: frame {s.frame_index}, t = {w.time:.3f} s"
                   f"{'  [paused]' if self.paused else ''}")
            g.text(f"{self.fps:5.1f} fps   draw {self.draw_ms:6.1f} ms   sim {self.sim_ms:6.1f} ms")
            g.text(f"particles {st['count']}   contacts {c['contacts']}")
            g.text(f"clusters {cl['cluster_count']}   largest {cl['cluster_largest']}")
            g.text(f"overlap max {100 * c['penetration_frame_max']:.2f} %r   mean {100 * c['penetration_frame_mean']:.2f} %r")
            g.text(f"E kin {h['kinetic_energy']:.4g}  pot {h['potential_energy']:.4g}  total {h['total_energy']:.4g} J")
            p = h["linear_momentum"]
            g.text(f"momentum ({p[0]:.3g}, {p[1]:.3g}, {p[2]:.3g})  max |v| {h['max_speed']:.3g}")
            g.text(f"outside walls {h['outside_domain']}   NaN/Inf {h['nonfinite_count']}")
            for name, ms in st["stage_ms"].items():
                g.text(f"  {name:<22s}{ms:8.3f} ms/step")
            e = g.slider_float("restitution", w.restitution, 0.0, 1.0)
            gy = g.slider_float("gravity y", w.gravity[1], -30.0, 30.0)
            if abs(e - w.restitution) > 1e-6 or abs(gy - w.gravity[1]) > 1e-5:   # the slider is f32
                w.set_parameters(gravity=(w.gravity[0], gy, w.gravity[2]), restitution=e)
            it = g.slider_int("solver iterations", w.cfg.solver_iterations, 1, 64)
            if it != w.cfg.solver_iterations:
                w.cfg = dataclasses.replace(w.cfg, solver_iterations=int(it))
            s.steps_per_frame = int(g.slider_int("steps / frame (h fixed)", s.steps_per_frame, 1, 32))
            self.push_speed = g.slider_float("push [m/s]", self.push_speed, 0.0, 10.0)
            g.text(f"colour: {s.color_by} (c cycles)")
            for mode in COLOR_MODES:
                if mode != s.color_by and g.button(mode):
                    s.set_color_by(mode)
            built = {x.name for x in w.plan if x.enabled}
            for name in TOGGLEABLE:
                if name not in built:
                    g.text(f"  {name}: off in the plan (physics.stages + save)")
                    continue
                on = g.checkbox(name, name in w.enabled)
                if on != (name in w.enabled):
                    (w.enabled.add if on else w.enabled.discard)(name)
            if self.note:
                g.text(self.note)
            if self.message:
                g.text(self.message, color=(1.0, 0.45, 0.4))
        if self.help:
            with self.gui.sub_window("keys and mouse", 0.62, 0.01, 0.37, 0.62) as g:
                for key, what in HELP:
                    g.text(f"{key:<24s}{what}")

    def tick(self) -> None:
        now = time.perf_counter()
        dt = now - self._frame_t
        self._frame_t = now
        self.fps = 0.9 * self.fps + 0.1 * (1.0 / max(dt, 1e-6)) if self.fps else 1.0 / max(dt, 1e-6)


def run_viewer(scene, arch=None, precision=None, threads=None, frames=None, session=None, out_dir=None,
               width=None, height=None, load=None, on_close=None, renderer: str = "auto") -> int:
    """The window until escape (or ``frames``).  ``session``: one already built (sandbox live
    attaches its driver first; ``arch``, ``precision`` and ``threads`` then say only what a
    reload that starts Taichi again keeps: ``Restart``); ``load``: how a saved scene is read again (default
    app.scene.load_scene); ``on_close(viewer)``: called before the window goes; ``renderer``:
    ggui | software | auto (``window_renderer``)."""
    from .scene import load_scene
    from .session import Session
    if session is None:
        session = Session(scene, arch=arch, precision=precision, threads=threads, render=False, headroom=True)
    r = scene.render
    size = (int(width or r.width), int(height or r.height))
    restart = Restart(arch=arch, precision=precision, threads=threads)
    window = restart.window(scene, size)
    out = Path(out_dir) if out_dir is not None else (scene.output.dir or Path("out") / scene.path.stem)
    viewer = Viewer(scene, window, session, out, load or load_scene, renderer=renderer, restart=restart)
    last = time.perf_counter()
    while viewer.window.running:   # (a reload may replace the window: Viewer.rebuild)
        now = time.perf_counter()
        presses, held, cursor = viewer.events()
        if not viewer.frame(presses, held, cursor, now - last):
            break
        last = now
        viewer.window.show()
        viewer.tick()
        if frames is not None and viewer.session.frame_index >= frames:
            break
    if on_close is not None:
        on_close(viewer)
    viewer.window.destroy()
    return 0
