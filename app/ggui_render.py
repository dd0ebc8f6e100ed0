"""GGUI renderer: Taichi's own rasteriser (Vulkan) draws the particles straight from device
fields (``scene.particles`` with per-particle radius and colour), the domain's far walls and
the colliders as meshes.  Offscreen (``show_window=False``) it is a headless renderer where
Vulkan exists; the window viewer (app.viewer) hands it its window instead.

It takes what the software renderer (app.render) takes: the same ``ParticleColors``, the same
``OcclusionGrid`` (GGUI has no shadows, so the per-particle sky / AO terms darken the particle
colours and the floor's vertex colours), the same camera tuple and background.  GGUI shades in
the colour space it is given and writes the result unconverted, so colours go in gamma-encoded
(``linear ** (1 / 2.2)``, what the software renderer writes).  The depth cue is the same fog,
applied per particle.  How far the two renderers' frames lie apart is measured in
tests/test_render.py.
"""

import math

import numpy as np
import taichi as ti

from sim.runtime import data_oriented
from .render import LIGHT, _look_at, background_gradient, euler_matrix, hull_planes

CHECKER = 8              # checker squares per wall side (as app.render)
FLOOR_SUB = 6            # floor quads per checker square (vertex colours carry the shadow)
COLLIDER_RGB = (0.50, 0.52, 0.58)


def _srgb(c):
    return tuple(float(v) ** (1 / 2.2) for v in c)


# ---------------------------------------------------------------------------- meshes (host, once)

