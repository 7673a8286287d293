"""The SPG smoothed gradient, its exact transpose (internal force), and the stabilization.

Operators (the paper's Eqs. 9–13, smoothing function = shape function), all evaluated at the
particles in the kernel reference configuration X^ (the positions at the last kernel build):

    P[I, J] = Phi_J(X^_I)           D[N, I] = grad Phi_I(X^_N)           (ELL rows, gathers)
    A = P P     (A[N, J] = Psi_J(X^_N), the smoothed shape function at the nodes)
    G f = D (P f)                   (grad of the smoothed field at the nodes, [N, 3, 3])
    G^T T = P^T (D^T T)             (exact transpose: <G f, T> = <f, G^T T>)

Two gather passes each. A transposed pass forms the per-slot products (no gather) and sums
them per column through the transposed neighbour list (``SlotTranspose``), so it is a gather
of 3 values per slot too, never a scatter-add.

Stabilization of direct nodal integration (a reconstruction — the
exact LS-DYNA operator is unpublished). Smoothing alone leaves the checkerboard (zero-energy)
modes of nodal integration in place; a separate displacement-smoothing penalty removes them:

    Pi_stab = 1/2 sum_N kappa_N |d_N - (A d)_N|^2,      f_stab = -(q - A^T q),  q = kappa (d - A d)
    kappa_N = G V_N l_N^2 / (3 m_N^2),   l_N = V_N^(1/3),   m_N = 1/3 sum_J Psi_J(X^_N) |X^_J - X^_N|^2

It vanishes on every linear field (A reproduces linear fields), so rigid motion and the patch test
are untouched; it is positive for every other mode. kappa follows from matching the second-order
term of the exactly integrated energy of a nodal cell (no free control parameter); G is the
shear modulus (matches shear waves, barely lowers the time step). In plastic flow the step
scales kappa by the material's incremental shear stiffness H / (3G + H) (see
``integrate.material_update``): the matched energy is that of the incremental response. m_N is floored at the
interior value m_int of a regular lattice with the same spacing, DX and ISPLINE, so kappa cannot
blow up at corners where Psi becomes interpolatory (there d = A d anyway).
"""
from __future__ import annotations

