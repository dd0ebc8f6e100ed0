"""Static convex colliders: signed distance, normal and time of impact for a moving sphere.

Shapes (``shape`` key of each spec; all take ``restitution``, default 0.5):

* ``"domain"``  ``min``, ``max``: the *inside* of an AABB; particles are kept inside by its six
  walls, each handled as a half-space (a particle in a corner gets one contact per wall it
  can reach).  When a World has a domain it is collider 0.
* ``"plane"``   ``point``, ``normal``: the solid half-space below the plane.
* ``"box"``     ``center``, ``half_extents``, optional ``rotation``: a 3x3 matrix whose columns
  are the box axes in world coordinates, or three Euler angles in degrees ``[rx, ry, rz]``
  meaning ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``.
* ``"sphere"``  ``center``, ``radius``.
* ``"capsule"`` ``a``, ``b``, ``radius``: the points within ``radius`` of segment ab.
* ``"convex"``  ``points``: the convex hull of the points (faces found once on the host with
  ``scipy.spatial.ConvexHull``).

Signed distance ``phi(x)`` (negative inside) and outward unit normal ``n(x)``: closed form for
plane, box, sphere and capsule; for hulls GJK on the point vs the hull (Gilbert–Johnson–
Keerthi with Johnson's sub-simplex regions, Ericson's closest-point routines), and, for a
point inside the hull, the face planes: ``phi = max_f (n_f . x + o_f)``, exact inside.

Time of impact of a sphere (radius r, displacement d over the step) against a collider:
planes/walls in closed form (``t = gap / (-d . n)``), the sphere collider with the sphere–
sphere quadratic (``sim.ccd``), boxes, capsules and hulls by **conservative advancement**
(the paper's ref. [6], Zhang 2014): ``phi`` is 1-Lipschitz, so the gap shrinks by at most
``|d| dt`` and the step ``dt = gap / |d|`` never passes the first contact:

    t_{k+1} = t_k + (phi(x + t_k d) - r) / |d|        until gap <= tol or t > 1.

Stopped by the iteration cap it returns the current ``t``, a lower bound of the true TOI.

Since every shape but the domain is convex, ``phi`` is a convex function, so
``phi(x + t d) >= phi(x) + t (n . d)``: the speculative test ``gap + min(0, n . d) <= margin``
never misses a contact the step can reach (walls are planes, exact).
"""
import math

import numpy as np
import taichi as ti

from .runtime import data_oriented
from sim import ccd

SHAPE_DOMAIN, SHAPE_PLANE, SHAPE_BOX, SHAPE_SPHERE, SHAPE_CAPSULE, SHAPE_CONVEX = range(6)
SHAPES = {"domain": SHAPE_DOMAIN, "plane": SHAPE_PLANE, "box": SHAPE_BOX, "sphere": SHAPE_SPHERE,
          "capsule": SHAPE_CAPSULE, "convex": SHAPE_CONVEX}
GJK_ITERATIONS = 48
CA_ITERATIONS = 64


def _get(spec, key, default=None):
    if isinstance(spec, dict):
        return spec.get(key, default)
    return getattr(spec, key, default)


def euler_rotation(deg) -> np.ndarray:
    """R = Rz(rz) Ry(ry) Rx(rx) from [rx, ry, rz] in degrees (columns = box axes)."""
    rx, ry, rz = (math.radians(float(a)) for a in deg)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _rotation(spec) -> np.ndarray:
    rot = _get(spec, "rotation")
    if rot is None:
        return np.eye(3)
    rot = np.asarray(rot, np.float64)
    if rot.shape == (3,):
        return euler_rotation(rot)
    if rot.shape != (3, 3):
        raise ValueError("box rotation must be a 3x3 matrix or 3 Euler angles in degrees")
    return rot


