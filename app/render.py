"""Software renderer: shaded sphere impostors with depth, drawn by Taichi kernels into an
image field.  Needs no display and no Vulkan, so it works on every arch and headless.

Per frame, each step one parallel loop:
  1. colours (``ParticleColors``): the ``color_by`` palette per particle (app.palettes);
  2. occlusion (``OcclusionGrid``): particles splat their volume into a coarse voxel grid, and
     a column pass turns it into the light that reaches each cell from above ("sky"
     transmittance).  It gives the floor and walls a soft shadow under the particles, and
     every surface an ambient-occlusion term, without tracing a ray per pixel;
  3. per particle, over its projected disc: the depth of the sphere's front, packed with the
     particle index into one 64-bit key -> atomic_min (nearest wins; on a tie the largest index,
     the same every run);
  4. per pixel: shade the owning sphere, the colliders and the inside of the domain box, the
     background gradient, the depth cue (fog toward the background with distance); where the
     owners of the pixel and its 4 neighbours differ (a silhouette), 4 rotated-grid samples
     are shaded against those candidates and averaged (supersampled edges); then gamma and
     8-bit encoding into the final (height, width, 3) layout.

Every frame source (window viewer, PNG/MP4 exporter) takes the frame a renderer produces; the
GGUI renderer (app.ggui_render) takes the same colours, camera and occlusion terms.
"""

import math

import numpy as np
import taichi as ti

from sim.runtime import data_oriented
from . import palettes

MAX_COLLIDERS = 64
MAX_PALETTE = 128       # colours of color_by = "emitter" (particle groups + emitters)
DEPTH_SCALE = float(2 ** 30)
EMPTY_KEY = 2 ** 63 - 1
INDEX_BASE = 2 ** 31 - 1    # key = depth << 32 | (INDEX_BASE - index): a tie goes to the largest index

# collider kinds in the render table
K_PLANE, K_BOX, K_SPHERE, K_CAPSULE, K_CONVEX = 0, 1, 2, 3, 4
MAX_HULL_PLANES = 64

COLOR_MODES = ("speed", "cluster", "mass", "frequency", "emitter")
TILE = 8                            # pixels per side of the splat's tiles (Renderer._tile_max)
GAMMA_TABLE = 4096                  # entries of the 8-bit gamma table (Renderer._gamma_255)
RAMP_TABLE = 1024                   # entries of each scalar colour ramp's table (ParticleColors._ramp)
RAMP_ROWS = 3                       # the ramps tabled: viridis (speed), magma (mass), plasma (frequency)
LIGHT = (0.32, 0.88, 0.36)          # key light direction (mostly from above: the shadow is cast down)
SKY_SIGMA = 0.8                     # extinction per cell of full occupancy (3 layers of spheres ~ half light)
GRID_MAX = 96                       # cells along the grid's longest side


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


def gamma_table() -> np.ndarray:
    """255 * x^(1/2.2) at x = (j / GAMMA_TABLE)^2, j = 0 .. GAMMA_TABLE: indexed by sqrt(x), where
    the curve s^(1/1.1) is nearly straight (its slope stays finite at 0, unlike x^(1/2.2)), so
    linear interpolation between entries is within 0.02 of a level of the exact value (the second
    derivative bound h^2/8 |g''| beyond the first entry, g(h)/10 inside it; tests/test_render.py)."""
    s = np.arange(GAMMA_TABLE + 1, dtype=np.float64) / GAMMA_TABLE
    return (255.0 * (s * s) ** (1.0 / 2.2)).astype(np.float32)


@ti.func
def background_gradient(u, v, bg):
    """Linear background at image point (u, v) in [0, 1]^2 (v up): a vertical gradient, darker
    below and lighter, a little bluer above, with a vignette (both renderers)."""
    top = bg * 1.55 + ti.Vector([0.010, 0.016, 0.030])
    bottom = bg * 0.45
    s = v * v * (3.0 - 2.0 * v)
    return (bottom + (top - bottom) * s) * (1.0 - 0.45 * ((u - 0.5) * (u - 0.5) + (v - 0.5) * (v - 0.5)))


