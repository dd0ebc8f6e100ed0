"""The ``sandbox`` command.

    sandbox SCENE.toml                      viewer where a display and Vulkan are present, else headless
    sandbox run SCENE.toml --frames N --out DIR [--arch A] [--video FILE.mp4|.webm|.gif] [--force]
    sandbox plot DIR [--out PLOTDIR]
    sandbox bench SCENE.toml --arch cpu,vulkan --frames N --json FILE
    sandbox bench --suite [--quick] [--out DIR] [--docs docs]
    sandbox stress [--case NAME ...] [--full] [--json FILE]
    sandbox validate SCENE.toml
    sandbox analyze AUDIO [--json FILE] [--plot FILE.png] [--bands N] [--hop N] [--frame-size N]
    sandbox live SCENE.toml [--input FILE [--fast]] [--headless --out DIR]

Exit status: 0 success; 2 bad input (one line naming the file and the key); 3 numerical
failure (step, particle, stage); 130 / 143 stopped by SIGINT / SIGTERM (at a frame boundary,
run.json says so); 1 an internal error (a bug: one line, the traceback in a log file).  A user's
mistake never prints a traceback.
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

EXIT_OK, EXIT_INPUT, EXIT_NUMERIC = 0, 2, 3
_STARTED = time.perf_counter()


class UsageError(Exception):
    pass


class _Terminated(BaseException):
    """SIGTERM outside the frame loop (which stops at a frame boundary itself)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse exits 2 too, but with usage noise: keep one line
        raise UsageError(f"sandbox: {message}")