class ColliderSpec:
    """Normalised host-side copy of one spec (float64 numpy), also used by the references."""

    def __init__(self, spec):
        shape = _get(spec, "shape")
        if shape not in SHAPES:
            raise ValueError(f"collider shape must be one of {', '.join(SHAPES)} (got {shape!r})")
        self.shape = shape
        self.restitution = float(_get(spec, "restitution", 0.5))
        self.a = np.zeros(3)
        self.b = np.zeros(3)
        self.radius = 0.0
        self.rotation = np.eye(3)
        self.points = np.zeros((0, 3))
        self.face_normal = np.zeros((0, 3))
        self.face_offset = np.zeros(0)
        self.triangles = np.zeros((0, 3, 3))
        vec = lambda k: np.asarray(_get(spec, k), np.float64).reshape(3)  # noqa: E731
        if shape == "domain":
            self.a, self.b = vec("min"), vec("max")
            if np.any(self.b <= self.a):
                raise ValueError("domain max must exceed min on every axis")
        elif shape == "plane":
            self.a = vec("point")
            nrm = vec("normal")
            self.b = nrm / np.linalg.norm(nrm)
        elif shape == "box":
            self.a, self.b = vec("center"), np.abs(vec("half_extents"))
            self.rotation = _rotation(spec)
        elif shape == "sphere":
            self.a, self.radius = vec("center"), float(_get(spec, "radius"))
        elif shape == "capsule":
            self.a, self.b, self.radius = vec("a"), vec("b"), float(_get(spec, "radius"))
        else:
            from scipy.spatial import ConvexHull
            pts = np.asarray(_get(spec, "points"), np.float64).reshape(-1, 3)
            hull = ConvexHull(pts)
            self.points = pts[hull.vertices]
            self.face_normal = hull.equations[:, :3]
            self.face_offset = hull.equations[:, 3]
            self.triangles = pts[hull.simplices]
            self.a = self.points.mean(0)


HULL_ROOM = 256      # hull vertices and faces a set with room (``slots``) holds beyond its own


def tested(colliders) -> bool:
    """Whether the kernels test particles against ``colliders`` (a compile-time choice): a set
    with some now, or with room for some (``Colliders(slots=)``)."""
    return colliders is not None and (colliders.count > 0 or colliders.dynamic)