@data_oriented
class ParticleColors:
    """Per-particle linear RGB for one ``color_by`` mode (both renderers draw these)."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.particle_color = ti.Vector.field(3, ti.f32, self.capacity)   # linear RGB in [0, 1]
        self.palette = ti.Vector.field(3, ti.f32, MAX_PALETTE)           # color_by = "emitter" (app.emitters)
        self.ramp_table = ti.Vector.field(3, ti.f32, (RAMP_ROWS, RAMP_TABLE + 1))   # linear RGB per ramp
        self._fill_ramps()

    @ti.kernel
    def _fill_ramps(self):
        """The scalar modes' ramps in linear RGB at u = j / RAMP_TABLE (rows: RAMP_ROWS)."""
        for m, j in self.ramp_table:
            u = ti.cast(j, ti.f32) / RAMP_TABLE
            c = palettes.viridis(u)
            if m == 1:
                c = palettes.magma(u)
            elif m == 2:
                c = palettes.plasma(u)
            self.ramp_table[m, j] = palettes.srgb_to_linear(c)

    @ti.func
    def _ramp(self, m, u):
        """Linear RGB of ramp row m at u in [0, 1] (clamped): the table, linear between entries,
        one lookup instead of a polynomial and three powers per particle.  Within 1e-4 of the
        ramp's own value (h^2/8 |f''| with h = 1 / RAMP_TABLE; most where a channel's clamp to
        [0, 1] kinks, in magma), 0.02 of an 8-bit level after gamma (tests/test_render.py)."""
        x = ti.min(ti.max(u, 0.0), 1.0) * RAMP_TABLE
        j = ti.min(ti.max(ti.cast(x, ti.i32), 0), RAMP_TABLE - 1)
        a = self.ramp_table[m, j]
        return a + (x - ti.cast(j, ti.f32)) * (self.ramp_table[m, j + 1] - a)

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
            u = (s - lo) / ti.max(hi - lo, 1e-12)
            m = 0                           # viridis
            if mode == 1:
                m = 1                       # magma
            elif mode == 3:
                m = 2                       # plasma
            self.particle_color[i] = self._ramp(m, u)

    def set_palette(self, colors) -> None:
        """Linear RGB per palette index (app.emitters.palette); rows beyond MAX_PALETTE wrap."""
        colors = np.asarray(colors, np.float32).reshape(-1, 3)
        table = colors[np.arange(MAX_PALETTE) % len(colors)] if len(colors) else np.ones((MAX_PALETTE, 3), np.float32)
        self.palette.from_numpy(np.ascontiguousarray(table, np.float32))

    @ti.kernel
    def _color_palette(self, state: ti.template(), model: ti.template()):
        """tag = palette index + (1 - brightness) / 2  (app.emitters): colour times brightness,
        smoothed (smoothstep) and with a floor so a dark particle still reads as its emitter's hue."""
        for i in range(state.particle_count[None]):
            tag = model.particle_tag[i]
            k = ti.cast(ti.floor(tag), ti.i32)
            b = ti.min(ti.max(1.0 - 2.0 * (tag - ti.cast(k, ti.f32)), 0.0), 1.0)
            b = b * b * (3.0 - 2.0 * b)
            k = ti.min(ti.max(k, 0), MAX_PALETTE - 1)
            self.particle_color[i] = self.palette[k] * (0.18 + 0.82 * b)

    @ti.kernel
    def _color_label(self, state: ti.template(), label: ti.template()):
        for i in range(state.particle_count[None]):
            self.particle_color[i] = palettes.srgb_to_linear(palettes.sinebow(label[i]))

    @ti.kernel
    def _grade(self, state: ti.template(), m: ti.types.matrix(3, 3, ti.f32)):
        for i in range(state.particle_count[None]):
            self.particle_color[i] = ti.min(ti.max(m @ self.particle_color[i], 0.0), 1.0)

    def color(self, state, model, color_by: str, scale: tuple[float, float], labels=None, grade=None) -> None:
        """``grade``: a (3, 3) colour matrix applied after the palette (app.palettes.color_grade:
        the bindings' ``render.color`` / ``render.color.hue``); None: none, no launch."""
        if color_by == "cluster" and labels is not None:
            self._color_label(state, labels)
        elif color_by == "emitter":
            self._color_palette(state, model)
        else:
            mode = {"speed": 0, "mass": 1, "frequency": 3, "cluster": 2}[color_by]
            self._color_scalar(state, model, mode, float(scale[0]), float(scale[1]))
        if grade is not None:
            self._grade(state, ti.Matrix(np.asarray(grade, np.float32).tolist(), ti.f32))


def grid_box(domain_min, domain_max, points: np.ndarray):
    """The box the occlusion grid covers: the domain, else the particles' box grown by half."""
    if domain_min is not None:
        return np.asarray(domain_min, float), np.asarray(domain_max, float)
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = 0.5 * (hi - lo) + 1e-3
    return lo - pad, hi + pad


