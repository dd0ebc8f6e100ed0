"""One Eq. 11 sweep of a scene's giant cluster: the slab order against the cluster order.

    PYTHONPATH=. python bench/bench_slabs.py [SCENE] [--frames F] [--threads T] [--repeats R]

Builds the World users run (app.builder, cpu, the scene's precision), runs ``frames`` frames
(default 9: the 100k block has landed), then times, in the same process and alternating,
8 sweeps of the contact operation in the slab order (``GaussSeidel.sweep_slabs``, sim.slabs)
and 8 in the cluster order with one thread per cluster (a second ``GaussSeidel`` without
slabs), and the slab order's build (``SlabOrder.build``).  Prints ms per sweep and the ratio
for each repeat: the ratio is what to compare (docs/benchmarks.md "The slab order").
"""
import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", nargs="?", default="scenes/bench/block_100k.toml")
    ap.add_argument("--frames", type=int, default=9)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    import taichi as ti

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    from sim.impulses import GaussSeidel
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision, threads=a.threads or None)
    w, _ = build_world(scene)
    w.advance(a.frames * scene.meta.substeps)
    s = w.solver
    gs, op = s.gauss_seidel, s.contact_impulses
    if gs.slabs is None:
        raise SystemExit("this runtime has no slab order (vulkan?)")
    plain = GaussSeidel(s.colouring, w.capacity, None)      # one thread per cluster
    st, mo, co, cl = w.state, w.model, w.contacts, w.clusters
    extra = s.no_collider_restitution
    for g in (gs, plain):
        g.mark_live(st, mo, co, cl, op.contact_impulse, w.h)
    gs.slabs_on[None] = 1
    plain.slabs_on[None] = 0

    def ms(fn, reps):
        fn()
        ti.sync()
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        ti.sync()
        return 1e3 * (time.perf_counter() - t) / reps

    sl = gs.slabs
    sl.build(st, mo, co, cl)
    start = sl.task_start.to_numpy()
    print(f"{a.scene}: {cl.contact_stored} contacts, largest cluster {int(cl.cluster_largest[None])} particles, "
          f"{int(sl.slabs[None])} slabs along axis {int(sl.frame[0])}, remainder {int(start[-1] - start[-2])}")
    for _ in range(a.repeats):
        slab = ms(lambda: [gs.sweep_slabs(op, st, mo, co, cl, extra) for _ in range(8)], 2) / 8
        cluster = ms(lambda: plain.sweep_clusters(op, False, st, mo, co, cl, extra, 8), 2) / 8
        print(f"per sweep: slab order {slab:.2f} ms, cluster order {cluster:.2f} ms, ratio {cluster / slab:.2f}")
    print(f"slab order build: {ms(lambda: sl.build(st, mo, co, cl), 4):.2f} ms")


if __name__ == "__main__":
    main()
