"""Reference pair finders: brute force (numpy sequential, Taichi parallel) and the paper's
forward-link structure "swap-NStack 2000" (Transue & Steinmetz, §5).

These are the oracles the grid (``sim.broad_phase``) and the narrow phase
(``sim.narrow_phase``) are tested against, and the baselines ``bench/bench_detection.py``
times.  All of them are O(n^2).

Predicates (the same ones the fast path uses):

* candidate:   |m_a - m_b| <= e_a + e_b,  m = x + h (v - c) / 2,
               e = r + h |v - c| / 2 + margin / 2 + 16 eps (|x| + h |v - c|)    (broad phase;
               c: ``grid_frame``, eps of float64)
* contact:     gap + h min(0, (v_a - v_b) . n) <= margin,
               gap = |x_a - x_b| - r_a - r_b,  n = (x_a - x_b) / |x_a - x_b|   (speculative)
"""

import numpy as np
import taichi as ti

from .runtime import data_oriented


def _chunks(n: int, size: int = 2048):
    for s in range(0, n, size):
        yield s, min(n, s + size)


def grid_frame(v) -> np.ndarray:
    """The broad phase's frame velocity c: 0 or the per-axis mid-range of v, whichever gives
    the smaller sum of |v - c| (``sim.broad_phase``, "Frame")."""
    v = np.asarray(v, np.float64).reshape(-1, 3)
    if len(v) == 0:
        return np.zeros(3)
    mid = 0.5 * (v.min(axis=0) + v.max(axis=0))
    return mid if np.linalg.norm(v - mid, axis=1).sum() < np.linalg.norm(v, axis=1).sum() else np.zeros(3)


