"""Window and renderer figures (docs/benchmarks.md, "Window and renderers"):

  export   software renderer at W x H on a scene (block_100k: 108k particles): ms per frame for
           colours + occlusion grid + draw + 8-bit frame + PNG encoding (simulation excluded)
  window   the viewer's drawing loop with the simulation paused, GGUI in a real window (run it
           under Xvfb: xvfb-run -a python bench/bench_window.py window); fps of whole frames
  reload   the viewer's reload on save: from the save to the new scene drawn (warm cache)
  rebuild  what a reload that rebuilds costs, part by part (world build, first step, first draw)

    PYTHONPATH=. python bench/bench_window.py export [SCENE] [--frames N]
    PYTHONPATH=. xvfb-run -a python bench/bench_window.py window [SCENE] [--renderer ggui|software|auto]
    PYTHONPATH=. xvfb-run -a python bench/bench_window.py reload [SCENE] [--rebuild | --reset] [--replace OLD NEW]
    PYTHONPATH=. python bench/bench_window.py rebuild scenes/test_small.toml --width 320 --height 200
"""
import argparse
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load(path):
    from app.scene import load_scene
    return load_scene(path)


def export(args):
    """Per frame, each part timed on its own (ti.sync between: the cpu arch launches asynchronously
    only across the kernel boundary, so a sync charges each kernel to its part): colours, occlusion
    grid, the renderer's kernels (clear + splat + shade), the host copy of the 8-bit frame, PNG
    encoding, and (--video) the write of the frame into ffmpeg's pipe (H.264, as `run --video`)."""
    import taichi as ti

    from app.export import VideoWriter, png_bytes
    from app.session import Session
    s = Session(load(args.scene), arch="cpu", width=args.width, height=args.height, renderer="software")
    s.draw()                                       # compile
    writer = None
    if args.video:
        writer = VideoWriter(Path(tempfile.mkdtemp()) / "bench.mp4", s.renderer.width, s.renderer.height, 30.0)
    names = ("colors", "grid", "render", "host copy", "png", "video")
    parts = {k: [] for k in names}
    totals, cpu = [], []
    w = s.world
    labels = getattr(w, "particle_cluster", None)
    t_start = time.perf_counter()
    for _ in range(args.frames):
        c0 = time.process_time()
        t = [time.perf_counter()]
        s.colors.color(w.state, w.model, s.color_by, s._color_scale, labels)
        ti.sync()
        t.append(time.perf_counter())
        s.grid.update(w.state, w.model)
        ti.sync()
        t.append(time.perf_counter())
        s.renderer.render(w.state, w.model, s.camera, s.scene_radius)
        ti.sync()
        t.append(time.perf_counter())
        img = s.renderer.to_uint8()
        t.append(time.perf_counter())
        png_bytes(img)
        t.append(time.perf_counter())
        if writer is not None:
            writer.add(img)
        t.append(time.perf_counter())
        for k, a, b in zip(names, t, t[1:]):
            parts[k].append(1e3 * (b - a))
        totals.append(1e3 * (t[-1] - t[0]))
        cpu.append(1e3 * (time.process_time() - c0))
    encoder = ""
    if writer is not None:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        writer.close()                                 # ffmpeg exits: its CPU time is ours to read
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        spent = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        encoder = (f"; ffmpeg CPU {1e3 * spent / args.frames:.1f} ms/frame beside it; whole loop until the "
                   f"video is closed {1e3 * (time.perf_counter() - t_start) / args.frames:.1f} ms/frame")
    detail = ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in parts.items() if k != "video" or writer)
    print(f"export {w.state.count()} particles {args.width}x{args.height}: median {statistics.median(totals):.1f} "
          f"ms/frame ({detail}), min {min(totals):.1f}; our CPU {statistics.median(cpu):.1f} ms/frame{encoder}; "
          f"load {os.getloadavg()[0]:.2f}")


def _viewer(scene_path, width, height, renderer="auto"):
    from app.session import Session
    from app.viewer import Restart, Viewer
    scene = load(scene_path)
    session = Session(scene, arch="cpu", render=False, headroom=True)     # as app.viewer.run_viewer builds it
    restart = Restart(arch="cpu", fps_limit=1000)
    window = restart.window(scene, (width, height))
    return Viewer(scene, window, session, tempfile.mkdtemp(), load, renderer=renderer, restart=restart)


def window(args):
    """Whole frames of the viewer (input, drawing, panel, show), median fps, in three states: paused
    with the camera still, paused while the camera moves (key d held: a new view every frame), and
    running (a step every frame)."""
    v = _viewer(args.scene, args.width, args.height, args.renderer)
    v.paused = True

    def frames(held, n):
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            v.frame([], held, (0.5, 0.5), 1 / 60)
            v.window.show()
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    frames({"d"}, 3)                               # compile: drawing after a camera move
    still = frames(set(), args.frames)
    moving = frames({"d"}, args.frames)
    v.paused = False
    frames(set(), 2)                               # compile: the step
    running = frames(set(), args.frames)
    print(f"window {v.session.world.state.count()} particles {args.width}x{args.height}, renderer "
          f"{v.renderer_kind}: paused, camera still {1 / still:.1f} fps ({1e3 * still:.1f} ms/frame); paused, "
          f"camera moving {1 / moving:.1f} fps ({1e3 * moving:.1f} ms); running {1 / running:.1f} fps "
          f"({1e3 * running:.1f} ms, of it drawing + panel {v.draw_ms:.1f} ms, simulation {v.sim_ms:.1f} ms); "
          f"load {os.getloadavg()[0]:.2f}")


