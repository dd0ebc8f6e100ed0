"""Software renderer: shaded sphere impostors with depth, drawn by Taichi kernels into an
image field.  Needs no display and no Vulkan, so it works on every arch and headless.

Three passes, each one parallel loop:
  1. per particle, over its screen-space bounding box: exact ray-sphere depth -> atomic_min
     into an integer depth buffer;
  2. per particle again: where its depth equals the buffer, claim the pixel (atomic_max of
     the index, so ties resolve the same way every run);
  3. per pixel: shade the claimed sphere (Lambert + ambient + specular), or the static
     colliders and the inside of the domain box hit by the pixel's ray, or the background.

Every frame source (window viewer, PNG/MP4 exporter) takes the frame this produces.
"""

import math

import numpy as np
import taichi as ti

MAX_COLLIDERS = 64
MAX_PALETTE = 128       # colours of color_by = "emitter" (particle groups + emitters)
DEPTH_SCALE = float(2 ** 30)

# collider kinds in the render table
K_PLANE, K_BOX, K_SPHERE, K_CAPSULE, K_CONVEX = 0, 1, 2, 3, 4
MAX_HULL_PLANES = 64


def _look_at(eye, target, up):
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:  # looking along up: pick another up
        r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return f, r, u


def default_camera(domain_min, domain_max, points: np.ndarray, fov_deg: float):
    """Frame the domain (or the particles) from the front, slightly above."""
    if domain_min is not None:
        lo, hi = np.asarray(domain_min, float), np.asarray(domain_max, float)
    else:
        lo, hi = points.min(axis=0), points.max(axis=0)
    c = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo)) + 1e-6
    dist = radius / math.tan(math.radians(fov_deg) / 2) * 1.05
    direction = np.array([0.35, 0.45, 1.0])
    direction /= np.linalg.norm(direction)
    return tuple(c + dist * direction), tuple(c)


def euler_matrix(deg) -> np.ndarray:
    ax, ay, az = np.radians(np.asarray(deg, float))
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def hull_planes(points: np.ndarray) -> np.ndarray:
    """Outward face planes (n, d) with n.x <= d inside, of the convex hull of a few points
    (brute force over triples: fine for the tens of points a scene gives)."""
    p = np.asarray(points, np.float64)
    c = p.mean(axis=0)
    scale = float(np.abs(p - c).max()) + 1e-12
    planes = []
    m = len(p)
    for i in range(m):
        for j in range(i + 1, m):
            for k in range(j + 1, m):
                n = np.cross(p[j] - p[i], p[k] - p[i])
                ln = np.linalg.norm(n)
                if ln < 1e-12 * scale * scale:
                    continue
                n /= ln
                d = n @ p[i]
                s = p @ n - d
                tol = 1e-9 * scale
                if np.all(s <= tol):
                    pass
                elif np.all(s >= -tol):
                    n, d = -n, -d
                else:
                    continue
                if not any(np.allclose(n, q[:3], atol=1e-9) and abs(d - q[3]) < 1e-9 * scale for q in planes):
                    planes.append(np.array([*n, d]))
    return np.array(planes)


@ti.func
def _ray_sphere(o, d, c, r):
    """Nearest t > 0 of |o + t d - c| = r (d unit), or -1."""
    oc = o - c
    b = oc.dot(d)
    q = oc.dot(oc) - r * r
    disc = b * b - q
    t = -1.0
    if disc >= 0:
        s = ti.sqrt(disc)
        t0 = -b - s
        t1 = -b + s
        if t0 > 1e-6:
            t = t0
        elif t1 > 1e-6:
            t = t1
    return t


@ti.func
def _colormap(s):
    """A viridis-like ramp for s in [0, 1]."""
    s = ti.min(ti.max(s, 0.0), 1.0)
    c0 = ti.Vector([0.267, 0.005, 0.329])
    c1 = ti.Vector([0.128, 0.567, 0.551])
    c2 = ti.Vector([0.993, 0.906, 0.144])
    col = c0 + (c1 - c0) * (s / 0.5)
    if s > 0.5:
        col = c1 + (c2 - c1) * ((s - 0.5) / 0.5)
    return col


@ti.func
def _hash_color(k):
    h = ti.cast(k, ti.u32) * ti.u32(2654435761)
    r = ti.cast((h >> 8) & ti.u32(255), ti.f32) / 255.0
    g = ti.cast((h >> 16) & ti.u32(255), ti.f32) / 255.0
    b = ti.cast((h >> 24) & ti.u32(255), ti.f32) / 255.0
    return 0.25 + 0.75 * ti.Vector([r, g, b])


