"""The renderers: palettes against their reference tables, golden frames per renderer, the
software and GGUI renderers against each other, and the features that make frames worth
sharing (supersampled silhouettes, the floor shadow, the depth cue).

Golden frames are scenes/test_render.toml at frame 0 (no physics), 160 x 100.  Regenerate them
with SANDBOX_UPDATE_GOLDEN=1 after a deliberate change of the look, and look at them.

Tolerances (8-bit levels, per channel):
  * software vs its golden: the renderer is deterministic (ownership by an order-independent
    atomic_min, ties to the largest index), so the same machine reproduces it bit for bit; another
    CPU / LLVM may round pow / sqrt / fast-math differently by an ulp, 1 level after gamma, and an
    ulp can flip which of two touching spheres a silhouette sub-sample meets (a quarter of the
    local contrast on that pixel).  Bound: mean |diff| <= 0.5 and <= 0.5 % of pixels off by > 2.
  * GGUI vs its golden: rasterised by the Vulkan driver (lavapipe here), whose coverage and
    interpolation rules may differ by a pixel row at edges between drivers.  Bound: mean <= 2,
    <= 3 % of pixels off by > 8.
  * software vs GGUI: the same camera, colours, occlusion terms, walls and colliders, but GGUI
    lights gamma-encoded colours with its own Phong model, has no silhouette supersampling and a
    half-pixel different raster convention.  Measured on test_render (2026-12-16, lavapipe): mean
    7.1 levels, 2.8 % of pixels off by > 32 (edges, highlights).  Bound: mean <= 9, <= 5 % > 32.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, SCENES, require_arch

GOLDEN = ROOT / "tests" / "golden"
UPDATE = os.environ.get("SANDBOX_UPDATE_GOLDEN") == "1"

_DRAW = """
import sys
sys.path.insert(0, {root!r})
from app.export import png_bytes
from app.scene import load_scene
from app.session import Session
scene = load_scene({scene!r})
s = Session(scene, arch="cpu", renderer={renderer!r})
open({out!r}, "wb").write(png_bytes(s.draw()))
"""


def draw(tmp_path, renderer: str, scene=SCENES / "test_render.toml") -> np.ndarray:
    """One frame of ``scene`` by ``renderer``, in its own process (GGUI holds a window)."""
    import imageio.v3 as iio
    out = tmp_path / f"{renderer}.png"
    code = _DRAW.format(root=str(ROOT), scene=str(scene), renderer=renderer, out=str(out))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return iio.imread(out)


def diff_stats(a: np.ndarray, b: np.ndarray, level: int) -> tuple[float, float]:
    """(mean |a - b| over pixels and channels, fraction of pixels with a channel off by > level)."""
    assert a.shape == b.shape
    d = np.abs(a.astype(np.int32) - b.astype(np.int32))
    return float(d.mean()), float((d.max(axis=-1) > level).mean())


def check_golden(img: np.ndarray, name: str, mean_max: float, level: int, frac_max: float) -> None:
    import imageio.v3 as iio
    path = GOLDEN / name
    if UPDATE or not path.exists():
        if not UPDATE:
            pytest.fail(f"{path} is missing: run with SANDBOX_UPDATE_GOLDEN=1 and look at it")
        path.parent.mkdir(exist_ok=True)
        iio.imwrite(path, img)
    mean, frac = diff_stats(img, iio.imread(path), level)
    assert mean <= mean_max and frac <= frac_max, f"{name}: mean |diff| {mean:.3f}, {100 * frac:.2f} % > {level}"


# ---------------------------------------------------------------------------- palettes

@pytest.mark.parametrize("name", ["viridis", "plasma", "magma"])
def test_ramps_match_matplotlibs_tables(name):
    cm = pytest.importorskip("matplotlib").colormaps[name]
    from app.palettes import RAMP_RANGE, ramp_numpy
    s = np.linspace(0, 1, 101)
    lo, hi = RAMP_RANGE[name]
    ref = cm(lo + (hi - lo) * s)[:, :3]
    assert np.abs(ramp_numpy(name, s) - ref).max() < 0.03     # the fit's error (docstring: ~0.01)


@pytest.mark.parametrize("name", ["viridis", "plasma", "magma"])
def test_ramps_are_perceptually_ordered(name):
    """Lightness (CIE L* of the sRGB colour) grows along the ramp: equal steps read as steps."""
    from app.palettes import ramp_numpy
    rgb = ramp_numpy(name, np.linspace(0, 1, 64))
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    y = lin @ np.array([0.2126, 0.7152, 0.0722])
    lstar = np.where(y > 216 / 24389, 116 * np.cbrt(y) - 16, y * 24389 / 27)
    assert np.all(np.diff(lstar) > 0)


def test_kernel_palettes_equal_their_numpy_twins():
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app import palettes
    n = 57
    out = ti.Vector.field(3, ti.f32, (4, n))

    @ti.kernel
    def fill():
        for i in range(n):
            s = i / (n - 1)
            out[0, i] = palettes.viridis(s)
            out[1, i] = palettes.plasma(s)
            out[2, i] = palettes.magma(s)
            out[3, i] = palettes.sinebow(i)
    fill()
    got = out.to_numpy()
    s = np.linspace(0, 1, n)
    for k, name in enumerate(("viridis", "plasma", "magma")):
        assert np.abs(got[k] - palettes.ramp_numpy(name, s)).max() < 1e-4
    assert np.abs(got[3] - palettes.sinebow_numpy(np.arange(n))).max() < 1e-4
    # neighbouring cluster labels get distinct hues
    assert np.linalg.norm(np.diff(got[3], axis=0), axis=1).min() > 0.1


def test_particle_colours_table_matches_the_ramps():
    """ParticleColors' scalar modes read a linear-RGB table of each ramp, linear between entries:
    against the numpy twin raised to 2.2 at random u, within the interpolation's bound h^2/8 |f''|
    (1e-4 with h = 1/1024, most at magma's clamp kink) plus the f32 ramp's rounding (1e-4, as above)."""
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app import palettes
    from app.render import ParticleColors
    n = 4096
    u = np.random.default_rng(11).random(n).astype(np.float32)
    u[:3] = (0.0, 1.0, 0.5)
    c = ParticleColors(n)
    uf = ti.field(ti.f32, n)
    uf.from_numpy(u)
    out = ti.Vector.field(3, ti.f32, (3, n))

    @ti.kernel
    def probe():
        for m, i in out:
            out[m, i] = c._ramp(m, uf[i])
    probe()
    got = out.to_numpy()
    for m, name in enumerate(("viridis", "magma", "plasma")):
        assert np.abs(got[m] - palettes.ramp_numpy(name, u) ** 2.2).max() < 2e-4, name


def test_color_grade_turns_hue_about_the_grey_axis_and_scales_brightness():
    # Reference: Rodrigues' rotation about k = (1, 1, 1)/sqrt(3).  A third of a turn is the cyclic
    # permutation r -> g -> b -> r (exact up to float64 rounding); any angle keeps grey and r + g + b.
    from app.palettes import color_grade, grade_numpy
    eps = 1e-12
    np.testing.assert_allclose(color_grade(), np.eye(3), atol=eps)
    np.testing.assert_allclose(color_grade(hue=1.0), np.eye(3), atol=eps)        # a full turn
    third = color_grade(hue=1 / 3)
    np.testing.assert_allclose(third @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=eps)
    np.testing.assert_allclose(third @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=eps)
    rng = np.random.default_rng(3)
    c = rng.random((50, 3))
    m = color_grade(gain=0.7, hue=rng.random())
    np.testing.assert_allclose((c @ m.T).sum(axis=1), 0.7 * c.sum(axis=1), rtol=eps)
    np.testing.assert_allclose(m @ [0.4, 0.4, 0.4], [0.28, 0.28, 0.28], atol=eps)
    assert np.array_equal(grade_numpy(c, color_grade(gain=-2.0)), np.zeros_like(c))  # a negative gain: black
    assert grade_numpy([[0.9, 0.9, 0.9]], color_grade(gain=3.0)).max() == 1.0         # clamped to [0, 1]


def test_gamma_table_matches_the_exact_curve():
    # Reference: 255 x^(1/2.2) in float64.  The table's interpolation error is bounded by 0.02 of
    # a level (app.render.gamma_table); f32 arithmetic adds ~255 * 2^-23 * a few.
    from tests.conftest import runtime_for
    runtime_for("cpu", "f32")
    import taichi as ti

    from app.render import Renderer
    x = np.concatenate([np.linspace(0.0, 1.0, 20001), np.geomspace(1e-9, 1e-2, 2000), [-0.5, 1.5]])
    r = Renderer(4, 16, 16)
    lin = ti.Vector.field(3, ti.f32, x.size)
    out = ti.Vector.field(3, ti.f32, x.size)
    lin.from_numpy(np.repeat(x[:, None], 3, axis=1).astype(np.float32))

    @ti.kernel
    def fill():
        for i in range(x.size):
            out[i] = r._gamma_255(lin[i])
    fill()
    xf = np.clip(x.astype(np.float32).astype(np.float64), 0.0, 1.0)
    assert np.abs(out.to_numpy() - 255.0 * xf[:, None] ** (1.0 / 2.2)).max() < 0.02 + 255 * 2.0 ** -20


# ---------------------------------------------------------------------------- golden frames

def test_software_frame_matches_its_golden(tmp_path):
    check_golden(draw(tmp_path, "software"), "test_render_software.png", 0.5, 2, 0.005)


@pytest.mark.window
def test_ggui_frame_matches_its_golden_and_the_software_frame(tmp_path):
    require_arch("vulkan")   # GGUI draws through Vulkan (lavapipe here)
    import imageio.v3 as iio
    img = draw(tmp_path, "ggui")
    check_golden(img, "test_render_ggui.png", 2.0, 8, 0.03)
    mean, frac = diff_stats(img, iio.imread(GOLDEN / "test_render_software.png"), 32)
    assert mean <= 9.0 and frac <= 0.05, f"ggui vs software: mean {mean:.2f}, {100 * frac:.2f} % > 32"


def test_renderer_flag_is_checked(tmp_path):
    from app.cli import main
    r = subprocess.run([sys.executable, "-m", "app.cli", "run", str(SCENES / "test_small.toml"), "--renderer",
                        "opengl", "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "--renderer" in r.stderr and "opengl" in r.stderr
    assert main  # the module imports (the flag is parsed before anything is built)


# ---------------------------------------------------------------------------- what frames show

LIT_SCENE = """
[scene]
name = "lit"
fps = 30
substeps = 1
frames = 1
[physics]
gravity = [0.0, -9.81, 0.0]
[domain]
min = [-1.0, 0.0, -1.0]
max = [1.0, 2.0, 1.0]
[[particles]]
kind = "block"
min = [-0.05, 0.3, -0.05]
max = [0.35, 0.55, 0.35]
spacing = 0.1
radius = 0.05
[[particles]]
kind = "list"
positions = [[-0.6, 0.9, 0.6], [-0.6, 0.9, -0.9]]
radii = [0.08, 0.08]
mass = 1.0
[render]
width = 200
height = 150
color_by = "mass"
camera = { eye = [0.0, 0.9, 2.6], target = [0.0, 0.3, 0.0], fov = 50 }
"""


def _pixel(point, cam, w, h):
    """Image (row, col) of a world point (app.render's camera model, row 0 at the top)."""
    from app.render import _look_at
    eye, target, up, fov = cam
    f, r, u = _look_at(eye, target, up)
    d = np.asarray(point, float) - np.asarray(eye, float)
    th = np.tan(np.radians(fov) / 2)
    x = (d @ r) / (d @ f) / (th * w / h)
    y = (d @ u) / (d @ f) / th
    return int((1 - (y + 1) / 2) * h), int((x + 1) / 2 * w)


def test_floor_shadow_supersampled_edges_and_depth_cue(tmp_path):
    import imageio.v3 as iio
    scene = tmp_path / "lit.toml"
    scene.write_text(LIT_SCENE)
    img = draw(tmp_path, "software", scene).astype(float)
    cam = ((0.0, 0.9, 2.6), (0.0, 0.3, 0.0), (0.0, 1.0, 0.0), 50.0)
    lum = img @ np.array([0.2126, 0.7152, 0.0722])
    # the floor under the raised block (seen below it; the centre of an even checker square)
    # against a square of the same parity beside it, at the same depth: the shadow darkens it
    # (measured 0.84 with SKY_SIGMA = 0.8 and 3 layers; unshadowed both read the same to 1 level)
    under = lum[_pixel((0.125, 0.0, 0.125), cam, 200, 150)]
    away = lum[_pixel((0.625, 0.0, 0.125), cam, 200, 150)]
    assert under < 0.9 * away, (under, away)
    # silhouettes are supersampled: across the left edge of a lone sphere some pixels lie
    # between the background and the sphere
    row, col = _pixel((-0.6, 0.9, 0.6), cam, 200, 150)
    line = lum[row, col - 12: col + 1]
    inside, outside = line[-1], line[0]
    between = (line > min(inside, outside) + 0.15 * abs(inside - outside)) & \
              (line < max(inside, outside) - 0.15 * abs(inside - outside))
    assert between.any(), line
    # depth cue: the same sphere farther away is nearer the background's colour
    near = img[_pixel((-0.6, 0.9, 0.6), cam, 200, 150)]
    far = img[_pixel((-0.6, 0.9, -0.9), cam, 200, 150)]
    bg = img[2, 100]
    assert np.abs(far - bg).sum() < np.abs(near - bg).sum()
    iio.imwrite(tmp_path / "seen.png", img.astype(np.uint8))


def test_two_pass_splat_gives_the_keys_of_splatting_every_sphere():
    """Renderer's splat takes the spheres seen in the frame before first, then skips any other
    whose footprint's tiles are all nearer already: the owners must be those of splatting every
    sphere (the first frame, stamp 0, does), frame after frame and when the camera moves."""
    from app.scene import load_scene
    from app.session import Session
    s = Session(load_scene(SCENES / "test_render.toml"), arch="cpu", renderer="software", width=320, height=200)
    w, r = s.world, s.renderer
    eye, target, up, fov = s.camera
    moved = (tuple(np.add(eye, (0.3, -0.2, 0.1))), target, up, fov)
    every = {}
    for camera in (s.camera, moved):
        r.stamp = 0                                 # as a first frame: every sphere in pass 1
        r.render(w.state, w.model, camera, s.scene_radius)
        every[camera] = r.pixel_key.to_numpy()
        assert (every[camera] != np.iinfo(np.int64).max).mean() > 0.05     # spheres in view
    for camera in (s.camera, s.camera, moved, moved, s.camera):     # pass 1 from this view and the other
        r.render(w.state, w.model, camera, s.scene_radius)
        assert np.array_equal(r.pixel_key.to_numpy(), every[camera])
    s.draw()
    before = r.particle_seen.to_numpy() == r.stamp
    assert 0 < before.sum() < w.state.count()       # some seen, some hidden: both passes ran


@pytest.mark.parametrize("shape", [(1, 1, 3), (72, 96, 3), (540, 960, 3)])
def test_png_encoder_round_trips(shape):
    import imageio.v3 as iio

    from app.export import png_bytes
    img = np.random.default_rng(shape[0]).integers(0, 256, shape, dtype=np.uint8)
    img[: shape[0] // 2] //= 7                       # smooth and noisy parts (the Up filter wraps)
    assert np.array_equal(iio.imread(png_bytes(img)), img)
