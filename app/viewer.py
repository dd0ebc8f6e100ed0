"""Interactive GGUI window.  It shows the frames of the same software renderer the exporter
writes (``Session.draw``), so what you see is what you export.

Keys: space pause/resume, n single frame while paused, s screenshot, escape or q quit.
"""
from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path


@functools.lru_cache(maxsize=None)
def vulkan_available() -> bool:
    """Whether a Vulkan device starts here (probed in a subprocess: a broken driver can abort)."""
    code = ("import taichi as ti; ti.init(arch=ti.vulkan, log_level=ti.ERROR);"
            "import sys; sys.exit(0 if ti.lang.impl.current_cfg().arch == ti.vulkan else 7)")
    try:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def run_viewer(scene, arch=None, precision=None, threads=None, frames=None, session=None) -> int:
    import taichi as ti

    from .session import Session
    if session is None:       # ``session``: one already built (sandbox live attaches its driver first)
        session = Session(scene, arch=arch, precision=precision, threads=threads)
    r = session.renderer
    window = ti.ui.Window(f"particle-sandbox - {scene.meta.name}", (r.width, r.height), vsync=True)
    canvas = window.get_canvas()
    paused = False
    shot = 0
    while window.running:
        step_once = False
        for e in window.get_events(ti.ui.PRESS):
            if e.key in (ti.ui.ESCAPE, "q"):
                window.running = False
            elif e.key == ti.ui.SPACE:
                paused = not paused
            elif e.key == "n":
                step_once = True
            elif e.key == "s":
                out = Path(f"{scene.path.stem}_shot_{shot:03d}.png")
                import imageio.v3 as iio
                iio.imwrite(out, session.draw())
                print(f"saved {out}", file=sys.stderr)
                shot += 1
        if not window.running:
            break
        if not paused or step_once:
            session.advance_frame()
        session.draw()
        canvas.set_image(r.image)
        window.show()
        if frames is not None and session.frame_index >= frames:
            break
    window.destroy()
    return 0
