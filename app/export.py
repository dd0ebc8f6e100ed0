"""Headless export: PNG frames, a video (with the scene's sound), run.json and state.npz.

Contract (DESIGN.md): ``DIR/frame_00000.png ...``, ``DIR/run.json`` and ``DIR/state.npz``
(final x, v, m, r as float64, shapes (n,3)/(n,3)/(n,)/(n,)).

Output that never lies:

* a run owns its folder: a folder holding an earlier run is refused unless ``force``, which
  removes that run's files (only the files listed in ``run_files``) before the new run writes;
* every file is written under ``NAME.sandbox-tmp`` and renamed, so a reader never sees half a
  file; the temporaries left by a failure are removed;
* ``run.json`` is written first with ``"complete": false, "status": "running"`` and rewritten
  on every way out (ok, numerical failure, SIGINT, SIGTERM, a write failure, an internal
  error) with the status and the last whole frame;
* SIGINT / SIGTERM stop the run at the next frame boundary: the video is closed (so it
  plays), the encoder waited for, and ``RunStopped`` raised for the CLI to exit 130 / 143.
"""
from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sim.records import Column, Rows

if TYPE_CHECKING:                     # the session pulls in Taichi; plot and the CLI's checks do not need it
    from .session import Session

RUN_JSON_VERSION = 2          # 2: complete, status while running, frames_written, stage_ms_series
TMP_SUFFIX = ".sandbox-tmp"   # every file is written under NAME + TMP_SUFFIX, then renamed
FRAME_RE = re.compile(r"frame_\d{5,}\.png")
CHECKPOINT = "checkpoint.npz"  # --checkpoint-every K: the full state of the last checkpointed frame
PLOT_NAMES = ("clusters.png", "stage_times.png", "energy.png", "momentum.png", "overlap.png")


# ---------------------------------------------------------------------------- errors

class OutputError(Exception):
    """A file of the run could not be written (disk full, read-only, the encoder failed)."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"cannot write {path}: {reason}")
        self.path, self.reason = path, reason


class VideoFormatError(ValueError):
    """A video path whose extension names no container the sandbox writes (exit 2)."""


class FolderInUse(Exception):
    """``--out`` holds an earlier run and ``force`` was not given."""


class RunStopped(Exception):
    """SIGINT / SIGTERM ended the run at a frame boundary; run.json says so."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


class _StopNow(BaseException):
    """A second SIGINT / SIGTERM: stop inside the frame (the frame is dropped)."""

    def __init__(self, signum: int):
        self.signum = signum


SIGNAL_STATUS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


# ---------------------------------------------------------------------------- the run's folder

def run_files(out_dir: Path, video: Path | None = None) -> list[Path]:
    """The files of an earlier sandbox run in ``out_dir``: ``frame_NNNNN.png``, ``run.json``,
    ``state.npz``, ``error.log``, temporaries (``*.sandbox-tmp``), the PNGs ``sandbox plot``
    writes in ``plots/``, and the videos (this run's and the earlier one's, as its run.json
    records them) if they lie inside.  Nothing else is ever removed."""
    if not out_dir.is_dir():
        return []
    found = [p for p in out_dir.iterdir() if p.is_file() and (
        FRAME_RE.fullmatch(p.name) or p.name in ("run.json", "state.npz", "error.log", CHECKPOINT)
        or p.name.endswith(TMP_SUFFIX))]
    plots = out_dir / "plots"
    if plots.is_dir():
        found += [plots / n for n in PLOT_NAMES if (plots / n).is_file()]
        found += [p for p in plots.iterdir() if p.name.endswith(TMP_SUFFIX)]
    videos = [video] if video is not None else []
    try:
        old = json.loads((out_dir / "run.json").read_text())
        enc = old.get("video_encoding") or {}
        videos += [Path(p) for p in (old.get("video"), enc.get("path")) if isinstance(p, str)]
    except (OSError, ValueError, AttributeError):
        pass
    root = out_dir.resolve()
    for v in videos:
        for cand in (v, v.with_name(v.name + TMP_SUFFIX)):
            if cand.is_file() and root in cand.resolve().parents and cand not in found:
                found.append(cand)
    return found


def holds_run(out_dir: Path) -> bool:
    """Whether ``out_dir`` holds an earlier run (run.json, state.npz or a frame PNG)."""
    if not out_dir.is_dir():
        return False
    return any(p.name in ("run.json", "state.npz", CHECKPOINT) or FRAME_RE.fullmatch(p.name)
               for p in out_dir.iterdir())