WINDOW_RENDERER_HELP = ("the window's renderer: ggui (GGUI's own particles) | software (Taichi kernels, shown "
                        "as an image) | auto (default: ggui on a Vulkan GPU, software where Vulkan runs on the CPU)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sandbox", description="Audio-driven rigid-sphere particle fluid sandbox.")
    sub = p.add_subparsers(dest="command")

    def common(sp, frames_default=None, scene_optional=False):
        sp.add_argument("scene", type=Path, help="scene TOML file", nargs="?" if scene_optional else None)
        sp.add_argument("--arch", default=None, help="cpu | cuda | vulkan | auto (default: the scene's)")
        sp.add_argument("--precision", choices=("f32", "f64"), default=None)
        sp.add_argument("--frames", type=int, default=frames_default, help="frames to simulate")
        sp.add_argument("--threads", type=int, default=None, help="CPU threads (cpu arch)")
        outside(sp)
        verbose(sp)

    def outside(sp):
        sp.add_argument("--allow-outside-paths", action="store_true",
                        help="let the scene's asset paths be absolute or leave the scene's folder tree")

    r = sub.add_parser("run", help="simulate and export frames (headless unless --window)")
    common(r)
    r.add_argument("--headless", action="store_true",
                   help="kept for old scripts: run is always headless unless --window is given")
    r.add_argument("--window", action="store_true",
                   help="show the run in the viewer instead (writes no files; needs a display and Vulkan)")
    r.add_argument("--out", type=Path, default=None, help="output directory (default: the scene's output.dir)")
    r.add_argument("--force", action="store_true",
                   help="replace an earlier run in --out: removes only the files a run writes there (frame_*.png, "
                        "run.json, state.npz, error.log, *.sandbox-tmp, the PNGs `sandbox plot` wrote in plots/, the "
                        "run's video if inside), never other files")
    r.add_argument("--video", type=Path, default=None,
                   help="also write a video: .mp4/.mov/.mkv (H.264 + AAC), .webm (VP9 + Opus), .gif (no sound); "
                        "the scene's audio is muxed where the container has sound")
    r.add_argument("--crf", type=int, default=None,
                   help="video quality, lower is better: 0-51 for H.264 (default 18), 0-63 for VP9 (default 31)")
    r.add_argument("--fps", type=float, default=None,
                   help="video frame rate (default: the scene's fps / --every, i.e. real time)")
    r.add_argument("--every", type=int, default=1,
                   help="write every Nth frame as PNG / video frame (the simulation still runs every frame)")
    r.add_argument("--no-png", action="store_true", help="skip the PNG frames")
    r.add_argument("--width", type=int, default=None)
    r.add_argument("--profile", action="store_true",
                   help="sync after every stage so per-stage times are exact on cuda/vulkan (slower)")
    r.add_argument("--height", type=int, default=None)
    r.add_argument("--checkpoint-every", type=int, default=None, metavar="K",
                   help="save the full state every K frames into the output folder (checkpoint.npz)")
    r.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the run in DIR from its last checkpoint (the same command otherwise)")
    r.add_argument("--renderer", default="auto",
                   help="ggui (Taichi GGUI offscreen, needs Vulkan) | software (Taichi kernels, any arch) | auto "
                        "(default: ggui on a Vulkan GPU, else software)")

    b = sub.add_parser("bench", help="time each stage per arch; --suite: scaling, run time against error, stress")
    common(b, frames_default=30, scene_optional=True)
    b.add_argument("--json", type=Path, default=None, help="write the timings here")
    b.add_argument("--repeats", type=int, default=3, help="repeats per arch (median reported)")
    b.add_argument("--suite", action="store_true",
                   help="no scene: run the benchmark suite (scaling 1k-1M, run time against error, stress)")
    b.add_argument("--quick", action="store_true", help="with --suite: the smallest cases only (a shape check, < 2 min)")
    b.add_argument("--out", type=Path, default=Path("out/bench_suite"),
                   help="with --suite: where suite.json, the report and its plots go (default out/bench_suite)")
    b.add_argument("--docs", type=Path, default=None,
                   help="with --suite: also write the report (benchmarks_suite.md) and plots into this folder")
    b.add_argument("--parts", default=None,
                   help="with --suite: comma-separated parts (scaling, sweep, stress, paper, peers; default the first "
                        "three); "
                        "parts left out are kept from an earlier suite.json in --out")
    b.add_argument("--jobs", type=int, default=None,
                   help="with --suite: worker processes for the sweep and stress parts (default 1; --quick 2)")

    st = sub.add_parser("stress", help="the stress cases: NaN count, deepest overlap, energy growth, peak memory")
    st.add_argument("--case", action="append", default=None,
                    help="a case (repeatable; default all): " + ", ".join(_stress_cases()))
    st.add_argument("--full", action="store_true",
                    help="the issue's sizes: 1M pile, 100,000 elastic steps, an emitter for 60 s (hours here)")
    st.add_argument("--json", type=Path, default=None, help="write the figures here")
    st.add_argument("--jobs", type=int, default=1, help="cases run side by side (default 1)")
    verbose(st)

    lv = sub.add_parser("live", help="drive a scene's emitters and bindings from live sound")
    common(lv)
    lv.add_argument("--input", type=Path, default=None,
                    help="play this audio file as the live input (default: the input device, via sounddevice)")
    lv.add_argument("--fast", action="store_true", help="with --input: do not wait for real time")
    lv.add_argument("--headless", action="store_true", help="no window: write frames to --out")
    lv.add_argument("--out", type=Path, default=None,
                    help="output directory: the frames when headless, the screenshots (p) in the window")
    lv.add_argument("--video", type=Path, default=None, help="also write a video when headless")
    lv.add_argument("--force", action="store_true", help="headless: replace an earlier run in the output folder")
    lv.add_argument("--width", type=int, default=None)
    lv.add_argument("--height", type=int, default=None)
    lv.add_argument("--renderer", default="auto", choices=("ggui", "software", "auto"),
                    help=WINDOW_RENDERER_HELP)

    v = sub.add_parser("validate", help="check a scene and its inputs; print the resolved configuration")
    v.add_argument("scene", type=Path)
    v.add_argument("--precision", choices=("f32", "f64"), default=None, help="for the memory estimate")
    v.add_argument("--width", type=int, default=None, help="for the memory estimate")
    v.add_argument("--height", type=int, default=None, help="for the memory estimate")
    outside(v)
    verbose(v)

    pl = sub.add_parser("plot", help="draw a run's run.json as PNGs (needs the `plot` extra: matplotlib)")
    pl.add_argument("dir", type=Path, help="a run's output folder (holding run.json)")
    pl.add_argument("--out", type=Path, default=None, help="where the PNGs go (default: DIR/plots)")

    a = sub.add_parser("analyze", help="describe a sound: tempo, beats, onsets, bands, RMS per hop")
    a.add_argument("audio", type=Path, help="audio file (WAV, FLAC, OGG, MP3)")
    a.add_argument("--json", type=Path, default=None, help="write the features here")
    a.add_argument("--plot", type=Path, default=None, help="draw them over the spectrogram (PNG; needs matplotlib)")
    a.add_argument("--bands", type=int, default=None, help="log-spaced bands (default 8)")
    a.add_argument("--hop", type=int, default=None, help="samples between frames (default 512)")
    a.add_argument("--frame-size", type=int, default=None, help="STFT frame (default 1024)")
    a.add_argument("--arch", default=None, help="cpu | cuda | vulkan | auto (default cpu)")
    verbose(a)
    return p