@data_oriented
class OcclusionGrid:
    """A coarse voxel grid of particle occupancy (fraction of a cell's volume) and of the
    light that reaches each cell from straight above: T = exp(-SKY_SIGMA * sum of occupancy
    above, half of the own cell).  Allocated once; four kernels per frame."""

    def __init__(self, capacity: int, lo, hi, radius: float):
        # fields for the largest layout: a scene loaded into the running World (the window's
        # reload) takes another box or radius by field writes (``set_layout``), no compile
        full = (GRID_MAX, GRID_MAX, GRID_MAX)
        self.occupancy = ti.field(ti.f32, full)    # [-] sphere volume / cell volume, cells [0, dims)
        self.sky = ti.field(ti.f32, full)          # [-] light from above, 0..1
        self.particle_light = ti.Vector.field(3, ti.f32, capacity)   # (sky at top, sky at centre, ao)
        self.corner_cell = ti.field(ti.f32, 4)     # [m] the grid's low corner (x, y, z) and its cell size
        self.shape = ti.Vector.field(3, ti.i32, ())   # cells per axis in use
        self.set_layout(lo, hi, radius)

    @staticmethod
    def layout(lo, hi, radius: float) -> tuple:
        """(corner, cells per axis, cell size) of the grid over the box lo..hi for particles of
        ``radius``: cells of 2.5 r, at most GRID_MAX along the longest side."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        ext = np.maximum(hi - lo, 1e-6)
        cell = max(float(ext.max()) / GRID_MAX, 2.5 * float(radius))
        dims = tuple(int(max(1, min(GRID_MAX, math.ceil(e / cell)))) for e in ext)
        return tuple(map(float, lo)), dims, cell

    def set_layout(self, lo, hi, radius: float) -> None:
        """Lay the grid over the box lo..hi for particles of ``radius`` (``layout``)."""
        self.lo, self.dims, self.cell = self.layout(lo, hi, radius)
        self.corner_cell.from_numpy(np.array(self.lo + (self.cell,), np.float32))
        self.shape[None] = self.dims

    @ti.func
    def _corner(self):
        return ti.Vector([self.corner_cell[0], self.corner_cell[1], self.corner_cell[2]])

    @ti.kernel
    def _clear(self):
        d = self.shape[None]
        for I in ti.grouped(ti.ndrange(d[0], d[1], d[2])):
            self.occupancy[I] = 0.0

    @ti.kernel
    def _splat(self, state: ti.template(), model: ti.template()):
        """Trilinear splat of each sphere's volume (so the terms move smoothly)."""
        lo = self._corner()
        inv = 1.0 / self.corner_cell[3]
        d = self.shape[None]
        for i in range(state.particle_count[None]):
            g = (ti.cast(state.particle_x[i], ti.f32) - lo) * inv - 0.5
            r = ti.cast(model.particle_radius[i], ti.f32) * inv
            vol = 4.18879 * r * r * r
            base = ti.cast(ti.floor(g), ti.i32)
            f = g - ti.cast(base, ti.f32)
            for o in ti.static(ti.grouped(ti.ndrange(2, 2, 2))):
                c = base + o
                w = 1.0
                for a in ti.static(range(3)):
                    w *= f[a] if o[a] == 1 else 1.0 - f[a]
                if 0 <= c[0] < d[0] and 0 <= c[1] < d[1] and 0 <= c[2] < d[2]:
                    ti.atomic_add(self.occupancy[c], w * vol)

    @ti.kernel
    def _sky(self):
        d = self.shape[None]
        for ix, iz in ti.ndrange(d[0], d[2]):
            acc = 0.0
            for k in range(d[1]):                   # serial down the column
                iy = d[1] - 1 - k
                occ = self.occupancy[ix, iy, iz]
                depth = acc + 0.5 * occ
                light = 1.0                         # exp(0): open sky, no exp (most cells above the particles)
                if depth > 0.0:
                    light = ti.exp(-SKY_SIGMA * depth)
                self.sky[ix, iy, iz] = light
                acc += occ

    def update(self, state, model) -> None:
        self._clear()
        self._splat(state, model)
        self._sky()
        self._particle_terms(state)

    @ti.func
    def locate(self, p):
        """Where world point p falls for trilinear sampling: (cell, f), the lowest of the 8 cells
        packed as ix | iy << 10 | iz << 20 (GRID_MAX <= 1023) and the weights' fractions, or cell
        -1 beyond the grid.  Every field sampled at one point shares it (``sample_at``)."""
        g = (p - self._corner()) / self.corner_cell[3] - 0.5
        cell = -1
        f = ti.Vector([0.0, 0.0, 0.0])
        hi = self.shape[None]
        if (g[0] > -1.0 and g[1] > -1.0 and g[2] > -1.0 and g[0] < hi[0] and g[1] < hi[1]
                and g[2] < hi[2]):
            gc = ti.min(ti.max(g, 0.0), ti.cast(hi - 1, ti.f32))
            base = ti.min(ti.cast(ti.floor(gc), ti.i32), hi - 2)
            base = ti.max(base, 0)
            f = ti.min(ti.max(gc - ti.cast(base, ti.f32), 0.0), 1.0)
            cell = base[0] | (base[1] << 10) | (base[2] << 20)
        return cell, f

    @ti.func
    def sample_at(self, field: ti.template(), cell, f, outside):
        """Trilinear value of ``field`` at a point ``locate`` gave (``outside`` beyond the grid)."""
        val = outside
        if cell >= 0:
            hi = self.shape[None]
            base = ti.Vector([cell & 1023, (cell >> 10) & 1023, cell >> 20])
            val = 0.0
            for o in ti.static(ti.grouped(ti.ndrange(2, 2, 2))):
                c = ti.min(base + o, hi - 1)
                w = 1.0
                for a in ti.static(range(3)):
                    w *= f[a] if o[a] == 1 else 1.0 - f[a]
                val += w * field[c]
        return val

    @ti.func
    def sample(self, field: ti.template(), p, outside):
        """Trilinear value of ``field`` at world point p (``outside`` beyond the grid)."""
        cell, f = self.locate(p)
        return self.sample_at(field, cell, f, outside)

    @ti.func
    def light_at(self, cell, f):
        """(sky, ao) at a point ``locate`` gave (see ``light_terms``)."""
        sky = self.sample_at(self.sky, cell, f, 1.0)
        occ = self.sample_at(self.occupancy, cell, f, 0.0)
        return sky, 1.0 - 0.7 * ti.min(occ / 0.6, 1.0)

    @ti.func
    def light_point(self, p, n):
        """The point whose light a surface point p with normal n takes: half a cell out along n."""
        return p + n * (0.6 * self.corner_cell[3])

    @ti.func
    def light_terms(self, p, n):
        """(sky, ao) at a surface point p with normal n: light from above reaching p, and
        1 - the occupancy half a cell out along n (ambient occlusion)."""
        cell, f = self.locate(self.light_point(p, n))
        return self.light_at(cell, f)

    @ti.kernel
    def _particle_terms(self, state: ti.template()):
        """Per particle: sky light at its top and at its centre, and its ambient occlusion (the
        occupancy around it beyond its own share)."""
        for i in range(state.particle_count[None]):
            p = ti.cast(state.particle_x[i], ti.f32)
            top = self.sample(self.sky, p + ti.Vector([0.0, 0.6 * self.corner_cell[3], 0.0]), 1.0)
            cell, f = self.locate(p)
            mid = self.sample_at(self.sky, cell, f, 1.0)
            occ = self.sample_at(self.occupancy, cell, f, 0.0)
            self.particle_light[i] = ti.Vector([top, mid, 1.0 - 0.55 * ti.min(ti.max(occ - 0.25, 0.0) / 0.45, 1.0)])

    @ti.kernel
    def shade_particles(self, state: ti.template(), colors: ti.template(), out: ti.template()):
        """Per-particle colour times its occlusion terms (for GGUI, which draws no shadows)."""
        for i in range(state.particle_count[None]):
            t = self.particle_light[i]
            out[i] = colors[i] * (0.3 + 0.7 * (0.5 * t[0] + 0.5 * t[1])) * t[2]


