"""Levenberg–Marquardt for least-squares fits, in its trust-region form: small ``init`` /
``propose`` / ``update`` functions on the host (P parameters, M residuals; P is a handful, so the
P x P solves cost nothing next to one simulator run).

The loss is L(u) = r(u)ᵀ r(u) (``loss.residuals``: the mse loss of a job). One evaluation gives
the residuals r [M] and their Jacobian J [M, P] (forward mode, P tangents). The step is the
Gauss–Newton step δ = -(JᵀJ)⁻¹ Jᵀ r when its scaled length |D δ| fits the trust radius Δ, else
the Levenberg–Marquardt step

    (JᵀJ + λ D²) δ = -Jᵀ r,   λ > 0 such that |D δ| = Δ,

D = diag(d), d_j = the largest column norm |J[:, j]| met so far (Moré 1978: invariant to the
parameters' scales). The trial u + δ is evaluated (residuals and Jacobian at once, so an
accepted trial needs nothing more) and judged by the gain ratio

    ρ = (L(u) - L(u + δ)) / (L(u) - |r + J δ|²)

(actual over predicted decrease): accepted when ρ > ``ACCEPT``; the radius becomes |D δ| / 4
when ρ < 1/4 and 2 Δ when ρ > 3/4 on a step that reached the radius (Nocedal & Wright,
"Numerical Optimization", 2nd ed., algorithm 4.1). A rejected trial thus shrinks the next step
four-fold whatever λ was, so a forward whose loss has small jumps near the answer (the drilling
scene's) costs a couple of rejected evaluations before the step falls below the fit's
``xtol``, not a long climb of λ. Near the answer the steps are Gauss–Newton steps, which converge
in a few iterations where the residuals are small, each one Jacobian evaluation, with no line
search.

Why for calibration: with the drilling scene one forward run is about 40 s on a 2-core CPU and
a Jacobian of two parameters about 4 runs; L-BFGS's line search spends several such evaluations
per iteration, Levenberg–Marquardt one.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["LMState", "init", "propose", "predicted_decrease", "update", "loss_gradient", "ACCEPT"]

ACCEPT = 1e-4          # smallest gain ratio of an accepted step
_BISECTIONS = 200      # bisection steps on log λ for |D δ(λ)| = Δ (P x P solves: negligible)


class LMState(NamedTuple):
    """The accepted iterate and the trust region: x [P] (scaled parameters), residual [M] and
    jacobian [M, P] there, radius Δ (of |D δ|, residual units), scale d [P] (the running
    maximum of J's column norms)."""

    x: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    radius: np.ndarray
    scale: np.ndarray


def _column_norms(jac) -> np.ndarray:
    return np.maximum(np.sqrt(np.sum(jac * jac, axis=0)), np.finfo(float).tiny)


def _step(jac, r, d, lam: float) -> np.ndarray:
    lhs = jac.T @ jac + lam * np.diag(d * d)
    return np.linalg.lstsq(lhs, -(jac.T @ r), rcond=None)[0] if lam == 0.0 else np.linalg.solve(lhs, -(jac.T @ r))


def init(x, residual, jacobian) -> LMState:
    """State at the first iterate; its radius admits the first Gauss–Newton step."""
    x, r, jac = (np.asarray(a, float) for a in (x, residual, jacobian))
    d = _column_norms(jac)
    first = float(np.linalg.norm(d * _step(jac, r, d, 0.0)))
    return LMState(x, r, jac, np.asarray(max(first, np.finfo(float).tiny)), d)


def propose(state: LMState) -> np.ndarray:
    """The step δ [P] from the accepted iterate: Gauss–Newton inside the radius, else the
    Levenberg–Marquardt step on it."""
    jac, r, d, radius = state.jacobian, state.residual, state.scale, float(state.radius)
    gn = _step(jac, r, d, 0.0)
    if np.linalg.norm(d * gn) <= radius:
        return gn
    lo, hi = -40.0, 40.0  # log10 λ relative to the largest diagonal of JᵀJ: |D δ| falls as λ grows
    top = float(np.max(np.sum(jac * jac, axis=0)))
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(d * _step(jac, r, d, top * 10.0 ** mid)) > radius:
            lo = mid
        else:
            hi = mid
    return _step(jac, r, d, top * 10.0 ** hi)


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
    finite = bool(np.all(np.isfinite(r_new)) and np.all(np.isfinite(jac_new)))
    rho = (old - float(r_new @ r_new)) / pred if finite and pred > 0 else -np.inf
    length = float(np.linalg.norm(state.scale * step))
    radius = float(state.radius)
    if rho < 0.25:
        radius = 0.25 * length
    elif rho > 0.75 and length >= 0.99 * radius:
        radius = 2.0 * radius
    if rho > ACCEPT:
        scale = np.maximum(state.scale, _column_norms(jac_new))
        return LMState(state.x + step, r_new, jac_new, np.asarray(radius), scale), True, rho
    return state._replace(radius=np.asarray(radius)), False, rho


def loss_gradient(residual, jacobian) -> np.ndarray:
    """∇L = 2 Jᵀ r [P] of L = rᵀ r."""
    return 2.0 * np.asarray(jacobian, float).T @ np.asarray(residual, float)
