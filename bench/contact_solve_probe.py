"""How far a step's Eq. 11 solve is from converged, and what other sweep schemes would leave.

    PYTHONPATH=. python bench/contact_solve_probe.py SCENE --frame F [--sweeps 8,16,32,64] [--orders]

Runs the scene's World (cpu, the scene's precision) to frame F, then in the next step copies the
contact stage's problem as its sweeps would start it (velocities after the warm start, the
warm-started accumulated impulses, the contacts and their key order) and solves it again in
numpy (float64), one contact after another as ``sim.impulses.ContactImpulses._update`` does:

    lambda_k <- max(lambda_k + (target_k - v_ab.n) / (w_a + w_b), 0),   target_k = -max(gap_k, 0) / h

Prints, after K sweeps, the approach each contact is left with beyond its target, in radii per
step, ``max(target - v_ab.n, 0) h / r`` (max, 99.9th percentile, mean), for

* ``pgs``: the World's projected Gauss-Seidel in key order (the contact stage's);
* ``nncg``: the same sweeps with the nonsmooth nonlinear conjugate gradient step between them
  (Silcowitz, Niebe, Erleben, "A nonsmooth nonlinear conjugate gradient method for interactive
  contact force problems", The Visual Computer 2010): d_k = lambda after sweep k minus before,
  beta = |d_k|^2 / |d_{k-1}|^2, restart (p = d_k) when beta > 1, else lambda <- max(lambda + beta p, 0)
  with the velocities following, p <- beta p + d_k;

and with ``--orders`` plain sweeps in other orders (bottom-up, along x, random, cells) and
symmetric sweeps (every other one reversed).  Then the contacts left approaching fastest after
the World's sweep count.  The push-out removes at most 0.01 r a step (``max_push_speed``), so a
contact left approaching faster than that deepens.  A probe, not a test: the World is not changed.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import start_scene  # noqa: E402


def capture(scene, frame: int) -> dict:
    """The contact stage's problem of the first step after ``frame`` frames."""
    from app.builder import build_world
    w, _ = build_world(scene)
    for _ in range(frame):
        w.advance(scene.meta.substeps)
    gs, op, got = w.solver.gauss_seidel, w.solver.contact_impulses, {}
    sweep = gs.sweep

    def probe(o, mode, iterations, state, model, contacts, clusters, extra, gathered=False):
        if o is op and not got:
            m = clusters.contact_stored
            got.update(v=state.particle_v.to_numpy(), x=state.particle_x.to_numpy(),
                       w=model.particle_inv_mass.to_numpy(), a=contacts.contact_a.to_numpy()[:m],
                       b=contacts.contact_b.to_numpy()[:m], n=contacts.contact_normal.to_numpy()[:m],
                       gap=contacts.contact_gap.to_numpy()[:m], lam=op.contact_impulse.to_numpy()[:m],
                       order=clusters.contact_order.to_numpy()[:m], clusters=int(clusters.cluster_count[None]),
                       h=w.h, r=w.min_radius, iterations=int(iterations))
        return sweep(o, mode, iterations, state, model, contacts, clusters, extra, gathered)
    gs.sweep = probe
    w.step()
    return got