def _stress_cases() -> tuple:
    from .bench_cases import STRESS_CASES
    return STRESS_CASES


def verbose(sp) -> None:
    sp.add_argument("--verbose", action="store_true",
                    help="show Taichi's own output: its banner, its warnings (CUDA fallback of auto, loop unrolling), "
                         "its log at level warn (SANDBOX_TAICHI_LOG=info|debug picks another)")


def _fail(msg: str, code: int) -> int:
    """The one line: a path or value holding a line break or control character is escaped."""
    from .scene import one_line
    print(one_line(msg), file=sys.stderr)
    return code


def _check_arch(arch: str | None) -> None:
    if arch is not None and arch not in ("cpu", "cuda", "vulkan", "auto"):
        raise UsageError(f"sandbox: --arch: must be cpu, cuda, vulkan or auto (got {arch!r})")


def _positive(name: str, value: int | None) -> None:
    if value is not None and value <= 0:
        raise UsageError(f"sandbox: {name}: must be > 0 (got {value})")


_TAICHI_ENV = ("SANDBOX_TAICHI_LOG", "ENABLE_TAICHI_HEADER_PRINT")


def main(argv: list[str] | None = None) -> int:
    saved = {k: os.environ.get(k) for k in _TAICHI_ENV}
    with warnings.catch_warnings():            # _taichi_output's filter ends with the command
        try:
            return _main(argv)
        finally:                               # the environment as it was (main is called in-process too)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def _taichi_output(verbose: bool) -> None:
    """Taichi's own output stays out of the terminal unless ``--verbose``: its banner (printed
    when taichi is imported), its "Starting on arch" line and its log (sim.runtime: the CUDA
    fallback of ``auto``, the offline cache's lock contention), its Python warnings
    (SyntaxWarning "You are unrolling more than 32 iterations", one per compiled colour sweep).
    A line of Taichi's breaks the one-line contract of an error.  The environment carries the
    choice to sim.runtime and to child processes (bench's per-arch runs);
    SANDBOX_TAICHI_LOG=warn|info|debug|trace is the same as ``--verbose`` with that log level."""
    if verbose:
        os.environ.setdefault("SANDBOX_TAICHI_LOG", "warn")
    if os.environ.get("SANDBOX_TAICHI_LOG"):
        return
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    warnings.filterwarnings("ignore", module=r"taichi")


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = ("run", "bench", "stress", "validate", "live", "plot", "analyze", "-h", "--help")
    if argv and argv[0] not in commands and not argv[0].startswith("-"):
        argv = ["view"] + argv
    old_term = _on_sigterm()
    try:
        if argv and argv[0] == "view":
            return _view(argv[1:])
        args = _parser().parse_args(argv)
        _taichi_output(getattr(args, "verbose", False))
        if args.command is None:
            _parser().print_help()
            return EXIT_INPUT
        return {"run": _run, "bench": _bench, "stress": _stress, "validate": _validate, "live": _live,
                "plot": _plot, "analyze": _analyze}[args.command](args)
    except UsageError as e:
        return _fail(str(e), EXIT_INPUT)
    except BrokenPipeError:        # whoever read our output stopped reading (`sandbox validate x | head`)
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error at exit
        except (OSError, ValueError):
            pass
        return EXIT_OK
    except KeyboardInterrupt:
        return _fail("sandbox: interrupted by SIGINT", 130)
    except _Terminated:
        return _fail("sandbox: terminated by SIGTERM", 128 + signal.SIGTERM)
    except Exception as e:  # our own errors, mapped to exit codes
        from sim.runtime import ArchUnavailable
        from sim.world import NumericalError

        from .export import CheckpointError, FolderInUse, OutputError, RunStopped, VideoFormatError
        from .live import LiveError
        from .scene import SceneError
        if isinstance(e, (SceneError, LiveError)):
            return _fail(str(e), EXIT_INPUT)
        if isinstance(e, ArchUnavailable):
            return _fail(f"sandbox: --arch: {e}", EXIT_INPUT)
        if isinstance(e, NumericalError):
            return _fail(f"sandbox: {e}", EXIT_NUMERIC)
        if isinstance(e, RunStopped):
            return _fail(str(e), e.exit_code)
        if isinstance(e, (FolderInUse, OutputError, VideoFormatError, CheckpointError)):
            return _fail(f"sandbox: {e}", EXIT_INPUT)
        return _internal_error(e)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _on_sigterm():
    """SIGTERM ends the program with one line and 143 (the frame loop installs its own
    handler, which stops at a frame boundary); returns the handler to restore."""
    def handler(signum, frame):
        raise _Terminated()
    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:                       # not the main thread
        return None