@data_oriented
class Colliders:
    """Static colliders in Taichi fields, allocated once from a list of specs.

    ``slots`` (the window's World, for reloads that add or remove colliders): room for that
    many colliders, and for ``HULL_ROOM`` more hull vertices and faces; the kernels then read
    how many there are from a field (``number``), so ``load`` takes any set that fits.  The
    hull test (GJK) stays a compile-time choice: it makes every collider kernel much longer
    to compile, and hulls are rare.  0: the count of ``specs`` is compiled in too (what every
    other World does: no field read per particle)."""

    def __init__(self, specs, real, slots: int = 0):
        self.specs = [ColliderSpec(s) for s in specs]
        self.count = len(self.specs)
        self.real = real
        self.dynamic = int(slots) > 0
        self.has_convex = any(s.shape == "convex" for s in self.specs)
        m = max(1, self.count, int(slots))
        room = HULL_ROOM if self.dynamic else 0
        nv = max(1, sum(len(s.points) for s in self.specs) + room)
        nf = max(1, sum(len(s.face_offset) for s in self.specs) + room)
        self.collider_shape = ti.field(ti.i32, m)                 # SHAPE_*, (count,)
        self.collider_a = ti.Vector.field(3, real, m)             # [m] point/center/a/min, (count, 3)
        self.collider_b = ti.Vector.field(3, real, m)             # normal / half extents / b / max
        self.collider_radius = ti.field(real, m)                  # [m] sphere, capsule
        self.collider_rotation = ti.Matrix.field(3, 3, real, m)   # box axes (world from local)
        self.collider_restitution = ti.field(real, m)             # [-]
        self.collider_vertex_start = ti.field(ti.i32, m)          # hull vertices range
        self.collider_vertex_count = ti.field(ti.i32, m)
        self.collider_face_start = ti.field(ti.i32, m)            # hull face planes range
        self.collider_face_count = ti.field(ti.i32, m)
        self.vertex_x = ti.Vector.field(3, real, nv)              # [m] hull vertices, (vertices, 3)
        self.face_normal = ti.Vector.field(3, real, nf)           # unit outward, (faces, 3)
        self.face_offset = ti.field(real, nf)                     # [m] n . x + o = plane distance
        self.active = ti.field(ti.i32, ())                        # colliders now (read with ``slots``)
        self._load()

    @property
    def slots(self) -> int:
        """Colliders these fields hold."""
        return self.collider_shape.shape[0]

    @ti.func
    def number(self):
        """How many colliders the kernels test: compiled in, or (``slots``) read from a field."""
        n = self.count
        if ti.static(self.dynamic):
            n = self.active[None]
        return n

    def fits(self, specs) -> bool:
        """Whether ``load`` can take these specs into this set's fields: the same count (with
        ``slots``: at most that many) and compiled-in choice of a hull test, hull vertices and
        faces within what was allocated."""
        return self._fits([ColliderSpec(s) for s in specs])

    def _fits(self, new: list) -> bool:
        count = len(new) <= self.slots if self.dynamic else len(new) == self.count
        return count and any(s.shape == "convex" for s in new) == self.has_convex \
            and sum(len(s.points) for s in new) <= self.vertex_x.shape[0] \
            and sum(len(s.face_offset) for s in new) <= self.face_offset.shape[0]

    def load(self, specs) -> None:
        """Other colliders (``fits``) by field writes: shapes, placements, restitutions (with
        ``slots``: also how many)."""
        new = [ColliderSpec(s) for s in specs]
        if not self._fits(new):
            raise ValueError("these colliders need a new Colliders (another count or compiled-in shape)")
        self.specs = new
        self.count = len(new)
        self._load()

    def _load(self):
        np_real = np.float64 if self.real == ti.f64 else np.float32
        m = self.slots
        shape = np.zeros(m, np.int32)
        a = np.zeros((m, 3)); b = np.zeros((m, 3)); rad = np.zeros(m); rest = np.zeros(m)
        rot = np.tile(np.eye(3), (m, 1, 1))
        vs = np.zeros(m, np.int32); vc = np.zeros(m, np.int32)
        fs = np.zeros(m, np.int32); fc = np.zeros(m, np.int32)
        verts, fn, fo = [np.zeros((0, 3))], [np.zeros((0, 3))], [np.zeros(0)]
        nv = nf = 0
        for k, s in enumerate(self.specs):
            shape[k] = SHAPES[s.shape]
            a[k], b[k], rad[k], rest[k], rot[k] = s.a, s.b, s.radius, s.restitution, s.rotation
            vs[k], vc[k], fs[k], fc[k] = nv, len(s.points), nf, len(s.face_offset)
            verts.append(s.points); fn.append(s.face_normal); fo.append(s.face_offset)
            nv += len(s.points); nf += len(s.face_offset)
        pad = lambda arr, n: np.concatenate([arr, np.zeros((max(1, n) - len(arr),) + arr.shape[1:])])  # noqa: E731
        self.collider_shape.from_numpy(shape)
        self.collider_a.from_numpy(a.astype(np_real))
        self.collider_b.from_numpy(b.astype(np_real))
        self.collider_radius.from_numpy(rad.astype(np_real))
        self.collider_rotation.from_numpy(rot.astype(np_real))
        self.collider_restitution.from_numpy(rest.astype(np_real))
        self.collider_vertex_start.from_numpy(vs); self.collider_vertex_count.from_numpy(vc)
        self.collider_face_start.from_numpy(fs); self.collider_face_count.from_numpy(fc)
        nv, nf = self.vertex_x.shape[0], self.face_offset.shape[0]     # (with room past this set's)
        self.vertex_x.from_numpy(pad(np.concatenate(verts), nv).astype(np_real))
        self.face_normal.from_numpy(pad(np.concatenate(fn), nf).astype(np_real))
        self.face_offset.from_numpy(pad(np.concatenate(fo), nf).astype(np_real))
        self.active[None] = self.count

    # ------------------------------------------------------------------ closed forms
    @ti.func
    def wall_distance(self, c, w, x):
        """Domain wall w (0..5: -x, +x, -y, +y, -z, +z) of collider c: (phi, normal into the box)."""
        axis = w // 2
        n = ti.Vector([0.0, 0.0, 0.0])
        phi = 0.0
        if w % 2 == 0:
            n[axis] = 1.0
            phi = x[axis] - self.collider_a[c][axis]
        else:
            n[axis] = -1.0
            phi = self.collider_b[c][axis] - x[axis]
        return phi, n

    @ti.func
    def _box_distance(self, c, x):
        R = self.collider_rotation[c]
        q = R.transpose() @ (x - self.collider_a[c])
        he = self.collider_b[c]
        dd = ti.abs(q) - he
        sgn = ti.Vector([1.0 if q[k] >= 0 else -1.0 for k in ti.static(range(3))])
        phi = 0.0
        n_local = ti.Vector([0.0, 0.0, 0.0])
        outside = ti.max(dd, 0.0)
        out_norm = outside.norm()
        if out_norm > 0:
            phi = out_norm
            n_local = sgn * outside / out_norm
        else:                                      # inside: the nearest face
            k = 0
            if dd[1] > dd[k]:
                k = 1
            if dd[2] > dd[k]:
                k = 2
            phi = dd[k]
            n_local[k] = sgn[k]
        return phi, R @ n_local

    @ti.func
    def _capsule_distance(self, c, x):
        a = self.collider_a[c]
        ab = self.collider_b[c] - a
        t = 0.0
        L2 = ab.dot(ab)
        if L2 > 0:
            t = ti.min(1.0, ti.max(0.0, (x - a).dot(ab) / L2))
        return self._round_distance(x, a + t * ab, self.collider_radius[c])

    @ti.func
    def _round_distance(self, x, centre, radius):
        p = x - centre
        dist = p.norm()
        n = ti.Vector([0.0, 1.0, 0.0])             # centre exactly hit: any direction is a normal
        if dist > 0:
            n = p / dist
        return dist - radius, n

    # ------------------------------------------------------------------ GJK (point vs hull)
    @ti.func
    def _support(self, c, direction):
        s = self.collider_vertex_start[c]
        best = self.vertex_x[s]
        best_dot = best.dot(direction)
        for k in range(1, self.collider_vertex_count[c]):
            v = self.vertex_x[s + k]
            dv = v.dot(direction)
            if dv > best_dot:
                best = v
                best_dot = dv
        return best

    @ti.func
    def hull_distance(self, c, x):
        """Signed distance and normal from x to hull c: face planes inside, GJK outside."""
        fs = self.collider_face_start[c]
        face_max = -1e30
        face_n = ti.Vector([0.0, 1.0, 0.0])
        for f in range(fs, fs + self.collider_face_count[c]):
            s = self.face_normal[f].dot(x) + self.face_offset[f]
            if s > face_max:
                face_max = s
                face_n = self.face_normal[f]
        phi = face_max
        n = face_n
        if face_max > 0:                           # outside: GJK gives the exact distance
            p = self.gjk_closest(c, x)
            dist = p.norm()
            phi = dist
            if dist > 0:
                n = -p / dist
        return phi, n

    @ti.func
    def gjk_closest(self, c, x):
        """Vector p from x to the closest point of hull c (p = 0 when x is inside).

        GJK on the Minkowski difference hull - x: keep a simplex W of support points,
        replace it by the sub-simplex that supports its point closest to the origin, add the
        support point in direction -p, stop when the support point does not get closer than
        |p| (|p|^2 - p.w <= tol |p|^2).
        """
        s0 = self.vertex_x[self.collider_vertex_start[c]] - x
        s1 = s0
        s2 = s0
        s3 = s0
        n = 1
        p = s0
        tol = 64.0 * ti.static(2.0 ** -52 if self.real == ti.f64 else 2.0 ** -23)
        for _ in range(GJK_ITERATIONS):
            pp = p.dot(p)
            if pp <= 1e-60:
                break
            w = self._support(c, -p) - x
            # no support point beyond p: converged (rounding of p.w scales with |p| |w|)
            if pp - p.dot(w) <= tol * ti.max(pp, ti.sqrt(pp) * w.norm()):
                break
            prev = p
            if n == 1:
                s1 = w
            elif n == 2:
                s2 = w
            else:
                s3 = w
            n += 1
            mask = 0
            if n == 2:
                p, mask = _closest_segment(s0, s1)
            elif n == 3:
                p, mask = _closest_triangle(s0, s1, s2)
            else:
                p, mask = _closest_tetrahedron(s0, s1, s2, s3)
            # keep the vertices in the mask, in order
            o0, o1, o2, o3 = s0, s0, s0, s0
            k = 0
            for bit in ti.static(range(4)):
                if (mask >> bit) & 1:
                    src = s0
                    if ti.static(bit == 1):
                        src = s1
                    elif ti.static(bit == 2):
                        src = s2
                    elif ti.static(bit == 3):
                        src = s3
                    if k == 0:
                        o0 = src
                    elif k == 1:
                        o1 = src
                    elif k == 2:
                        o2 = src
                    else:
                        o3 = src
                    k += 1
            s0, s1, s2, s3 = o0, o1, o2, o3
            n = k
            if n < 4 and p.dot(p) >= pp:            # no progress (rounding): keep the last p
                p = prev
                break
            if n == 4:                              # origin inside the tetrahedron
                p = p * 0.0
                break
        return p

    # ------------------------------------------------------------------ dispatch
    @ti.func
    def distance(self, c, x):
        """(phi, normal) of collider c at x; not for the domain (see wall_distance)."""
        shape = self.collider_shape[c]
        phi = 0.0
        n = ti.Vector([0.0, 1.0, 0.0])
        if shape == SHAPE_PLANE:
            n = self.collider_b[c]
            phi = (x - self.collider_a[c]).dot(n)
        elif shape == SHAPE_BOX:
            phi, n = self._box_distance(c, x)
        elif shape == SHAPE_SPHERE:
            phi, n = self._round_distance(x, self.collider_a[c], self.collider_radius[c])
        elif shape == SHAPE_CAPSULE:
            phi, n = self._capsule_distance(c, x)
        elif ti.static(self.has_convex):
            if shape == SHAPE_CONVEX:
                phi, n = self.hull_distance(c, x)
        return phi, n

    @ti.func
    def sphere_toi(self, c, x, radius, d, gap, tol):
        """TOI fraction in [0, 1] of a sphere (x, radius) moving by d against collider c
        (not the domain), else ccd.TOI_NONE; ``gap`` = phi(x) - radius at the start."""
        shape = self.collider_shape[c]
        t = gap * 0.0 + ccd.TOI_NONE
        if gap <= 0:
            t = 0.0
        elif shape == SHAPE_PLANE:
            rate = d.dot(self.collider_b[c])
            if rate < 0 and gap <= -rate:
                t = gap / (-rate)
        elif shape == SHAPE_SPHERE:
            t = ccd.sphere_sphere_toi(x - self.collider_a[c], d, radius + self.collider_radius[c], gap)
        else:
            t = self.advance(c, x, radius, d, gap, tol)
        return t

    @ti.func
    def advance(self, c, x, radius, d, gap, tol):
        """Conservative advancement (ref. [6]) with the convexity bound.

        g(t) = phi(x + t d) - r is convex in t (phi of a convex set is convex), so its
        tangent lies below it: from g(t_k) > 0 the step t_{k+1} = t_k + g / (-n . d) never
        passes the first root, and it is at least the Lipschitz step g / |d| of plain CA
        (|n . d| <= |d|).  It converges quadratically (Newton from the left), where the
        Lipschitz step converges only linearly at grazing angles.  A non-negative slope
        with g > 0 means the sphere never reaches the collider in this step.
        """
        t = gap * 0.0 + ccd.TOI_NONE
        s = 0.0
        g = gap
        phi0, n = self.distance(c, x)
        slope = n.dot(d)
        for _ in range(CA_ITERATIONS):
            if g <= tol or slope >= 0:
                break
            s += g / (-slope)
            if s > 1.0:
                break
            phi, n = self.distance(c, x + s * d)
            g = phi - radius
            slope = n.dot(d)
        if s <= 1.0 and g <= tol:
            t = s
        return t

    # ------------------------------------------------------------------ launchers (tests, tools)
    @ti.kernel
    def _distance_kernel(self, c: ti.i32, x: ti.types.ndarray(), phi: ti.types.ndarray(),
                         n: ti.types.ndarray()):
        for k in range(phi.shape[0]):
            p = ti.Vector([x[k, 0], x[k, 1], x[k, 2]])
            f, nn = self.distance(c, p)
            phi[k] = f
            for a in ti.static(range(3)):
                n[k, a] = nn[a]

    @ti.kernel
    def _toi_kernel(self, c: ti.i32, x: ti.types.ndarray(), radius: ti.types.ndarray(),
                    d: ti.types.ndarray(), tol: ti.f64, toi: ti.types.ndarray()):
        for k in range(toi.shape[0]):
            p = ti.Vector([x[k, 0], x[k, 1], x[k, 2]])
            dk = ti.Vector([d[k, 0], d[k, 1], d[k, 2]])
            phi, _n = self.distance(c, p)
            toi[k] = self.sphere_toi(c, p, radius[k], dk, phi - radius[k], ti.cast(tol, self.real))

    def _np_real(self):
        return np.float64 if self.real == ti.f64 else np.float32

    def distance_batch(self, c: int, x: np.ndarray):
        """(phi, normal) of collider c at many points (float64 numpy out)."""
        r = self._np_real()
        x = np.ascontiguousarray(x, r).reshape(-1, 3)
        phi = np.zeros(len(x), r)
        n = np.zeros((len(x), 3), r)
        self._distance_kernel(int(c), x, phi, n)
        return phi.astype(np.float64), n.astype(np.float64)

    def toi_batch(self, c: int, x, radius, d, tol: float):
        r = self._np_real()
        x = np.ascontiguousarray(x, r).reshape(-1, 3)
        d = np.ascontiguousarray(d, r).reshape(-1, 3)
        radius = np.ascontiguousarray(np.broadcast_to(radius, len(x)), r)
        toi = np.zeros(len(x), r)
        self._toi_kernel(int(c), x, radius, d, float(tol), toi)
        return toi.astype(np.float64)


