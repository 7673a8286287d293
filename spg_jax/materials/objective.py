"""Objective (Jaumann) stress rotation by the Hughes–Winget incremental rotation.

All functions broadcast over any leading axes: tensors are ``[..., 3, 3]``.
"""
import jax.numpy as jnp


def _skew(a):
    """Skew-symmetric part ``(a - a^T)/2`` of ``a`` [..., 3, 3]."""
    return 0.5 * (a - jnp.swapaxes(a, -1, -2))


def rotation_matrix(d_omega):
    """Hughes–Winget rotation ``R = (I - d_omega/2)^-1 (I + d_omega/2)``.

    Args:
      d_omega: spin increment ``dt * W`` [..., 3, 3] (dimensionless). Only its skew part is used,
        so R is orthogonal (det +1) to round-off for any input.

    Returns:
      R [..., 3, 3]. The inverse of ``I - A`` (A = d_omega/2 skew, axial vector a) is written
      explicitly as ``I + (A + A^2)/(1 + |a|^2)`` (exact, since ``A^3 = -|a|^2 A``), which gives
      the closed form ``R = I + 2 (A + A^2)/(1 + |a|^2)``: a rotation by ``2 atan(|a|)``
      about a. No iteration, smooth everywhere.
    """
    a = 0.5 * _skew(d_omega)
    a2 = a @ a
    # |a|^2 = (1/2) sum_ij A_ij^2 for a skew tensor.
    norm2 = 0.5 * jnp.sum(a * a, axis=(-2, -1))
    eye = jnp.eye(3, dtype=a.dtype)
    return eye + (2.0 / (1.0 + norm2))[..., None, None] * (a + a2)


def hughes_winget(sigma, d_omega):
    """Rotate a symmetric tensor: ``R sigma R^T`` with ``R = rotation_matrix(d_omega)``.

    Args:
      sigma: symmetric tensor [..., 3, 3] (e.g. Cauchy stress, Pa).
      d_omega: spin increment ``dt * W`` [..., 3, 3].

    Returns:
      The rotated tensor [..., 3, 3], same units as ``sigma``; its invariants are unchanged.
    """
    r = rotation_matrix(d_omega)
    return r @ sigma @ jnp.swapaxes(r, -1, -2)