def _internal_error(e: BaseException) -> int:
    """A bug: one line, the traceback in DIR/error.log (a run's folder) or a temporary file."""
    text = "".join(traceback.format_exception(type(e), e, e.__traceback__))
    log = None
    folder = getattr(e, "sandbox_log_dir", None)
    try:
        if folder is not None:
            log = Path(folder) / "error.log"
            log.write_text(text)
        else:
            fd, name = tempfile.mkstemp(prefix="sandbox-error-", suffix=".log")
            with os.fdopen(fd, "w") as f:
                f.write(text)
            log = Path(name)
        where = f"traceback in {log}"
    except OSError:
        where = "the traceback could not be logged"
    detail = str(e).splitlines()[0] if str(e) else ""
    return _fail(f"sandbox: internal error (a bug), {type(e).__name__}{': ' + detail if detail else ''}; {where}", 1)


MAX_IMAGE = 8192          # pixels per side, as the scene's render.width / height


def _check_limits(args) -> None:
    """The flags' limits, with the reason, before the scene is read."""
    from .scene import MAX_FRAMES
    for flag in ("--frames", "--threads", "--width", "--height", "--checkpoint-every"):
        _positive(flag, getattr(args, flag[2:].replace("-", "_"), None))
    frames = getattr(args, "frames", None)
    if frames is not None and frames > MAX_FRAMES:
        raise UsageError(f"sandbox: --frames: must be <= {MAX_FRAMES} (got {frames})")
    for flag in ("--width", "--height"):
        v = getattr(args, flag[2:], None)
        if v is not None and not 16 <= v <= MAX_IMAGE:
            raise UsageError(f"sandbox: {flag}: must be 16 .. {MAX_IMAGE} pixels, as render.{flag[2:]} (got {v})")
    threads = getattr(args, "threads", None)
    if threads is not None and threads > 1024:
        raise UsageError(f"sandbox: --threads: must be <= 1024 (got {threads})")


def _load(path: Path, args=None, render: bool = True):
    """The scene, its inputs checked (audio decoded) and its memory estimated against what the
    machine has available, before anything is allocated: (scene, memory estimate, audio found)."""
    from .builder import check_inputs
    from .memory import OutOfMemory, check, estimate
    from .scene import load_scene
    if args is not None:
        _check_limits(args)
    scene = load_scene(path, allow_outside_paths=bool(getattr(args, "allow_outside_paths", False)))
    audio = check_inputs(scene)
    est = estimate(scene, getattr(args, "width", None), getattr(args, "height", None),
                   getattr(args, "precision", None), render=render)
    try:
        check(scene, est)
    except OutOfMemory as e:
        raise UsageError(str(e)) from None
    return scene, est, audio