# ---------------------------------------------------------------------- simplex routines
@ti.func
def _closest_segment(a, b):
    """Point of segment ab closest to the origin and the mask of the vertices supporting it."""
    ab = b - a
    t = -a.dot(ab) / ti.max(ab.dot(ab), 1e-30)
    p = a
    mask = 1
    if t >= 1.0:
        p = b
        mask = 2
    elif t > 0.0:
        p = a + t * ab
        mask = 3
    return p, mask


@ti.func
def _closest_triangle(a, b, c):
    """Ericson, Real-Time Collision Detection §5.1.5, with the query point at the origin."""
    ab = b - a
    ac = c - a
    d1 = -ab.dot(a)
    d2 = -ac.dot(a)
    d3 = -ab.dot(b)
    d4 = -ac.dot(b)
    d5 = -ab.dot(c)
    d6 = -ac.dot(c)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    p = a
    mask = 1
    if d1 <= 0 and d2 <= 0:
        p = a
        mask = 1
    elif d3 >= 0 and d4 <= d3:
        p = b
        mask = 2
    elif vc <= 0 and d1 >= 0 and d3 <= 0:
        p = a + d1 / (d1 - d3) * ab
        mask = 3
    elif d6 >= 0 and d5 <= d6:
        p = c
        mask = 4
    elif vb <= 0 and d2 >= 0 and d6 <= 0:
        p = a + d2 / (d2 - d6) * ac
        mask = 5
    elif va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        p = b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
        mask = 6
    else:
        denom = 1.0 / (va + vb + vc)
        p = a + ab * (vb * denom) + ac * (vc * denom)
        mask = 7
    return p, mask


