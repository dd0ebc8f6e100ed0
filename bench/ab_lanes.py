"""Slabs swept several at once (``sim.slabs.LANES``) against one after another, in one process.

    PYTHONPATH=. python bench/ab_lanes.py SCENE [--skip S] [--frames F] [--lanes L]

Builds the scene's World twice; the first sweeps each worker's slabs one after another
(lanes 1, as before), the second ``L`` at a time (default ``sim.slabs.LANES``).  Slabs of one
parity share no particle, so both give the same bits (checked at the end), and the step times
compare the same work.  Both advance ``skip`` frames, then ``frames`` frames alternately
(``bench/timing.alternate``).  Prints the median ms/step of each and their ratio.  cpu arch,
the scene's precision.  Only scenes with a cluster of more than ``sim.slabs.BIG_CLUSTER``
contacts sweep slabs (a landed 100k block, a dam break).
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import ab_line, alternate, start_scene

    from app.builder import build_world
    from sim import slabs
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--skip", type=int, default=5)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--lanes", type=int, default=slabs.LANES)
    a = ap.parse_args()
    scene = start_scene(a.scene)
    lanes = (1, a.lanes)
    worlds = [build_world(scene)[0] for _ in lanes]

    def use(k):     # the solver is rebuilt where the contact buffer grows: set it every frame
        worlds[k].solver.gauss_seidel.lanes = lanes[k]
    times, same = alternate(worlds, scene.meta.substeps, a.skip, a.frames, before=use)
    print(ab_line(a, ("lanes 1", f"lanes {a.lanes}"), times, same, f", {int(worlds[0].state.count())} particles"))


if __name__ == "__main__":
    main()
