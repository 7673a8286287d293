"""Reproducing-kernel (RK) shape functions with a linear basis in 3D, and the sparse operators.

For an evaluation point y with gather list S(y) = {J : y in supp(phi_J)}:

    M(y)     = sum_J H(xi_J) H(xi_J)^T phi_J(y),   xi_J = (y - x_J) / s,   H = [1, xi]
    Phi_J(y) = e1^T M(y)^-1 H(xi_J) phi_J(y)

with s a representative support (the mean half-width of the valid neighbours) that keeps the 4x4
moment matrix O(1). Gradients dPhi/dy are the analytic derivative of this expression (``shape_functions``;
the window's from ``kernels.window_and_gradient``), one 4x4 factorization and four solves per point.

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

from .window import window_and_gradient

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
        # einsum, not broadcast-multiply-reduce over the K axis: at K = 48 (kernel updates'
        # headroom) a step inside lax.scan took 10.8-11.4 ms against 15.0-17.4 ms (8,192
        # particles, f64, XLA:CPU); the same at the exact K = 27
        return jnp.einsum("rk...,rkc->r...c", g, self.vals)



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


def _weights(d, a, valid, ispline, bond):
    """Kernel weights w [M, K] and their gradients dw/dy [M, K, 3] (1/m): the window on valid
    slots, times the bond weights if any (which do not depend on the evaluation point y)."""
    w, dw = window_and_gradient(d, a, ispline)
    if bond is not None:
        w, dw = w * bond, dw * bond[..., None]
    return jnp.where(valid, w, 0.0), jnp.where(valid[..., None], dw, 0.0)


def _basis_scale(a, valid):
    """Mean half-width s [M, 3] (m) of the valid neighbours: H = [1, d / s] keeps M O(1); 1 for a
    point with no neighbour (a split run's padding), whose functions are zero."""
    n_valid = jnp.maximum(jnp.sum(valid, axis=-1), 1)
    s = jnp.sum(jnp.where(valid[..., None], a, 0.0), axis=-2) / n_valid[..., None]
    return jnp.where(s > 0, s, 1.0)


def _moments(w, H):
    """Moment matrices sum_K w H H^T [M, 4, 4]. An einsum: XLA:CPU's multiply-reduce over the
    neighbour axis with small trailing axes was 8x slower (8,192 x 48 points, float64)."""
    return jnp.einsum("mk,mki,mkj->mij", w, H, H)


def ldl4(M):
    """LDL^T factorization of symmetric 4x4 matrices [..., 4, 4], unrolled (no LAPACK call).

    Returns (L [..., 4, 4] unit lower triangular, D [..., 4] pivots). Written out because
    XLA:CPU's batched LAPACK kernels are slow for tiny matrices and can deadlock its thread pool
    on large vmapped graphs (PyAutoFit issue 1528 describes the same hang).
    """
    L = [[None] * 4 for _ in range(4)]
    D = [None] * 4
    for j in range(4):
        D[j] = M[..., j, j] - sum(L[j][k] * L[j][k] * D[k] for k in range(j))
        for i in range(j + 1, 4):
            L[i][j] = (M[..., i, j] - sum(L[i][k] * L[j][k] * D[k] for k in range(j))) / D[j]
    one, zero = jnp.ones_like(M[..., 0, 0]), jnp.zeros_like(M[..., 0, 0])
    rows = [jnp.stack([L[i][j] if j < i else (one if i == j else zero) for j in range(4)], axis=-1) for i in range(4)]
    return jnp.stack(rows, axis=-2), jnp.stack(D, axis=-1)


def ldl4_solve(L, D, rhs):
    """Solve L diag(D) L^T x = rhs [..., 4] for the factors of ``ldl4`` (broadcast over ...)."""
    y = []
    for i in range(4):
        y.append(rhs[..., i] - sum(L[..., i, k] * y[k] for k in range(i)))
    z = [y[i] / D[..., i] for i in range(4)]
    x = [None] * 4
    for i in range(3, -1, -1):
        x[i] = z[i] - sum(L[..., k, i] * x[k] for k in range(i + 1, 4))
    return jnp.stack(x, axis=-1)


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
    weights (graded failure). Returns (phi [M, K], dphi [M, K, 3] = dPhi_J/dy (1/m),
    degenerate [M] bool, rcond [M]).

    With the weights normalized by their sum W (a constant factor that cancels in Phi, so it
    is held fixed when differentiating): M = sum_J w_J H_J H_J^T, M b = e1, Phi_J = w_J H_J.b,
    and with dH_J/dy_c = e_(c+1) / s_c and M e1 = sum_J w_J H_J =: m0 (as H_J,0 = 1),

        dPhi_J/dy_c = dw_Jc H_J.b + w_J b_(c+1) / s_c + w_J H_J.db_c,
        M db_c = -(sum_J dw_Jc (H_J.b) H_J + (e_(c+1) + m0 b_(c+1)) / s_c)     (m0.b = 1).

    The Shepard fallback is Phi_J = w_J (normalized), dPhi_J = dw_J - w_J sum_I dw_I.
    """
    w, dw = _weights(d, a, mask, ispline, bond)
    wsum = jnp.sum(w, axis=1)
    inv = 1.0 / jnp.where(wsum > 0, wsum, 1.0)
    w, dw = w * inv[:, None], dw * inv[:, None, None]
    s = _basis_scale(a, mask)  # [M, 3]
    H = jnp.concatenate([jnp.ones_like(d[..., :1]), d / s[:, None, :]], axis=-1)  # [M, K, 4]
    M = _moments(w, H)
    # conditioning: min/max ratio of the LDL^T pivots. For a symmetric positive matrix
    # lambda_min <= min pivot and max pivot <= lambda_max, so it bounds lambda_min/lambda_max
    # from above; exactly 0 for coplanar or fewer than four neighbours (NaN: no neighbour)
    _, pivots = ldl4(jax.lax.stop_gradient(M))
    rcond = jnp.min(pivots, axis=-1) / jnp.max(pivots, axis=-1)
    degenerate = ~(rcond >= rcond_min)  # NaN rcond counts as degenerate
    # RK (on safe inputs where degenerate: double-where)
    L, D = ldl4(jnp.where(degenerate[:, None, None], jnp.eye(4, dtype=d.dtype), M))
    b = ldl4_solve(L, D, jnp.broadcast_to(jnp.eye(4, dtype=d.dtype)[0], (d.shape[0], 4)))  # [M, 4]
    hb = jnp.sum(H * b[:, None, :], axis=-1)  # [M, K]
    phi_rk = w * hb
    eye3 = jnp.eye(4, dtype=d.dtype)[1:]  # e_(c+1), [3, 4]
    rhs = jnp.einsum("mkc,mki->mci", dw * hb[..., None], H)  # [M, 3, 4] (einsum: see _moments)
    rhs = rhs + (eye3[None] + M[:, None, :, 0] * b[:, 1:, None]) / s[..., None]
    db = -ldl4_solve(L[:, None], D[:, None], rhs)  # [M, 3, 4]
    dphi_rk = dw * hb[..., None] + w[..., None] * (b[:, None, 1:] / s[:, None, :]) + w[..., None] * jnp.sum(
        H[:, :, None, :] * db[:, None, :, :], axis=-1)
    # Shepard
    phi_s, dphi_s = w, dw - w[..., None] * jnp.sum(dw, axis=1)[:, None, :]
    phi = jnp.where(degenerate[:, None], phi_s, phi_rk)
    dphi = jnp.where(degenerate[:, None, None], dphi_s, dphi_rk)
    if guard is None:
        return phi, dphi, degenerate, rcond
    a_mean = jnp.sum(s, axis=-1) / 3.0
    steep = jax.lax.stop_gradient(jnp.max(jnp.abs(jnp.where(mask[..., None], dphi, 0.0)), axis=(1, 2)) * a_mean)
    steep = guard & ~degenerate & (steep > GRADIENT_MAX)
    phi = jnp.where(steep[:, None], phi_s, phi)
    dphi = jnp.where(steep[:, None, None], dphi_s, dphi)
    return phi, dphi, degenerate | steep, rcond
