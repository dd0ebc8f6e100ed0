"""Continuous collision detection: closed-form time of impact of two moving spheres.

Two spheres ``a`` and ``b`` move linearly during the step (positions at step start,
displacement ``d = h (v_a - v_b)`` over the step).  With ``p = x_a - x_b`` and
``R = r_a + r_b`` they touch at the fraction ``t`` of the step where

    |p + t d|^2 = R^2   <=>   (d.d) t^2 + 2 (p.d) t + (|p|^2 - R^2) = 0.         (TOI quadratic)

The first root is ``t = (-b - sqrt(b^2 - a c)) / a`` with ``a = d.d``, ``b = p.d``,
``c = |p|^2 - R^2``.  It is evaluated as ``t = c / (-b + sqrt(b^2 - a c))`` (the product
of the roots is ``c / a``), which never divides by zero where a root exists and has no
cancellation because ``-b > 0`` for an approaching pair; ``c`` itself is computed as
``gap (gap + 2R)`` from the signed gap, so it keeps full relative precision when the
spheres are nearly touching.

Robustness cases (each tested): touching or penetrating (``gap <= 0``) gives 0; coincident
centres give 0; zero relative velocity or a separating pair (``b >= 0``) gives no impact;
grazing (discriminant exactly 0) gives the tangency time; a miss (discriminant < 0) or an
impact later than the step (``t > 1``) gives no impact.

The paper (§5) finds the time of impact by conservative advancement for every pair and
notes that a closed form exists for spheres; the project uses the closed form for
sphere–sphere pairs and keeps conservative advancement for convex colliders
(``sim.colliders``).
"""

import numpy as np
import taichi as ti

TOI_NONE = 2.0  # sentinel (> 1): no impact within the step


@ti.func
def sphere_sphere_toi(p, d, radius_sum, gap):
    """Fraction of the step in [0, 1] at which two moving spheres first touch, else TOI_NONE.

    ``p`` = x_a - x_b at step start, ``d`` = h (v_a - v_b), ``radius_sum`` = r_a + r_b,
    ``gap`` = |p| - radius_sum (passed in, since callers have it already).
    """
    t = gap * 0.0 + TOI_NONE                      # same precision as the inputs
    if gap <= 0:
        t = 0.0                                   # touching or penetrating (coincident centres too)
    else:
        b = p.dot(d)
        if b < 0:                                 # approaching; b >= 0: separating or at rest
            a = d.dot(d)
            c = gap * (gap + 2.0 * radius_sum)    # |p|^2 - R^2 without cancellation
            disc = b * b - a * c
            if disc >= 0:                         # disc < 0: the spheres miss
                tt = c / (-b + ti.sqrt(disc))     # = (-b - sqrt(disc)) / a, stable form
                if tt <= 1.0:
                    t = tt
    return t


@ti.kernel
def _toi_batch_kernel(p: ti.types.ndarray(), d: ti.types.ndarray(), radius_sum: ti.types.ndarray(),
                      toi: ti.types.ndarray()):
    for k in range(toi.shape[0]):
        pk = ti.Vector([p[k, 0], p[k, 1], p[k, 2]])
        dk = ti.Vector([d[k, 0], d[k, 1], d[k, 2]])
        gap = pk.norm() - radius_sum[k]
        toi[k] = sphere_sphere_toi(pk, dk, radius_sum[k], gap)


def sphere_sphere_toi_batch(p: np.ndarray, d: np.ndarray, radius_sum: np.ndarray) -> np.ndarray:
    """Launcher (tests, tools): TOI of many pairs at the runtime's precision; TOI_NONE = none."""
    from sim import runtime
    np_real = np.float64 if runtime.current().precision == "f64" else np.float32
    p = np.ascontiguousarray(p, np_real).reshape(-1, 3)
    d = np.ascontiguousarray(d, np_real).reshape(-1, 3)
    radius_sum = np.ascontiguousarray(radius_sum, np_real).reshape(-1)
    toi = np.zeros(len(radius_sum), np_real)
    _toi_batch_kernel(p, d, radius_sum, toi)
    return toi.astype(np.float64)


def sphere_sphere_toi_reference(p: np.ndarray, d: np.ndarray, radius_sum: np.ndarray) -> np.ndarray:
    """numpy float64 reference: textbook smallest root of the TOI quadratic, TOI_NONE if none."""
    p = np.asarray(p, np.float64).reshape(-1, 3)
    d = np.asarray(d, np.float64).reshape(-1, 3)
    R = np.asarray(radius_sum, np.float64).reshape(-1)
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", p, d)
    c = np.einsum("ij,ij->i", p, p) - R * R
    disc = b * b - a * c
    out = np.full(len(R), TOI_NONE)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hit = (c > 0) & (b < 0) & (disc >= 0) & (t <= 1.0)
    out[hit] = t[hit]
    out[c <= 0] = 0.0
    return out