def _validate(args) -> int:
    from .builder import resolved_config
    scene, est, audio = _load(args.scene, args)
    print(f"{scene.path.name}: ok ({scene.particle_count} particles, {len(scene.colliders)} colliders, "
          f"h = {scene.meta.dt:.6g} s)")
    for path, a in audio.items():
        print(f"  audio {Path(path).name}: {a['sample_rate']} Hz, {a['frames'] / a['sample_rate']:.3f} s")
    print(f"  memory: about {est.line()}")
    for key, value in resolved_config(scene, precision=args.precision).items():
        if key == "stages":
            for st in value:
                print(f"  stage {st['stage']}: {'on' if st['enabled'] else 'off'} ({st['reason']})")
        else:
            print(f"  {key} = {value}")
    return EXIT_OK


def _resolve_out(args, scene) -> Path | None:
    if args.out is not None:
        return args.out
    if scene.output.dir is not None:
        return scene.output.dir
    return Path("out") / scene.path.stem


def _check_video_args(args, video: Path | None) -> None:
    """--video's container, --crf, --fps, --every: one line naming the flag when wrong."""
    from .export import video_format
    _positive("--every", args.every)
    fmt = None
    if video is not None:
        try:
            fmt = video_format(video)
        except ValueError as e:
            raise UsageError(f"sandbox: {e}") from None
    if args.fps is not None:
        if fmt is None:
            raise UsageError("sandbox: --fps: sets the video's frame rate; it needs --video")
        if not (math.isfinite(args.fps) and 0 < args.fps <= 1000):
            raise UsageError(f"sandbox: --fps: must be a number in (0, 1000] (got {args.fps:g})")
    if args.crf is not None:
        if fmt is None:
            raise UsageError("sandbox: --crf: sets the video's quality; it needs --video")
        if fmt.crf_max is None:
            raise UsageError(f"sandbox: --crf: a {fmt.suffix} has no quality setting")
        if not 0 <= args.crf <= fmt.crf_max:
            raise UsageError(f"sandbox: --crf: must be 0..{fmt.crf_max} for {fmt.suffix} "
                             f"({fmt.video_codec}) (got {args.crf})")


def _renderer(args) -> str:
    renderer = getattr(args, "renderer", "auto")
    if renderer not in ("ggui", "software", "auto"):
        raise UsageError(f"sandbox: --renderer: must be ggui, software or auto (got {renderer!r})")
    return renderer