def check_folder(out_dir: Path, force: bool) -> None:
    """Refuse a folder holding an earlier run unless ``force`` (called before anything is built)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FolderInUse(f"--out: {out_dir} exists and is not a directory")
    try:
        used = holds_run(out_dir)
    except OSError as e:
        raise FolderInUse(f"--out: cannot read {out_dir}: {e.strerror or e}") from None
    if used and not force:
        raise FolderInUse(f"--out: {out_dir} holds an earlier run (run.json / frames / state.npz); "
                          f"choose another folder or add --force to replace it")


def clear_run(out_dir: Path, video: Path | None = None) -> list[Path]:
    files = run_files(out_dir, video)
    for p in files:
        p.unlink(missing_ok=True)
    plots = out_dir / "plots"
    if plots.is_dir() and not any(plots.iterdir()):
        plots.rmdir()
    return files


class Files:
    """Atomic writes (temporary name, then rename) and the temporaries still open."""

    def __init__(self):
        self.pending: set[Path] = set()

    def tmp(self, path: Path) -> Path:
        t = path.with_name(path.name + TMP_SUFFIX)
        self.pending.add(t)
        return t

    def commit(self, tmp: Path, path: Path) -> None:
        try:
            os.replace(tmp, path)
        except OSError as e:
            raise OutputError(path, e.strerror or str(e)) from e
        self.pending.discard(tmp)

    def write_bytes(self, path: Path, data: bytes) -> None:
        tmp = self.tmp(path)
        try:
            _write_tmp(tmp, data)
        except OSError as e:
            self.discard(tmp)
            raise OutputError(path, e.strerror or str(e)) from e
        self.commit(tmp, path)

    def discard(self, tmp: Path) -> None:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        self.pending.discard(tmp)

    def cleanup(self) -> None:
        for t in list(self.pending):
            self.discard(t)


def _write_tmp(tmp: Path, data: bytes) -> None:
    """The one place bytes reach the disk (tests fail it to simulate a full disk)."""
    with open(tmp, "wb") as f:
        f.write(data)


PNG_STRIPS = 2                      # zlib streams deflated side by side per PNG (one per core here)
PNG_STRIP_MIN = 1 << 18             # bytes of filtered rows below which one stream is quicker
_png_pool = None


def _deflate_strips(raw: memoryview, level: int) -> bytes:
    """One zlib stream of ``raw`` (run-length matches only, zlib's Z_RLE: on Sub-filtered frames
    ~10 % less CPU than the default matcher at level 1 and ~15 % fewer bytes), deflated as
    PNG_STRIPS raw-deflate pieces on threads (zlib releases the GIL) and joined: every piece but
    the last ends in a sync flush (byte-aligned, no final block), so the pieces concatenate into
    one valid stream (pigz's way); a piece does not see the previous one's window, which costs
    nothing here (RLE matches only the byte before).  Adler-32 over the whole."""
    import zlib
    from concurrent.futures import ThreadPoolExecutor
    global _png_pool
    n = len(raw)
    strips = PNG_STRIPS if n >= PNG_STRIP_MIN else 1
    if strips > 1 and _png_pool is None:
        _png_pool = ThreadPoolExecutor(PNG_STRIPS, thread_name_prefix="png")
    cuts = [n * k // strips for k in range(strips + 1)]

    def piece(k: int) -> bytes:
        z = zlib.compressobj(level, zlib.DEFLATED, -15, 9, zlib.Z_RLE)
        return z.compress(raw[cuts[k]:cuts[k + 1]]) + z.flush(zlib.Z_FINISH if k == strips - 1 else zlib.Z_SYNC_FLUSH)
    pieces = [piece(0)] if strips == 1 else list(_png_pool.map(piece, range(strips)))
    header = bytes((0x78, 0x01))                   # deflate, 32 KiB window, "fastest" (a multiple of 31)
    return header + b"".join(pieces) + (zlib.adler32(raw) & 0xFFFFFFFF).to_bytes(4, "big")


def png_bytes(img: np.ndarray, level: int = 1) -> bytes:
    """8-bit RGB PNG of (h, w, 3) ``img``: every row filtered "Sub" (byte minus the same channel
    of the pixel to its left; numpy) and deflated at zlib ``level`` 1 with run-length matches
    (``_deflate_strips``): on a 960 x 540 frame of 100k particles (docs/benchmarks.md) 189 kB in
    ~12 ms CPU, against 224 kB and ~13.5 ms for "Up" rows and zlib's default matcher, and
    2-3x faster than imageio's adaptive filters at level 6."""
    import struct
    import zlib
    img = np.ascontiguousarray(img, np.uint8)
    h, w, c = img.shape
    rows = img.reshape(h, w * c)
    raw = np.empty((h, 1 + w * c), np.uint8)
    raw[:, 0] = 1                                  # filter type 1: Sub
    raw[:, 1:1 + c] = rows[:, :c]                  # the first pixel: nothing to its left
    np.subtract(rows[:, c:], rows[:, :-c], out=raw[:, 1 + c:])   # uint8 wraps mod 256, as PNG wants

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", _deflate_strips(memoryview(raw).cast("B"), level)) + chunk(b"IEND", b""))


def state_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(arrays[k], np.float64) for k in ("x", "v", "m", "r")})
    return buf.getvalue()


