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

# Shepard fallback below this reciprocal condition of the normalized moment matrix. Intact
# lattices sit far above it (regular 0.034, DX = 1.2: 6e-3, 30 % jitter: 5e-3); after bond
# loss the RK gradients grow as the conditioning drops (|grad Phi| h reached 4 at 3.5e-4 with
# four neighbours left, against 0.9 intact), which would outrun the time step.
RCOND_MIN = 1e-3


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
        # broadcast-multiply-reduce, not einsum: XLA:CPU lowers the batched [K, 3] x [K, ...]
        # contraction to a slow tiny-matrix dot; this form fuses with the gather (2x faster)
        v = self.vals.reshape(self.vals.shape[:2] + (1,) * (g.ndim - 2) + self.vals.shape[2:])
        return jnp.sum(v * g[..., None], axis=1)



@partial(jax.tree_util.register_dataclass, data_fields=["slot", "mask"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class SlotTranspose:
    """Transpose of a gather list as a gather: for per-slot values w [M, K, ...] of an ELL
    matrix with columns ``cols``, ``sum(w)[j] = sum over (m, k) with cols[m, k] == j of w[m, k]``.

    slot: [N, KT] int32 flat indices m*K + k (padding: any valid index); mask: [N, KT] bool.
    """

    slot: jax.Array
    mask: jax.Array

    def sum(self, w):
        flat = w.reshape((-1,) + w.shape[2:])[self.slot]  # [N, KT, ...]
        m = self.mask.reshape(self.mask.shape + (1,) * (flat.ndim - 2))
        return jnp.sum(jnp.where(m, flat, 0.0), axis=1)


def rk_shape_at(d, a, valid, ispline: int, degenerate, bond=None):
    """RK shape functions of the K neighbours of one evaluation point y.

    d: [K, 3] offsets y - x_J (m); a: [K, 3] neighbour half-widths (m); valid: [K] bool;
    degenerate: bool scalar, use the Shepard fallback; bond: [K] or None, weights (-) that
    multiply the window (graded bond failure). Returns Phi [K] (zero on invalid slots).
    """
    dtype = d.dtype
    w = _weights(d, a, valid, ispline, bond).astype(dtype)
    wsum = jnp.sum(w)
    H = _basis(d, a, valid)
    M = jnp.einsum("k,ki,kj->ij", w, H, H) / wsum
    M_safe = jnp.where(degenerate, jnp.eye(4, dtype=dtype), M)
    L, D = ldl4(M_safe)
    b = ldl4_solve(L, D, jnp.eye(4, dtype=dtype)[0])
    phi_rk = (H @ b) * w / wsum
    phi_shepard = w / wsum
    return jnp.where(degenerate, phi_shepard, phi_rk)


def _weights(d, a, valid, ispline, bond):
    """Kernel weights [..., K]: the window on valid slots, times the bond weights if any."""
    w = window(d, a, ispline)
    return jnp.where(valid, w if bond is None else w * bond, 0.0)


def _basis(d, a, valid):
    """Linear basis H = [1, d / s] [K, 4], s the mean half-width of the valid neighbours."""
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    scale = jnp.sum(jnp.where(valid[:, None], a, 0.0), axis=0) / n_valid  # [3]
    return jnp.concatenate([jnp.ones((d.shape[0], 1), d.dtype), d / scale], axis=1)


def ldl4(M):
    """LDL^T factorization of a symmetric 4x4 matrix, unrolled (no LAPACK call).

    Returns (L [4, 4] unit lower triangular, D [4] pivots). Written out because XLA:CPU's
    batched LAPACK kernels are slow for tiny matrices and can deadlock its thread pool on large
    vmapped graphs (PyAutoFit issue 1528 describes the same hang).
    """
    L = [[None] * 4 for _ in range(4)]
    D = [None] * 4
    for j in range(4):
        D[j] = M[j, j] - sum(L[j][k] * L[j][k] * D[k] for k in range(j))
        for i in range(j + 1, 4):
            L[i][j] = (M[i, j] - sum(L[i][k] * L[j][k] * D[k] for k in range(j))) / D[j]
    one, zero = jnp.ones_like(M[0, 0]), jnp.zeros_like(M[0, 0])
    Lm = jnp.stack([jnp.stack([L[i][j] if j < i else (one if i == j else zero) for j in range(4)]) for i in range(4)])
    return Lm, jnp.stack(D)


def ldl4_solve(L, D, rhs):
    """Solve L diag(D) L^T x = rhs for the factors of ``ldl4``."""
    y = []
    for i in range(4):
        y.append(rhs[i] - sum(L[i, k] * y[k] for k in range(i)))
    z = [y[i] / D[i] for i in range(4)]
    x = [None] * 4
    for i in range(3, -1, -1):
        x[i] = z[i] - sum(L[k, i] * x[k] for k in range(i + 1, 4))
    return jnp.stack(x)


def moment_rcond(d, a, valid, ispline: int, bond=None):
    """Conditioning of the normalized moment matrix: min/max ratio of its LDL^T pivots.

    For a symmetric positive matrix lambda_min <= min pivot and max pivot <= lambda_max, so the
    ratio bounds lambda_min/lambda_max from above; it is exactly 0 when the neighbours are
    coplanar or fewer than four, and O(0.01-0.1) for interior and boundary particles.
    """
    w = _weights(d, a, valid, ispline, bond)
    H = _basis(d, a, valid)
    M = jnp.einsum("k,ki,kj->ij", w, H, H) / jnp.sum(w)
    _, D = ldl4(M)
    return jnp.min(D) / jnp.max(D)


# Shepard fallback of a guarded point (one that lost bonds) whose RK gradients exceed this many
# 1/a (a: the mean neighbour half-width). Intact lattices stay below it (regular DX 1.6: 1.4,
# 30 % jitter: 3.4); lopsided neighbour sets after failure reach 6-9, and their stiffness grows
# with the square: the explicit step would collapse.
GRADIENT_MAX = 2.5


@partial(jax.jit, static_argnames=("ispline",))
def shape_functions(d, a, mask, ispline: int, rcond_min: float = RCOND_MIN, guard=None, bond=None):
    """Shape functions and gradients at M evaluation points for their K gathered neighbours.

    d: [M, K, 3] offsets y_m - x_J (m); a: [M, K, 3] half-widths of the neighbours (m);
    mask: [M, K] valid slots; guard: [M] bool or None, points that also fall back to Shepard
    when max_J |dPhi_J| exceeds GRADIENT_MAX / a (bond failure); bond: [M, K] or None, bond
    weights (graded failure, ``rk_shape_at``). Returns (phi [M, K],
    dphi [M, K, 3] = dPhi_J/dy (1/m), degenerate [M] bool, rcond [M]).
    """
    rcond = jax.lax.stop_gradient(jax.vmap(lambda dp, ap, vp, bp: moment_rcond(dp, ap, vp, ispline, bp))(d, a, mask, bond))
    degenerate = ~(rcond >= rcond_min)  # NaN rcond counts as degenerate
    phi, dphi = _evaluate(d, a, mask, ispline, degenerate, bond)
    if guard is None:
        return phi, dphi, degenerate, rcond
    n_valid = jnp.maximum(jnp.sum(mask, axis=1), 1)
    a_mean = jnp.sum(jnp.where(mask[..., None], a, 0.0), axis=(1, 2)) / (3.0 * n_valid)
    steep = jax.lax.stop_gradient(jnp.max(jnp.abs(jnp.where(mask[..., None], dphi, 0.0)), axis=(1, 2)) * a_mean)
    steep = guard & ~degenerate & (steep > GRADIENT_MAX)
    phi_s, dphi_s = _evaluate(d, a, mask, ispline, jnp.ones_like(degenerate), bond)
    phi = jnp.where(steep[:, None], phi_s, phi)
    dphi = jnp.where(steep[:, None, None], dphi_s, dphi)
    return phi, dphi, degenerate | steep, rcond


def _evaluate(d, a, mask, ispline, degenerate, bond=None):
    """(phi, dphi) at every point: RK, or Shepard where ``degenerate``."""

    def point(dp, ap, vp, dg, bp):
        f = lambda z: rk_shape_at(z, ap, vp, ispline, dg, bp)
        phi = f(dp)
        dphi = jax.jacfwd(lambda y: f(dp + y[None, :]))(jnp.zeros(3, dp.dtype))
        return phi, dphi

    return jax.vmap(point)(d, a, mask, degenerate, bond)