def _run(args) -> int:
    _check_arch(args.arch)
    renderer = _renderer(args)
    if renderer == "ggui" and not args.window:
        from .viewer import vulkan_available
        if not vulkan_available():
            raise UsageError("sandbox: --renderer: ggui needs Vulkan, which does not start here "
                             "(--renderer software or auto)")
    scene, _, _ = _load(args.scene, args, render=not args.window and (not args.no_png or args.video is not None))
    if args.window:
        given = [f for f, v in (("--out", args.out), ("--video", args.video), ("--crf", args.crf),
                                ("--fps", args.fps), ("--every", args.every != 1 or None),
                                ("--force", args.force or None)) if v is not None]
        if given:
            raise UsageError(f"sandbox: --window: the window writes no files; drop {', '.join(given)} "
                             f"(or --window to write them headless)")
        reason = _display_reason()
        if reason is not None:
            raise UsageError(f"sandbox: --window: {reason}")
        return _view_scene(scene, args)
    resume = getattr(args, "resume", None)
    every_k = getattr(args, "checkpoint_every", None)
    if resume is not None:
        if args.out is not None and args.out.resolve() != resume.resolve():
            raise UsageError(f"sandbox: --resume: continues the run in {resume}; drop --out {args.out} "
                             "(or give the same folder)")
        if args.force:
            raise UsageError("sandbox: --resume: continues the earlier run; --force would remove it")
        args.out = resume
    out = _resolve_out(args, scene)
    video = args.video
    if video is None and scene.output.video is not None:
        video = out / scene.output.video
    _check_video_args(args, video)
    from .export import CHECKPOINT, Checkpoint, CheckpointError, FolderInUse, check_folder
    checkpoint = None
    try:
        if resume is not None:
            checkpoint = Checkpoint.read(resume)        # before anything is built: fail fast
            if video is not None and (args.no_png or not scene.output.png):
                raise UsageError(f"sandbox: --resume: the video is made again from the PNG frames, and this run "
                                 f"writes none (--no-png); drop the video or the --no-png")
        else:
            check_folder(out, args.force)
    except (FolderInUse, CheckpointError) as e:
        raise UsageError(f"sandbox: {e}") from None
    frames = args.frames or scene.meta.frames
    if every_k is not None and every_k >= frames:
        raise UsageError(f"sandbox: --checkpoint-every: {every_k} frames is not less than the run's {frames}: "
                         f"no checkpoint would be written")
    from .export import run_headless
    from .session import Session
    png = not args.no_png and scene.output.png
    session = Session(scene, arch=args.arch, precision=args.precision, threads=args.threads,
                      width=args.width, height=args.height, render=png or video is not None,
                      renderer=renderer)
    session.world.profile = bool(getattr(args, "profile", False))
    if checkpoint is not None:
        try:
            checkpoint.check(session, frames, args.every, png)
        except CheckpointError as e:
            raise UsageError(f"sandbox: {e}") from None
        if checkpoint.meta["frame"] + 1 >= frames:
            raise UsageError(f"sandbox: --resume: {out / CHECKPOINT} is of frame {checkpoint.meta['frame']}, "
                             f"the last of {frames}: nothing to continue")
    doc = run_headless(session, frames, out, video, png=png, started=_STARTED, audio=scene.output.audio,
                       every=args.every, video_fps=args.fps or scene.meta.fps / args.every, crf=args.crf,
                       force=args.force, checkpoint_every=every_k, resume=checkpoint)
    enc = doc.get("video_encoding")
    clip = (f" + {doc['video']} ({enc['video_codec']}{' + ' + enc['audio_codec'] if enc['audio_codec'] else ''}, "
            f"{enc['frames']} frames at {enc['fps']:g} fps)") if enc else ""
    print(f"{scene.path.name}: {doc['frames']} frames, {doc['steps']} steps of {doc['particle_count']} particles "
          f"on {doc['arch']} in {doc['wall_time_s']:.2f} s ({doc['ms_per_step']:.3f} ms/step) -> {out}{clip}")
    return EXIT_OK


def _plot(args) -> int:
    from .plot import PlotError, plot_run
    try:
        written = plot_run(args.dir, args.out)
    except PlotError as e:
        raise UsageError(str(e)) from None
    print(f"{args.dir}: {len(written)} plots -> {written[0].parent if written else args.out}: "
          + ", ".join(p.name for p in written))
    return EXIT_OK


