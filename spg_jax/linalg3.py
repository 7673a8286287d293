"""Closed-form 3x3 determinant and inverse, batched over leading axes.

XLA:CPU's batched LU (``jnp.linalg.solve``/``det``) has a large per-matrix overhead for 3x3
blocks; the cofactor formulas fuse with the surrounding elementwise work.
"""
import jax.numpy as jnp


def det3(a):
    """Determinant of a [..., 3, 3] -> [...]."""
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def adjugate3(a):
    """Adjugate (transposed cofactor matrix) of a [..., 3, 3]: adj(a) a = det(a) I."""
    c = lambda i, j, k, l: a[..., i, j] * a[..., k, l] - a[..., i, l] * a[..., k, j]
    rows = [
        [c(1, 1, 2, 2), -c(0, 1, 2, 2), c(0, 1, 1, 2)],
        [-c(1, 0, 2, 2), c(0, 0, 2, 2), -c(0, 0, 1, 2)],
        [c(1, 0, 2, 1), -c(0, 0, 2, 1), c(0, 0, 1, 1)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def inv3(a):
    """Inverse of a [..., 3, 3] (no guard: callers pass deformation gradients, det > 0)."""
    return adjugate3(a) / det3(a)[..., None, None]


def sym3_eigvals(s):
    """Eigenvalues (ascending: lo, mid, hi) of symmetric s [..., 3, 3], closed form (trigonometric).

    Guarded for the isotropic case s = c I (all three equal; the deviator is zero), so values
    and gradients stay finite there.
    """
    q = jnp.trace(s, axis1=-2, axis2=-1) / 3.0
    off = s[..., 0, 1] ** 2 + s[..., 0, 2] ** 2 + s[..., 1, 2] ** 2
    p2 = (s[..., 0, 0] - q) ** 2 + (s[..., 1, 1] - q) ** 2 + (s[..., 2, 2] - q) ** 2 + 2.0 * off
    scale = jnp.maximum(jnp.max(jnp.abs(s), axis=(-2, -1)), jnp.finfo(s.dtype).tiny)
    isotropic = p2 <= (1e-12 * scale) ** 2
    p = jnp.sqrt(jnp.where(isotropic, 1.0, p2) / 6.0)
    b = (s - q[..., None, None] * jnp.eye(3, dtype=s.dtype)) / p[..., None, None]
    r = jnp.clip(det3(b) / 2.0, -1.0 + 1e-15, 1.0 - 1e-15)
    phi = jnp.arccos(r) / 3.0
    hi = q + 2.0 * p * jnp.cos(phi)
    lo = q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    mid = 3.0 * q - hi - lo
    return tuple(jnp.where(isotropic, q, e) for e in (lo, mid, hi))