def json_bytes(doc: dict) -> bytes:
    return (json.dumps(doc, indent=2, sort_keys=False, default=_json_default) + "\n").encode()


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.ndarray, Column)):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON: {type(o).__name__}")


# ---------------------------------------------------------------------------- video

@dataclass(frozen=True)
class VideoFormat:
    """What a container gets: ffmpeg muxer, encoders, codec names as ffmpeg reports them."""
    suffix: str
    muxer: str
    video_encoder: str
    video_codec: str
    audio_encoder: str | None      # None: the container carries no sound here
    audio_codec: str | None
    crf_max: int | None            # None: no quality setting (gif)
    crf_default: int | None


VIDEO_FORMATS = {
    ".mp4": VideoFormat(".mp4", "mp4", "libx264", "h264", "aac", "aac", 51, 18),
    ".mov": VideoFormat(".mov", "mov", "libx264", "h264", "aac", "aac", 51, 18),
    ".mkv": VideoFormat(".mkv", "matroska", "libx264", "h264", "aac", "aac", 51, 18),
    ".webm": VideoFormat(".webm", "webm", "libvpx-vp9", "vp9", "libopus", "opus", 63, 31),
    ".gif": VideoFormat(".gif", "gif", "gif", "gif", None, None, None, None),
}
VIDEO_SUFFIXES = ".mp4, .mov, .mkv (H.264 + AAC), .webm (VP9 + Opus) or .gif (no sound)"


def video_format(path: Path) -> VideoFormat:
    """The format a video path asks for; ValueError (one line) for any other extension."""
    fmt = VIDEO_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise VideoFormatError(f"--video: {path.name}: the extension must be {VIDEO_SUFFIXES}")
    return fmt


