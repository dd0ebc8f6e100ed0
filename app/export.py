"""Headless export: PNG frames, an MP4 (with the scene's sound), run.json and state.npz.

Contract (DESIGN.md): ``DIR/frame_00000.png ...``, ``DIR/run.json`` and ``DIR/state.npz``
(final x, v, m, r as float64, shapes (n,3)/(n,3)/(n,)/(n,)).  run.json and state.npz are
written to a temporary name and renamed, so a reader never sees half a file.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .session import Session

RUN_JSON_VERSION = 1


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_state(path: Path, arrays: dict) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: np.asarray(arrays[k], np.float64) for k in ("x", "v", "m", "r")})
    os.replace(tmp, path)


def write_json(path: Path, doc: dict) -> None:
    _atomic_write_bytes(path, (json.dumps(doc, indent=2, sort_keys=False) + "\n").encode())


class VideoWriter:
    """Streams frames to ffmpeg (imageio-ffmpeg's bundled binary), optionally muxing audio."""

    def __init__(self, path: Path, width: int, height: int, fps: float, audio: Path | None,
                 frames: int | None = None):
        import imageio_ffmpeg
        self.path = path
        # The video sets the length: a longer track is cut at the last frame (-t), a shorter one
        # leaves silence after it.  (-shortest would close ffmpeg's input early: broken pipe.)
        params = None
        if audio is not None and frames:
            params = ["-t", f"{(frames + 0.5) / fps:.6f}"]
        self._gen = imageio_ffmpeg.write_frames(
            str(path), (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p", quality=7,
            macro_block_size=1, audio_path=str(audio) if audio else None,
            audio_codec="aac" if audio else None, output_params=params, ffmpeg_log_level="error")
        self._gen.send(None)

    def add(self, frame: np.ndarray) -> None:
        self._gen.send(np.ascontiguousarray(frame))

    def close(self) -> None:
        self._gen.close()


class _Progress:
    """A rich progress bar on a terminal, nothing otherwise."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.bar = None
        if enabled and sys.stderr.isatty():
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
            self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                TextColumn("{task.completed}/{task.total} frames"), TimeRemainingColumn(),
                                transient=True)
            self.bar.start()
            self.task = self.bar.add_task(label, total=total)

    def advance(self) -> None:
        if self.bar:
            self.bar.advance(self.task)

    def close(self) -> None:
        if self.bar:
            self.bar.stop()


def run_headless(session: Session, frames: int, out_dir: Path | None, video: Path | None,
                 png: bool = True, progress: bool = True, started: float | None = None,
                 audio: bool | None = None) -> dict:
    """Simulate ``frames`` frames (frame 0 is the initial state), export, return run.json."""
    started = time.perf_counter() if started is None else started
    scene, world = session.scene, session.world
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    need_pixels = session.renderer is not None and (png and out_dir is not None or video is not None)
    writer = None
    if video is not None:
        video.parent.mkdir(parents=True, exist_ok=True)
        mux = audio if audio is not None else bool(scene.audio_files)
        track = scene.audio_files[0] if (mux and scene.audio_files) else None
        writer = VideoWriter(video, session.renderer.width, session.renderer.height, scene.meta.fps, track,
                             frames=frames)
    series = []
    first_frame_s = None
    bar = _Progress(frames, scene.meta.name, progress)
    failure = None
    t_loop = time.perf_counter()
    render_s = 0.0
    try:
        for f in range(frames):
            if f > 0:
                session.advance_frame()
            if need_pixels:
                t_r = time.perf_counter()
                img = session.draw()
                if png and out_dir is not None:
                    import imageio.v3 as iio
                    iio.imwrite(out_dir / f"frame_{f:05d}.png", img)
                if writer is not None:
                    writer.add(img)
                render_s += time.perf_counter() - t_r
            if first_frame_s is None:
                first_frame_s = time.perf_counter() - started
            series.append(_frame_health(session))
            bar.advance()
    except Exception as e:  # NumericalError ends the run; keep what we learnt in run.json
        from sim.world import NumericalError
        if not isinstance(e, NumericalError):
            raise
        failure = e
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    wall = time.perf_counter() - t_loop
    doc = run_report(session, frames=len(series), wall_s=wall, render_s=render_s, series=series,
                     first_frame_s=first_frame_s, video=video, failure=failure)
    if out_dir is not None:
        write_json(out_dir / "run.json", doc)
        if failure is None:
            write_state(out_dir / "state.npz", world.arrays())
    if failure is not None:
        raise failure
    return doc


def _frame_health(session: Session) -> dict:
    h = session.world.health()
    h["frame"] = session.frame_index
    h["time"] = session.world.time
    h["live_particles"] = session.world.state.count()
    emitter = getattr(session.world, "emitter", None)
    h["emission_waiting"] = emitter.waiting_count() if emitter is not None else 0   # due, held back for room
    h.update(session.world.contact_report())
    return h


def run_report(session: Session, frames: int, wall_s: float, render_s: float, series: list,
               first_frame_s: float | None, video: Path | None, failure=None) -> dict:
    scene, world = session.scene, session.world
    steps = world.step_index
    final = series[-1] if series else {}
    sim_s = sum(world.stage_seconds.values())
    return {
        "version": RUN_JSON_VERSION,
        "status": "ok" if failure is None else "numerical_failure",
        "failure": None if failure is None else {"step": failure.step, "particle": failure.particle,
                                                 "stage": failure.stage, "detail": failure.detail},
        "scene": {"name": scene.meta.name, "path": str(scene.path), "seed": scene.meta.seed},
        "arch": session.runtime.arch,
        "precision": session.runtime.precision,
        "threads": session.runtime.threads,
        "particle_count": world.capacity,
        "live_particles": world.state.count(),
        "frames": frames,
        "steps": steps,
        "substeps": scene.meta.substeps,
        "dt": world.h,
        "fps": scene.meta.fps,
        "wall_time_s": wall_s,
        "simulation_s": sim_s,
        "render_s": render_s,
        "build_s": session.build_seconds,
        "fourier_s": session.initial.fourier_seconds,
        "time_to_first_frame_s": first_frame_s,
        "ms_per_step": 1e3 * sim_s / max(1, steps),
        "stage_ms": world.stage_ms(),
        "stage_ms_synced": bool(world.profile or world.runtime.arch == "cpu"),
        "stage_first_call_s": dict(world.stage_first_call_s),
        "stages": world.plan_report(),
        "stages_run": [s.name for s in world.plan if s.enabled],
        "solver_mode": world.cfg.solver_mode,
        "solver_colour_fallbacks": getattr(getattr(world, "solver", None), "colour_fallbacks", 0),
        "clusters": world.cluster_report(),
        "cluster_events": world.cluster_events,
        "contacts": world.contact_report(),
        "health": {k: v for k, v in final.items() if k not in ("frame", "time")},
        "health_series": series,
        "video": str(video) if video else None,
    }
