"""The shock pass's projection stopping at a sweep that moves nothing (``ShockPass.stop_early``)
against all ``LOCAL_SWEEPS`` sweeps a particle, in one process.

    PYTHONPATH=. python bench/ab_shock_stop.py SCENE [--skip S] [--frames F]

Builds the scene's World twice; the first projects every particle onto its supports with all
``sim.shock.LOCAL_SWEEPS`` sweeps (as before), the second stops a particle's projection at the
first sweep that moves nothing (the next would read the same values: the same bits, checked at
the end).  Both advance ``skip`` frames, then ``frames`` frames alternately
(``bench/timing.alternate``).  Prints the median ms of the shock pass itself (timed between two
``ti.sync()``: the pass is ~5-15 % of a step, less than this host's noise on whole steps) and of
the whole step of each, and their ratios.  cpu arch, the scene's precision; scenes under gravity
(the shock pass runs there only).
"""
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    import numpy as np
    import taichi as ti
    from timing import ab_line, alternate, scene_frames_args, start_scene

    from app.builder import build_world
    a = scene_frames_args()
    scene = start_scene(a.scene)
    worlds = [build_world(scene)[0] for _ in range(2)]
    if worlds[0].shock is None:
        sys.exit(f"{a.scene}: no shock pass (no gravity, or physics.shock_propagation = false)")
    worlds[0].shock.stop_early = False      # compiled in: set before the first step
    passes = ([], [])
    for k, w in enumerate(worlds):
        def timed(*args, _run=w.shock.velocities, _out=passes[k], **kw):
            ti.sync()
            t = time.perf_counter()
            _run(*args, **kw)
            ti.sync()
            _out.append((time.perf_counter() - t) * 1e3)
        w.shock.velocities = timed
    times, same = alternate(worlds, scene.meta.substeps, a.skip, a.frames)
    n = a.frames * scene.meta.substeps
    full, early = (float(np.median(p[-n:])) for p in passes)
    print(ab_line(a, ("all sweeps", "stop at a sweep that moves nothing"), times, same,
                  f", {int(worlds[0].state.count())} particles; the shock pass {full:.2f} against "
                  f"{early:.2f} ms ({early / full:.3f}); whole steps"))


if __name__ == "__main__":
    main()
