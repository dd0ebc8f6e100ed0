"""Colour palettes of ``render.color_by``, as Taichi functions with a numpy twin each (the
tests compare the twins with matplotlib's tables and the kernels with the twins).

Scalar modes use perceptually uniform ramps (lightness grows evenly along the ramp, so equal
steps in the quantity read as equal steps in colour): speed -> viridis, mass -> magma,
frequency -> plasma.  Each ramp is the 6th-degree polynomial fit of the matplotlib table by
Matt Zucker (shadertoy WlfXRN, CC0), max error ~0.01 per channel.  Categorical modes (cluster
labels) take a hue from the golden-ratio sequence on the "sinebow" (sin^2 of three phases), a
smooth hue circle of nearly constant brightness.  Ramps are sRGB; the renderer shades in linear
RGB, so ``srgb_to_linear`` converts once per particle.
"""
from __future__ import annotations

import numpy as np
import taichi as ti

# polynomial coefficients c0..c6 per ramp, each (r, g, b)
_VIRIDIS = ((0.2777273272234177, 0.005407344544966578, 0.3340998053353061),
            (0.1050930431085774, 1.404613529898575, 1.384590162594685),
            (-0.3308618287255563, 0.214847559468213, 0.09509516302823659),
            (-4.634230498983486, -5.799100973351585, -19.33244095627987),
            (6.228269936347081, 14.17993336680509, 56.69055260068105),
            (4.776384997670288, -13.74514537774601, -65.35303263337234),
            (-5.435455855934631, 4.645852612178535, 26.3124352495832))
_PLASMA = ((0.05873234392399702, 0.02333670892565664, 0.5433401826748754),
           (2.176514634195958, 0.2383834171260182, 0.7539604599784036),
           (-2.689460476458034, -7.455851135738909, 3.110799939717086),
           (6.130348345893603, 42.3461881477227, -28.51885465332158),
           (-11.10743619062271, -82.66631109428045, 60.13984767418263),
           (10.02306557647065, 71.41361770095349, -54.07218655560067),
           (-3.658713842777788, -22.93153465461149, 18.19190778539828))
_MAGMA = ((-0.002136485053939582, -0.000749655052795221, -0.005386127855323933),
          (0.2516605407371642, 0.6775232436837668, 2.494026599312351),
          (8.353717279216625, -3.577719514958484, 0.3144679030132573),
          (-27.66873308576866, 14.26473078096533, -13.64921318813922),
          (52.17613981234068, -27.94360607168351, 12.94416944238394),
          (-50.76852536473588, 29.04658282127291, 4.23415299384598),
          (18.65570506591883, -11.48977351997711, -5.601961508734096))

RAMPS = {"viridis": _VIRIDIS, "plasma": _PLASMA, "magma": _MAGMA}
# the part of each ramp used: magma's and plasma's dark ends would vanish into the background
RAMP_RANGE = {"viridis": (0.0, 1.0), "plasma": (0.08, 0.95), "magma": (0.18, 0.97)}
GOLDEN = 0.6180339887498949


def ramp_numpy(name: str, s) -> np.ndarray:
    """sRGB (..., 3) of ramp ``name`` at s in [0, 1] (clamped), over its RAMP_RANGE."""
    lo, hi = RAMP_RANGE[name]
    t = lo + (hi - lo) * np.clip(np.asarray(s, np.float64), 0.0, 1.0)[..., None]
    c = np.asarray(RAMPS[name], np.float64)
    out = c[6]
    for k in range(5, -1, -1):
        out = c[k] + t * out
    return np.clip(out, 0.0, 1.0)


def sinebow_numpy(label) -> np.ndarray:
    h = np.mod(np.asarray(label, np.float64) * GOLDEN, 1.0)[..., None]
    rgb = np.sin(np.pi * (h + np.array([0.0, 1.0 / 3.0, 2.0 / 3.0]))) ** 2
    return 0.22 + 0.72 * rgb


def _ramp_func(coeffs, lo, hi):
    c = [ti.Vector(list(map(float, row))) for row in coeffs]

    @ti.func
    def ramp(s):
        t = lo + (hi - lo) * ti.min(ti.max(s, 0.0), 1.0)
        out = c[6]
        for k in ti.static(range(5, -1, -1)):
            out = c[k] + t * out
        return ti.min(ti.max(out, 0.0), 1.0)
    return ramp


viridis = _ramp_func(_VIRIDIS, *RAMP_RANGE["viridis"])
plasma = _ramp_func(_PLASMA, *RAMP_RANGE["plasma"])
magma = _ramp_func(_MAGMA, *RAMP_RANGE["magma"])


@ti.func
def sinebow(label):
    """Categorical colour of an integer label (cluster id): golden-ratio hues."""
    h = ti.cast(label, ti.f32) * GOLDEN      # f32: exact enough for hues up to ~1e6 labels
    h = h - ti.floor(h)
    rgb = ti.Vector([ti.sin(np.pi * h), ti.sin(np.pi * (h + 1.0 / 3.0)), ti.sin(np.pi * (h + 2.0 / 3.0))])
    return 0.22 + 0.72 * rgb * rgb


@ti.func
def srgb_to_linear(c):
    return ti.pow(ti.max(c, 0.0), 2.2)


def color_grade(gain: float = 1.0, hue: float = 0.0) -> np.ndarray:
    """(3, 3) matrix of the per-frame colour grade (bindings ``render.color`` = ``gain``,
    ``render.color.hue`` = ``hue`` [turns]): gain * R(2 pi hue), R the rotation of linear RGB
    about the grey axis k = (1, 1, 1) / sqrt(3) (Rodrigues: cos t I + sin t [k]x + (1 - cos t) k k^T).
    Grey stays grey and r + g + b is kept (only the hue turns); a third of a turn sends red to
    green, green to blue and blue to red exactly.  The renderers clamp the result to [0, 1]."""
    t = 2.0 * np.pi * float(hue)
    k = np.full(3, 1.0 / np.sqrt(3.0))
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    rot = np.cos(t) * np.eye(3) + np.sin(t) * cross + (1.0 - np.cos(t)) * np.outer(k, k)
    return max(float(gain), 0.0) * rot


def grade_numpy(rgb, matrix) -> np.ndarray:
    """The grade applied to linear RGB (..., 3), as the kernel does it (clamped to [0, 1])."""
    return np.clip(np.asarray(rgb, np.float64) @ np.asarray(matrix, np.float64).T, 0.0, 1.0)