def brute_force_candidate_pairs(x, radius, v=None, h: float = 0.0, margin: float = 0.0) -> np.ndarray:
    """All pairs a < b with |m_a - m_b| <= e_a + e_b (module docstring; numpy float64, O(n^2)
    in row blocks)."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    n = len(x)
    v = np.zeros_like(x) if v is None else np.asarray(v, np.float64).reshape(-1, 3)
    u = h * (v - grid_frame(v))
    s_u = np.linalg.norm(u, axis=1)
    m = x + 0.5 * u
    e = (np.asarray(radius, np.float64).reshape(-1) + 0.5 * s_u + 0.5 * margin
         + 16 * 2.0 ** -52 * (np.linalg.norm(x, axis=1) + s_u))
    out = []
    for s, t in _chunks(n):
        dist = np.linalg.norm(m[s:t, None, :] - m[None, :, :], axis=2)
        ok = dist <= e[s:t, None] + e[None, :]
        ia, ib = np.nonzero(ok)
        ia = ia + s
        keep = ib > ia
        out.append(np.stack([ia[keep], ib[keep]], 1))
    return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


def brute_force_contact_pairs(x, radius, v=None, h: float = 0.0, margin: float = 0.0) -> np.ndarray:
    """All pairs a < b satisfying the speculative contact predicate (numpy float64)."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    n = len(x)
    v = np.zeros_like(x) if v is None else np.asarray(v, np.float64).reshape(-1, 3)
    r = np.asarray(radius, np.float64).reshape(-1)
    out = []
    for s, t in _chunks(n):
        p = x[s:t, None, :] - x[None, :, :]
        dist = np.linalg.norm(p, axis=2)
        gap = dist - r[s:t, None] - r[None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm = p / np.where(dist > 0, dist, 1.0)[..., None]
        vn = np.einsum("ijk,ijk->ij", v[s:t, None, :] - v[None, :, :], nrm)
        ok = gap + h * np.minimum(0.0, vn) <= margin
        ia, ib = np.nonzero(ok)
        ia = ia + s
        keep = ib > ia
        out.append(np.stack([ia[keep], ib[keep]], 1))
    return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


def swap_nstack_2000(x, radius, epsilon: float = 0.0) -> np.ndarray:
    """The paper's forward-link structure (§5, "swap-NStack 2000"), sequential, as printed:

        For i:N         A[i].Collide = -1
        For i:N-1
          For j=i+1:N-1
            If Collides(A[i], A[j])  A[i].Collide = j

    One ``Collide`` index per particle; every later colliding j overwrites it, so the link
    keeps the *last* j (the text says "first"; the pseudo-code keeps the last).  This is the
    paper's baseline, kept for comparison only: a particle touching two others that do not
    touch each other keeps one link and loses the other contact — the project's narrow
    phase keeps every pair instead.  ``Collides`` = overlap within ``epsilon``.
    """
    x = np.asarray(x, np.float64).reshape(-1, 3)
    r = np.asarray(radius, np.float64).reshape(-1)
    n = len(x)
    collide = np.full(n, -1, np.int64)
    for i in range(n - 1):
        d = np.linalg.norm(x[i + 1:] - x[i], axis=1) - r[i + 1:] - r[i]
        hit = np.nonzero(d <= epsilon)[0]
        if len(hit):
            collide[i] = i + 1 + hit[-1]
    return collide


def forward_link_pairs(collide: np.ndarray) -> np.ndarray:
    """The pairs a forward-link array represents: (i, Collide[i]) where Collide[i] >= 0."""
    collide = np.asarray(collide).reshape(-1)
    i = np.nonzero(collide >= 0)[0]
    return np.stack([i, collide[i]], 1).astype(np.int64)


@data_oriented
class BruteForcePairs:
    """Parallel Taichi brute force (O(n^2): outer loop parallel, inner loop serial).

    ``contact_pairs`` uses the same speculative contact predicate as the narrow phase;
    ``forward_links`` is the paper's swap-NStack 2000 in parallel (one OpenMP-style loop
    over i), the baseline its 90.66 ms / 10k particles figure refers to.
    """

    def __init__(self, capacity: int, pair_capacity: int, real):
        self.capacity = int(capacity)
        self.pair_capacity = int(pair_capacity)
        self.real = real
        self.pair_a = ti.field(ti.i32, self.pair_capacity)
        self.pair_b = ti.field(ti.i32, self.pair_capacity)
        self.pair_count = ti.field(ti.i32, ())
        self.particle_collide = ti.field(ti.i32, self.capacity)   # paper's A[i].Collide

    @ti.kernel
    def _pairs_kernel(self, x: ti.template(), v: ti.template(), radius: ti.template(),
                      count: ti.template(), h: ti.f64, margin: ti.f64):
        hh = ti.cast(h, self.real)
        mm = ti.cast(margin, self.real)
        n = count[None]
        for i in range(n):
            for j in range(i + 1, n):
                p = x[i] - x[j]
                dist = p.norm()
                gap = dist - radius[i] - radius[j]
                nrm = p / ti.max(dist, 1e-30)
                vn = (v[i] - v[j]).dot(nrm)
                if gap + hh * ti.min(0.0, vn) <= mm:
                    k = ti.atomic_add(self.pair_count[None], 1)
                    if k < self.pair_capacity:
                        self.pair_a[k] = i
                        self.pair_b[k] = j

    @ti.kernel
    def _links_kernel(self, x: ti.template(), radius: ti.template(), count: ti.template(),
                      epsilon: ti.f64):
        eps = ti.cast(epsilon, self.real)
        n = count[None]
        for i in range(n):
            link = -1
            for j in range(i + 1, n):
                if (x[i] - x[j]).norm() - radius[i] - radius[j] <= eps:
                    link = j
            self.particle_collide[i] = link

    def contact_pairs(self, state, model, h: float = 0.0, margin: float = 0.0) -> int:
        """Fill pair_a/pair_b; returns the pair count (may exceed pair_capacity: overflow)."""
        self.pair_count[None] = 0
        self._pairs_kernel(state.particle_x, state.particle_v, model.particle_radius,
                           state.particle_count, float(h), float(margin))
        return int(self.pair_count[None])

    def pairs(self) -> np.ndarray:
        m = min(int(self.pair_count[None]), self.pair_capacity)
        return np.stack([self.pair_a.to_numpy()[:m], self.pair_b.to_numpy()[:m]], 1).astype(np.int64)

    def forward_links(self, state, model, epsilon: float = 0.0) -> None:
        self._links_kernel(state.particle_x, model.particle_radius, state.particle_count, float(epsilon))