class VideoWriter:
    """Streams RGB frames to ffmpeg (imageio-ffmpeg's bundled binary), muxing audio where the
    container has sound.  The file is written as ``NAME.sandbox-tmp`` and renamed by
    ``close``; ffmpeg runs in its own session, so a Ctrl-C reaches only us and we close it
    properly (an MP4 without its moov atom does not play)."""

    def __init__(self, path: Path, width: int, height: int, fps: float, audio: Path | None = None,
                 frames: int | None = None, crf: int | None = None, files: Files | None = None):
        import imageio_ffmpeg
        self.path, self.fps = path, fps
        self.format = fmt = video_format(path)
        self.files = files or Files()
        self.tmp = self.files.tmp(path)
        self.audio = audio if fmt.audio_encoder is not None else None
        self.crf = None if fmt.crf_max is None else (fmt.crf_default if crf is None else crf)
        self.frames = 0
        self.planned = frames                     # the sound is cut for this many frames
        self.audio_trimmed = False
        cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-framerate", f"{fps:.6g}",
               "-i", "-"]
        if self.audio is not None:
            cmd += ["-i", str(self.audio), "-map", "0:v:0", "-map", "1:a:0"]
        even = "pad=ceil(iw/2)*2:ceil(ih/2)*2"        # 4:2:0 needs even sizes
        if fmt.video_encoder == "libx264":
            # preset veryfast: half the encoder's CPU of the default (medium) for ~1 dB PSNR at the
            # same crf and a file within 5 % (measured on drumloop frames, docs/benchmarks.md)
            cmd += ["-c:v", "libx264", "-preset", "veryfast", "-pix_fmt", "yuv420p", "-crf", str(self.crf),
                    "-vf", even]
        elif fmt.video_encoder == "libvpx-vp9":       # constant quality: -crf with -b:v 0
            cmd += ["-c:v", "libvpx-vp9", "-pix_fmt", "yuv420p", "-crf", str(self.crf), "-b:v", "0",
                    "-deadline", "good", "-cpu-used", "4", "-row-mt", "1", "-vf", even]
        else:                                          # gif: one palette for the whole clip
            cmd += ["-vf", "split[a][b];[a]palettegen[p];[b][p]paletteuse", "-loop", "0"]
        if self.audio is not None:
            cmd += ["-c:a", fmt.audio_encoder, "-b:a", "160k" if fmt.audio_encoder == "aac" else "128k"]
            if frames:
                # The video sets the length: a longer track is cut at the last frame (-t), a
                # shorter one leaves silence after it (-shortest would close ffmpeg's input
                # early: broken pipe).
                cmd += ["-t", f"{(frames + 0.5) / fps:.6f}"]
        if fmt.muxer in ("mp4", "mov"):
            cmd += ["-movflags", "+faststart"]
        cmd += ["-f", fmt.muxer, str(self.tmp)]
        self._log = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                          stderr=self._log, start_new_session=True)
        except OSError as e:
            self._log.close()
            self.files.discard(self.tmp)
            raise OutputError(path, f"cannot start ffmpeg: {e}") from e

    def _ffmpeg_said(self) -> str:
        try:
            self._log.seek(0)
            lines = [s for s in self._log.read().decode(errors="replace").splitlines() if s.strip()]
        except (OSError, ValueError):
            lines = []
        return lines[-1].strip() if lines else f"ffmpeg exited with status {self._proc.returncode}"

    def add(self, frame: np.ndarray) -> None:
        try:
            self._proc.stdin.write(memoryview(np.ascontiguousarray(frame, dtype=np.uint8)).cast("B"))   # no copy
        except (BrokenPipeError, OSError) as e:
            self._proc.wait()
            reason = self._ffmpeg_said() if self._proc.returncode else str(e)
            self.abort()
            raise OutputError(self.path, f"ffmpeg: {reason}") from e
        self.frames += 1

    def close(self) -> None:
        """Finish the file (ffmpeg writes the index / moov atom), wait for ffmpeg, rename."""
        if self._proc is None:
            return
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        rc = self._proc.wait()
        if rc != 0:
            reason = self._ffmpeg_said()
            self.abort()
            raise OutputError(self.path, f"ffmpeg: {reason}")
        self._proc = None
        self._log.close()
        if self.audio is not None and self.planned and self.frames < self.planned:
            self._trim_sound()
        self.files.commit(self.tmp, self.path)

    def _trim_sound(self) -> None:
        """A run stopped early: the track was cut for the planned length, so copy the streams
        once more (no re-encoding), cut where the last frame ends.  Untrimmed if that fails."""
        import imageio_ffmpeg
        trimmed = self.files.tmp(self.path.with_name(self.path.name + ".trim"))
        cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
               "-i", str(self.tmp), "-map", "0", "-c", "copy", "-t", f"{(self.frames + 0.5) / self.fps:.6f}"]
        if self.format.muxer in ("mp4", "mov"):
            cmd += ["-movflags", "+faststart"]
        cmd += ["-f", self.format.muxer, str(trimmed)]
        try:
            ok = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, timeout=120,
                                start_new_session=True).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            os.replace(trimmed, self.tmp)
            self.files.pending.discard(trimmed)
            self.audio_trimmed = True
        else:
            self.files.discard(trimmed)

    def abort(self) -> None:
        """Stop ffmpeg at once and remove the partial file."""
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
            self._proc.wait()
            self._proc = None
        try:
            self._log.close()
        except OSError:
            pass
        self.files.discard(self.tmp)

    def report(self) -> dict:
        f = self.format
        return {"path": str(self.path.resolve()), "container": f.muxer, "video_codec": f.video_codec,
                "audio_codec": f.audio_codec if self.audio is not None else None,
                "audio": str(self.audio) if self.audio is not None else None,
                "fps": self.fps, "crf": self.crf, "frames": self.frames, "audio_trimmed": self.audio_trimmed}


# ---------------------------------------------------------------------------- progress

class _Progress:
    """A rich progress bar (frames, simulated time, ETA) on a terminal, nothing otherwise."""

    def __init__(self, total: int, label: str, enabled: bool, console=None):
        self.bar = None
        if enabled and (console is not None or sys.stderr.isatty()):
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)
            self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("frames · t = {task.fields[sim_time]:.3f} s simulated ·"),
                                TimeElapsedColumn(), TextColumn("elapsed · ETA"), TimeRemainingColumn(),
                                console=console or Console(stderr=True), transient=True)
            self.bar.start()
            self.task = self.bar.add_task(label, total=total, sim_time=0.0)

    def advance(self, sim_time: float) -> None:
        if self.bar:
            self.bar.update(self.task, advance=1, sim_time=sim_time)

    def close(self) -> None:
        if self.bar:
            self.bar.stop()
            self.bar = None


