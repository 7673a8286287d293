"""Critical time step of the explicit SPG system, and mass scaling to a target step.

Central difference is stable for dt < 2 / omega_max, omega_max^2 the largest eigenvalue of
M^-1 K (lumped M, K the stiffness of the stabilized SPG system at the reference state:
K = G^T (V C) G + (I - A)^T kappa (I - A)). ``critical_step`` returns a lower bound of that limit,
so that a step it accepts is stable:

* ``lanczos`` (default): ``LANCZOS_MARGIN`` and ``LANCZOS_FAILURE`` fix the number of Lanczos
  steps (``lanczos_steps``) on M^-1/2 K M^-1/2, started from a Gaussian random vector on the free
  dofs. The top Ritz value theta is a Rayleigh quotient (theta <= omega_max^2); for any symmetric
  positive semi-definite operator of dimension n, k + 1 steps leave theta below
  (1 - eps) omega_max^2 with probability at most 1.648 sqrt(n) exp(-sqrt(eps) (2k - 1)) over the
  start vector (Kuczynski & Wozniakowski, SIAM J. Matrix Anal. Appl. 13 (1992), Lanczos
  algorithm with a random start; the bound holds for every spectrum, gaps or clusters, in exact
  arithmetic, which the full reorthogonalization of ``lanczos_max`` keeps to round-off). So
  omega_max^2 <= theta / (1 - eps) except with that probability, and the step limit is
  2 sqrt(1 - eps) / sqrt(theta): 0.5 % below the exact one when theta has converged, never above
  it unless the start vector is one of the rare failures (probability <= 1e-6). The residual
  |A y - theta y| of the Ritz pair is not used: it bounds the distance of theta to *some*
  eigenvalue, not to the largest one. The result is also never below the Gerschgorin bound.
* ``gerschgorin``: a rigorous upper bound of every row's absolute sum, evaluated with the
  absolute values of the sparse operators (|G| <= |D||P|, |A| <= |P||P|). Conservative
  (35-50 % of the exact limit on the built-in scenes); also the per-particle estimate used by
  mass scaling.

After a kernel rebuild the step is re-estimated with a few warm-started Lanczos steps
(``lanczos_max``), which find a mode local to a few particles that power iteration would need
tens of iterations for.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .shape import Ell
from .smoothing import SPGOperators, apply_DT, apply_PT, resisting_force

# critical_step("lanczos"): relative margin eps on omega_max^2 (the step limit is sqrt(1 - eps) =
# 0.995 of the converged estimate) and the largest probability, over the random start, that
# the top Ritz value is short of (1 - eps) omega_max^2
LANCZOS_MARGIN = 0.01
LANCZOS_FAILURE = 1.0e-6


def per_point(modulus, trailing: int):
    """A modulus (scalar, or [N] per point) shaped to broadcast against [N, *trailing axes]."""
    return jnp.reshape(modulus, jnp.shape(modulus) + (1,) * trailing) if jnp.ndim(modulus) else modulus


def stiffness_product(ops: SPGOperators, lam, mu, kappa, u):
    """K u for the linear-elastic stabilized SPG system at the reference state, [N, 3] (N);
    lam, mu (Pa): scalars or [N] per point; kappa [N] (N/m)."""
    pu = ops.P.apply(u)  # shared by G u = D (P u) and A u = P (P u)
    H = ops.D.apply(pu)
    eps = 0.5 * (H + jnp.swapaxes(H, -1, -2))
    tr = jnp.trace(eps, axis1=-2, axis2=-1)
    sig = per_point(lam, 2) * tr[:, None, None] * jnp.eye(3, dtype=u.dtype) + 2.0 * per_point(mu, 2) * eps
    r = kappa[:, None] * (u - ops.P.apply(pu))
    return resisting_force(ops, sig, r)  # the small-strain stress is its own Piola stress at F = I


def mass_normalized_stiffness(ops: SPGOperators, mass, lam, mu, kappa, fixed_mask):
    """y [N, 3] -> M^-1/2 K M^-1/2 y restricted to the free dofs (fixed_mask [N, 3]: constrained
    dofs, zero in and out): the symmetric operator whose top eigenvalue is omega_max^2."""
    inv_sqrt_m = 1.0 / jnp.sqrt(mass)[:, None]
    free = ~fixed_mask

    def apply(y):
        return jnp.where(free, inv_sqrt_m * stiffness_product(ops, lam, mu, kappa, jnp.where(free, y, 0.0) * inv_sqrt_m), 0.0)

    return apply


def power_iteration(ops: SPGOperators, mass, lam, mu, kappa, fixed_mask, y0, n_iter: int):
    """(omega^2 estimate (1/s^2), unit vector [N, 3]) after n_iter power iterations on M^-1 K
    (mass-normalized) from y0 [N, 3]; fixed_mask [N, 3]: constrained dofs. The estimate is a
    Rayleigh quotient, so it approaches omega_max^2 from below."""
    apply = mass_normalized_stiffness(ops, mass, lam, mu, kappa, fixed_mask)
    free = ~fixed_mask

    def body(_, y):
        z = apply(y)
        return z / jnp.linalg.norm(z)

    y = jnp.where(free, y0, 0.0)
    y = jax.lax.fori_loop(0, n_iter, body, y / jnp.linalg.norm(y))
    return jnp.sum(y * apply(y)), y


def lanczos_max(ops: SPGOperators, mass, lam, mu, kappa, fixed_mask, y0, n_steps: int):
    """(omega^2 estimate (1/s^2), unit Ritz vector [N, 3]) after n_steps Lanczos steps on
    M^-1/2 K M^-1/2 from y0 [N, 3] (``krylov_top``); fixed_mask [N, 3]: constrained dofs."""
    free = ~fixed_mask
    return krylov_top(mass_normalized_stiffness(ops, mass, lam, mu, kappa, fixed_mask), jnp.where(free, y0, 0.0), n_steps)


def krylov_top(apply, y0, n_steps: int):
    """(top Ritz value, unit Ritz vector shaped like y0) after n_steps Lanczos steps on the
    symmetric positive semi-definite operator ``apply`` from y0.

    The estimate is the largest Ritz value, the maximum of the Rayleigh quotient over the Krylov
    space span{y0, A y0, ..., A^(n_steps-1) y0} (which holds every power iterate up to
    n_steps - 1), so it is a lower bound of the top eigenvalue; it converges like a Chebyshev
    polynomial in the spectral gap, not like a power of the eigenvalue ratio, and finds a mode
    local to a few particles in a few steps where power iteration needs tens. Full
    reorthogonalization against the stored [n_steps, *y0.shape] basis keeps the basis orthogonal in
    floating point; a Krylov space that closes early (an invariant subspace) leaves zero vectors
    behind, whose zero Ritz values never win the maximum.
    """
    def unit(z):
        n = jnp.sqrt(jnp.sum(z * z))
        tiny = jnp.finfo(z.dtype).tiny
        return jnp.where(n > tiny, z / jnp.where(n > tiny, n, 1.0), 0.0), n

    def body(j, carry):
        basis, alpha, beta, q = carry
        basis = basis.at[j].set(q)
        z = apply(q)
        a = jnp.sum(q * z)
        for _ in range(2):  # classical Gram-Schmidt twice against every stored vector ("twice is enough")
            z = z - jnp.tensordot(jnp.tensordot(basis, z, axes=z.ndim), basis, axes=1)
        q_next, b = unit(z)
        return basis, alpha.at[j].set(a), beta.at[j].set(b), q_next

    q0, _ = unit(y0)
    zeros = jnp.zeros(n_steps, q0.dtype)
    basis, alpha, beta, _ = jax.lax.fori_loop(
        0, n_steps, body, (jnp.zeros((n_steps,) + q0.shape, q0.dtype), zeros, zeros, q0))
    # T = tridiag(beta, alpha, beta): the projection of the operator on the orthonormal basis
    T = jnp.diag(alpha) + jnp.diag(beta[:-1], 1) + jnp.diag(beta[:-1], -1)
    values, vectors = jnp.linalg.eigh(T)
    ritz, _ = unit(jnp.tensordot(vectors[:, -1], basis, axes=1))
    return values[-1], ritz


def _abs(e: Ell) -> Ell:
    return dataclasses.replace(e, vals=jnp.abs(e.vals))  # an Ell or a split run's HaloEll


@jax.jit
def gerschgorin_rows(ops: SPGOperators, lam, mu, kappa):
    """Upper bound of sum_J |K_NJ| for each particle and component, [N, 3] (N/m); lam, mu (Pa):
    scalars or [N] per point; kappa [N] (N/m)."""
    a = dataclasses.replace(ops, P=_abs(ops.P), D=_abs(ops.D))
    P, D = a.P, a.D
    n = ops.volume.shape[0]
    dtype = ops.volume.dtype
    ones = jnp.ones(n, dtype)
    p = P.apply(ones)  # sum_J |P_IJ|
    y = D.apply(p)  # [N, 3(e)]: sum_J |g_PJe| bound
    eye = jnp.eye(3, dtype=dtype)
    lam, mu = per_point(lam, 3), per_point(mu, 3)
    # S[(p,) a, c, e] = sum_b |C_acbe| for isotropic C
    S = jnp.where(
        eye[:, :, None] > 0,
        lam + 2.0 * mu * eye[:, None, :],  # a == c: lam + 2 mu delta_ae
        mu * (eye[None, :, :] + eye[:, None, :]),  # a != c: mu (delta_ce + delta_ae)
    )
    z = (jnp.einsum("ace,pe->pac", S, y) if S.ndim == 3 else jnp.einsum("pace,pe->pac", S, y)
         ) * ops.quadrature_volume[:, None, None]
    rows_dni = apply_PT(a, apply_DT(a, z))  # [N, 3(a)]
    u = kappa * (1.0 + P.apply(P.apply(ones)))
    rows_stab = u + apply_PT(a, apply_PT(a, u))
    return rows_dni + rows_stab[:, None]


def lanczos_steps(n_dof: int, margin: float = LANCZOS_MARGIN, failure: float = LANCZOS_FAILURE) -> int:
    """Lanczos steps (Krylov dimension) after which the top Ritz value of a symmetric positive
    semi-definite operator of dimension n_dof is >= (1 - margin) lambda_max, except with
    probability <= failure over a uniformly random start: the smallest k + 1 with
    1.648 sqrt(n_dof) exp(-sqrt(margin) (2k - 1)) <= failure (k matrix products build the space)."""
    k = (math.log(1.648 * math.sqrt(max(n_dof, 1)) / failure) / math.sqrt(margin) + 1.0) / 2.0
    return int(math.ceil(k)) + 1


_lanczos_max_jit = jax.jit(lanczos_max, static_argnames=("n_steps",))


@dataclasses.dataclass(frozen=True)
class CriticalStep:
    """A critical-step bound: dt (s), the method that set it, and for ``lanczos`` the number of
    steps, the top Ritz value (1/s^2) and the margin; dt_gerschgorin (s) the rigorous bound."""

    dt: float
    method: str
    dt_gerschgorin: float
    steps: int = 0
    ritz: float = float("nan")
    margin: float = 0.0

    def describe(self) -> str:
        """One line on how dt was bounded (for messages)."""
        if self.method == "lanczos":
            return (f"lower bound of the stable step: top Ritz value of {self.steps} Lanczos steps "
                    f"/ (1 - {self.margin:g}); Gerschgorin bound {self.dt_gerschgorin:.4g} s")
        return "rigorous Gerschgorin bound of the stable step"


def critical_step(ops, mass, lam, mu, kappa, fixed_mask=None, method="lanczos", seed=0) -> CriticalStep:
    """Lower bound (``CriticalStep``) of the stability limit 2/omega_max (s), without safety
    factor; see the module docstring for the two methods. mass [N] (kg), lam, mu (Pa, scalars
    or [N] per point), kappa
    [N] (N/m), fixed_mask [N, 3] constrained dofs (left out of the operator; with every dof
    held, the free body's bound, which the constraints can only raise)."""
    mass = jnp.asarray(mass)
    if fixed_mask is None or bool(np.all(np.asarray(fixed_mask))):
        fixed_mask = jnp.zeros(mass.shape + (3,), bool)
    fixed_mask = jnp.asarray(fixed_mask)
    rows = gerschgorin_rows(ops, lam, mu, kappa)
    w2_g = float(jnp.max(jnp.where(fixed_mask, 0.0, rows / mass[:, None])))
    dt_g = 2.0 / np.sqrt(w2_g) if w2_g > 0 else math.inf
    if method == "gerschgorin":
        return CriticalStep(dt_g, method, dt_g)
    if method != "lanczos":
        raise ValueError(f"dt method {method!r}; allowed: 'lanczos', 'gerschgorin'")
    n_dof = int(np.asarray(~fixed_mask).sum())
    steps = min(lanczos_steps(n_dof), n_dof)  # the Krylov space closes at n_dof steps
    y0 = jnp.asarray(np.random.default_rng(seed).standard_normal((mass.shape[0], 3)), mass.dtype)
    ritz = float(_lanczos_max_jit(ops, mass, lam, mu, kappa, fixed_mask, y0, n_steps=steps)[0])
    w2 = ritz / (1.0 - LANCZOS_MARGIN)
    dt = max(2.0 / np.sqrt(w2), dt_g) if w2 > 0 else dt_g
    return CriticalStep(float(dt), method, float(dt_g), steps, ritz, LANCZOS_MARGIN)


def mass_scaling(ops, mass, lam, mu, kappa, dt_target, safety, fixed_mask=None, max_rounds=8, method="lanczos"):
    """Add mass where needed so that safety * (the critical-step bound of ``method``) >= dt_target.

    Per-particle need from the Gerschgorin rows, calibrated by that bound and refined until it
    meets the target. Returns (new mass [N] kg, ``CriticalStep`` of the scaled system).
    """
    mass = np.asarray(mass, float)
    rows = np.asarray(gerschgorin_rows(ops, lam, mu, kappa)).max(axis=1)
    dt_g = 2.0 / np.sqrt(np.max(rows / mass))
    dt_p = critical_step(ops, jnp.asarray(mass, ops.volume.dtype), lam, mu, kappa, fixed_mask, method).dt
    calib = (dt_g / dt_p) ** 2  # Gerschgorin rows overestimate omega^2 by this factor
    new = mass
    factor = 1.0
    for _ in range(max_rounds):
        need = rows * calib * factor * (dt_target / (2.0 * safety)) ** 2
        new = np.maximum(mass, need)
        step = critical_step(ops, jnp.asarray(new, ops.volume.dtype), lam, mu, kappa, fixed_mask, method)
        dt_c = step.dt
        if safety * dt_c >= dt_target * (1.0 - 1e-9):
            return new, step
        factor *= (dt_target / (safety * dt_c)) ** 2 * 1.02
    raise RuntimeError(
        f"mass scaling did not reach dt_target = {dt_target:.3e} s in {max_rounds} rounds "
        f"(critical step {dt_c:.3e} s)"
    )