@ti.func
def _outside_face(a, b, c, opposite):
    """Origin on the other side of plane abc than vertex `opposite` (or on it / degenerate)."""
    nrm = (b - a).cross(c - a)
    return (-a).dot(nrm) * (opposite - a).dot(nrm) <= 0


@ti.func
def _closest_tetrahedron(a, b, c, d):
    """Closest point to the origin of tetrahedron abcd: origin inside -> mask 15."""
    best = a * 0.0
    best_d = 1e30
    mask = 15
    if _outside_face(a, b, c, d):
        p, m = _closest_triangle(a, b, c)
        if p.dot(p) < best_d:
            best, best_d, mask = p, p.dot(p), m          # bits a=1 b=2 c=4
    if _outside_face(a, c, d, b):
        p, m = _closest_triangle(a, c, d)
        if p.dot(p) < best_d:
            best, best_d = p, p.dot(p)
            mask = (m & 1) | ((m & 2) << 1) | ((m & 4) << 1)   # a c d -> bits 1 4 8
    if _outside_face(a, d, b, c):
        p, m = _closest_triangle(a, d, b)
        if p.dot(p) < best_d:
            best, best_d = p, p.dot(p)
            mask = (m & 1) | ((m & 2) << 2) | ((m & 4) >> 1)   # a d b -> bits 1 8 2
    if _outside_face(b, c, d, a):
        p, m = _closest_triangle(b, c, d)
        if p.dot(p) < best_d:
            best, best_d = p, p.dot(p)
            mask = m << 1                                 # b c d -> bits 2 4 8
    return best, mask