# ---------------------------------------------------------------------------- signals

class _StopAtFrameBoundary:
    """SIGINT / SIGTERM set a flag that the frame loop reads between frames; a second one
    stops inside the frame; once the run is finishing (closing the video, writing run.json)
    further signals are only noted.  Handlers are restored on exit (main thread only)."""

    def __init__(self):
        self.signum: int | None = None
        self.finishing = False
        self._old = {}

    def _handle(self, signum, _frame):
        if self.signum is not None and not self.finishing:
            raise _StopNow(signum)
        if self.signum is None:
            self.signum = signum

    def __enter__(self):
        try:
            for s in SIGNAL_STATUS:
                self._old[s] = signal.signal(s, self._handle)
        except ValueError:                  # not the main thread: signals stay as they are
            self._old = {}
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


# ---------------------------------------------------------------------------- the run

@dataclass
class Outcome:
    """How a run ended: run.json's ``status``, the exit code, the exception, the one line."""
    status: str
    exit_code: int
    error: BaseException | None = None
    message: str | None = None

    @property
    def stopped_by_signal(self) -> bool:
        return self.status in SIGNAL_STATUS.values()

    def report(self) -> dict | None:
        if self.status == "ok":
            return None
        doc = {"message": self.message}
        e = self.error
        if self.status == "numerical_failure":
            doc.update({"step": e.step, "particle": e.particle, "stage": e.stage, "detail": e.detail})
        elif self.status == "write_failed":
            doc.update({"path": str(e.path), "error": e.reason})
        elif self.status == "internal_error":
            doc.update({"error": f"{type(e).__name__}: {e}", "log": "error.log"})
        return doc


def run_headless(session: Session, frames: int, out_dir: Path | None, video: Path | None,
                 png: bool = True, progress: bool = True, started: float | None = None,
                 audio: bool | None = None, every: int = 1, video_fps: float | None = None,
                 crf: int | None = None, force: bool = False, checkpoint_every: int | None = None,
                 resume: "Checkpoint | None" = None) -> dict:
    """Simulate ``frames`` frames (frame 0 is the initial state), write every ``every``-th as
    PNG / video frame, keep run.json true to what is on disk, return the final run.json.

    Raises, after run.json has been rewritten with the status: ``NumericalError`` (exit 3),
    ``RunStopped`` (SIGINT / SIGTERM: 130 / 143), ``OutputError`` (a write failed); any other
    exception is re-raised with ``sandbox_log_dir`` set to the folder, where the CLI logs the
    traceback.

    ``checkpoint_every`` K: every K-th frame the full state goes to ``DIR/checkpoint.npz``
    (atomically); ``resume``: a ``Checkpoint`` read from ``out_dir`` — the world continues
    from it, the earlier frames' PNGs stay (and feed the video again)."""
    started = time.perf_counter() if started is None else started
    export = _Export(session, frames, out_dir, video, png, audio, every, video_fps, crf, started)
    export.checkpoint_every = checkpoint_every
    with _StopAtFrameBoundary() as stop:        # a signal from here on stops the run cleanly
        if resume is not None:
            try:
                export.resume_from(resume)
            except (KeyError, ValueError, TypeError) as e:      # fields of another version of the sandbox
                raise CheckpointError(f"--resume: {out_dir / CHECKPOINT} does not fit this world: {e}") from None
        elif out_dir is not None:
            check_folder(out_dir, force)
            try:
                if force:
                    clear_run(out_dir, video)
                out_dir.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise OutputError(out_dir, e.strerror or str(e)) from e
        try:
            export.start(progress)
            export.loop(stop)
            outcome = Outcome("ok", 0) if stop.signum is None else export.signal_outcome(stop.signum)
        except BaseException as e:                     # every way out is recorded
            outcome = export.classify(e)
        stop.finishing = True
        doc, outcome = export.finish(outcome)
    if outcome.status == "ok":
        return doc
    if outcome.stopped_by_signal:
        raise RunStopped(outcome.message, outcome.exit_code)
    raise outcome.error


