"""The ``sandbox`` command.

    sandbox SCENE.toml                      viewer where a display and Vulkan are present, else headless
    sandbox run SCENE.toml --headless --frames N --out DIR [--arch A] [--video FILE.mp4]
    sandbox bench SCENE.toml --arch cpu,vulkan --frames N --json FILE
    sandbox validate SCENE.toml
    sandbox analyze AUDIO [--json FILE] [--plot FILE.png] [--bands N] [--hop N] [--frame-size N]

Exit status: 0 success; 2 bad input (one line naming the file and the key); 3 numerical
failure (step, particle, stage).  A user's mistake never prints a traceback.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_INPUT, EXIT_NUMERIC = 0, 2, 3
_STARTED = time.perf_counter()


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse exits 2 too, but with usage noise: keep one line
        raise UsageError(f"sandbox: {message}")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sandbox", description="Audio-driven rigid-sphere particle fluid sandbox.")
    sub = p.add_subparsers(dest="command")

    def common(sp, frames_default=None):
        sp.add_argument("scene", type=Path, help="scene TOML file")
        sp.add_argument("--arch", default=None, help="cpu | cuda | vulkan | auto (default: the scene's)")
        sp.add_argument("--precision", choices=("f32", "f64"), default=None)
        sp.add_argument("--frames", type=int, default=frames_default, help="frames to simulate")
        sp.add_argument("--threads", type=int, default=None, help="CPU threads (cpu arch)")

    r = sub.add_parser("run", help="simulate and export frames")
    common(r)
    r.add_argument("--headless", action="store_true", help="no window (always the case without a display)")
    r.add_argument("--out", type=Path, default=None, help="output directory (default: the scene's output.dir)")
    r.add_argument("--video", type=Path, default=None, help="also write an MP4 (with the scene's audio)")
    r.add_argument("--no-png", action="store_true", help="skip the PNG frames")
    r.add_argument("--width", type=int, default=None)
    r.add_argument("--profile", action="store_true",
                   help="sync after every stage so per-stage times are exact on cuda/vulkan (slower)")
    r.add_argument("--height", type=int, default=None)

    b = sub.add_parser("bench", help="time each stage per arch")
    common(b, frames_default=30)
    b.add_argument("--json", type=Path, default=None, help="write the timings here")
    b.add_argument("--repeats", type=int, default=3, help="repeats per arch (median reported)")

    v = sub.add_parser("validate", help="check a scene file only")
    v.add_argument("scene", type=Path)

    a = sub.add_parser("analyze", help="describe a sound: tempo, beats, onsets, bands, RMS per hop")
    a.add_argument("audio", type=Path, help="audio file (WAV, FLAC, OGG, MP3)")
    a.add_argument("--json", type=Path, default=None, help="write the features here")
    a.add_argument("--plot", type=Path, default=None, help="draw them over the spectrogram (PNG; needs matplotlib)")
    a.add_argument("--bands", type=int, default=None, help="log-spaced bands (default 8)")
    a.add_argument("--hop", type=int, default=None, help="samples between frames (default 512)")
    a.add_argument("--frame-size", type=int, default=None, help="STFT frame (default 1024)")
    a.add_argument("--arch", default=None, help="cpu | cuda | vulkan | auto (default cpu)")
    return p


def _fail(msg: str, code: int) -> int:
    print(msg, file=sys.stderr)
    return code


def _check_arch(arch: str | None) -> None:
    if arch is not None and arch not in ("cpu", "cuda", "vulkan", "auto"):
        raise UsageError(f"sandbox: --arch: must be cpu, cuda, vulkan or auto (got {arch!r})")


def _positive(name: str, value: int | None) -> None:
    if value is not None and value <= 0:
        raise UsageError(f"sandbox: {name}: must be > 0 (got {value})")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in ("run", "bench", "validate", "analyze", "-h", "--help") and not argv[0].startswith("-"):
        argv = ["view"] + argv
    try:
        if argv and argv[0] == "view":
            return _view(argv[1:])
        args = _parser().parse_args(argv)
        if args.command is None:
            _parser().print_help()
            return EXIT_INPUT
        return {"run": _run, "bench": _bench, "validate": _validate, "analyze": _analyze}[args.command](args)
    except UsageError as e:
        return _fail(str(e), EXIT_INPUT)
    except KeyboardInterrupt:
        return _fail("sandbox: interrupted", 130)
    except Exception as e:  # our own errors, mapped to exit codes
        from sim.runtime import ArchUnavailable
        from sim.world import NumericalError

        from .scene import SceneError
        if isinstance(e, SceneError):
            return _fail(str(e), EXIT_INPUT)
        if isinstance(e, ArchUnavailable):
            return _fail(f"sandbox: --arch: {e}", EXIT_INPUT)
        if isinstance(e, NumericalError):
            return _fail(f"sandbox: {e}", EXIT_NUMERIC)
        raise


def _load(path: Path):
    from .scene import load_scene
    return load_scene(path)


def _validate(args) -> int:
    scene = _load(args.scene)
    print(f"{scene.path.name}: ok ({scene.particle_count} particles, {len(scene.colliders)} colliders, "
          f"h = {scene.meta.dt:.6g} s)")
    return EXIT_OK


def _resolve_out(args, scene) -> Path | None:
    if args.out is not None:
        return args.out
    if scene.output.dir is not None:
        return scene.output.dir
    return Path("out") / scene.path.stem


def _run(args) -> int:
    _check_arch(args.arch)
    _positive("--frames", args.frames)
    _positive("--threads", args.threads)
    _positive("--width", args.width)
    _positive("--height", args.height)
    scene = _load(args.scene)
    out = _resolve_out(args, scene)
    if out.exists() and not out.is_dir():
        raise UsageError(f"sandbox: --out: {out} exists and is not a directory")
    video = args.video
    if video is None and scene.output.video is not None:
        video = out / scene.output.video
    if video is not None and video.suffix.lower() not in (".mp4", ".mkv", ".mov", ".webm"):
        raise UsageError(f"sandbox: --video: must end in .mp4, .mkv, .mov or .webm (got {video})")
    frames = args.frames or scene.meta.frames
    if not args.headless and _display_reason() is None:
        return _view_scene(scene, args)
    from .export import run_headless
    from .session import Session
    session = Session(scene, arch=args.arch, precision=args.precision, threads=args.threads,
                      width=args.width, height=args.height,
                      render=(not args.no_png and scene.output.png) or video is not None)
    session.world.profile = bool(getattr(args, "profile", False))
    doc = run_headless(session, frames, out, video, png=not args.no_png and scene.output.png,
                       started=_STARTED, audio=scene.output.audio)
    print(f"{scene.path.name}: {doc['frames']} frames, {doc['steps']} steps of {doc['particle_count']} particles "
          f"on {doc['arch']} in {doc['wall_time_s']:.2f} s ({doc['ms_per_step']:.3f} ms/step) -> {out}")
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
    args = p.parse_args(argv)
    _check_arch(args.arch)
    scene = _load(args.scene)
    reason = _display_reason()
    if reason is None:
        return _view_scene(scene, args)
    print(f"sandbox: {reason}: running headless (frames go to "
          f"{_resolve_out(args, scene)})", file=sys.stderr)
    args.headless, args.no_png = True, False
    return _run(args)


def _view_scene(scene, args) -> int:
    from .viewer import run_viewer
    return run_viewer(scene, arch=args.arch, precision=args.precision, threads=args.threads,
                      frames=args.frames)


def _bench(args) -> int:
    _positive("--frames", args.frames)
    from .bench import run_bench
    scene = _load(args.scene)
    arches = [a.strip() for a in (args.arch or "cpu").split(",") if a.strip()]
    for a in arches:
        _check_arch(a)
    return run_bench(scene, arches, args.frames, args.json, args.repeats, args.precision, args.threads)


def _analyze(args) -> int:
    _check_arch(args.arch)
    from .analyze import run_analyze
    return run_analyze(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