@ti.data_oriented
class Renderer:
    """Allocated once per world: image, depth and id buffers, per-particle colours."""

    def __init__(self, capacity: int, width: int, height: int, background=(0.08, 0.09, 0.11)):
        self.width, self.height = int(width), int(height)
        self.capacity = int(capacity)
        self.image = ti.Vector.field(3, ti.f32, (self.width, self.height))   # linear RGB in [0,1]
        self.depth = ti.field(ti.i32, (self.width, self.height))             # quantised ray t
        self.pixel_owner = ti.field(ti.i32, (self.width, self.height))       # particle index or -1
        self.particle_color = ti.Vector.field(3, ti.f32, self.capacity)
        self.palette = ti.Vector.field(3, ti.f32, MAX_PALETTE)   # color_by = "emitter" (app.emitters)
        self.collider_kind = ti.field(ti.i32, MAX_COLLIDERS)
        self.collider_param = ti.Vector.field(16, ti.f32, MAX_COLLIDERS)
        self.hull_plane = ti.Vector.field(4, ti.f32, (MAX_COLLIDERS, MAX_HULL_PLANES))
        self.collider_count = 0
        self.collider_count_f = ti.field(ti.i32, ())
        self.has_domain_f = ti.field(ti.i32, ())
        self.domain_lo_f = ti.Vector.field(3, ti.f32, ())
        self.domain_hi_f = ti.Vector.field(3, ti.f32, ())
        self.background = tuple(float(c) for c in background)
        self.has_domain = 0
        self.domain_lo = (0.0, 0.0, 0.0)
        self.domain_hi = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ setup

    def set_scene(self, domain_min, domain_max, colliders) -> None:
        if domain_min is not None:
            self.has_domain = 1
            self.domain_lo, self.domain_hi = tuple(map(float, domain_min)), tuple(map(float, domain_max))
            self.has_domain_f[None] = 1
            self.domain_lo_f[None] = self.domain_lo
            self.domain_hi_f[None] = self.domain_hi
        colliders = list(colliders)[:MAX_COLLIDERS]
        kinds = np.zeros(MAX_COLLIDERS, np.int32)
        params = np.zeros((MAX_COLLIDERS, 16), np.float32)
        planes = np.zeros((MAX_COLLIDERS, MAX_HULL_PLANES, 4), np.float32)
        for i, c in enumerate(colliders):
            shape = c["shape"]
            if shape == "plane":
                kinds[i] = K_PLANE
                params[i, :6] = [*c["point"], *c["normal"]]
            elif shape == "box":
                kinds[i] = K_BOX
                rot = euler_matrix(c.get("rotation", (0, 0, 0)))
                params[i, :3] = c["center"]
                params[i, 3:6] = c["half_extents"]
                params[i, 6:15] = rot.T.ravel()   # world -> box frame
            elif shape == "sphere":
                kinds[i] = K_SPHERE
                params[i, :4] = [*c["center"], c["radius"]]
            elif shape == "capsule":
                kinds[i] = K_CAPSULE
                params[i, :7] = [*c["a"], *c["b"], c["radius"]]
            elif shape == "convex":
                kinds[i] = K_CONVEX
                hp = hull_planes(np.asarray(c["points"]))[:MAX_HULL_PLANES]
                planes[i, :len(hp)] = hp
                params[i, 0] = len(hp)
        self.collider_kind.from_numpy(kinds)
        self.collider_param.from_numpy(params)
        self.hull_plane.from_numpy(planes)
        self.collider_count = len(colliders)
        self.collider_count_f[None] = len(colliders)

    # ------------------------------------------------------------------ colours

    @ti.kernel
    def _color_scalar(self, state: ti.template(), model: ti.template(), mode: ti.i32, lo: ti.f32, hi: ti.f32):
        for i in range(state.particle_count[None]):
            s = 0.0
            if mode == 0:
                s = ti.cast(state.particle_v[i].norm(), ti.f32)
            elif mode == 1:
                s = ti.cast(model.particle_mass[i], ti.f32)
            elif mode == 3:
                s = ti.log(ti.max(model.particle_tag[i], 1e-6))   # frequency: log scale, like pitch
            else:
                s = model.particle_tag[i]
            self.particle_color[i] = _colormap((s - lo) / ti.max(hi - lo, 1e-12))

    def set_palette(self, colors) -> None:
        """Linear RGB per palette index (app.emitters.palette); rows beyond MAX_PALETTE wrap."""
        table = np.zeros((MAX_PALETTE, 3), np.float32)
        colors = np.asarray(colors, np.float32).reshape(-1, 3)
        for i in range(MAX_PALETTE):
            table[i] = colors[i % len(colors)] if len(colors) else 1.0
        self.palette.from_numpy(table)

    @ti.kernel
    def _color_palette(self, state: ti.template(), model: ti.template()):
        """tag = palette index + (1 - brightness) / 2  (app.emitters): colour times brightness,
        with a floor so a dark particle still reads as its emitter's hue."""
        for i in range(state.particle_count[None]):
            tag = model.particle_tag[i]
            k = ti.cast(ti.floor(tag), ti.i32)
            brightness = 1.0 - 2.0 * (tag - ti.cast(k, ti.f32))
            k = ti.min(ti.max(k, 0), MAX_PALETTE - 1)
            self.particle_color[i] = self.palette[k] * (0.2 + 0.8 * ti.min(ti.max(brightness, 0.0), 1.0))

    @ti.kernel
    def _color_label(self, state: ti.template(), label: ti.template()):
        for i in range(state.particle_count[None]):
            self.particle_color[i] = _hash_color(label[i])

    def color(self, state, model, color_by: str, scale: tuple[float, float], labels=None) -> None:
        if color_by == "cluster" and labels is not None:
            self._color_label(state, labels)
            return
        if color_by == "emitter":
            self._color_palette(state, model)
            return
        mode = {"speed": 0, "mass": 1, "frequency": 3, "cluster": 2}[color_by]
        self._color_scalar(state, model, mode, float(scale[0]), float(scale[1]))

    # ------------------------------------------------------------------ passes

    @ti.kernel
    def _clear(self):
        for i, j in self.depth:
            self.depth[i, j] = 2 ** 31 - 1
            self.pixel_owner[i, j] = -1

    @ti.func
    def _pixel_ray(self, px, py, eye, fwd, right, up, tan_half, aspect):
        sx = (2.0 * (px + 0.5) / self.width - 1.0) * tan_half * aspect
        sy = (2.0 * (py + 0.5) / self.height - 1.0) * tan_half
        return (fwd + sx * right + sy * up).normalized()

    @ti.func
    def _footprint(self, c, r, eye, fwd, right, up, tan_half, aspect):
        """Screen bounding box (x0, x1, y0, y1) of a sphere; empty when behind the eye."""
        d = c - eye
        z = d.dot(fwd)
        x0, x1, y0, y1 = 0, -1, 0, -1
        if z > r * 1.0001:
            # angular radius, projected conservatively
            sr = r / ti.sqrt(ti.max(z * z - r * r, 1e-12))
            cx = d.dot(right) / z / (tan_half * aspect)
            cy = d.dot(up) / z / tan_half
            ex = sr * (1.0 + ti.abs(cx) * tan_half * aspect) / (tan_half * aspect) * 1.05
            ey = sr * (1.0 + ti.abs(cy) * tan_half) / tan_half * 1.05
            x0 = ti.max(0, ti.cast(ti.floor((cx - ex + 1.0) * 0.5 * self.width), ti.i32))
            x1 = ti.min(self.width - 1, ti.cast(ti.floor((cx + ex + 1.0) * 0.5 * self.width), ti.i32))
            y0 = ti.max(0, ti.cast(ti.floor((cy - ey + 1.0) * 0.5 * self.height), ti.i32))
            y1 = ti.min(self.height - 1, ti.cast(ti.floor((cy + ey + 1.0) * 0.5 * self.height), ti.i32))
        return x0, x1, y0, y1

    @ti.kernel
    def _splat(self, state: ti.template(), model: ti.template(), eye: ti.types.vector(3, ti.f32),
               fwd: ti.types.vector(3, ti.f32), right: ti.types.vector(3, ti.f32),
               up: ti.types.vector(3, ti.f32), tan_half: ti.f32, aspect: ti.f32, far: ti.f32,
               claim: ti.template()):
        """Pass 1 (claim=False): nearest quantised depth per pixel.  Pass 2 (claim=True): the
        particles at that depth claim the pixel (largest index wins, the same every run)."""
        for i in range(state.particle_count[None]):
            c = ti.cast(state.particle_x[i], ti.f32)
            r = ti.cast(model.particle_radius[i], ti.f32)
            x0, x1, y0, y1 = self._footprint(c, r, eye, fwd, right, up, tan_half, aspect)
            for px in range(x0, x1 + 1):
                for py in range(y0, y1 + 1):
                    d = self._pixel_ray(px, py, eye, fwd, right, up, tan_half, aspect)
                    t = _ray_sphere(eye, d, c, r)
                    if t > 0:
                        q = ti.cast(ti.min(t / far, 1.0) * DEPTH_SCALE, ti.i32)
                        if ti.static(claim):
                            if q == self.depth[px, py]:
                                ti.atomic_max(self.pixel_owner[px, py], i)
                        else:
                            ti.atomic_min(self.depth[px, py], q)

    @ti.func
    def _ray_colliders(self, o, d):
        """Nearest collider hit: (t, normal, kind) with t < 0 for none."""
        best_t = -1.0
        best_n = ti.Vector([0.0, 1.0, 0.0])
        for k in range(self.collider_count_f[None]):
            kind = self.collider_kind[k]
            p = self.collider_param[k]
            t = -1.0
            n = ti.Vector([0.0, 1.0, 0.0])
            if kind == K_PLANE:
                pn = ti.Vector([p[3], p[4], p[5]])
                den = d.dot(pn)
                if ti.abs(den) > 1e-8:
                    tt = (ti.Vector([p[0], p[1], p[2]]) - o).dot(pn) / den
                    if tt > 1e-5:
                        t = tt
                        n = pn if den < 0 else -pn
            elif kind == K_SPHERE:
                c = ti.Vector([p[0], p[1], p[2]])
                t = _ray_sphere(o, d, c, p[3])
                if t > 0:
                    n = (o + t * d - c).normalized()
            elif kind == K_BOX:
                c = ti.Vector([p[0], p[1], p[2]])
                he = ti.Vector([p[3], p[4], p[5]])
                rt = ti.Matrix([[p[6], p[7], p[8]], [p[9], p[10], p[11]], [p[12], p[13], p[14]]])
                lo_ = rt @ (o - c)
                ld = rt @ d
                t_near = -1e30
                t_far = 1e30
                ax = 0
                for a in ti.static(range(3)):
                    if ti.abs(ld[a]) < 1e-12:
                        if ti.abs(lo_[a]) > he[a]:
                            t_near = 1e30
                    else:
                        t1 = (-he[a] - lo_[a]) / ld[a]
                        t2 = (he[a] - lo_[a]) / ld[a]
                        if t1 > t2:
                            t1, t2 = t2, t1
                        if t1 > t_near:
                            t_near = t1
                            ax = a
                        t_far = ti.min(t_far, t2)
                if t_near <= t_far and t_near > 1e-5:
                    t = t_near
                    ln = ti.Vector([0.0, 0.0, 0.0])
                    for a in ti.static(range(3)):
                        if a == ax:
                            ln[a] = -1.0 if ld[a] > 0 else 1.0
                    n = rt.transpose() @ ln
            elif kind == K_CAPSULE:
                a = ti.Vector([p[0], p[1], p[2]])
                b = ti.Vector([p[3], p[4], p[5]])
                rad = p[6]
                # march the ray against the capsule's distance function (few dozen steps)
                tt = 0.0
                for _ in range(64):
                    q = o + tt * d
                    ab = b - a
                    h = ti.min(ti.max((q - a).dot(ab) / ti.max(ab.dot(ab), 1e-12), 0.0), 1.0)
                    dist = (q - (a + h * ab)).norm() - rad
                    if dist < 1e-4 * (1.0 + rad):
                        t = tt
                        n = (q - (a + h * ab)).normalized()
                        break
                    tt += dist
                    if tt > 1e4:
                        break
            elif kind == K_CONVEX:
                t_near = -1e30
                t_far = 1e30
                nn = ti.Vector([0.0, 1.0, 0.0])
                for f in range(ti.cast(p[0], ti.i32)):
                    pl = self.hull_plane[k, f]
                    pn = ti.Vector([pl[0], pl[1], pl[2]])
                    den = d.dot(pn)
                    dist = pl[3] - o.dot(pn)
                    if ti.abs(den) < 1e-12:
                        if dist < 0:
                            t_near = 1e30
                    else:
                        tt = dist / den
                        if den < 0:
                            if tt > t_near:
                                t_near = tt
                                nn = pn
                        else:
                            t_far = ti.min(t_far, tt)
                if t_near <= t_far and t_near > 1e-5:
                    t = t_near
                    n = nn
            if t > 0 and (best_t < 0 or t < best_t):
                # colliders are drawn clipped to the domain (a plane is infinite)
                q = o + t * d
                inside = True
                if self.has_domain_f[None] == 1:
                    for a in ti.static(range(3)):
                        if q[a] < self.domain_lo_f[None][a] - 1e-4 or q[a] > self.domain_hi_f[None][a] + 1e-4:
                            inside = False
                if inside:
                    best_t = t
                    best_n = n
        return best_t, best_n

    @ti.kernel
    def _shade(self, state: ti.template(), eye: ti.types.vector(3, ti.f32), fwd: ti.types.vector(3, ti.f32),
               right: ti.types.vector(3, ti.f32), up: ti.types.vector(3, ti.f32), tan_half: ti.f32,
               aspect: ti.f32, model: ti.template(), bg: ti.types.vector(3, ti.f32),
               dlo: ti.types.vector(3, ti.f32), dhi: ti.types.vector(3, ti.f32), has_domain: ti.template(),
               has_colliders: ti.template()):
        light = ti.Vector([0.4, 0.8, 0.45]).normalized()
        for px, py in self.image:
            d = self._pixel_ray(px, py, eye, fwd, right, up, tan_half, aspect)
            col = bg * (0.85 + 0.3 * ti.cast(py, ti.f32) / self.height)
            t_best = 1e30
            owner = self.pixel_owner[px, py]
            if owner >= 0:
                c = ti.cast(state.particle_x[owner], ti.f32)
                r = ti.cast(model.particle_radius[owner], ti.f32)
                t = _ray_sphere(eye, d, c, r)
                if t > 0:
                    t_best = t
                    n = (eye + t * d - c).normalized()
                    base = self.particle_color[owner]
                    diff = ti.max(n.dot(light), 0.0)
                    hv = (light - d).normalized()
                    spec = ti.pow(ti.max(n.dot(hv), 0.0), 40.0)
                    col = base * (0.28 + 0.72 * diff) + 0.25 * spec
            if ti.static(has_colliders):  # compiled only for scenes with colliders
                tc, nc = self._ray_colliders(eye, d)
                if tc > 0 and tc < t_best:
                    t_best = tc
                    diff = ti.abs(nc.dot(light))
                    col = ti.Vector([0.62, 0.64, 0.70]) * (0.35 + 0.65 * diff)
            if ti.static(has_domain) and t_best > 1e29:
                # inside of the domain box: the far walls, where the ray leaves the box
                t_exit = 1e30
                ax = 0
                for a in ti.static(range(3)):
                    if ti.abs(d[a]) > 1e-9:
                        t1 = (dlo[a] - eye[a]) / d[a]
                        t2 = (dhi[a] - eye[a]) / d[a]
                        tf = ti.max(t1, t2)
                        if tf < t_exit:
                            t_exit = tf
                            ax = a
                t_enter = -1e30
                for a in ti.static(range(3)):
                    if ti.abs(d[a]) > 1e-9:
                        t1 = (dlo[a] - eye[a]) / d[a]
                        t2 = (dhi[a] - eye[a]) / d[a]
                        t_enter = ti.max(t_enter, ti.min(t1, t2))
                if t_exit > 0 and t_enter <= t_exit:
                    p = eye + t_exit * d
                    ext = dhi - dlo
                    u = (p - dlo) / ext
                    chk = 0
                    for a in ti.static(range(3)):
                        if a != ax:
                            chk += ti.cast(ti.floor(u[a] * 8.0), ti.i32)
                    shade = 0.17 if ax == 1 else 0.13
                    if chk % 2 == 0:
                        shade += 0.03
                    col = ti.Vector([shade, shade, shade * 1.1])
            self.image[px, py] = ti.min(ti.max(col, 0.0), 1.0)

    # ------------------------------------------------------------------ frame

    def render(self, state, model, camera, scene_radius: float) -> None:
        """camera = (eye, target, up, fov_deg); scene_radius bounds the depth range."""
        eye, target, up_hint, fov = camera
        fwd, right, up = _look_at(eye, target, up_hint)
        tan_half = math.tan(math.radians(fov) / 2)
        aspect = self.width / self.height
        far = 2.0 * (float(np.linalg.norm(np.subtract(eye, target))) + scene_radius) + 1e-6
        args = (tuple(map(float, eye)), tuple(fwd), tuple(right), tuple(up), tan_half, aspect)
        self._clear()
        self._splat(state, model, *args, far, False)
        self._splat(state, model, *args, far, True)
        self._shade(state, *args, model, self.background, self.domain_lo, self.domain_hi, bool(self.has_domain),
                    self.collider_count > 0)

    def to_uint8(self) -> np.ndarray:
        """(height, width, 3) uint8, row 0 at the top, sRGB-ish gamma."""
        img = self.image.to_numpy()               # (w, h, 3), y up
        img = np.transpose(img, (1, 0, 2))[::-1]
        return (np.clip(img, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