class _Export:
    """One headless run: the frame loop and what it has written."""

    def __init__(self, session, frames, out_dir, video, png, audio, every, video_fps, crf, started):
        self.session, self.frames_requested, self.out_dir, self.video = session, frames, out_dir, video
        self.every, self.crf, self.started = every, crf, started
        self.files = Files()
        self.png = bool(png and out_dir is not None and session.renderer is not None)
        self.need_pixels = session.renderer is not None and (self.png or video is not None)
        self.video_fps = float(video_fps or session.scene.meta.fps)
        self.audio = audio
        self.writer: VideoWriter | None = None
        self.bar: _Progress | None = None
        self.series = Rows()            # health per frame, in typed columns (sim.records): flat memory
        self.stage_series = _stage_series()
        self.frames_written = 0
        self.last_frame: int | None = None
        self.first_frame_s = None
        self.t_loop = None
        self.wall_s = 0.0
        self.render_s = 0.0
        self.meta = {"out": str(out_dir) if out_dir is not None else None, "png": self.png,
                     "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "pid": os.getpid()}
        self.first = 0                  # first frame this process simulates (> 0 after --resume)
        self.checkpoint_every: int | None = None
        self.checkpoint_frame: int | None = None
        self.resumed: dict | None = None

    # -- steps of the run
    def start(self, progress: bool) -> None:
        self._save_json(self._start_report())
        scene = self.session.scene
        if self.video is not None:
            mux = self.audio if self.audio is not None else bool(scene.audio_files)
            track = scene.audio_files[0] if (mux and scene.audio_files) else None
            try:
                self.video.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise OutputError(self.video.parent, e.strerror or str(e)) from e
            r = self.session.renderer
            self.writer = VideoWriter(self.video, r.width, r.height, self.video_fps, track,
                                      frames=math.ceil(self.frames_requested / self.every), crf=self.crf,
                                      files=self.files)
            if self.first > 0:          # resumed: the frames before the checkpoint, from their PNGs
                import imageio.v3 as iio
                for f in range(0, self.first, self.every):
                    self.writer.add(iio.imread(self.out_dir / f"frame_{f:05d}.png"))
        self.bar = _Progress(self.frames_requested, scene.meta.name, progress)

    def loop(self, stop: _StopAtFrameBoundary) -> None:
        session, world = self.session, self.session.world
        self.t_loop = time.perf_counter()
        for f in range(self.first, self.frames_requested):
            if stop.signum is not None:
                return
            before = dict(world.stage_seconds)
            if f > 0:
                session.advance_frame()
            health = _frame_health(session)
            render_s = 0.0
            if self.need_pixels and f % self.every == 0:
                t_r = time.perf_counter()
                img = session.draw()
                if self.png:
                    self.files.write_bytes(self.out_dir / f"frame_{f:05d}.png", png_bytes(img))
                if self.writer is not None:
                    self.writer.add(img)
                render_s = time.perf_counter() - t_r
                self.frames_written += 1
            self._whole_frame(f, health, before, world.stage_seconds, render_s)
            if self.checkpoint_every and f % self.checkpoint_every == 0 and f > self.first:
                self._checkpoint(f)
            self.bar.advance(world.time)

    # -- checkpoints
    def _checkpoint(self, f: int) -> None:
        """The full state after frame ``f``, atomically, into DIR/checkpoint.npz."""
        if self.out_dir is None:
            return
        cp = Checkpoint(self.session.world.save_state(), {
            "frame": f, "frames_written": self.frames_written, "series": self.series.rows(),
            "stage_series": self.stage_series, "cluster_events": self.session.world.cluster_events.to_dict(),
            "last_momentum": getattr(self.session.world, "_last_momentum", None),
            "identity": run_identity(self.session, self.frames_requested, self.every, self.png)})
        self.files.write_bytes(self.out_dir / CHECKPOINT, cp.to_bytes())
        self.checkpoint_frame = f

    def resume_from(self, cp: "Checkpoint") -> None:
        """Continue after the checkpoint's frame: the world's state, the frames' records."""
        session, world, m = self.session, self.session.world, cp.meta
        world.load_state(cp.arrays)
        if m["last_momentum"] is not None:
            world._last_momentum = np.asarray(m["last_momentum"], np.float64)
        from sim.clusters import ClusterEvents
        world.cluster_events = ClusterEvents.from_dict(world.capacity, m["cluster_events"])
        session.frame_index = self.last_frame = self.checkpoint_frame = m["frame"]
        self.first = m["frame"] + 1
        self.series = Rows(m["series"])
        self.stage_series = _stage_series(m["stage_series"])
        self.frames_written = m["frames_written"]
        self.resumed = {"frame": m["frame"], "checkpoint": CHECKPOINT}

    def _whole_frame(self, f, health, before, after, render_s) -> None:
        """Frame ``f`` is simulated and every file of it written."""
        self.series.append(health)
        self.last_frame = f
        self.render_s += render_s
        if self.first_frame_s is None:
            self.first_frame_s = time.perf_counter() - self.started
        if f > 0:                       # frame 0 is the initial state: no step ran
            s = self.stage_series
            s["frame"].append(f)
            for k, v in after.items():
                s["ms"].setdefault(k, Column(np.float64)).append(1e3 * (v - before.get(k, 0.0)))
            s["render_ms"].append(1e3 * render_s)

    def signal_outcome(self, signum: int) -> Outcome:
        status = SIGNAL_STATUS[signum]
        last = "" if self.last_frame is None else f", last whole frame {self.last_frame}"
        where = f"; {self.out_dir / 'run.json'} says so" if self.out_dir is not None else ""
        return Outcome(status, 128 + signum, None,
                       f"sandbox: {status} by {signal.Signals(signum).name} after {len(self.series)} of "
                       f"{self.frames_requested} frames ({self.frames_written} written{last}){where}")

    def classify(self, e: BaseException) -> Outcome:
        from sim.world import NumericalError
        if isinstance(e, _StopNow):
            return self.signal_outcome(e.signum)
        if isinstance(e, KeyboardInterrupt):
            return self.signal_outcome(signal.SIGINT)
        if isinstance(e, NumericalError):
            return Outcome("numerical_failure", 3, e, f"sandbox: {e}")
        if isinstance(e, OutputError):
            return Outcome("write_failed", 2, e, f"sandbox: {e}")
        if isinstance(e, VideoFormatError):
            return Outcome("bad_input", 2, e, f"sandbox: {e}")
        if not isinstance(e, Exception):               # SystemExit and the like: not ours to map
            return Outcome("internal_error", 1, e, f"sandbox: {type(e).__name__}")
        if self.out_dir is not None and self.out_dir.is_dir():
            e.sandbox_log_dir = self.out_dir
        return Outcome("internal_error", 1, e, f"sandbox: internal error: {type(e).__name__}: {e}")

    def finish(self, outcome: Outcome) -> tuple[dict, Outcome]:
        """Close the video, write state.npz (after a clean stop) and the final run.json,
        remove the temporaries.  A failure here replaces a clean outcome."""
        if self.t_loop is not None:
            self.wall_s = time.perf_counter() - self.t_loop
        if self.bar is not None:
            self.bar.close()
        clean = outcome.status == "ok" or (outcome.stopped_by_signal and outcome.error is None)
        video_report = None
        if self.writer is not None:
            try:                        # what was encoded stays playable, whatever ended the run
                self.writer.close()
                video_report = self.writer.report()
            except Exception as e:
                self.writer.abort()
                if clean:
                    outcome, clean = self.classify(e), False
        state_frame = None
        if self.out_dir is not None and clean and self.last_frame is not None:
            try:
                self.files.write_bytes(self.out_dir / "state.npz", state_bytes(self.session.world.arrays()))
                state_frame = self.last_frame
            except Exception as e:
                outcome = self.classify(e)
        try:
            doc = self._final_report(outcome, video_report, state_frame)
        except Exception:               # the world itself may be what failed: the short report
            doc = {**self._start_report(), "status": outcome.status, "exit_code": outcome.exit_code,
                   "frames": len(self.series), "frames_written": self.frames_written,
                   "last_frame": self.last_frame, "failure": outcome.report()}
        try:
            self._save_json(doc)
        except OutputError as e:
            if outcome.status == "ok" or outcome.stopped_by_signal:
                outcome = self.classify(e)
            else:
                outcome.message = f"{outcome.message} (and {e})"
        finally:
            self.files.cleanup()
        return doc, outcome

    # -- run.json
    def _save_json(self, doc: dict) -> None:
        if self.out_dir is not None:
            self.files.write_bytes(self.out_dir / "run.json", json_bytes(doc))

    def _start_report(self) -> dict:
        session = self.session
        scene, world = session.scene, session.world
        return {
            "version": RUN_JSON_VERSION,
            "complete": False,
            "status": "running",
            "scene": {"name": scene.meta.name, "path": str(scene.path), "seed": scene.meta.seed},
            "arch": session.runtime.arch,
            "precision": session.runtime.precision,
            "threads": session.runtime.threads,
            "particle_count": world.particle_total,
            "frames_requested": self.frames_requested,
            "every": self.every,
            "substeps": scene.meta.substeps,
            "dt": world.h,
            "fps": scene.meta.fps,
            "video": str(self.video) if self.video else None,
            "resolved_config": resolved_config_report(session),
            "checkpoint_every": self.checkpoint_every, "checkpoint_frame": self.checkpoint_frame,
            "resumed_from": self.resumed,
            **self.meta,
        }

    def _final_report(self, outcome: Outcome, video_report, state_frame) -> dict:
        doc = run_report(self.session, frames=len(self.series), wall_s=self.wall_s, render_s=self.render_s,
                         series=self.series.rows(), first_frame_s=self.first_frame_s, video=self.video)
        doc.update({"complete": outcome.status == "ok", "status": outcome.status,
                    "exit_code": outcome.exit_code, "failure": outcome.report(),
                    "frames_requested": self.frames_requested, "frames_written": self.frames_written,
                    "last_frame": self.last_frame, "every": self.every, "state_frame": state_frame,
                    "video_encoding": video_report, "stage_ms_series": self.stage_series,
                    "checkpoint_every": self.checkpoint_every, "checkpoint_frame": self.checkpoint_frame,
                    "resumed_from": self.resumed, **self.meta})
        return doc


def _stage_series(doc: dict | None = None) -> dict:
    """run.json's ``stage_ms_series`` (frame, ms per stage, render ms), each a typed column;
    ``doc``: the lists of a checkpoint."""
    doc = doc or {"frame": [], "ms": {}, "render_ms": []}
    return {"frame": Column(np.int64, values=doc["frame"]),
            "ms": {k: Column(np.float64, values=v) for k, v in doc["ms"].items()},
            "render_ms": Column(np.float64, values=doc["render_ms"])}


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
        "particle_count": world.particle_total,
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
        "resolved_config": resolved_config_report(session),
        "solver_colour_fallbacks": getattr(getattr(world, "solver", None), "colour_fallbacks", 0),
        "clusters": world.cluster_report(),
        "cluster_events": world.cluster_events.to_dict(),
        "contacts": world.contact_report(),
        "health": {k: v for k, v in final.items() if k not in ("frame", "time")},
        "health_series": series,
        "video": str(video) if video else None,
    }