def _display_reason() -> str | None:
    """None when a window can open (a display and a working Vulkan), else why not."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display"
    from .viewer import vulkan_available
    if not vulkan_available():
        return "no Vulkan for the window"
    return None


def _view(argv: list[str]) -> int:
    p = _Parser(prog="sandbox", description="Open SCENE in the viewer (headless where no display).")
    p.add_argument("scene", type=Path)
    p.add_argument("--arch", default=None)
    p.add_argument("--precision", choices=("f32", "f64"), default=None)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--video", type=Path, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--renderer", default="auto", help=WINDOW_RENDERER_HELP + "; headless: as for run")
    p.add_argument("--force", action="store_true", help="headless: replace an earlier run in the output folder")
    p.add_argument("--allow-outside-paths", action="store_true",
                   help="let the scene's asset paths be absolute or leave the scene's folder tree")
    verbose(p)
    args = p.parse_args(argv)
    _taichi_output(args.verbose)
    _check_arch(args.arch)
    scene, _, _ = _load(args.scene, args)
    reason = _display_reason()
    if reason is None:
        return _view_scene(scene, args)
    print(f"sandbox: {reason}: running headless (frames go to "
          f"{_resolve_out(args, scene)})", file=sys.stderr)
    args.headless, args.window, args.no_png = True, False, False
    args.crf = args.fps = None
    args.every = 1
    return _run(args)


def _view_scene(scene, args) -> int:
    from .viewer import run_viewer
    out = _resolve_out(args, scene) if getattr(args, "out", None) is not None else None
    renderer = _renderer(args)
    return run_viewer(scene, arch=args.arch, precision=args.precision, threads=args.threads,
                      frames=args.frames, out_dir=out, width=args.width, height=args.height, renderer=renderer)


def _live(args) -> int:
    """Live input -> the scene's emitters and bindings (app.live): a window where one can
    open, else (or with --headless) frames into --out."""
    _check_arch(args.arch)
    from .live import DeviceSource, FileSource, LiveDriver, LiveError, check_live_scene
    scene, _, _ = _load(args.scene, args)
    check_live_scene(scene)
    if args.fast and args.input is None:
        raise UsageError("sandbox: --fast: only with --input FILE (a device arrives in real time)")
    headless = args.headless or _display_reason() is not None
    out = _resolve_out(args, scene) if headless else None
    if out is not None and out.exists() and not out.is_dir():
        raise UsageError(f"sandbox: --out: {out} exists and is not a directory")
    if out is not None:
        from .export import check_folder
        check_folder(out, args.force)                  # before the input opens: fail fast
    source = FileSource(args.input, realtime=not args.fast) if args.input is not None else DeviceSource()
    from .session import Session
    session = Session(scene, arch=args.arch, precision=args.precision, threads=args.threads,
                      width=args.width, height=args.height, live=True, render=headless)
    try:
        session.live = LiveDriver(session, source)
    except LiveError:
        source.close()
        raise
    try:
        if not headless:
            from .live import load_live_scene, summary
            from .viewer import run_viewer

            def report(viewer):          # the window's session (a reset or reload makes a new one)
                s = viewer.session
                print(summary(s.scene, s.frame_index, s.world.state.count(), s.live))
            # (arch, precision, threads: what a reload that starts Taichi again keeps)
            return run_viewer(scene, arch=args.arch, precision=args.precision, threads=args.threads,
                              frames=args.frames, session=session, out_dir=args.out, width=args.width,
                              height=args.height, load=load_live_scene, on_close=report, renderer=args.renderer)
        from .export import run_headless
        from .live import summary
        frames = args.frames or scene.meta.frames
        doc = run_headless(session, frames, out, args.video, png=True, started=_STARTED, audio=False,
                           force=args.force)
        print(summary(scene, doc["frames"], doc["live_particles"], session.live, out))
        return EXIT_OK
    finally:
        session.live.close()


def _bench(args) -> int:
    if args.suite:
        if args.scene is not None:
            raise UsageError("sandbox bench: --suite takes no scene (it runs scenes/bench/ and its own cases)")
        _positive("--jobs", args.jobs)
        arches = [a.strip() for a in (args.arch or "cpu").split(",") if a.strip()]
        for a in arches:
            _check_arch(a)
        from .bench_suite import PARTS, run_suite
        parts = [p.strip() for p in (args.parts or "scaling,sweep,stress").split(",") if p.strip()]
        bad = [p for p in parts if p not in PARTS]
        if bad or not parts:
            raise UsageError(f"sandbox bench: --parts: must be some of {', '.join(PARTS)} (got {args.parts!r})")
        return run_suite(args.out, quick=args.quick, docs=args.docs, arches=arches, jobs=args.jobs, parts=parts)
    if args.scene is None:
        raise UsageError("sandbox bench: a scene is required (or --suite)")
    if args.quick:
        raise UsageError("sandbox bench: --quick needs --suite")
    from .bench import run_bench
    scene, _, _ = _load(args.scene, args)
    arches = [a.strip() for a in (args.arch or "cpu").split(",") if a.strip()]
    for a in arches:
        _check_arch(a)
    return run_bench(scene, arches, args.frames, args.json, args.repeats, args.precision, args.threads)


def _stress(args) -> int:
    cases = args.case or list(_stress_cases())
    for c in cases:
        if c not in _stress_cases():
            raise UsageError(f"sandbox stress: --case: must be one of {', '.join(_stress_cases())} (got {c!r})")
    _positive("--jobs", args.jobs)
    from .bench_suite import run_stress_command
    return run_stress_command(cases, args.full, args.json, args.jobs)


def _analyze(args) -> int:
    _check_arch(args.arch)
    from .analyze import run_analyze
    return run_analyze(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
