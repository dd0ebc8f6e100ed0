"""A giant cluster's Eq. 11 sweeps on one thread: what limits them, and what a sweep order buys.

    PYTHONPATH=. python bench/bench_sweep_order.py [SCENE] [--frames F] [--sweeps S] [--repeats R]

Builds the World users run (app.builder, cpu, the scene's precision), runs ``frames`` frames
(default: fountain, 120: the pool is one cluster of ~9k particles and ~38k contacts), takes
the cluster with the most contacts of the last step, and copies its contacts, velocities
and inverse masses (and the warm-start impulses the World held) into fields of this
script.  Then it times ``sweeps`` serial sweeps of Eq. 11 (sim.impulses ``ContactImpulses``:
``j_new = max(j + (-max(gap, 0)/h - v_ab.n) / (w_a + w_b), 0)``) over that cluster, from the
same start each repeat, in these orders and layouts:

* ``key, indirect``: key order, each contact's fields read through ``contact_order`` from
  the detection's buffer (the World's sweep of a cluster under ``PACKED_MIN`` contacts, and
  of every cluster before 2026-12-24);
* ``key, packed``: the same order, the fields gathered into sweep order first;
* ``streams S, packed``: S interleaved runs of the key order (contact t*S + s of the visit
  is key-order contact s*q + t, q = ceil(L / S)), so that consecutive updates rarely share a
  particle (S = 4: what the World's ``PackedClusters`` does for a big cluster);
* ``streams S, packed, 1/(w_a + w_b)``: also the division replaced by a stored reciprocal.

and prints the median ms, ns per contact update, and the complementarity residual after the
sweeps, max and mean over the cluster's contacts of |min((w_a + w_b) j, v_ab.n + max(gap, 0)/h)|
[m/s] (0 for an exact solution of the contact problem: j >= 0, the gap's velocity bound holds,
and one of the two is tight), computed in numpy in f64 from the swept state: an order is
worth as much as it converges per unit of time (issue 9 item 4), not by its speed alone.
"""
import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def _residual(d, lo_order, v, imp, h):
    """max and mean complementarity residual of the cluster's contacts (numpy, f64)."""
    import numpy as np
    k = lo_order
    a, b = d["a"][k], d["b"][k]
    n = d["normal"][k].astype(np.float64)
    vb = np.where((b >= 0)[:, None], v[np.maximum(b, 0)], 0.0)
    vn = ((v[a] - vb) * n).sum(axis=1)
    wa = d["w"][a]
    wb = np.where(b >= 0, d["w"][np.maximum(b, 0)], 0.0)
    r = np.abs(np.minimum((wa + wb) * imp, vn + np.maximum(d["gap"][k], 0.0) / h))
    return float(r.max()), float(r.mean())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", nargs="?", default="scenes/fountain.toml")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--sweeps", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=9)
    a = ap.parse_args()
    import numpy as np
    import taichi as ti

    from app.builder import build_world
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(a.scene)
    runtime.init("cpu", scene.meta.precision)
    w, _ = build_world(scene)
    w.advance(a.frames * scene.meta.substeps)
    w.step()
    co, cl = w.contacts, w.clusters
    m, n_p = int(cl.contact_stored), int(w.state.count())
    d = {"a": co.contact_a.to_numpy()[:m], "b": co.contact_b.to_numpy()[:m],
         "normal": co.contact_normal.to_numpy()[:m], "gap": co.contact_gap.to_numpy()[:m],
         "w": w.model.particle_inv_mass.to_numpy()[:n_p].astype(np.float64)}
    order = cl.contact_order.to_numpy()[:m]
    start = cl.cluster_start.to_numpy()[: int(cl.cluster_count[None]) + 1]
    big = int(np.argmax(np.diff(start)))
    lo, hi = int(start[big]), int(start[big + 1])
    L = hi - lo
    v0 = w.state.particle_v.to_numpy()[:n_p]
    imp0 = w.solver.contact_impulses.contact_impulse.to_numpy()[:m]
    real = w.model.particle_inv_mass.dtype
    h = float(w.h)
    print(f"{a.scene}, frame {a.frames + 1}: {n_p} particles, {m} contacts; the largest cluster "
          f"{L} contacts; {a.sweeps} sweeps of Eq. 11, one thread, {real}")

    # the World's layout: buffer-indexed fields, the key order through ``order``
    A, B, G, I = (ti.field(ti.i32, m), ti.field(ti.i32, m), ti.field(real, m), ti.field(real, m))
    N = ti.Vector.field(3, real, m)
    O = ti.field(ti.i32, L)
    V, W = ti.Vector.field(3, real, n_p), ti.field(real, n_p)
    fp = np.float32 if real == ti.f32 else np.float64
    for f, x in ((A, d["a"]), (B, d["b"]), (G, d["gap"]), (N, d["normal"]), (W, d["w"].astype(fp))):
        f.from_numpy(x)
    O.from_numpy(order[lo:hi])
    # packed: the cluster's contacts gathered in a visit order
    PA, PB, PG, PI, PK = (ti.field(ti.i32, L), ti.field(ti.i32, L), ti.field(real, L), ti.field(real, L),
                          ti.field(real, L))
    PN, PW = ti.Vector.field(3, real, L), ti.Vector.field(2, real, L)

    @ti.kernel
    def indirect(sweeps: ti.i32):
        ti.loop_config(serialize=True)
        for _ in range(1):
            for s in range(sweeps):
                for j in range(L):
                    k = O[j]
                    ia, ib, nk, gap = A[k], B[k], N[k], G[k]
                    wa, va = W[ia], V[ia]
                    wb = ti.cast(0.0, real)
                    vb = ti.Vector.zero(real, 3)
                    if ib >= 0:
                        wb, vb = W[ib], V[ib]
                    if wa + wb > 0:
                        vn = (va - vb).dot(nk)
                        old = I[k]
                        new = ti.max(old + (-ti.max(gap, 0.0) / h - vn) / (wa + wb), 0.0)
                        dj = new - old
                        I[k] = new
                        V[ia] = va + (dj * wa) * nk
                        if ib >= 0:
                            V[ib] = vb - (dj * wb) * nk

    @ti.kernel
    def packed(sweeps: ti.i32, reciprocal: ti.template()):
        ti.loop_config(serialize=True)
        for _ in range(1):
            for s in range(sweeps):
                for j in range(L):
                    ia, ib, nk, gap, wab = PA[j], PB[j], PN[j], PG[j], PW[j]
                    va = V[ia]
                    vb = ti.Vector.zero(real, 3)
                    if ib >= 0:
                        vb = V[ib]
                    if wab[0] + wab[1] > 0:
                        vn = (va - vb).dot(nk)
                        old = PI[j]
                        new = ti.cast(0.0, real)
                        if ti.static(reciprocal):
                            new = ti.max(old + (-ti.max(gap, 0.0) / h - vn) * PK[j], 0.0)
                        else:
                            new = ti.max(old + (-ti.max(gap, 0.0) / h - vn) / (wab[0] + wab[1]), 0.0)
                        dj = new - old
                        PI[j] = new
                        V[ia] = va + (dj * wab[0]) * nk
                        if ib >= 0:
                            V[ib] = vb - (dj * wab[1]) * nk

    def visit(streams):
        """Positions in the key order, in the order the sweep visits them."""
        q = -(-L // streams)
        t = np.arange(L)
        return np.argsort((t % q) * streams + t // q, kind="stable")

    def load(perm):
        k = order[lo:hi][perm]
        b = d["b"][k]
        wa, wb = d["w"][d["a"][k]], np.where(b >= 0, d["w"][np.maximum(b, 0)], 0.0)
        PA.from_numpy(d["a"][k])
        PB.from_numpy(b)
        PN.from_numpy(d["normal"][k])
        PG.from_numpy(d["gap"][k])
        PW.from_numpy(np.stack([wa, wb], 1).astype(fp))
        PK.from_numpy(np.where(wa + wb > 0, 1.0 / np.where(wa + wb > 0, wa + wb, 1.0), 0.0).astype(fp))
        return k

    def run(fn, reset):
        times = []
        for _ in range(a.repeats + 1):
            V.from_numpy(v0)
            reset()
            ti.sync()
            t = time.perf_counter()
            fn()
            ti.sync()
            times.append(time.perf_counter() - t)
        return 1e3 * float(np.median(times[1:]))

    def row(name, ms, k, imp):
        rmax, rmean = _residual(d, k, V.to_numpy().astype(np.float64), imp.astype(np.float64), h)
        print(f"  {name:34s} {ms:7.2f} ms  {1e6 * ms / (a.sweeps * L):6.1f} ns/update  "
              f"residual max {rmax:.3e} mean {rmean:.3e} m/s")

    ms = run(lambda: indirect(a.sweeps), lambda: I.from_numpy(imp0))
    row("key, indirect", ms, order[lo:hi], I.to_numpy()[order[lo:hi]])
    for streams in (1, 2, 4, 8):
        k = load(visit(streams))
        for reciprocal in (False, True):
            ms = run(lambda: packed(a.sweeps, reciprocal), lambda: PI.from_numpy(imp0[k]))
            name = ("key" if streams == 1 else f"streams {streams}") + ", packed" + (", 1/(w_a + w_b)" if reciprocal else "")
            row(name, ms, k, PI.to_numpy())
    print(f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