import dataclasses
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from .window import window
from .shape import Ell, SlotTranspose, shape_functions


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["P", "D", "T", "volume", "kappa_geo", "degenerate", "weight"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class SPGOperators:
    """Kernel operators of one kernel build.

    P: Ell [N, K] (dimensionless); D: Ell [N, K, 3] (1/m); T: SlotTranspose [N, KT] of their
    common neighbour list; volume: [N] reference nodal volume V^ (m^3); kappa_geo: [N] geometric stabilization factor
    V l^2 / (3 m^2) (m), so kappa = G * kappa_geo (N/m); degenerate: [N] bool, Shepard fallback;
    weight: [N] quadrature weight factor, 1, or 0 for an inactive particle: one that lost bonds
    and has no linear basis left (``shape`` fallback). It stays a node of its neighbours'
    functions and interpolates its own value (unit P row, zero D row), but is no longer an
    integration point: its stress and stabilization exert no force.
    """

    P: Ell
    D: Ell
    T: SlotTranspose
    volume: jax.Array
    kappa_geo: jax.Array
    degenerate: jax.Array
    weight: jax.Array

    @property
    def quadrature_volume(self):
        """[N] volumes of the integration points (m^3): volume x weight."""
        return self.volume * self.weight


def smooth(ops: SPGOperators, f):
    """Smoothed nodal values A f = P (P f); f [N, ...]."""
    return ops.P.apply(ops.P.apply(f))


def apply_PT(ops: SPGOperators, f):
    """P^T f for f [N, ...]."""
    v = ops.P.vals.reshape(ops.P.vals.shape + (1,) * (f.ndim - 1))
    return ops.T.sum(v * f[:, None])


def smooth_T(ops: SPGOperators, f):
    """Transpose A^T f = P^T (P^T f)."""
    return apply_PT(ops, apply_PT(ops, f))


def smoothed_gradient(ops: SPGOperators, f):
    """Gradient of the smoothed field at the nodes: G f [N, 3, 3], [n, a, c] = d f_a / d X^_c."""
    return ops.D.apply(ops.P.apply(f))


def smoothed_gradient_T(ops: SPGOperators, T):
    """Transpose of ``smoothed_gradient``: (G^T T)_J,a = sum_N sum_c T_N,ac dPsi_J/dX_c (X^_N)."""
    return apply_PT(ops, apply_DT(ops, T))


def resisting_force(ops: SPGOperators, stress, q):
    """Internal + stabilization force resisting the deformation, [N, 3] (N):
    G^T (V stress) + q - A^T q = P^T (D^T (V stress) - P^T q) + q (one shared outer P^T pass).

    stress: [N, 3, 3] first Piola-Kirchhoff stress on the kernel reference (Pa); q: [N, 3] the
    stabilization force (N); V the quadrature volumes.
    """
    return apply_PT(ops, apply_DT(ops, ops.quadrature_volume[:, None, None] * stress) - apply_PT(ops, q)) + q


def apply_DT(ops: SPGOperators, T):
    """D^T T for T [N, 3, 3]: (D^T T)_I,a = sum over slots (N, k) of I of sum_c D[N,k,c] T_N,ac."""
    # multiply-reduce rather than einsum: fuses on XLA:CPU (the batched tiny dot is 2x slower)
    return ops.T.sum(jnp.sum(ops.D.vals[:, :, None, :] * T[:, None, :, :], axis=-1))


def build_operators(d, a, volume, spacing, idx, mask, slot, slot_mask, ispline: int, m_interior, guard=None,
                    bond=None):
    """All kernel operators at the reference positions X^ of the particles.

    d: [N, K, 3] offsets X^_N - X^_J of the gathered neighbours (m; the caller applies any
    periodic image); a: [N, 3] support half-widths (m); volume: [N] (m^3); spacing: [N, 3]
    nodal spacing (m); idx, mask: [N, K] gather lists; slot, slot_mask: [N, KT] their transpose;
    m_interior: [3] dimensionless interior per-axis second moment of Psi for unit spacing;
    guard: [N] bool or None, particles that lost bonds (``shape.GRADIENT_MAX`` fallback);
    bond: [N, K] or None, bond weights of graded failure (``kernel_update``).
    """
    phi, dphi, degenerate, _ = shape_functions(d, a[idx], mask, ispline, guard=guard, bond=bond)
    phi = jnp.where(mask, phi, 0.0)
    dphi = jnp.where(mask[..., None], dphi, 0.0)
    if guard is not None:
        # an inactive particle (lost bonds, no linear basis) interpolates its own value: its P
        # row is the unit row, so P still reproduces linear fields and G = D P stays consistent
        # in its neighbours' rows (a Shepard row there would break G X = I next to a crack)
        inactive = guard & degenerate
        own = mask & (idx == jnp.arange(idx.shape[0], dtype=idx.dtype)[:, None])
        own = own & (jnp.cumsum(own, axis=1) == 1)
        phi = jnp.where(inactive[:, None], own.astype(phi.dtype), phi)
        dphi = jnp.where(inactive[:, None, None], 0.0, dphi)
    P = Ell(idx, phi)
    D = Ell(idx, dphi)
    # m_N = 1/3 sum_I P_NI (s_I + |X_I - X_N|^2), s_I = sum_J P_IJ |X_J - X_I|^2 (uses reproduction)
    dist2 = jnp.sum(d * d, axis=-1)
    s = jnp.sum(phi * dist2, axis=1)
    m = jnp.sum(phi * (s[idx] + dist2), axis=1) / 3.0
    m_floor = jnp.sum(jnp.asarray(m_interior, d.dtype) * spacing**2, axis=1) / 3.0
    m_eff = jnp.maximum(m, m_floor)
    ell2 = volume ** (2.0 / 3.0)
    weight = jnp.ones_like(volume) if guard is None else jnp.where(guard & degenerate, 0.0, 1.0).astype(volume.dtype)
    positive = m_eff > 0  # zero only for a point of no volume and no list (a split run's padding)
    m_safe = jnp.where(positive, m_eff, 1.0)
    kappa_geo = jnp.where(positive, weight * volume * ell2 / (3.0 * m_safe**2), 0.0)
    return SPGOperators(P, D, SlotTranspose(slot, slot_mask), volume, kappa_geo, degenerate, weight)


def empty_operators(dtype) -> SPGOperators:
    """Operators of no particle (a scene of finite elements only): every array has 0 rows."""
    cols = jnp.zeros((0, 1), jnp.int32)
    zeros = jnp.zeros(0, dtype)
    return SPGOperators(P=Ell(cols, jnp.zeros((0, 1), dtype)), D=Ell(cols, jnp.zeros((0, 1, 3), dtype)),
                        T=SlotTranspose(cols, jnp.zeros((0, 1), bool)), volume=zeros, kappa_geo=zeros,
                        degenerate=jnp.zeros(0, bool), weight=zeros)


@lru_cache(maxsize=32)
def interior_second_moment(dilation: tuple, ispline: int) -> tuple:
    """Per-axis second moment of Psi at an interior node of a unit lattice, [3] (dimensionless).

    dilation: (DX, DY, DZ). Computed once on a small dense lattice in float64 (host side).
    """
    dil = np.asarray(dilation, float)
    r = int(np.ceil(2.0 * dil.max())) + 1  # two-level stencil radius in lattice units
    g = np.arange(-r, r + 1, dtype=float)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    centre = X.shape[0] // 2
    # evaluation points: the centre's gather list (Phi is needed there and at the centre)
    rows = np.flatnonzero(np.all(np.abs(X - X[centre]) < dil, axis=1))
    d = X[rows][:, None, :] - X[None, :, :]
    mask = np.all(np.abs(d) < dil, axis=-1)  # box gather list (contains the spherical one)
    # NumPy RK evaluation (no XLA compile for this one-off host computation)
    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        w = np.asarray(jax.jit(window, static_argnums=2)(d, dil, ispline)) * mask
    H = np.concatenate([np.ones(d.shape[:2] + (1,)), d / dil], axis=-1)
    M = np.einsum("rj,rja,rjb->rab", w, H, H)
    b = np.linalg.solve(M, np.broadcast_to(np.eye(4)[0], (rows.size, 4))[..., None])[..., 0]
    Pd = np.einsum("ra,rja->rj", b, H) * w
    c = int(np.flatnonzero(rows == centre)[0])
    psi = Pd[c, rows] @ Pd  # Psi_J(X_centre) = sum_I Phi_I(X_c) Phi_J(X_I)
    return tuple(float(v) for v in (psi[:, None] * (X - X[centre]) ** 2).sum(0))


__all__ = [
    "SPGOperators",
    "build_operators",
    "interior_second_moment",
    "empty_operators",
    "smooth",
    "smooth_T",
    "smoothed_gradient",
    "smoothed_gradient_T",
    "apply_DT",
    "apply_PT",
    "resisting_force",
    "window",
]
