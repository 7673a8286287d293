"""Kernel (window) functions and supports of SPG, with LS-DYNA's ``ISPLINE`` meaning.

``ISPLINE`` (``*SECTION_SOLID_SPG``):

* 0: cubic B-spline, cubical (box) support — the tensor product w(|dx|/ax) w(|dy|/ay) w(|dz|/az);
* 1: quadratic spline, cubical support (LS-DYNA's exact polynomial is not published; we use the
  C1 quadratic B-spline rescaled to unit support, see ``quadratic_spline``);
* 2: cubic B-spline, spherical support w(|d / a|) (ellipsoidal when DX, DY, DZ differ).

The support half-widths of particle J are ``a_J = (DX, DY, DZ) * c_J`` with c_J the particle's
nodal spacing (m). Scale factors of the window do not matter: the RK correction normalizes them.
"""
from __future__ import annotations

import jax.numpy as jnp

CUBICAL_SPLINES = (0, 1)
SPHERICAL_SPLINES = (2,)
ISPLINE_CHOICES = (0, 1, 2)


def cubic_spline(r):
    """Cubic B-spline on unit support, r >= 0 (normalized distance); zero for r >= 1."""
    r = jnp.abs(r)
    inner = 2.0 / 3.0 - 4.0 * r**2 + 4.0 * r**3
    outer = 4.0 / 3.0 - 4.0 * r + 4.0 * r**2 - (4.0 / 3.0) * r**3
    return jnp.where(r <= 0.5, inner, jnp.where(r < 1.0, outer, 0.0))


def quadratic_spline(r):
    """C1 quadratic B-spline rescaled to unit support: 3/4 - 9/4 r^2 (r <= 1/3), 9/8 (1-r)^2."""
    r = jnp.abs(r)
    inner = 0.75 - 2.25 * r**2
    outer = 1.125 * (1.0 - r) ** 2
    return jnp.where(r <= 1.0 / 3.0, inner, jnp.where(r < 1.0, outer, 0.0))


def cubic_spline_slope_over_r(r):
    """(d/dr cubic_spline)(r) / r for r >= 0: finite (-8) at r = 0, so the gradient
    z * slope_over_r(|z|) is smooth through z = 0 (its autodiff derivative there is w''(0))."""
    r = jnp.abs(r)
    outer = -4.0 * (1.0 - r) ** 2 / jnp.where(r > 0.5, r, 1.0)
    return jnp.where(r <= 0.5, -8.0 + 12.0 * r, jnp.where(r < 1.0, outer, 0.0))


def quadratic_spline_slope_over_r(r):
    """(d/dr quadratic_spline)(r) / r for r >= 0 (-4.5 at r = 0)."""
    r = jnp.abs(r)
    outer = -2.25 * (1.0 - r) / jnp.where(r > 1.0 / 3.0, r, 1.0)
    return jnp.where(r <= 1.0 / 3.0, -4.5, jnp.where(r < 1.0, outer, 0.0))


def _safe_norm(z):
    """Euclidean norm over the last axis with a finite gradient at zero (double-where)."""
    s = jnp.sum(z * z, axis=-1)
    positive = s > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, s, 1.0)), 0.0)


def window(d, a, ispline: int):
    """Kernel weight phi_J(y) for offsets d = y - x_J [..., 3] (m) and half-widths a [..., 3] (m).

    Returns [...] weights (dimensionless, >= 0, zero outside the support).
    """
    z = d / a
    if ispline == 0:
        w = cubic_spline(z)
        return w[..., 0] * w[..., 1] * w[..., 2]
    if ispline == 1:
        w = quadratic_spline(z)
        return w[..., 0] * w[..., 1] * w[..., 2]
    if ispline == 2:
        return cubic_spline(_safe_norm(z))
    raise ValueError(f"ISPLINE = {ispline!r} is not supported; allowed: {ISPLINE_CHOICES}")


def window_and_gradient(d, a, ispline: int):
    """``window`` and its gradient with respect to the evaluation point y (d = y - x_J).

    Returns (w [...], dw/dy [..., 3] in 1/m). Analytic, written as z * slope(|z|)/|z| so that it
    is smooth through z = 0 and its own derivative there is the spline's curvature (forward
    tangents of ``window`` give 0 there for the spherical support, whose norm is guarded), and
    several times cheaper than three forward-mode tangents of ``window``.
    """
    z = d / a
    if ispline in CUBICAL_SPLINES:
        spline, over_r = (cubic_spline, cubic_spline_slope_over_r) if ispline == 0 else \
            (quadratic_spline, quadratic_spline_slope_over_r)
        w = spline(z)  # [..., 3] per-axis factors
        dw = over_r(z) * z / a  # d w_c / d y_c
        w0, w1, w2 = w[..., 0], w[..., 1], w[..., 2]
        grad = jnp.stack([dw[..., 0] * w1 * w2, w0 * dw[..., 1] * w2, w0 * w1 * dw[..., 2]], axis=-1)
        return w0 * w1 * w2, grad
    if ispline in SPHERICAL_SPLINES:
        r = _safe_norm(z)
        return cubic_spline(r), cubic_spline_slope_over_r(r)[..., None] * z / a
    raise ValueError(f"ISPLINE = {ispline!r} is not supported; allowed: {ISPLINE_CHOICES}")


def support_shape(ispline: int) -> str:
    """'cubical' or 'spherical': the support shape used by the neighbour search."""
    if ispline in CUBICAL_SPLINES:
        return "cubical"
    if ispline in SPHERICAL_SPLINES:
        return "spherical"
    raise ValueError(f"ISPLINE = {ispline!r} is not supported; allowed: {ISPLINE_CHOICES}")