@data_oriented
class Renderer:
    """Allocated once per world: image, depth-and-owner keys, 8-bit frame, occlusion grid."""

    def __init__(self, capacity: int, width: int, height: int, background=(0.08, 0.09, 0.11),
                 colors: ParticleColors | None = None, grid: OcclusionGrid | None = None):
        self.width, self.height = int(width), int(height)
        self.capacity = int(capacity)
        self.colors = colors if colors is not None else ParticleColors(capacity)
        self.grid = grid
        self.has_grid = grid is not None
        self.pixel_key = ti.field(ti.i64, (self.width, self.height))         # depth << 32 | owner
        # the largest key per TILE x TILE block between the splat's two passes (_tile_max)
        self.tile_key = ti.field(ti.i64, (-(-self.width // TILE), -(-self.height // TILE)))
        # per particle: the frame (stamp) in which it last owned a pixel centre (_shade marks it);
        # the splat's first pass takes those of the frame before
        self.particle_seen = ti.field(ti.i32, self.capacity)
        self.stamp = 0
        # the 8-bit sRGB frame, row 0 at the top: host memory the shading kernel writes into (on the
        # cpu arch in place; on a GPU Taichi copies it back after the launch), so no field -> numpy pass
        self.frame = np.zeros((self.height, self.width, 3), np.uint8)
        self.gamma_table = ti.field(ti.f32, GAMMA_TABLE + 1)
        # per pixel, the domain's far walls while the camera stays (_cache_domain; env_key: for
        # which camera): distance [m] (1e30: no wall), ambient and direct parts of the lit colour
        # and the fog's share (linear RGB), the occlusion grid cell and weights of its light
        shape = (self.width, self.height)
        self.env_t = ti.field(ti.f32, shape)
        self.env_ambient = ti.Vector.field(3, ti.f32, shape)
        self.env_direct = ti.Vector.field(3, ti.f32, shape)
        self.env_fog = ti.Vector.field(3, ti.f32, shape)
        self.env_cell = ti.field(ti.i32, shape)
        self.env_frac = ti.Vector.field(3, ti.f32, shape)
        self.env_key = None
        self.gamma_table.from_numpy(gamma_table())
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
        self.colliders = ()

    @property
    def particle_color(self):
        return self.colors.particle_color

    def set_palette(self, colors) -> None:
        self.colors.set_palette(colors)

    def color(self, state, model, color_by: str, scale, labels=None, grade=None) -> None:
        self.colors.color(state, model, color_by, scale, labels, grade)

    # ------------------------------------------------------------------ setup

    def set_scene(self, domain_min, domain_max, colliders) -> None:
        self.env_key = None                 # the walls' cache is the old domain's
        if domain_min is not None:
            self.has_domain = 1
            self.domain_lo, self.domain_hi = tuple(map(float, domain_min)), tuple(map(float, domain_max))
            self.has_domain_f[None] = 1
            self.domain_lo_f[None] = self.domain_lo
            self.domain_hi_f[None] = self.domain_hi
        colliders = list(colliders)[:MAX_COLLIDERS]
        self.colliders = tuple(colliders)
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

    # ------------------------------------------------------------------ passes

    @ti.kernel
    def _clear(self):
        for i, j in self.pixel_key:
            self.pixel_key[i, j] = ti.i64(EMPTY_KEY)

    @ti.func
    def _pixel_ray(self, px, py, eye, fwd, right, up, tan_half, aspect):
        """Unit ray through image point (px, py) in pixels (pixel centres at + 0.5)."""
        sx = (2.0 * px / self.width - 1.0) * tan_half * aspect
        sy = (2.0 * py / self.height - 1.0) * tan_half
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

    @ti.func
    def _disc(self, state: ti.template(), model: ti.template(), i, eye, fwd, right, up, tan_half, aspect, far):
        """Sphere i on screen: its footprint box (x0, x1, y0, y1; empty behind the eye), the disc's
        centre and radius [px], and its key (depth of the sphere's front << 32 | INDEX_BASE - i)."""
        sx = 0.5 * self.width / (tan_half * aspect)     # pixels per unit of x / z
        sy = 0.5 * self.height / tan_half
        c = ti.cast(state.particle_x[i], ti.f32)
        r = ti.cast(model.particle_radius[i], ti.f32)
        x0, x1, y0, y1 = self._footprint(c, r, eye, fwd, right, up, tan_half, aspect)
        d = c - eye
        z = d.dot(fwd)
        cx = 0.5 * self.width + d.dot(right) / z * sx
        cy = 0.5 * self.height + d.dot(up) / z * sy
        rr = r / ti.sqrt(ti.max(z * z - r * r, 1e-12)) * ti.max(sx, sy)   # disc radius [px]
        q = ti.cast(ti.min(ti.max(d.norm() - r, 0.0) / far, 1.0) * DEPTH_SCALE, ti.i64)
        key = (q << 32) + ti.cast(INDEX_BASE - i, ti.i64)
        return x0, x1, y0, y1, cx, cy, rr, key

    @ti.func
    def _splat_disc(self, x0, x1, y0, y1, cx, cy, rr, key):
        for px in range(x0, x1 + 1):
            for py in range(y0, y1 + 1):
                ex = px + 0.5 - cx
                ey = py + 0.5 - cy
                if ex * ex + ey * ey <= rr * rr and key < self.pixel_key[px, py]:
                    ti.atomic_min(self.pixel_key[px, py], key)

    @ti.kernel
    def _splat_seen(self, state: ti.template(), model: ti.template(), eye: ti.types.vector(3, ti.f32),
                    fwd: ti.types.vector(3, ti.f32), right: ti.types.vector(3, ti.f32),
                    up: ti.types.vector(3, ti.f32), tan_half: ti.f32, aspect: ti.f32, far: ti.f32, stamp: ti.i32):
        """Nearest sphere per pixel centre, pass 1: atomic_min of each sphere's key over the pixels
        inside its projected disc, for the spheres that owned a pixel in the frame before (``seen``
        = stamp).  One depth per sphere, not per pixel: it only decides ownership, and where two
        spheres' images meet (their pixels and neighbours own different spheres) the shading pass
        intersects the candidates exactly."""
        for i in range(state.particle_count[None]):
            if self.particle_seen[i] == stamp:
                x0, x1, y0, y1, cx, cy, rr, key = self._disc(state, model, i, eye, fwd, right, up, tan_half,
                                                             aspect, far)
                self._splat_disc(x0, x1, y0, y1, cx, cy, rr, key)

    @ti.kernel
    def _tile_max(self):
        """The largest key (the farthest owner, or EMPTY_KEY) of each TILE x TILE block of pixels."""
        for tx, ty in self.tile_key:
            m = ti.i64(0)
            for a, b in ti.ndrange(TILE, TILE):
                px = tx * TILE + a
                py = ty * TILE + b
                if px < self.width and py < self.height:
                    m = ti.max(m, self.pixel_key[px, py])
            self.tile_key[tx, ty] = m

    @ti.kernel
    def _splat_rest(self, state: ti.template(), model: ti.template(), eye: ti.types.vector(3, ti.f32),
                    fwd: ti.types.vector(3, ti.f32), right: ti.types.vector(3, ti.f32),
                    up: ti.types.vector(3, ti.f32), tan_half: ti.f32, aspect: ti.f32, far: ti.f32, stamp: ti.i32):
        """Pass 2: the other spheres, each skipped where every tile its footprint touches is nearer
        everywhere than it already (the tile's largest key below its key): it could win no pixel
        there, since keys only fall.  So the keys are those of splatting every sphere, whichever
        spheres pass 1 took; pass 1 only decides how many pass 2 can skip (most hidden ones)."""
        for i in range(state.particle_count[None]):
            if self.particle_seen[i] != stamp:
                x0, x1, y0, y1, cx, cy, rr, key = self._disc(state, model, i, eye, fwd, right, up, tan_half,
                                                             aspect, far)
                hidden = True                   # (an empty footprint: nothing to splat either)
                for tx in range(x0 // TILE, x1 // TILE + 1):
                    for ty in range(y0 // TILE, y1 // TILE + 1):
                        if self.tile_key[tx, ty] > key:
                            hidden = False
                if x1 >= x0 and y1 >= y0 and not hidden:
                    self._splat_disc(x0, x1, y0, y1, cx, cy, rr, key)

    @ti.func
    def _owner(self, px, py):
        owner = -1
        if 0 <= px < self.width and 0 <= py < self.height:
            k = self.pixel_key[px, py]
            if k != ti.i64(EMPTY_KEY):
                owner = INDEX_BASE - ti.cast(k & ti.i64(0xFFFFFFFF), ti.i32)
        return owner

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

    @ti.func
    def _background(self, px, py, bg):
        return background_gradient((ti.cast(px, ti.f32) + 0.5) / self.width,
                                   (ti.cast(py, ti.f32) + 0.5) / self.height, bg)

    @ti.func
    def _surface_terms(self, p, n):
        sky, ao = 1.0, 1.0
        if ti.static(self.has_grid):
            sky, ao = self.grid.light_terms(p, n)
        return sky, ao

    @ti.func
    def _lit_parts(self, n, d, base, shininess, spec_k):
        """Lambert + hemisphere ambient + Blinn specular as (ambient, direct): the colour is
        ambient * ao + direct * (0.22 + 0.78 sky), linear in the occlusion grid's two terms."""
        light = ti.Vector(LIGHT).normalized()
        diff = ti.max(n.dot(light), 0.0)
        hv = (light - d).normalized()
        spec = ti.pow(ti.max(n.dot(hv), 0.0), shininess)
        return base * (0.21 + 0.09 * n[1]), base * (0.82 * diff) + spec_k * spec

    @ti.func
    def _lit(self, n, d, base, shininess, spec_k, sky, ao):
        """Lambert + hemisphere ambient + Blinn specular, times the occlusion grid's sky and AO terms."""
        amb, direct = self._lit_parts(n, d, base, shininess, spec_k)
        return amb * ao + direct * (0.22 + 0.78 * sky)

    @ti.func
    def _fog(self, col, t, bgc, fog_near, fog_span):
        """Depth cue: fade toward the background with distance from the camera."""
        f = 0.55 * ti.min(ti.max((t - fog_near) / fog_span, 0.0), 1.0)
        return col * (1.0 - f) + bgc * f

    @ti.func
    def _sphere_color(self, state: ti.template(), model: ti.template(), i, eye, d, t):
        c = ti.cast(state.particle_x[i], ti.f32)
        p = eye + t * d
        n = (p - c).normalized()
        sky, ao = 1.0, 1.0
        if ti.static(self.has_grid):      # per particle (OcclusionGrid._particle_terms), along n.y
            t3 = self.grid.particle_light[i]
            sky = t3[1] + (t3[0] - t3[1]) * ti.max(n[1], 0.0)
            ao = t3[2]
        col = self._lit(n, d, self.colors.particle_color[i], 48.0, 0.22, sky, ao)
        rim = ti.pow(1.0 - ti.max(-d.dot(n), 0.0), 4.0)
        return col + 0.06 * rim * ti.Vector([0.7, 0.8, 1.0])

    @ti.func
    def _environment(self, px, py, d, eye, bgc, has_domain: ti.template(), has_colliders: ti.template(),
                     fog_near, fog_span):
        """(t, colour) of what a ray meets behind the particles: a collider, the inside of the
        domain box (its far walls, checkered; the floor carries the particles' shadow) or the
        background (t = 1e30).  The walls come from the cache ``_cache_domain`` filled."""
        col = bgc
        t_best = 1e30
        if ti.static(has_colliders):  # compiled only for scenes with colliders
            tc, nc = self._ray_colliders(eye, d)
            if tc > 0:
                t_best = tc
                nn = nc if nc.dot(d) < 0 else -nc
                sky, ao = self._surface_terms(eye + tc * d, nn)
                col = self._fog(self._lit(nn, d, ti.Vector([0.50, 0.52, 0.58]), 24.0, 0.08, sky, ao),
                                tc, bgc, fog_near, fog_span)
        if ti.static(has_domain):
            if t_best > 1e29 and self.env_t[px, py] < 1e29:
                # inside of the domain box (its far walls): geometry and lighting from the
                # per-pixel cache (_cache_domain); only the occlusion grid's terms are this frame's
                t_best = self.env_t[px, py]
                sky, ao = 1.0, 1.0
                if ti.static(self.has_grid):
                    sky, ao = self.grid.light_at(self.env_cell[px, py], self.env_frac[px, py])
                col = self.env_ambient[px, py] * ao + self.env_direct[px, py] * (0.22 + 0.78 * sky) \
                    + self.env_fog[px, py]
        return t_best, col

    @ti.func
    def _domain_wall(self, d, eye, dlo, dhi):
        """Where the ray (eye, d) leaves the domain box, seen from inside: (t, point, inward normal,
        checkered base colour); t = 1e30 where it misses the box."""
        t_exit = 1e30
        ax = 0
        t_enter = -1e30
        for a in ti.static(range(3)):
            if ti.abs(d[a]) > 1e-9:
                t1 = (dlo[a] - eye[a]) / d[a]
                t2 = (dhi[a] - eye[a]) / d[a]
                tf = ti.max(t1, t2)
                t_enter = ti.max(t_enter, ti.min(t1, t2))
                if tf < t_exit:
                    t_exit = tf
                    ax = a
        t = 1e30
        p = ti.Vector([0.0, 0.0, 0.0])
        n = ti.Vector([0.0, 0.0, 0.0])
        base = ti.Vector([0.0, 0.0, 0.0])
        if t_exit > 0 and t_enter <= t_exit:
            t = t_exit
            p = eye + t_exit * d
            u = (p - dlo) / (dhi - dlo)
            chk = 0
            for a in ti.static(range(3)):
                if a != ax:
                    chk += ti.cast(ti.floor(u[a] * 8.0), ti.i32)
                else:
                    n[a] = -1.0 if d[a] > 0 else 1.0
            shade = 0.15 if ax == 1 else 0.10
            if chk % 2 == 0:
                shade *= 1.15
            base = ti.Vector([shade, shade, shade * 1.08])
        return t, p, n, base

    @ti.kernel
    def _cache_domain(self, eye: ti.types.vector(3, ti.f32), fwd: ti.types.vector(3, ti.f32),
                      right: ti.types.vector(3, ti.f32), up: ti.types.vector(3, ti.f32), tan_half: ti.f32,
                      aspect: ti.f32, bg: ti.types.vector(3, ti.f32), dlo: ti.types.vector(3, ti.f32),
                      dhi: ti.types.vector(3, ti.f32), fog_near: ti.f32, fog_span: ti.f32):
        """Per pixel, what of the domain's far walls does not change while the camera stays: the
        wall's distance, its lit colour split into the parts the grid's AO and sky terms scale
        (fog applied: colour = ambient * ao + direct * (0.22 + 0.78 sky) + fog), and where
        its light is sampled.  Run by ``render`` when the camera (or the domain) changed."""
        for px, py in self.env_t:
            bgc = self._background(px, py, bg)
            d = self._pixel_ray(px + 0.5, py + 0.5, eye, fwd, right, up, tan_half, aspect)
            t, p, n, base = self._domain_wall(d, eye, dlo, dhi)
            self.env_t[px, py] = t
            cell = -1
            f = ti.Vector([0.0, 0.0, 0.0])
            amb, direct = self._lit_parts(n, d, base, 16.0, 0.03)
            fog = 0.55 * ti.min(ti.max((t - fog_near) / fog_span, 0.0), 1.0)    # as _fog
            if ti.static(self.has_grid):
                if t < 1e29:
                    cell, f = self.grid.locate(self.grid.light_point(p, n))
            self.env_ambient[px, py] = amb * (1.0 - fog)
            self.env_direct[px, py] = direct * (1.0 - fog)
            self.env_fog[px, py] = bgc * fog
            self.env_cell[px, py] = cell
            self.env_frac[px, py] = f

    @ti.kernel
    def _shade(self, state: ti.template(), model: ti.template(), eye: ti.types.vector(3, ti.f32),
               fwd: ti.types.vector(3, ti.f32), right: ti.types.vector(3, ti.f32),
               up: ti.types.vector(3, ti.f32), tan_half: ti.f32, aspect: ti.f32,
               bg: ti.types.vector(3, ti.f32), fog_near: ti.f32, fog_span: ti.f32, has_domain: ti.template(),
               has_colliders: ti.template(), stamp: ti.i32, frame: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        for px, py in self.pixel_key:
            bgc = self._background(px, py, bg)
            dc = self._pixel_ray(px + 0.5, py + 0.5, eye, fwd, right, up, tan_half, aspect)
            cand = ti.Vector([self._owner(px, py), self._owner(px - 1, py), self._owner(px + 1, py),
                              self._owner(px, py - 1), self._owner(px, py + 1)])
            if cand[0] >= 0:
                self.particle_seen[cand[0]] = stamp      # (every writer writes the same value)
            t_env, env = 1e30, bgc
            need_env = cand[0] < 0 or cand[1] < 0 or cand[2] < 0 or cand[3] < 0 or cand[4] < 0
            if ti.static(has_colliders):
                need_env = True
            if need_env:
                # what lies behind: needed where a ray may miss every candidate (particles lie
                # inside the domain box, so in front of its far walls; colliders may be nearer)
                t_env, env = self._environment(px, py, dc, eye, bgc, has_domain, has_colliders, fog_near,
                                               fog_span)
            # inside one sphere's image (all 5 owners equal): one sample at the centre;
            # a silhouette: 4 rotated-grid samples, each against the 5 candidates
            edge = not (cand[0] == cand[1] and cand[0] == cand[2] and cand[0] == cand[3] and cand[0] == cand[4])
            col = env
            if not edge:
                if cand[0] >= 0:
                    i = cand[0]
                    t = _ray_sphere(eye, dc, ti.cast(state.particle_x[i], ti.f32),
                                    ti.cast(model.particle_radius[i], ti.f32))
                    if t > 0 and t < t_env:
                        col = self._fog(self._sphere_color(state, model, i, eye, dc, t), t, bgc, fog_near, fog_span)
            else:
                # which candidate each sample ray meets first (-1: none); then each distinct hit
                # sphere is shaded once, along its first sample ray, and weighted by its samples
                hit = ti.Vector([-1, -1, -1, -1])
                hit_t = ti.Vector([0.0, 0.0, 0.0, 0.0])
                for s in ti.static(range(4)):
                    ox = (-0.125, -0.375, 0.375, 0.125)[s]
                    oy = (-0.375, -0.125, 0.125, 0.375)[s]
                    d = self._pixel_ray(px + 0.5 + ox, py + 0.5 + oy, eye, fwd, right, up, tan_half, aspect)
                    best_t = t_env
                    for k in ti.static(range(5)):
                        i = cand[k]
                        if i >= 0:
                            t = _ray_sphere(eye, d, ti.cast(state.particle_x[i], ti.f32),
                                            ti.cast(model.particle_radius[i], ti.f32))
                            if t > 0 and t < best_t:
                                best_t = t
                                hit[s] = i
                    hit_t[s] = best_t
                acc = ti.Vector([0.0, 0.0, 0.0])
                for s in range(4):
                    i = hit[s]
                    first = True
                    w = 0
                    for k in range(4):
                        if hit[k] == i:
                            w += 1
                            if k < s:
                                first = False
                    if first:
                        sample = env
                        if i >= 0:
                            ox = ti.cast((s * 3 + 1) % 4, ti.f32) * 0.25 - 0.375
                            oy = ti.cast(s, ti.f32) * 0.25 - 0.375
                            d = self._pixel_ray(px + 0.5 + ox, py + 0.5 + oy, eye, fwd, right, up, tan_half, aspect)
                            sample = self._fog(self._sphere_color(state, model, i, eye, d, hit_t[s]), hit_t[s], bgc,
                                               fog_near, fog_span)
                        acc += ti.cast(w, ti.f32) * sample
                col = 0.25 * acc
            # linear [0, 1] -> sRGB-ish gamma 1/2.2, 8 bits, row 0 at the top
            c8 = self._gamma_255(col)
            for a in ti.static(range(3)):
                frame[self.height - 1 - py, px, a] = ti.cast(c8[a] + 0.5, ti.u8)

    @ti.func
    def _gamma_255(self, col):
        """255 * clamp(col, 0, 1)^(1/2.2) per channel, from ``gamma_table`` (see gamma_table)."""
        s = ti.sqrt(ti.min(ti.max(col, 0.0), 1.0)) * GAMMA_TABLE
        out = ti.Vector([0.0, 0.0, 0.0])
        for a in ti.static(range(3)):
            j = ti.min(ti.max(ti.cast(s[a], ti.i32), 0), GAMMA_TABLE - 1)
            f = s[a] - ti.cast(j, ti.f32)
            out[a] = self.gamma_table[j] + f * (self.gamma_table[j + 1] - self.gamma_table[j])
        return out

    # ------------------------------------------------------------------ frame

    def render(self, state, model, camera, scene_radius: float) -> None:
        """camera = (eye, target, up, fov_deg); scene_radius bounds the depth range.  Colours
        (``color``) and the occlusion grid (``grid.update``) are the caller's, done before."""
        eye, target, up_hint, fov = camera
        fwd, right, up = _look_at(eye, target, up_hint)
        tan_half = math.tan(math.radians(fov) / 2)
        aspect = self.width / self.height
        dist = float(np.linalg.norm(np.subtract(eye, target)))
        far = 2.0 * (dist + scene_radius) + 1e-6
        args = (tuple(map(float, eye)), tuple(fwd), tuple(right), tuple(up), tan_half, aspect)
        fog_near = max(dist - 0.25 * scene_radius, 0.0)
        fog_span = max(1.0 * scene_radius, 1e-6)
        if self.has_domain:
            key = (args, fog_near, fog_span, self.domain_lo, self.domain_hi)
            if key != self.env_key:         # the camera moved (or the first frame): the walls again
                self._cache_domain(*args, self.background, self.domain_lo, self.domain_hi, fog_near, fog_span)
                self.env_key = key
        seen, self.stamp = self.stamp, self.stamp % (2 ** 31 - 2) + 1
        self._clear()
        self._splat_seen(state, model, *args, far, seen)     # the first frame: stamp 0, every sphere
        self._tile_max()
        self._splat_rest(state, model, *args, far, seen)
        self._shade(state, model, *args, self.background, fog_near, fog_span, bool(self.has_domain),
                    self.collider_count > 0, self.stamp, self.frame)

    def to_uint8(self) -> np.ndarray:
        """(height, width, 3) uint8, row 0 at the top, sRGB-ish gamma (a copy: the next frame
        overwrites ``frame``)."""
        return self.frame.copy()
