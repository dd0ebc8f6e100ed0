"""The incremental recheck (default) against a full detection at every recheck, in one process.

    PYTHONPATH=. python bench/ab_recheck.py SCENE [--skip S] [--frames F] [--passes P]

Builds the scene's World twice, one with ``incremental_recheck = False`` (every recheck pass
detects all pairs again, as before 2026-12-24).  Both advance ``skip`` frames, then ``frames``
frames alternately, which World goes first swapping every frame.  Prints the median ms/step
of each and their ratio, the collision passes a step, the detection's share, and whether the
two states agree bit for bit (the contact *set* is the same, tests/test_recheck.py; the
kept contacts come first in the buffer, so the solve's sweeps may round differently).  Only
scenes with more than one collision pass a step differ (``--passes``: set both Worlds'
``collision_passes``, e.g. 8 under gravity where the scene takes 1).  cpu arch, the scene's
precision.
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import alternate, scene_frames_args, start_scene
    a = scene_frames_args(passes=True)
    import numpy as np

    from app.builder import build_world
    scene = start_scene(a.scene)
    sub = scene.meta.substeps
    worlds = [build_world(scene)[0] for _ in range(2)]
    if a.passes:
        for w in worlds:
            w.reconfigure(collision_passes=a.passes)
    if worlds[0].cfg.passes() < 2:
        sys.exit(f"{a.scene}: one collision pass a step (physics.collision_passes): nothing to compare")
    worlds[0].reconfigure(incremental_recheck=False)
    times, same = alternate(worlds, sub, a.skip, a.frames)
    full_ms, inc_ms = (float(np.median(t)) for t in times)
    live = int(worlds[1].state.count())
    per_step = worlds[1].contact_report()["collision_passes"] / max(1, worlds[1].step_index)
    print(f"{a.scene}: {live} particles live at the end, frames {a.skip + 2}-{a.skip + 1 + a.frames}: "
          f"full rechecks {full_ms:.2f} ms/step, incremental {inc_ms:.2f} ms/step, ratio {inc_ms / full_ms:.3f}; "
          f"{per_step:.2f} collision passes a step over the run; same bits: {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
