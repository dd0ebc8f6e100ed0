"""Test-only stepping loop: gravity, brute-force speculative contacts, clusters, solvers.

Lets the solver tests simulate small scenes without the World.  Per substep h:

1. ``v += h g``; ``v_impact = v``;
2. contacts from numpy (a k-d tree over the particles, then exact tests): a particle pair,
   or a particle and one of the six walls of the AABB (collider 0), is a contact when its
   gap at the step start can close within the step, ``gap <= margin + h max(0, -v_ab.n)``
   (speculative contacts, the narrow phase's convention in ``sim/contacts.py``); its toi
   is ``gap / (-h v_ab.n)`` clamped to [0, 1] when it approaches with a positive gap,
   else 0; the buffer order is shuffled when ``shuffle_seed`` is given (the narrow phase's
   atomic pushes give no order);
3. ``Clusters.build``; ``solve_collisions``; ``solve_contacts``;
4. ``x_end = x + h (s v_impact + (1 - s) v)``, ``s = particle_impact_toi``.

Host round trips every step: fine for the few hundred particles of a test, never for the
World.  Not part of the package.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def load_contacts(contacts, a, b, normal, gap, toi) -> None:
    """Write contacts [0, m) into a ``Contacts`` buffer (normals normalised)."""
    m = len(a)
    cap = contacts.capacity
    assert m <= cap
    np_real = _np_real(contacts.real)
    pad = lambda arr, shape, dt: np.concatenate([np.asarray(arr, dt).reshape((m,) + shape),
                                                 np.zeros((cap - m,) + shape, dt)])
    normal = np.asarray(normal, np.float64).reshape(m, 3)
    normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    contacts.contact_a.from_numpy(pad(a, (), np.int32))
    contacts.contact_b.from_numpy(pad(b, (), np.int32))
    contacts.contact_normal.from_numpy(pad(normal, (3,), np_real))
    contacts.contact_gap.from_numpy(pad(gap, (), np_real))
    contacts.contact_toi.from_numpy(pad(toi, (), np_real))
    contacts.contact_count[None] = m


def _np_real(real):
    import taichi as ti
    return np.float64 if real == ti.f64 else np.float32


def speculative_contacts(x, v, radius, h, box_min=None, box_max=None, margin=0.0):
    """Brute-force speculative contacts (numpy/scipy): arrays a, b, normal (b->a), gap, toi."""
    x = np.asarray(x, np.float64)
    v = np.asarray(v, np.float64)
    r = np.asarray(radius, np.float64)
    n = len(x)
    reach = 2 * r.max() + margin + 2 * h * (np.linalg.norm(v, axis=1).max() if n else 0.0)
    pairs = cKDTree(x).query_pairs(reach, output_type="ndarray") if n > 1 else np.zeros((0, 2), int)
    a, b = pairs[:, 0], pairs[:, 1]
    d = x[a] - x[b]
    dist = np.linalg.norm(d, axis=1)
    normal = d / np.maximum(dist, 1e-300)[:, None]
    gap = dist - r[a] - r[b]
    vn = np.einsum("ij,ij->i", v[a] - v[b], normal)
    keep = gap <= margin + h * np.maximum(0.0, -vn)
    a, b, normal, gap, vn = a[keep], b[keep], normal[keep], gap[keep], vn[keep]
    bs = [b]
    parts_a, parts_n, parts_g, parts_vn = [a], [normal], [gap], [vn]
    if box_min is not None:
        for axis in range(3):
            for side, bound in ((1.0, box_min[axis]), (-1.0, box_max[axis])):
                g = side * (x[:, axis] - bound) - r
                nrm = np.zeros((n, 3))
                nrm[:, axis] = side
                wvn = side * v[:, axis]
                hit = g <= margin + h * np.maximum(0.0, -wvn)
                idx = np.nonzero(hit)[0]
                parts_a.append(idx)
                bs.append(np.full(len(idx), -1))
                parts_n.append(nrm[idx])
                parts_g.append(g[idx])
                parts_vn.append(wvn[idx])
    a = np.concatenate(parts_a).astype(np.int32)
    b = np.concatenate(bs).astype(np.int32)
    normal = np.concatenate(parts_n)
    gap = np.concatenate(parts_g)
    vn = np.concatenate(parts_vn)
    approach = (gap > 0) & (vn < 0)
    toi = np.where(approach, np.clip(gap / np.where(approach, -vn * h, 1.0), 0.0, 1.0), 0.0)
    return a, b, normal, gap, toi


def _pow2(n: int) -> int:
    return 1 << max(6, int(n - 1).bit_length())


_BUFFERS: dict = {}


def _buffers(particle_capacity, contact_capacity, deterministic, big_cluster=None, packed_min=None):
    """Model/State/Contacts/Clusters/ImpulseSolver reused across harnesses of one runtime.

    Every new data-oriented instance compiles its kernels again (about a second), so tests
    share instances sized to a power of two; ``ti.init`` (a new runtime) invalidates them.
    """
    import taichi as ti

    from sim.clusters import Clusters
    from sim.contacts import Contacts
    from sim.impulses import ImpulseSolver
    from sim.model import Model, State
    from sim.runtime import current

    rt = current()
    from sim import slabs
    from sim.impulses import PACKED_MIN
    big_cluster = slabs.BIG_CLUSTER if big_cluster is None else int(big_cluster)
    packed_min = PACKED_MIN if packed_min is None else int(packed_min)
    key = (particle_capacity, contact_capacity, deterministic, big_cluster, packed_min)
    if _BUFFERS.get("runtime") is not rt:
        _BUFFERS.clear()
        _BUFFERS["runtime"] = rt
    if key not in _BUFFERS:
        real = rt.real
        restitution = ti.field(real, 1)
        _BUFFERS[key] = (Model(particle_capacity, real), State(particle_capacity, real),
                         Contacts(contact_capacity, real),
                         Clusters(particle_capacity, contact_capacity, deterministic=deterministic),
                         ImpulseSolver(particle_capacity, contact_capacity, real, big_cluster, packed_min),
                         restitution)
    return _BUFFERS[key]


class ContactHarness:
    """A tiny world for solver tests: particles in an AABB, gravity, the two solvers."""

    def __init__(self, x, v, radius, mass, *, h, box_min=None, box_max=None, gravity=(0.0, -9.81, 0.0),
                 restitution=0.0, wall_restitution=0.0, iterations=8, contact_iterations=None,
                 threshold=0.0, max_push_speed=0.05, margin=None, mode="parallel",
                 shuffle_seed=None, contact_capacity=None, deterministic=True, warm_start=1.0, slop=None,
                 big_cluster=None, packed_min=None):
        from sim.runtime import current

        self.real = current().real
        self.np_real = _np_real(self.real)
        x = np.asarray(x, np.float64)
        n = self.n = len(x)
        radius = np.broadcast_to(np.asarray(radius, np.float64), (n,)).copy()
        mass = np.broadcast_to(np.asarray(mass, np.float64), (n,)).copy()
        self.radius, self.mass = radius, mass
        self.h = float(h)
        self.gravity = np.asarray(gravity, np.float64)
        self.box_min = None if box_min is None else np.asarray(box_min, np.float64)
        self.box_max = None if box_max is None else np.asarray(box_max, np.float64)
        self.restitution, self.threshold = float(restitution), float(threshold)
        self.iterations = int(iterations)
        self.contact_iterations = int(contact_iterations or iterations)
        self.max_push_speed = float(max_push_speed)
        self.margin = 0.02 * float(radius.max()) if margin is None else float(margin)
        self.mode = mode
        self.rng = None if shuffle_seed is None else np.random.default_rng(shuffle_seed)
        cap = int(contact_capacity or max(64, 16 * n))
        parts = _buffers(_pow2(n), _pow2(cap), deterministic, big_cluster, packed_min)
        self.model, self.state, self.contacts, self.clusters, self.solver, self.collider_restitution = parts
        P = self.model.capacity
        pad = P - n
        self.model.load(np.concatenate([radius, np.full(pad, radius.max())]),
                        np.concatenate([mass, np.ones(pad)]))
        far = 1e6 * (1 + np.arange(pad))[:, None] * np.ones((1, 3))
        self.state.load(np.concatenate([x, far]), np.concatenate([np.asarray(v, np.float64), np.zeros((pad, 3))]), n)
        self.state.particle_impact_toi.fill(0)
        self.state.particle_v_impact.fill(0)
        self.collider_restitution[0] = wall_restitution
        self.solver.forget()
        self.warm_start = float(warm_start)
        self.slop = 0.005 * float(radius.max()) if slop is None else float(slop)
        self.peak_penetration = 0.0
        self.steps = 0

    # ------------------------------------------------------------------ stepping
    def generate_contacts(self):
        x = self.x()
        v = self.v()
        a, b, normal, gap, toi = speculative_contacts(x, v, self.radius, self.h, self.box_min,
                                                      self.box_max, self.margin)
        if self.rng is not None:
            p = self.rng.permutation(len(a))
            a, b, normal, gap, toi = a[p], b[p], normal[p], gap[p], toi[p]
        if len(a) > self.contacts.capacity:
            raise RuntimeError("harness contact capacity too small")
        load_contacts(self.contacts, a, b, normal, gap, toi)
        return len(a)

    def solve(self):
        """Clusters and both solvers on the loaded contacts (velocities only)."""
        self.clusters.build(self.contacts, self.n)  # particles [n, capacity) are padding, far away
        self.solver.solve_collisions(self.state, self.model, self.contacts, self.clusters,
                                     self.collider_restitution, h=self.h, iterations=self.iterations,
                                     restitution=self.restitution, threshold=self.threshold,
                                     mode=self.mode)
        self.solver.solve_contacts(self.state, self.model, self.contacts, self.clusters, h=self.h,
                                   iterations=self.contact_iterations,
                                   max_push_speed=self.max_push_speed, warm_start=self.warm_start, slop=self.slop,
                                   mode=self.mode)

    def step(self):
        st = self.state
        v = st.particle_v.to_numpy()
        v[: self.n] = (v[: self.n] + (self.h * self.gravity).astype(self.np_real)).astype(self.np_real)
        st.particle_v.from_numpy(v)
        st.particle_v_impact.from_numpy(v)
        self.generate_contacts()
        self.solve()
        x = st.particle_x.to_numpy()
        v = st.particle_v.to_numpy()
        vi = st.particle_v_impact.to_numpy()
        s = st.particle_impact_toi.to_numpy()[:, None]
        hh = self.np_real(self.h)
        st.particle_x.from_numpy((x + hh * (s * vi + (1 - s) * v)).astype(self.np_real))
        self.steps += 1

    # ------------------------------------------------------------------ measures (f64)
    def x(self):
        return self.state.particle_x.to_numpy()[: self.n].astype(np.float64)

    def v(self):
        return self.state.particle_v.to_numpy()[: self.n].astype(np.float64)

    def kinetic_energy(self):
        return 0.5 * float(np.sum(self.mass * np.sum(self.v() ** 2, axis=1)))

    def potential_energy(self):
        return -float(np.sum(self.mass * (self.x() @ self.gravity)))

    def momentum(self):
        return (self.mass[:, None] * self.v()).sum(axis=0)

    def max_penetration(self):
        """Deepest overlap (pairs and walls) as a fraction of the radius, >= 0."""
        x = self.x()
        _, _, _, gap, _ = speculative_contacts(x, np.zeros_like(x), self.radius, 0.0, self.box_min,
                                               self.box_max, 0.0)
        return max(0.0, float(-gap.min() / self.radius.max())) if len(gap) else 0.0
