"""Levenberg–Marquardt for least-squares fits: small ``init`` / ``propose`` / ``update``
functions on the host (P parameters, M residuals; P is a handful, so the P x P solves cost
nothing next to one simulator run).

The loss is L(u) = r(u)ᵀ r(u) (``loss.residuals``: the mse loss of a job). One evaluation gives
the residuals r [M] and their Jacobian J [M, P] (forward mode, P tangents); the step solves

    (JᵀJ + λ D) δ = -Jᵀ r,     D = diag(d),  d_j = the largest (JᵀJ)_jj met so far

(Marquardt's scaling with Moré's running maximum: invariant to the parameters' scales and
never weaker than it was). The trial u + δ is evaluated (residuals and Jacobian at once, so an
accepted trial needs nothing more) and judged by the gain ratio

    ρ = (L(u) - L(u + δ)) / (L(u) - |r + J δ|²)

(actual over predicted decrease): accepted when ρ > 0, then λ ← λ max(1/3, 1 - (2ρ - 1)³) and
ν ← 2; rejected otherwise, λ ← λ ν, ν ← 2ν (Nielsen 1999, as in Madsen, Nielsen & Tingleff,
"Methods for non-linear least squares problems", 2004, section 3.2). Near the answer the steps
are Gauss–Newton steps, which converge in a few iterations where the residuals are small, and
each costs one Jacobian evaluation, with no line search.

Why for calibration: with the drilling scene one forward run is about 40 s on a 2-core CPU and
a Jacobian of two parameters about 4 runs; L-BFGS's line search spends several such
evaluations per iteration, Levenberg–Marquardt one.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["LMState", "init", "propose", "predicted_decrease", "update", "loss_gradient"]


class LMState(NamedTuple):
    """The accepted iterate and the damping: x [P] (scaled parameters), residual [M] and
    jacobian [M, P] there, damping λ (units of JᵀJ), growth ν (the factor of the next
    rejection), scale d [P] (the running maximum of diag JᵀJ)."""

    x: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    damping: np.ndarray
    growth: np.ndarray
    scale: np.ndarray


def init(x, residual, jacobian, damping: float) -> LMState:
    """State at the first iterate; ``damping``: λ0 relative to the largest diagonal of JᵀJ
    (``OptimizerSpec.damping``; small: a nearly Gauss–Newton first step)."""
    x, r, jac = (np.asarray(a, float) for a in (x, residual, jacobian))
    scale = np.maximum(np.sum(jac * jac, axis=0), np.finfo(float).tiny)
    return LMState(x, r, jac, np.asarray(damping * float(scale.max())), np.asarray(2.0), scale)


def propose(state: LMState) -> np.ndarray:
    """The damped Gauss–Newton step δ [P] from the accepted iterate."""
    jac, r = state.jacobian, state.residual
    lhs = jac.T @ jac + float(state.damping) * np.diag(state.scale)
    return np.linalg.solve(lhs, -(jac.T @ r))


def predicted_decrease(state: LMState, step) -> float:
    """L(x) - |r + J δ|²: the decrease the linearized residuals promise for the step δ."""
    r = state.residual
    lin = r + state.jacobian @ np.asarray(step, float)
    return float(r @ r - lin @ lin)


def update(state: LMState, step, residual, jacobian) -> tuple:
    """Judge the trial x + step with its residual [M] and jacobian [M, P] ->
    (new state, accepted, gain ratio ρ). A non-finite trial is rejected (ρ = -inf)."""
    step = np.asarray(step, float)
    r_new, jac_new = np.asarray(residual, float), np.asarray(jacobian, float)
    old = float(state.residual @ state.residual)
    pred = predicted_decrease(state, step)
    finite = np.all(np.isfinite(r_new)) and np.all(np.isfinite(jac_new))
    rho = (old - float(r_new @ r_new)) / pred if finite and pred > 0 else -np.inf
    if rho > 0:
        factor = max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        scale = np.maximum(state.scale, np.sum(jac_new * jac_new, axis=0))
        return (LMState(state.x + step, r_new, jac_new, np.asarray(float(state.damping) * factor),
                        np.asarray(2.0), scale), True, rho)
    nu = float(state.growth)
    return state._replace(damping=np.asarray(float(state.damping) * nu), growth=np.asarray(2.0 * nu)), False, rho


def loss_gradient(residual, jacobian) -> np.ndarray:
    """∇L = 2 Jᵀ r [P] of L = rᵀ r."""
    return 2.0 * np.asarray(jacobian, float).T @ np.asarray(residual, float)
