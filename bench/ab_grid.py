"""A hashed grid's levels dense over the occupied box (default) against hashed cells only, in one process.

    PYTHONPATH=. python bench/ab_grid.py SCENE [--skip S] [--frames F]

Builds the scene's World twice; in one its grid is replaced by the same grid with
``box_budget=0`` (every level of a hashed grid hashed, as before 2026-12-23).  Both advance
``skip`` frames, then ``frames`` frames alternately, which World goes first swapping every frame.
Prints the median ms/step of each and their ratio, the levels the default grid scanned dense,
and whether the two states agree bit for bit (the grid is exact either way: the contact *set*
is the same, the buffer order may differ, and with it the rounding of the solve).  Only
scenes whose grid is hashed (its domain box at the cell floor exceeds the dense budget, or no
domain) differ.  cpu arch, the scene's precision.
"""
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import alternate, scene_frames_args, start_scene
    a = scene_frames_args()
    import numpy as np

    from app.builder import build_world
    from sim.broad_phase import Grid
    scene = start_scene(a.scene)
    sub = scene.meta.substeps
    worlds = [build_world(scene)[0] for _ in range(2)]
    g = worlds[0].grid
    if not g.hashed:
        sys.exit(f"{a.scene}: the grid is dense over the domain box; nothing to compare")
    bounded = worlds[0].cfg.has_domain
    worlds[0].grid = Grid(g.capacity, g.real, g.domain_min if bounded else None, g.domain_max if bounded else None,
                          cell_size_hint=g.cell_size_min, hashed=True, box_budget=0)
    dense = []
    times, same = alternate(worlds, sub, a.skip, a.frames,
                            each_frame=lambda: dense.append(worlds[1].grid.stats()["dense"]))
    hashed_ms, box_ms = (float(np.median(t)) for t in times)
    frames_dense = sum(d[0] for d in dense)
    print(f"{a.scene}: {worlds[0].capacity} particles, frames {a.skip + 2}-{a.skip + 1 + a.frames}: "
          f"hashed cells {hashed_ms:.2f} ms/step, dense over the occupied box {box_ms:.2f} ms/step, "
          f"ratio {box_ms / hashed_ms:.3f}; level 0 dense in {frames_dense}/{len(dense)} frames; "
          f"same bits: {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