def _quad_grid(origin, ax_u, ax_v, n_cells, sub, shade_even, shade_odd):
    """Vertices, per-vertex colours and triangle indices of a checkered rectangle
    origin + s ax_u + t ax_v (s, t in [0, 1]); each checker square split into sub x sub quads."""
    n = n_cells * sub
    verts, cols, idx = [], [], []
    for a in range(n):
        for b in range(n):
            s0, s1, t0, t1 = a / n, (a + 1) / n, b / n, (b + 1) / n
            shade = shade_even if ((a // sub) + (b // sub)) % 2 == 0 else shade_odd
            k = len(verts)
            for s, t in ((s0, t0), (s1, t0), (s1, t1), (s0, t1)):
                verts.append(origin + s * ax_u + t * ax_v)
                cols.append(shade)
            idx += [k, k + 1, k + 2, k, k + 2, k + 3]
    return np.array(verts), np.array(cols), np.array(idx)


def domain_walls(lo, hi):
    """The 6 inner walls of the domain box: (inward normal, point, vertices, colours, indices),
    coloured as app.render colours them (floor 0.15, walls 0.10, checker x1.15, linear)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    walls = []
    for ax in range(3):
        u, v = [a for a in range(3) if a != ax]
        for side, n_sign in ((lo, 1.0), (hi, -1.0)):
            origin = lo.copy()
            origin[ax] = side[ax]
            eu, ev = np.zeros(3), np.zeros(3)
            eu[u], ev[v] = hi[u] - lo[u], hi[v] - lo[v]
            base = 0.15 if ax == 1 else 0.10
            floor = ax == 1 and n_sign > 0
            # the checker's even squares are brighter in app.render: floor(u * 8) + floor(v * 8) even
            even = np.array([base * 1.15] * 2 + [base * 1.15 * 1.08])
            odd = np.array([base] * 2 + [base * 1.08])
            verts, cols, idx = _quad_grid(origin, eu, ev, CHECKER, FLOOR_SUB if floor else 1, even, odd)
            normal = np.zeros(3)
            normal[ax] = n_sign
            walls.append({"normal": normal, "point": origin, "verts": verts, "colors": cols, "indices": idx,
                          "floor": floor})
    return walls


def _sphere_mesh(center, radius, nu=32, nv=16):
    verts, idx = [], []
    for j in range(nv + 1):
        th = math.pi * j / nv
        for i in range(nu + 1):
            ph = 2 * math.pi * i / nu
            verts.append([math.sin(th) * math.cos(ph), math.cos(th), math.sin(th) * math.sin(ph)])
    for j in range(nv):
        for i in range(nu):
            a, b = j * (nu + 1) + i, (j + 1) * (nu + 1) + i
            idx += [a, b, a + 1, a + 1, b, b + 1]
    n = np.array(verts)
    return np.asarray(center) + radius * n, n, np.array(idx)


def _capsule_mesh(a, b, radius, nu=32, nv=16):
    """A unit sphere's mesh stretched: the upper hemisphere moved to b, the lower to a."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    w = axis / length if length > 1e-12 else np.array([0.0, 1.0, 0.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(w, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(w, e1)
    _, n, idx = _sphere_mesh((0, 0, 0), 1.0, nu, nv)
    rot = np.stack([e1, w, e2], axis=1)            # local y -> capsule axis
    nw = n @ rot.T
    ends = np.where((n[:, 1] >= 0)[:, None], b, a)
    return ends + radius * nw, nw, idx


def _box_mesh(center, half, rotation):
    rot = euler_matrix(rotation)
    verts, norms, idx = [], [], []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            u, v = [k for k in range(3) if k != ax]
            nrm = np.zeros(3)
            nrm[ax] = sgn
            k = len(verts)
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[ax], p[u], p[v] = sgn * half[ax], su * half[u], sv * half[v]
                verts.append(rot @ p + center)
                norms.append(rot @ nrm)
            idx += [k, k + 1, k + 2, k, k + 2, k + 3]
    return np.array(verts), np.array(norms), np.array(idx)


def _convex_mesh(points):
    """Triangle fans of the hull's faces (app.render.hull_planes)."""
    p = np.asarray(points, float)
    verts, norms, idx = [], [], []
    scale = float(np.abs(p - p.mean(axis=0)).max()) + 1e-12
    for plane in hull_planes(p):
        n, d = plane[:3], plane[3]
        face = p[np.abs(p @ n - d) < 1e-7 * scale]
        if len(face) < 3:
            continue
        c = face.mean(axis=0)
        e1 = face[0] - c
        e1 /= np.linalg.norm(e1) + 1e-30
        e2 = np.cross(n, e1)
        order = np.argsort(np.arctan2((face - c) @ e2, (face - c) @ e1))
        k = len(verts)
        for q in face[order]:
            verts.append(q)
            norms.append(n)
        idx += [x for j in range(1, len(face) - 1) for x in (k, k + j, k + j + 1)]
    return np.array(verts), np.array(norms), np.array(idx)


def _plane_mesh(point, normal, lo, hi):
    """The plane clipped to the domain box (Sutherland-Hodgman on a big square), as a fan."""
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    lo = np.asarray(lo if lo is not None else np.asarray(point) - 10.0, float)
    hi = np.asarray(hi if hi is not None else np.asarray(point) + 10.0, float)
    c = 0.5 * (lo + hi)
    c = c - ((c - np.asarray(point)) @ n) * n
    size = 2.0 * float(np.linalg.norm(hi - lo))
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    poly = [c + size * (su * e1 + sv * e2) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    for ax in range(3):
        for bound, sgn in ((lo[ax], 1.0), (hi[ax], -1.0)):
            out = []
            for i, p in enumerate(poly):
                q = poly[(i + 1) % len(poly)]
                dp, dq = sgn * (p[ax] - bound), sgn * (q[ax] - bound)
                if dp >= 0:
                    out.append(p)
                if (dp >= 0) != (dq >= 0):
                    out.append(p + (q - p) * (dp / (dp - dq)))
            poly = out
            if not poly:
                return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int)
    verts = np.array(poly)
    idx = [x for j in range(1, len(poly) - 1) for x in (0, j, j + 1)]
    return verts, np.tile(n, (len(poly), 1)), np.array(idx)


def collider_mesh(c: dict, lo, hi):
    shape = c["shape"]
    if shape == "sphere":
        return _sphere_mesh(c["center"], c["radius"])
    if shape == "capsule":
        return _capsule_mesh(c["a"], c["b"], c["radius"])
    if shape == "box":
        return _box_mesh(np.asarray(c["center"], float), np.asarray(c["half_extents"], float),
                         c.get("rotation", (0, 0, 0)))
    if shape == "convex":
        return _convex_mesh(c["points"])
    return _plane_mesh(c["point"], c["normal"], lo, hi)


# ---------------------------------------------------------------------------- the renderer

@data_oriented
class GGUIRenderer:
    """Allocated once per world: f32 copies of position / radius, the shaded colours, meshes."""

    def __init__(self, capacity: int, width: int, height: int, background, colors, grid, window=None):
        self.width, self.height = int(width), int(height)
        self.capacity = int(capacity)
        self.colors, self.grid = colors, grid
        self.background = tuple(float(c) for c in background)
        self.own_window = window is None    # offscreen: this renderer ends each frame itself
        self._unshown = False
        self.window = window if window is not None else ti.ui.Window(
            "particle-sandbox (offscreen)", (self.width, self.height), show_window=False, vsync=False)
        self.canvas = self.window.get_canvas()
        self.scene = self.window.get_scene()
        self.camera = ti.ui.Camera()
        self.position = ti.Vector.field(3, ti.f32, self.capacity)       # [m] f32 copy for the VBO
        self.radius = ti.field(ti.f32, self.capacity)                   # [m]
        self.shaded = ti.Vector.field(3, ti.f32, self.capacity)         # gamma-encoded colour
        self.backdrop = ti.Vector.field(3, ti.f32, (self.width, self.height))   # gradient, drawn once
        self.walls, self.meshes = [], []
        self.colliders = ()
        # GGUI 1.7.4's mesh vertex shader always reads a model matrix from its instance buffer and
        # blends it in with weight has_attribute (0 for a plain scene.mesh): that buffer is left
        # uninitialised, and a NaN there (0 * NaN = NaN) drops the whole mesh from the frame.
        # Every mesh therefore goes in as one instance with this identity transform.
        self.identity = ti.Matrix.field(4, 4, ti.f32, 1)
        self.identity.from_numpy(np.eye(4, dtype=np.float32)[None])
        self._fill_backdrop(ti.Vector(self.background))

    @ti.kernel
    def _fill_backdrop(self, bg: ti.types.vector(3, ti.f32)):
        """app.render's background gradient and vignette, gamma-encoded."""
        for px, py in self.backdrop:
            col = background_gradient((ti.cast(px, ti.f32) + 0.5) / self.width,
                                      (ti.cast(py, ti.f32) + 0.5) / self.height, bg)
            self.backdrop[px, py] = ti.pow(ti.min(ti.max(col, 0.0), 1.0), 1.0 / 2.2)

    def _mesh_fields(self, verts, normals, colors, idx):
        m = {"n": len(verts), "v": ti.Vector.field(3, ti.f32, len(verts)),
             "nrm": ti.Vector.field(3, ti.f32, len(verts)), "c": ti.Vector.field(3, ti.f32, len(verts)),
             "i": ti.field(ti.i32, len(idx))}
        m["v"].from_numpy(np.asarray(verts, np.float32))
        m["nrm"].from_numpy(np.asarray(normals, np.float32))
        m["c"].from_numpy(np.asarray(colors, np.float32))
        m["i"].from_numpy(np.asarray(idx, np.int32))
        return m

    def set_scene(self, domain_min, domain_max, colliders) -> None:
        self.colliders = tuple(colliders)
        self.walls, self.meshes = [], []        # (another scene's, on a reload into the same renderer)
        if domain_min is not None:
            for w in domain_walls(domain_min, domain_max):
                f = self._mesh_fields(w["verts"], np.tile(w["normal"], (len(w["verts"]), 1)),
                                      np.asarray(w["colors"]) ** (1 / 2.2), w["indices"])
                f.update(normal=w["normal"], point=w["point"], floor=w["floor"])
                if w["floor"]:
                    f["base"] = ti.Vector.field(3, ti.f32, len(w["verts"]))
                    f["base"].from_numpy(np.asarray(w["colors"], np.float32))
                self.walls.append(f)
        for c in self.colliders:
            v, n, idx = collider_mesh(c, domain_min, domain_max)
            if len(idx):
                self.meshes.append(self._mesh_fields(v, n, np.tile(_srgb(COLLIDER_RGB), (len(v), 1)), idx))

    @ti.kernel
    def _prepare(self, state: ti.template(), model: ti.template(), eye: ti.types.vector(3, ti.f32),
                 bg: ti.types.vector(3, ti.f32), fog_near: ti.f32, fog_span: ti.f32, radius_scale: ti.f32):
        """f32 position / radius, and the colour: linear colour x occlusion terms, fogged toward
        the background with distance (app.render's depth cue), gamma-encoded.  Slots beyond the
        live count are parked with radius 0.  ``radius_scale``: see ``render``."""
        for i in range(self.capacity):
            if i < state.particle_count[None]:
                p = ti.cast(state.particle_x[i], ti.f32)
                self.position[i] = p
                self.radius[i] = ti.cast(model.particle_radius[i], ti.f32) * radius_scale
                t = self.grid.particle_light[i]
                sky = 0.5 * (t[0] + t[1])
                col = self.colors.particle_color[i] * (0.22 + 0.78 * sky) * t[2]
                f = 0.55 * ti.min(ti.max(((p - eye).norm() - fog_near) / fog_span, 0.0), 1.0)
                col = col * (1.0 - f) + bg * f
                self.shaded[i] = ti.pow(ti.min(ti.max(col, 0.0), 1.0), 1.0 / 2.2)
            else:
                self.radius[i] = 0.0

    @ti.kernel
    def _floor_shadow(self, v: ti.template(), base: ti.template(), out: ti.template(), lift: ti.f32):
        """The floor's vertex colours: linear base x the grid's sky and AO terms, gamma-encoded."""
        for k in v:
            q = v[k] + ti.Vector([0.0, lift, 0.0])
            sky = self.grid.sample(self.grid.sky, q, 1.0)
            occ = self.grid.sample(self.grid.occupancy, q, 0.0)
            ao = 1.0 - 0.7 * ti.min(occ / 0.6, 1.0)
            # GGUI lights the mesh itself: only the shadow and AO go into the vertex colour
            out[k] = ti.pow(ti.min(ti.max(base[k] * (0.3 + 0.7 * sky) * ao, 0.0), 1.0), 1.0 / 2.2)

    def render(self, state, model, camera, scene_radius: float) -> None:
        if self._unshown:   # offscreen, the last frame was never read: reading ends it (GGUI would
            self.window.get_image_buffer_as_numpy()    # draw both; show() is for a shown window only)
        eye, target, up, fov = camera
        dist = float(np.linalg.norm(np.subtract(eye, target)))
        fog_near = max(dist - 0.25 * scene_radius, 0.0)
        bg = tuple(float(c) for c in self.background)
        # GGUI 1.7.4 draws a particle's sprite (width / height) times too large (measured: a sphere
        # of radius r spans 2 r (W / H) of the image's height units), so the radius goes in scaled
        self._prepare(state, model, tuple(map(float, eye)), bg, fog_near, max(scene_radius, 1e-6),
                      self.height / self.width)
        cam = self.camera
        cam.position(*map(float, eye))
        cam.lookat(*map(float, target))
        fwd, _, up_v = _look_at(eye, target, up)
        cam.up(*map(float, up_v))
        cam.fov(float(fov))
        cam.z_near(max(1e-3, 1e-3 * dist))
        cam.z_far(4.0 * (dist + scene_radius))
        sc = self.scene
        sc.set_camera(cam)
        # GGUI lights gamma-encoded colours: light L there is app.render's L ** (1 / 2.2), so its
        # ambient ~0.3 becomes ~0.5 and a lit side (~1) stays ~1
        sc.ambient_light((0.47, 0.47, 0.47))
        light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
        sc.point_light(tuple(map(float, np.asarray(target) + light * 50.0 * (dist + scene_radius))), (0.58, 0.58, 0.58))
        self.canvas.set_image(self.backdrop)
        for w in self.walls:                      # the far walls: their inner side faces the eye
            if float(np.dot(np.asarray(eye) - w["point"], w["normal"])) > 0:
                if w["floor"]:
                    self._floor_shadow(w["v"], w["base"], w["c"], 0.3 * self.grid.cell)
                self._mesh(w)
        for m in self.meshes:
            self._mesh(m)
        sc.particles(self.position, radius=0.0, per_vertex_color=self.shaded, per_vertex_radius=self.radius,
                     index_count=int(state.count()))
        self.canvas.scene(sc)
        self._unshown = self.own_window

    def _mesh(self, m) -> None:
        self.scene.mesh_instance(m["v"], indices=m["i"], normals=m["nrm"], per_vertex_color=m["c"], two_sided=True,
                                 transforms=self.identity)

    def to_uint8(self) -> np.ndarray:
        """(height, width, 3) uint8, row 0 at the top (a host read of the frame)."""
        img = self.window.get_image_buffer_as_numpy()      # (width, height, 4) in [0, 1], y up
        self._unshown = False
        return (np.clip(np.transpose(img[:, :, :3], (1, 0, 2))[::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