# ---------------------------------------------------------------------------- resolved configuration

def resolved_config_report(session: Session) -> dict:
    """run.json's ``resolved_config``: every value the world derived from the scene
    (sim.world.resolved_settings, the same figures ``sandbox validate`` prints), as built."""
    from app.builder import radius_range
    from sim.world import resolved_settings
    world = session.world
    r_min, r_max = radius_range(session.scene)
    doc = {"arch": session.runtime.arch, "precision": session.runtime.precision, "particles": world.particle_total}
    doc.update(resolved_settings(world.cfg, world.particle_total, r_min, r_max, emits="emission" in world.enabled))
    return doc


# ---------------------------------------------------------------------------- checkpoints

class CheckpointError(Exception):
    """--resume: no usable checkpoint in the folder, or one of another run (exit 2)."""


def run_identity(session: Session, frames: int, every: int, png: bool) -> dict:
    """What must match for a checkpoint to continue this run: the scene's bytes, the arch,
    precision, threads, frames, the PNG stride and the determinism switch."""
    import hashlib
    scene = session.scene
    try:
        digest = hashlib.sha256(Path(scene.path).read_bytes()).hexdigest()
    except OSError:
        digest = None
    rt = session.runtime
    return {"scene": str(Path(scene.path).resolve()), "scene_sha256": digest, "arch": rt.arch,
            "precision": rt.precision, "threads": rt.threads, "frames": frames, "every": every, "png": png,
            "deterministic": session.world.cfg.deterministic, "particles": session.world.particle_total}


