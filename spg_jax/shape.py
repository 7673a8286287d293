"""Reproducing-kernel (RK) shape functions with a linear basis in 3D, and the sparse operators.

For an evaluation point y with gather list S(y) = {J : y in supp(phi_J)}:

    M(y)     = sum_J H(xi_J) H(xi_J)^T phi_J(y),   xi_J = (y - x_J) / s,   H = [1, xi]
    Phi_J(y) = e1^T M(y)^-1 H(xi_J) phi_J(y)

with s a representative support (the mean half-width of the valid neighbours) that keeps the 4x4
moment matrix O(1). Gradients dPhi/dy come from forward-mode autodiff of this function.

Guarded inverse: where the normalized moment matrix is near singular (reciprocal condition
number below ``rcond_min``: fewer than four non-coplanar neighbours, e.g. after bond failure or
for a one-layer sheet), the particle falls back to Shepard functions Phi_J = phi_J / sum phi
(constant basis: partition of unity kept, linear reproduction lost) and is reported in
``degenerate``. Both branches are evaluated on safe inputs (double-where), so values and
gradients stay finite.

Sparse operators are kept in ELL form (``Ell``: a padded column list and values per row; padded
values are exactly zero), so every operator application is a gather, never a scatter-add.
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from .kernels import window

RCOND_MIN = 1e-6


@partial(jax.tree_util.register_dataclass, data_fields=["cols", "vals"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Ell:
    """Row-gather sparse matrix: ``(A f)[r] = sum_k vals[r, k] * f[cols[r, k]]``.

    cols: [R, K] int32 column indices (padding points at any valid column);
    vals: [R, K] or [R, K, C] values, zero in padded slots (C: e.g. 3 gradient components).
    """

    cols: jax.Array
    vals: jax.Array

    def apply(self, f):
        """Scalar entries: f [Ncol, ...] -> [R, ...]; vector entries [R, K, C]: -> [R, ..., C]."""
        g = f[self.cols]  # [R, K, ...]
        if self.vals.ndim == 2:
            v = self.vals.reshape(self.vals.shape + (1,) * (g.ndim - 2))
            return jnp.sum(v * g, axis=1)
        return jnp.einsum("rkc,rk...->r...c", self.vals, g)

    def contract(self, f):
        """Vector entries [R, K, C] contracted with the last axis of f [Ncol, ..., C] -> [R, ...]."""
        return jnp.einsum("rkc,rk...c->r...", self.vals, f[self.cols])


def rk_shape_at(d, a, valid, ispline: int, degenerate):
    """RK shape functions of the K neighbours of one evaluation point y.

    d: [K, 3] offsets y - x_J (m); a: [K, 3] neighbour half-widths (m); valid: [K] bool;
    degenerate: bool scalar, use the Shepard fallback. Returns Phi [K] (zero on invalid slots).
    """
    dtype = d.dtype
    w = jnp.where(valid, window(d, a, ispline), 0.0).astype(dtype)
    wsum = jnp.sum(w)
    H = _basis(d, a, valid)
    M = jnp.einsum("k,ki,kj->ij", w, H, H) / wsum
    M_safe = jnp.where(degenerate, jnp.eye(4, dtype=dtype), M)
    b = jnp.linalg.solve(M_safe, jnp.eye(4, dtype=dtype)[0])
    phi_rk = (H @ b) * w / wsum
    phi_shepard = w / wsum
    return jnp.where(degenerate, phi_shepard, phi_rk)


def _basis(d, a, valid):
    """Linear basis H = [1, d / s] [K, 4], s the mean half-width of the valid neighbours."""
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    scale = jnp.sum(jnp.where(valid[:, None], a, 0.0), axis=0) / n_valid  # [3]
    return jnp.concatenate([jnp.ones((d.shape[0], 1), d.dtype), d / scale], axis=1)


def moment_rcond(d, a, valid, ispline: int):
    """Reciprocal condition number (lambda_min / lambda_max) of the normalized moment matrix."""
    w = jnp.where(valid, window(d, a, ispline), 0.0)
    H = _basis(d, a, valid)
    M = jnp.einsum("k,ki,kj->ij", w, H, H) / jnp.sum(w)
    ev = jnp.linalg.eigvalsh(M)
    return ev[0] / ev[-1]


@partial(jax.jit, static_argnames=("ispline",))
def shape_functions(d, a, mask, ispline: int, rcond_min: float = RCOND_MIN):
    """Shape functions and gradients at M evaluation points for their K gathered neighbours.

    d: [M, K, 3] offsets y_m - x_J (m); a: [M, K, 3] half-widths of the neighbours (m);
    mask: [M, K] valid slots. Returns (phi [M, K], dphi [M, K, 3] = dPhi_J/dy (1/m),
    degenerate [M] bool, rcond [M]).
    """
    rcond = jax.lax.stop_gradient(jax.vmap(partial(moment_rcond, ispline=ispline))(d, a, mask))
    degenerate = ~(rcond >= rcond_min)  # NaN rcond counts as degenerate

    def point(dp, ap, vp, dg):
        f = lambda z: rk_shape_at(z, ap, vp, ispline, dg)
        phi = f(dp)
        dphi = jax.jacfwd(lambda y: f(dp + y[None, :]))(jnp.zeros(3, dp.dtype))
        return phi, dphi

    phi, dphi = jax.vmap(point)(d, a, mask, degenerate)
    return phi, dphi, degenerate, rcond