class Problem:
    def __init__(self, d: dict):
        self.d = d
        self.v0 = d["v"].astype(np.float64)
        self.a, self.b = d["a"].astype(np.int64), d["b"].astype(np.int64)
        self.n = d["n"].astype(np.float64)
        W = d["w"].astype(np.float64)
        self.wa = W[self.a]
        self.wb = np.where(self.b >= 0, W[np.maximum(self.b, 0)], 0.0)
        self.h, self.r = float(d["h"]), float(d["r"])
        self.target = -np.maximum(d["gap"].astype(np.float64), 0.0) / self.h
        self.den = self.wa + self.wb
        self.lam0 = d["lam"].astype(np.float64)

    def left(self, V) -> np.ndarray:
        """Approach beyond the target after a solve, r per step."""
        vb = np.where((self.b >= 0)[:, None], V[np.maximum(self.b, 0)], 0.0)
        vn = np.einsum("ij,ij->i", V[self.a] - vb, self.n)
        return np.maximum(self.target - vn, 0.0) * self.h / self.r

    def sweep(self, V: list, lam: list, order) -> None:
        A, B, N, T, D = self._lists
        WA, WB = self._w
        for k in order:
            if D[k] <= 0:
                continue
            va = V[A[k]]
            nx, ny, nz = N[k]
            vn = va[0] * nx + va[1] * ny + va[2] * nz
            if B[k] >= 0:
                vb = V[B[k]]
                vn -= vb[0] * nx + vb[1] * ny + vb[2] * nz
            new = max(lam[k] + (T[k] - vn) / D[k], 0.0)
            dj = new - lam[k]
            if dj != 0.0:
                s = dj * WA[k]
                va[0] += s * nx
                va[1] += s * ny
                va[2] += s * nz
                if B[k] >= 0:
                    s = dj * WB[k]
                    vb[0] -= s * nx
                    vb[1] -= s * ny
                    vb[2] -= s * nz
            lam[k] = new

    def solve(self, sweeps: int, order, nncg: bool = False, symmetric: bool = False, at=()):
        """Velocities and impulses after ``sweeps`` sweeps; the approach left after each in ``at``."""
        self._lists = (self.a.tolist(), self.b.tolist(), self.n.tolist(), self.target.tolist(), self.den.tolist())
        self._w = (self.wa.tolist(), self.wb.tolist())
        forward = [int(k) for k in order]
        backward = forward[::-1]
        V = [list(q) for q in self.v0.tolist()]
        lam = self.lam0.tolist()
        p, previous, rows = None, None, {}
        for s in range(sweeps):
            before = np.array(lam)
            self.sweep(V, lam, backward if symmetric and s % 2 else forward)
            after = np.array(lam)
            d = after - before
            if nncg and s < sweeps - 1:        # never after the last sweep: it ends projected
                norm = float(d @ d)
                beta = norm / previous if previous else 2.0
                if p is None or beta > 1.0:
                    p = d.copy()               # restart
                else:
                    moved = np.maximum(after + beta * p, 0.0)
                    dl = moved - after
                    Va = np.array(V)
                    f = dl[:, None] * self.n
                    np.add.at(Va, self.a, self.wa[:, None] * f)
                    on = self.b >= 0
                    np.add.at(Va, self.b[on], -(self.wb[on, None] * f[on]))
                    V = [list(q) for q in Va.tolist()]
                    lam = moved.tolist()
                    p = beta * p + d
                previous = norm
            if s + 1 in at:
                rows[s + 1] = self.left(np.array(V))
        return np.array(V), np.array(lam), rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--frame", type=int, required=True)
    ap.add_argument("--sweeps", default="8,16,32,64")
    ap.add_argument("--orders", action="store_true")
    a = ap.parse_args()
    counts = sorted(int(s) for s in a.sweeps.split(","))
    d = capture(start_scene(a.scene), a.frame)
    if not d:
        sys.exit(f"{a.scene}: no contact solve in the step after frame {a.frame}")
    pb = Problem(d)
    print(f"{a.scene}, step after frame {a.frame}: {len(pb.a)} contacts, {d['clusters']} clusters, "
          f"{d['iterations']} sweeps in the World; left after the warm start: max {pb.left(pb.v0).max():.4f} r/step")
    print("| scheme | sweeps | left, max (r/step) | 99.9th pct | mean |\n|---|---:|---:|---:|---:|")
    for name, nncg in (("pgs", False), ("nncg", True)):
        for k, left in pb.solve(counts[-1], d["order"], nncg=nncg, at=counts)[2].items():
            print(f"| {name} | {k} | {left.max():.4f} | {np.percentile(left, 99.9):.5f} | {left.mean():.6f} |")
    if a.orders:
        x = d["x"].astype(np.float64)
        xb = np.where((pb.b >= 0)[:, None], x[np.maximum(pb.b, 0)], x[pb.a])
        mid = 0.5 * (x[pb.a] + xb)
        cell = np.floor(mid / (4 * pb.r))
        orders = {"key (the World's)": d["order"], "bottom-up": np.argsort(mid[:, 1], kind="stable"),
                  "along x": np.argsort(mid[:, 0], kind="stable"),
                  "random": np.random.default_rng(0).permutation(len(pb.a)),
                  "cells of 4 r": np.lexsort((cell[:, 2], cell[:, 0], cell[:, 1]))}
        print("\n| order | symmetric | " + " | ".join(f"left after {k}" for k in counts) + " |")
        print("|---|---|" + "---:|" * len(counts))
        for name, order in orders.items():
            for symmetric in (False, True):
                rows = pb.solve(counts[-1], order, symmetric=symmetric, at=counts)[2]
                print(f"| {name} | {'yes' if symmetric else 'no'} | " + " | ".join(f"{rows[k].max():.4f}" for k in counts) + " |")
    V, lam, _ = pb.solve(d["iterations"], d["order"])
    left = pb.left(V)
    x, v0 = d["x"], d["v"]
    print(f"\nleft after the World's {d['iterations']} sweeps, the fastest (height y, speeds before the stage):")
    for k in np.argsort(-left)[:10]:
        a_, b_ = pb.a[k], pb.b[k]
        yb = f"{x[b_, 1]:.3f}" if b_ >= 0 else "wall"
        print(f"  {left[k]:.4f} r/step: {a_}-{b_}, y {x[a_, 1]:.3f} / {yb}, gap {d['gap'][k] / pb.r:+.3f} r, "
              f"impulse {lam[k]:.3g} (warm {pb.lam0[k]:.3g}), |v| {np.linalg.norm(v0[a_]):.2f} / "
              f"{np.linalg.norm(v0[b_]) if b_ >= 0 else 0.0:.2f} m/s")
    fast = left > 0.01
    low = x[pb.a, 1].min() + 0.5 * pb.r        # the bottom layer: within 0.5 r of the lowest centre
    print(f"contacts left approaching > 0.01 r/step (the push-out's cap): {int(fast.sum())}, "
          f"of them in the bottom layer: {int((fast & (x[pb.a, 1] < low)).sum())}")


if __name__ == "__main__":
    main()