@dataclass
class Checkpoint:
    arrays: dict                    # sim.world.World.save_state()
    meta: dict                      # frame, records of the frames so far, identity

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json_bytes(self.meta), np.uint8), **self.arrays)
        return buf.getvalue()

    @classmethod
    def read(cls, out_dir: Path) -> "Checkpoint":
        path = out_dir / CHECKPOINT
        if not path.is_file():
            raise CheckpointError(f"--resume: {out_dir} holds no {CHECKPOINT} (run with --checkpoint-every K first)")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k != "meta"}
                meta = json.loads(bytes(z["meta"]).decode())
            meta["frame"], meta["identity"]      # noqa: B018 -- the keys a checkpoint must have
        except Exception as e:  # noqa: BLE001 -- a truncated or foreign file: zipfile, numpy, json errors
            raise CheckpointError(f"--resume: {path} is not a readable checkpoint ({type(e).__name__}: {e})") from None
        return cls(arrays, meta)

    def check(self, session: Session, frames: int, every: int, png: bool) -> None:
        want = run_identity(session, frames, every, png)
        got = self.meta["identity"]
        for key in want:
            if got.get(key) != want[key]:
                raise CheckpointError(f"--resume: {CHECKPOINT} is of another run: {key} was {got.get(key)!r}, "
                                      f"now {want[key]!r} (resume with the same command)")
