"""Another tree's grid (sim/broad_phase.py) against this tree's, in one process.

    PYTHONPATH=. python bench/ab_broad_phase.py BEFORE_TREE SCENE [--skip S] [--frames F]

Builds the scene's World twice; in the first its grid is replaced by BEFORE_TREE's ``Grid``
(loaded as a second module beside this tree's, with the same arguments), so the two differ in
the broad phase only.  Both advance ``skip`` frames, then ``frames`` frames alternately (the one
going first swapping every frame: ``bench/timing.alternate``).  Prints the median ms/step of each,
their ratio, and whether the two states agree bit for bit: a grid finds candidates, the narrow
phase's test decides the contacts, so an exact grid gives the same contact set (the buffer order
may differ).  Then the narrow phase alone on the last state, round-robin (``timed_together``): a
full detection from each grid, ms per call.  cpu arch, the scene's precision.
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from ab_features import load_module  # noqa: E402
from timing import ab_line, alternate, start_scene, timed_together  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("tree")
    ap.add_argument("scene")
    ap.add_argument("--skip", type=int, default=5)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=21)
    a = ap.parse_args()
    scene = start_scene(a.scene)
    from app.builder import build_world
    before = load_module(a.tree, "broad_phase")
    worlds = [build_world(scene)[0] for _ in range(2)]
    g, cfg = worlds[0].grid, worlds[0].cfg      # as the World builds it (sim.world)
    worlds[0].grid = before.Grid(g.capacity, g.real, cfg.domain_min, cfg.domain_max,
                                 cell_size_hint=g.cell_size_min)
    times, same = alternate(worlds, scene.meta.substeps, a.skip, a.frames)
    print(ab_line(a, ("before", "after"), times, same))

    # the narrow phase alone on one state: both grids built from the second World's state
    w = worlds[1]
    grids = {"before": worlds[0].grid, "after": w.grid}

    def detect(grid):
        def run():
            w.narrow.prepare(w.state, w.model, w.colliders, w.h, w.cfg.speculative_reach, w.cfg.speculative_shell)
            grid.build(w.state, w.model, w.h, w.margin, reach=w.narrow.particle_reach)
            w.narrow.detect(w.state, w.model, grid, w.colliders, w.contacts, w.h, w.cfg.ccd, w.margin,
                            reach=w.cfg.speculative_reach, shell=w.cfg.speculative_shell)
            w.contacts.pushed()          # waits for the device
        return run
    def build(grid):
        def run():
            grid.build(w.state, w.model, w.h, w.margin, reach=w.narrow.particle_reach)
            grid.particle_total[None]    # waits for the device
        return run
    res = timed_together({**{k: detect(v) for k, v in grids.items()},
                          **{"build " + k: build(v) for k, v in grids.items()}}, a.repeats)
    for what, (b, n) in (("grid build + full detection", ("before", "after")),
                         ("grid build alone", ("build before", "build after"))):
        tb, tn = res[b][1], res[n][1]
        print(f"{what} on the last state: before {tb:.3f} ms, after {tn:.3f} ms, ratio {tn / tb:.3f}; "
              f"{w.contact_last} contacts; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
