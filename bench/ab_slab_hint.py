"""The slab hint by contacts (default) against the hint by particles it replaced, in one process.

    PYTHONPATH=. python bench/ab_slab_hint.py SCENE [--skip S] [--frames F]

Builds the scene's World twice; the first keeps the hint of before 2026-12-24: the slab sweeps
(sim.slabs) launch while the last frame's largest cluster had more than ``BIG_CLUSTER / 12``
particles (12 contacts a particle at most), whether or not any cluster then held more than
``BIG_CLUSTER`` contacts, the only ones the slabs sweep.  The second uses the World's hint
(``note_most_contacts``: the most contacts of a cluster).  Both advance ``skip`` frames, then
``frames`` frames alternately (who goes first swapping every frame).  Prints the median
ms/step of each, their ratio, how often each launched the slab sweeps, and whether the states
agree bit for bit (they do while no cluster holds more than the threshold: the slab sweeps
then sweep nothing).  cpu arch, the scene's precision.
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))

OLD_CONTACTS_PER_PARTICLE = 12


def main() -> None:
    from timing import alternate, scene_frames_args, start_scene
    a = scene_frames_args()
    import numpy as np

    from app.builder import build_world
    scene = start_scene(a.scene)
    worlds = [build_world(scene)[0] for _ in range(2)]
    old = worlds[0].solver.gauss_seidel
    if not old.has_slabs:
        sys.exit(f"{a.scene}: this World has no slab order (solver mode, arch)")

    def by_particles(contacts, w=worlds[0], gs=old):
        largest = int(w.clusters.cluster_largest[None])     # one host read a frame
        if largest > 0:
            gs.use_slabs = largest * OLD_CONTACTS_PER_PARTICLE > gs.slabs.big_cluster

    old.note_most_contacts = by_particles
    on = [0, 0]

    def each_frame():
        for i, w in enumerate(worlds):
            on[i] += int(w.solver.gauss_seidel.use_slabs)

    times, same = alternate(worlds, scene.meta.substeps, a.skip, a.frames, each_frame=each_frame)
    old_ms, new_ms = (float(np.median(t)) for t in times)
    print(f"{a.scene}: {int(worlds[1].state.count())} particles live at the end, frames "
          f"{a.skip + 2}-{a.skip + 1 + a.frames}: hint by particles {old_ms:.2f} ms/step (slabs on "
          f"{on[0]} of {a.frames} frames), by contacts {new_ms:.2f} ms/step (on {on[1]}), ratio "
          f"{new_ms / old_ms:.3f}; same bits: {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