# ---------------------------------------------------------------------- numpy references
def _np_segment_distance(x, a, b):
    ab = b - a
    t = np.clip(((x - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[:, None] * ab), axis=1)


def _np_point_triangle_distance(x, tri):
    """Distance from points x (m,3) to triangle tri (3,3): plane projection or the edges."""
    a, b, c = tri
    nrm = np.cross(b - a, c - a)
    area2 = np.linalg.norm(nrm)
    nrm = nrm / area2
    h = (x - a) @ nrm
    q = x - h[:, None] * nrm
    # barycentric inside test
    inside = np.ones(len(x), bool)
    for p0, p1 in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(p1 - p0, q - p0) @ nrm) >= 0
    edge = np.minimum.reduce([_np_segment_distance(x, a, b), _np_segment_distance(x, b, c),
                              _np_segment_distance(x, c, a)])
    return np.where(inside, np.abs(h), edge)


def reference_distance(spec: ColliderSpec, x: np.ndarray) -> np.ndarray:
    """numpy float64 signed distance from points x to one collider (domain: to its walls).

    Hulls: brute force over the triangles of the hull outside (min point–triangle distance,
    independent of GJK), the face planes inside."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    s = spec
    if s.shape == "domain":
        return np.minimum((x - s.a).min(1), (s.b - x).min(1))
    if s.shape == "plane":
        return (x - s.a) @ s.b
    if s.shape == "sphere":
        return np.linalg.norm(x - s.a, axis=1) - s.radius
    if s.shape == "capsule":
        return _np_segment_distance(x, s.a, s.b) - s.radius
    if s.shape == "box":
        q = (x - s.a) @ s.rotation          # = R^T (x - c) per row
        dd = np.abs(q) - s.b
        return np.linalg.norm(np.maximum(dd, 0), axis=1) + np.minimum(dd.max(1), 0)
    face = x @ s.face_normal.T + s.face_offset
    inside = face.max(1)
    outside = np.min([_np_point_triangle_distance(x, t) for t in s.triangles], axis=0)
    return np.where(inside <= 0, inside, outside)


def reference_sphere_toi(spec: ColliderSpec, x, radius, d, samples: int = 4096,
                         bisections: int = 60) -> np.ndarray:
    """numpy reference TOI: first sample with gap <= 0 on a uniform grid of t, then bisection.

    Exact up to a contact shorter than 1 / samples of the step (grazing) — tests avoid those."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    d = np.asarray(d, np.float64).reshape(-1, 3)
    radius = np.broadcast_to(np.asarray(radius, np.float64), len(x))
    out = np.full(len(x), ccd.TOI_NONE)
    ts = np.linspace(0.0, 1.0, samples + 1)
    for k in range(len(x)):
        g = reference_distance(spec, x[k] + ts[:, None] * d[k]) - radius[k]
        hit = np.nonzero(g <= 0)[0]
        if len(hit) == 0:
            continue
        j = hit[0]
        if j == 0:
            out[k] = 0.0
            continue
        lo, hi = ts[j - 1], ts[j]
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            if reference_distance(spec, x[k] + mid * d[k])[0] - radius[k] <= 0:
                hi = mid
            else:
                lo = mid
        out[k] = hi
    return out