def reload(args):
    # the copy that is edited keeps the scene's relative asset paths (../assets/...) working
    scene = Path(args.scene).resolve()
    tmp = Path(tempfile.mkdtemp())
    (tmp / scene.parent.name).mkdir()
    path = tmp / scene.parent.name / scene.name
    shutil.copy(scene, path)
    if (scene.parent.parent / "assets").is_dir():
        shutil.copytree(scene.parent.parent / "assets", tmp / "assets")   # (a link would resolve outside)
    v = _viewer(path, args.width, args.height)
    for _ in range(args.warm):                   # (what the scene's first frames compile: its contacts' kernels)
        v.frame([], set(), (0.5, 0.5), 1 / 60)
        v.window.show()
    text = path.read_text()
    if args.reset:
        for k in range(args.frames):
            t0 = time.perf_counter()
            v.frame(["r"], set(), (0.5, 0.5), 1 / 60)        # r: the scene again from frame 0
            v.window.show()
            print(f"reset {k} ({'same world' if v.session.reused else 'new world'}): {time.perf_counter() - t0:.3f} s "
                  f"from the key to the scene drawn; load {os.getloadavg()[0]:.2f}")
        return
    for k in range(args.frames):
        time.sleep(0.3)
        edit = text.replace("restitution = ", f"restitution = 0.{k + 1}0 #", 1)   # live: a parameter
        if args.rebuild:                                                          # new particles
            edit = edit.replace("seed = ", f"seed = {k + 100} #", 1)
        for old, new in args.replace:                                             # e.g. the count, the radius
            if old not in text:
                sys.exit(f"--replace: {old!r} is not in {scene.name}")
            edit = edit.replace(old, new.replace("{k}", str(k)), 1)
        path.write_text(edit)
        t_save = time.perf_counter()
        while not v.reload_if_saved(time.monotonic()):
            time.sleep(0.01)
        v.frame([], set(), (0.5, 0.5), 1 / 60)
        v.window.show()
        w = v.session.world
        print(f"reload {k} ({v.note}; {w.particle_total} particles in {w.capacity} slots): "
              f"{time.perf_counter() - t_save:.3f} s from the save to the new scene drawn "
              f"(poll {v.watcher.poll_s} s); load {os.getloadavg()[0]:.2f}")


def rebuild(args):
    """What a reload that rebuilds costs, part by part, without a window: a second Session in the
    running runtime (as app.viewer.Viewer.rebuild does for a viewer without a Restart), software
    renderer, the world's first two frames and the renderer's first two draws, each synced."""
    import taichi as ti

    from app.session import Session
    scene = load(args.scene)

    def timed(label, f):
        t = time.perf_counter()
        out = f()
        ti.sync()
        print(f"{label}: {time.perf_counter() - t:.2f} s; load {os.getloadavg()[0]:.1f}", flush=True)
        return out
    for k in range(2):
        make = (lambda: Session(scene, arch="cpu", width=args.width, height=args.height)) if k == 0 else \
            (lambda: Session(scene, width=args.width, height=args.height, reuse_runtime=True))
        s = timed(f"world {k + 1}: Session ({'runtime start + ' if k == 0 else ''}build)", make)
        timed(f"world {k + 1}: frame 1 (the step kernels for its fields)", s.advance_frame)
        timed(f"world {k + 1}: frame 2", s.advance_frame)
        timed(f"world {k + 1}: first draw (the renderer's kernels)", s.draw)
        timed(f"world {k + 1}: second draw", s.draw)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=("export", "window", "reload", "rebuild"))
    p.add_argument("scene", nargs="?", default=str(ROOT / "scenes" / "bench" / "block_100k.toml"))
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--height", type=int, default=540)
    p.add_argument("--video", action="store_true", help="export: also stream each frame into ffmpeg (H.264)")
    p.add_argument("--rebuild", action="store_true", help="reload: edit the seed too (new particles: a rebuild)")
    p.add_argument("--reset", action="store_true", help="reload: press r instead of editing the file")
    p.add_argument("--warm", type=int, default=2, help="reload: frames the window runs before the first edit")
    p.add_argument("--replace", nargs=2, action="append", default=[], metavar=("OLD", "NEW"),
                   help="reload: also replace the text OLD by NEW ({k}: the reload's number), e.g. "
                        "--replace 'count = 12000' 'count = 1300{k}' --replace 'radius = 0.02' 'radius = 0.021'")
    p.add_argument("--renderer", default="auto", choices=("ggui", "software", "auto"), help="window: the renderer")
    args = p.parse_args()
    {"export": export, "window": window, "reload": reload, "rebuild": rebuild}[args.what](args)


if __name__ == "__main__":
    main()
