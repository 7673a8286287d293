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
