"""Identifiability of fitted parameters from the sensitivity of the curves.

At the fit, J [M, P] is the Jacobian of the concatenated normalized residual curves
(``loss.residuals``: sum of squares = the mse loss) with respect to the *bound-scaled*
parameters z = (θ - lower) / (upper - lower) — dimensionless, one unit = the whole bound range,
and unlike the optimizer's sigmoid coordinates not flattened near the bounds. The residuals are
the mse ones whatever metric the fit used. Linearized least squares gives

* sensitivity_j = ||J[:, j]||: change of the normalized curves (RMS-weighted) when parameter j
  sweeps its bound range; flagged "insensitive" when below ``INSENSITIVE_RTOL`` of the largest;
* covariance in z: σ² (JᵀJ)⁻¹ with the residual variance σ² = Σ r² / (M - P); standard errors
  in physical units = sqrt(diag) × (upper - lower). (JᵀJ)⁻¹ is taken through its eigenvalues,
  floored at ``EIGEN_FLOOR`` × the largest, so an exactly unidentifiable direction (e.g. two
  parameters that enter only as a product) shows up as a huge variance along that direction;
* correlation = (JᵀJ)⁻¹ scaled to unit diagonal (independent of σ², so defined even for an
  exact fit); pairs with |corr| > ``CORRELATION_LIMIT`` (0.95) are flagged.

The standard errors assume independent residuals; a filter (and the resampling of a finer
measurement) correlates neighbouring residuals, so read them as optimistic, order-of-magnitude
figures. Correlations and sensitivities do not depend on that assumption.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .gradients import jacobian

__all__ = ["analyze", "report", "CORRELATION_LIMIT", "INSENSITIVE_RTOL", "EIGEN_FLOOR"]

CORRELATION_LIMIT = 0.95
INSENSITIVE_RTOL = 1e-3
EIGEN_FLOOR = 1e-14


def analyze(jac, res, names, lower, upper) -> dict:
    """Identifiability report from J [M, P] (w.r.t. z) and residuals r [M] at the fit.

    Returns a JSON-ready dict: sensitivity, standard_error (physical units), correlation
    [P, P], residual_variance, condition_number (of J), flags {correlated_pairs, insensitive}.
    """
    jac = np.asarray(jac, float)
    res = np.asarray(res, float)
    m, p = jac.shape
    span = np.asarray(upper, float) - np.asarray(lower, float)
    sens = np.linalg.norm(jac, axis=0)
    jtj = jac.T @ jac
    w, v = np.linalg.eigh(jtj)
    wmax = float(w.max()) if w.size else 0.0
    floor = max(wmax * EIGEN_FLOOR, np.finfo(float).tiny)
    inv = (v / np.maximum(w, floor)) @ v.T
    d = np.sqrt(np.diag(inv))
    corr = inv / np.outer(d, d)
    dof = m - p
    s2 = float(res @ res / dof) if dof > 0 else float("nan")
    se = np.sqrt(s2 * np.diag(inv)) * span
    pairs = [[names[i], names[j], float(corr[i, j])]
             for i in range(p) for j in range(i + 1, p) if abs(corr[i, j]) > CORRELATION_LIMIT]
    smax = float(sens.max()) if sens.size else 0.0
    insensitive = [names[j] for j in range(p) if not sens[j] > INSENSITIVE_RTOL * smax]
    return {
        "scaled_space": "z = (value - lower) / (upper - lower)",
        "sensitivity": {n: float(s) for n, s in zip(names, sens)},
        "standard_error": {n: float(s) for n, s in zip(names, se)},
        "correlation": corr.tolist(),
        "residual_variance": s2,
        "degrees_of_freedom": dof,
        "condition_number": float(np.sqrt(wmax / max(float(w.min()), floor))) if w.size else float("nan"),
        "flags": {"correlated_pairs": pairs, "insensitive": insensitive},
    }


@partial(jax.jit, static_argnums=(0, 1))
def _jacobian_and_residuals(obj, mode: str, data, z):
    f = lambda v: (lambda r: (r, r))(obj.residuals_fraction(v, data))
    return jacobian(f, mode, has_aux=True)(z)


def report(objective, data, theta, mode: str = "forward") -> dict:
    """``analyze`` at physical parameters theta [P] of an ``optimize.Objective`` with its target
    data; J by ``gradients.jacobian`` in ``mode`` (forward: P tangents, the cheap choice while
    P < M; reverse: M cotangents). Adds relative standard errors (SE / |θ|)."""
    space = objective.space
    z = jnp.asarray(space.fraction(theta))
    jac, res = _jacobian_and_residuals(objective, mode, data, z)
    out = analyze(jac, res, space.names, space.lower, space.upper)
    out["relative_standard_error"] = {
        n: (se / abs(t) if t != 0 else float("inf")) for (n, se), t in zip(out["standard_error"].items(), np.asarray(theta, float))
    }
    return out
