"""Eq. 11's over-relaxation (``physics.contact_relaxation``, omega) over scenes and seeds, in one
process: the deepest overlaps and the rest they leave, then time.

    PYTHONPATH=. python bench/ab_relaxation.py SCENE [--omegas 1,1.2,1.4,1.6:2] [--seeds 3]
        [--jitter J] [--frames F]

An entry ``omega:tail`` runs the last ``tail`` sweeps of each step at omega 1
(``physics.contact_relaxation_tail``, the Gauss-Seidel tail); plain ``omega`` has none.

Per seed (the scene's own + 0 .. seeds-1; with ``--jitter J`` a block without jitter gets J, so
the seed moves its particles: ``bench/ab_visit_order.scene_text``) one World per omega, set
through ``World.reconfigure(contact_relaxation=..., contact_relaxation_tail=...)``; the Worlds
advance frame by frame in rotation (``bench/timing.rotate``), so the machine's load falls on all alike.  Printed per seed
and omega: the deepest overlap per frame (``contact_report()['penetration_frame_max']``, depth
/ r): worst, median and 90th percentile over the frames, the frames over 10 % r; the largest
mean overlap of a frame; the median ms/step and its ratio to the first omega of the seed; and
the largest kinetic energy of the last quarter of the frames over the run's peak (a pile's
rest).  cpu arch, the scene's precision.  docs/benchmarks.md, "Over-relaxed Eq. 11" and
"SOR with a Gauss-Seidel tail".
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--omegas", default="1,1.2,1.4")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jitter", type=float, default=0.0)
    ap.add_argument("--frames", type=int, default=0, help="0: the scene's")
    a = ap.parse_args()
    import numpy as np

    from ab_visit_order import seeded_scene
    from app.builder import build_world
    from sim import runtime
    from timing import rotate
    omegas = [(float(w.split(":")[0]), int(w.split(":")[1]) if ":" in w else 0) for w in a.omegas.split(",")]
    path = Path(a.scene)
    runs = []
    for seed in range(a.seeds):
        scene = seeded_scene(path, seed, a.jitter)
        if not runs:
            runtime.init("cpu", scene.meta.precision)
        for w, tail in omegas:
            world = build_world(scene)[0]
            world.reconfigure(contact_relaxation=w, contact_relaxation_tail=tail)
            runs.append((seed, f"{w}:{tail}" if tail else f"{w}", world))
    worlds = [w for _, _, w in runs]
    deep, mean, ke = ([[] for _ in runs] for _ in range(3))

    def after(k):
        world = worlds[k]
        report = world.contact_report()
        deep[k].append(report["penetration_frame_max"])
        mean[k].append(report["penetration_frame_mean"])
        n = world.state.count()
        v = world.state.particle_v.to_numpy()[:n].astype(np.float64)
        m = world.model.particle_mass.to_numpy()[:n].astype(np.float64)
        ke[k].append(0.5 * float(np.sum(m * np.sum(v * v, axis=1))))

    ms = rotate(worlds, scene.meta.substeps, a.frames or scene.meta.frames, after=after)
    first = {}
    for k, (seed, w, _) in enumerate(runs):
        d, e = np.asarray(deep[k]), np.asarray(ke[k])
        t = float(np.median(ms[k][1:]))
        first.setdefault(seed, t)
        rest = e[int(0.75 * len(e)):].max() / e.max() if e.max() > 0 else 0.0
        print(f"{path.name} seed+{seed} omega {w}: deepest per frame worst {d.max():.4f} median {np.median(d):.4f} "
              f"p90 {np.percentile(d, 90):.4f}, frames over 10 % r {int((d > 0.1).sum())} of {len(d)}; "
              f"largest frame mean {max(mean[k]):.4f}; {t:.2f} ms/step x{t / first[seed]:.3f}; "
              f"KE last quarter / peak {rest:.3g}", flush=True)
    print(f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
