"""Identifiability of fitted parameters and standard errors that allow for correlated residuals.

J [M, P]: Jacobian of the concatenated normalized residuals r [M] (``loss.residuals``, the mse
ones whatever the fit's metric) w.r.t. the bound fractions z = (θ - lower) / (upper - lower);
sensitivity_j = ||J[:, j]||, correlation = (JᵀJ)⁻¹ scaled to unit diagonal. A term's residuals
sample a resampled, filtered curve, so neighbours are correlated and σ² (JᵀJ)⁻¹ is far too small.
The standard error assumes instead that each term b (curve) has stationary residual noise whose
autocovariance γ_b(j) vanishes beyond K_b lags, and that terms are independent:
Cov(z) = (JᵀJ)⁻¹ (Σ_b J_bᵀ Γ_b J_b) (JᵀJ)⁻¹, SE = sqrt(diag Cov) × (upper - lower), Γ_b Toeplitz
in γ_b, γ_b unbiased from the lag products of r (the fit's projection accounted for exactly).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .gradients import jacobian

__all__ = ["analyze", "report", "noise_level", "forward_noise", "combine", "CORRELATION_LIMIT", "INSENSITIVE_RTOL",
           "EIGEN_FLOOR", "WINDOW_FACTOR", "NOISE_AGREEMENT", "DERIVATIVE_COSINE", "DERIVATIVE_NORM_RATIO"]

CORRELATION_LIMIT = 0.95
INSENSITIVE_RTOL = 1e-3
EIGEN_FLOOR = 1e-14
WINDOW_FACTOR = 2.0  # lag window K >= WINDOW_FACTOR × the residuals' integrated autocorrelation time

# Details of the method (the module docstring gives the formula):
#
# * Flags: "insensitive" when sensitivity < INSENSITIVE_RTOL × the largest; pairs with
#   |corr| > CORRELATION_LIMIT are "correlated_pairs". (JᵀJ)⁻¹ is taken through its eigenvalues
#   floored at EIGEN_FLOOR × the largest, so an exactly unidentifiable direction (two parameters
#   entering only as a product) shows a huge variance: σ² τ̄ / floor along it, τ̄ = M / M_eff.
# * Why not Newey-West: its Bartlett-weighted products of residuals are biased low twice over when
#   the correlation length is not small against the term (the kernel down-weights the lags that
#   matter, and least-squares residuals lack the low frequencies the fit absorbed). For a line fit
#   to 200 points of white noise through an 11-sample moving average, 2 SE covered the truth in
#   81 % of trials with Andrews' bandwidth (best fixed bandwidth 83 %); this estimator: 93-94 %.
# * The moments: c_b(k) = Σ_i r_i r_(i+k) within term b, k = 0..K_b; with r = (I - H) e,
#   H = Q Qᵀ the projector on J's identifiable columns, E[c_b(k)] = Σ_(b', j) γ_b'(j)
#   tr(S_k (I - H) T_(b', j) (I - H)) (S_k: lag-k shift in b, T_(b', j): lag ±j band in b'),
#   a square linear system solved for γ (an unbiased quadratic estimator, as in
#   variance-component estimation). The meat Qᵀ Γ Q is clipped to be positive semi-definite, and
#   each standard error is at least the one of white noise of each term's variance γ_b(0): a
#   low-pass filter does not make neighbours anti-correlated, so a smaller figure is estimation
#   noise.
# * Lag window per term: the smallest K with K >= WINDOW_FACTOR × τ(K), τ(K) = 1 + 2 Σ_(k<=K) ρ(k)
#   of the raw residual autocorrelation ρ (Sokal's automatic window; 2 τ covers a filter's
#   triangular autocorrelation, whose τ is its width, and leaves e^-4 of an exponential one), at
#   least ``min_lags`` (``report``: the filter's autocorrelation reach), at most (n_b - 1) / 3.
# * Effective number of independent points: M_eff = Σ_b n_b / τ_b,
#   τ_b = Σ_(|j|<=K_b) γ_b(j) / γ_b(0) floored at 1.
# * Limits: with few effective points the SE is itself uncertain and 2 SE cover less (line fits,
#   measured: 0.93-0.95 at M_eff 20-90, 0.90-0.92 at M_eff 11-13, 0.83 at M_eff 10 for AR(1)
#   noise of ρ = 0.95); a smooth misfit of the model reads as noise correlated over the term.


# ECnoise (Moré & Wild, SIAM J. Sci. Comput. 33(3):1292-1314, 2011): three consecutive orders'
# levels within this factor of each other, with the differences changing sign, make an estimate
NOISE_AGREEMENT = 4.0
# the secant and the derivative agree when their columns have a cosine of at least this and norms
# within this factor of each other
DERIVATIVE_COSINE = 0.9
DERIVATIVE_NORM_RATIO = 2.0

# The forward model's own roughness. A simulation with adaptive steps on a ladder, kernel rebuilds
# and bond failure is piecewise smooth in its parameters: small jumps where an event (a step
# level, a broken bond) moves, at a scale of 0.1-1 % of a parameter in the drilling scene. A fit
# lands where those jumps leave it, so its error is not only the data noise the residuals show.
# ``forward_noise`` runs the forward at stations z* + i h e_j along each parameter's line and
# measures two things there:
#
# * The forward's response over the stations: the secant Jacobian, column j the least-squares
#   slope of r along line j (curvature cancels on the symmetric stations). For a smooth forward
#   it is the derivative J. Along a rough one the derivative can describe something the forward
#   does not do at any finite step: in the whole-plunge drilling fit the forward-mode J of COF
#   is 3-8 x the residuals' change over 0.5-1 % steps and nearly orthogonal to it (cosine about
#   0.1; a contact that chatters amplifies tangents, not the response). A fit whose J overstates
#   the response stops early (its steps look small) and its standard errors are too small by the
#   same factor. So with the stations run, the data's standard errors and the roughness below use
#   the secant Jacobian, and the agreement of the two is reported.
# * The jitter of the Gauss-Newton estimate g(z) = z - A r(z), A = (J_sᵀJ_s)⁻¹J_sᵀ of the secant
#   J_s, along each line: for a smooth model g is flat there up to curvature terms, which
#   differences of order k >= 2 remove; its jitter is the error the roughness gives the fitted
#   parameters. ECnoise estimates that jitter's standard deviation per parameter from the
#   difference table; the variances of the P lines are pooled (each line samples the same
#   roughness) and added to the data's.


def noise_level(values, agreement: float = NOISE_AGREEMENT) -> tuple[float, int, str]:
    """ECnoise on values [m + 1] at equally spaced stations: (sigma, order k, status). sigma_k =
    sqrt(gamma_k mean (Delta^k f)^2), gamma_k = (k!)^2 / (2k)!; the estimate is sigma_k of the
    lowest k whose sigma_k, sigma_k+1, sigma_k+2 agree within ``agreement`` and whose k-th
    differences change sign. status: "ok"; "constant" (no difference at all: no noise at this
    resolution, sigma 0); "smooth" (no order qualifies: the smooth part dominates at this
    spacing, sigma the smallest level, an upper bound)."""
    f = np.asarray(values, float)
    m = f.size - 1
    if m < 3:
        raise ValueError(f"noise_level: give at least 4 stations, got {f.size}")
    levels, signs = np.zeros(m), np.zeros(m, bool)
    gamma, d = 1.0, f.copy()
    for k in range(1, m + 1):
        d = np.diff(d)
        if k == 1 and not np.any(d != 0):
            return 0.0, 0, "constant"
        gamma *= 0.5 * k / (2 * k - 1)
        levels[k - 1] = np.sqrt(gamma * np.mean(d * d))
        signs[k - 1] = d.min() * d.max() < 0
    for k in range(1, m - 1):
        window = levels[k - 1:k + 2]
        if window.max() <= agreement * window.min() and signs[k - 1]:
            return float(levels[k - 1]), k, "ok"
    return float(levels.min()), int(np.argmin(levels)) + 1, "smooth"


def forward_noise(residuals_at, z_fit, jac, res_fit, step, points: int) -> dict:
    """The forward's response and roughness at stations around the fit (bound-fraction units;
    comment above). residuals_at: z [P] -> r [M] (NaN where the run failed); z_fit [P], J [M, P]
    (the derivative) and r [M] at the fit; step [P]: station spacing along each parameter
    (fraction units); points: stations per line, odd, the fit at the centre. Returns
    {"sigma": [P] the roughness's standard deviation, "secant_jacobian": J_s [M, P],
    "agreement": per parameter {cosine, norm_ratio} of J_s's column against J's, "secant_step":
    [P] -A r of the fit's residuals, "lines": per parameter line {order, status, sigma [P]}}.
    A line with a failed run keeps J's column and is left out of sigma; sigma is NaN when every
    line is."""
    jac, res_fit, z_fit = (np.asarray(a, float) for a in (jac, res_fit, z_fit))
    p = z_fit.size
    half = points // 2
    offsets = np.arange(-half, half + 1)
    stations, runs, secant = [], [], jac.copy()
    for j in range(p):
        zs = np.repeat(z_fit[None, :], offsets.size, axis=0)
        zs[:, j] += offsets * step[j]
        rs = np.array([res_fit if i == 0 else np.asarray(residuals_at(z), float) for i, z in zip(offsets, zs)])
        stations.append(zs)
        runs.append(rs)
        if np.all(np.isfinite(rs)):
            secant[:, j] = offsets @ rs / (step[j] * float(offsets @ offsets))
    pinv = _pseudo_inverse(secant)
    lines, variances = [], []
    for zs, rs in zip(stations, runs):
        if not np.all(np.isfinite(rs)):
            lines.append({"order": 0, "status": "failed run", "sigma": [float("nan")] * p})
            continue
        g = zs - rs @ pinv.T  # [points, P] the Gauss-Newton estimate from each station
        found = [noise_level(g[:, q]) for q in range(p)]
        lines.append({"order": [k for _, k, _ in found], "status": [st for _, _, st in found],
                      "sigma": [float(sg) for sg, _, _ in found]})
        variances.append([sg * sg for sg, _, _ in found])
    sigma = np.sqrt(np.mean(variances, axis=0)) if variances else np.full(p, np.nan)
    norms = np.linalg.norm(jac, axis=0), np.linalg.norm(secant, axis=0)
    agreement = [{"cosine": float(secant[:, j] @ jac[:, j] / max(norms[0][j] * norms[1][j], np.finfo(float).tiny)),
                  "norm_ratio": float(norms[1][j] / norms[0][j]) if norms[0][j] > 0 else float("inf")}
                 for j in range(p)]
    return {"sigma": [float(x) for x in sigma], "secant_jacobian": secant, "agreement": agreement,
            "secant_step": [float(x) for x in -(pinv @ res_fit)], "lines": lines}


def _pseudo_inverse(jac):
    """(JᵀJ)⁻¹Jᵀ [P, M] through JᵀJ's eigenvalues floored at EIGEN_FLOOR x the largest."""
    w, v = np.linalg.eigh(jac.T @ jac)
    floor = max(float(w.max()) * EIGEN_FLOOR, np.finfo(float).tiny)
    return (v / np.maximum(w, floor)) @ v.T @ jac.T


def combine(out: dict, derivative: dict, noise: dict, names, span, step, points: int, theta) -> dict:
    """The report ``out`` (``analyze`` with the secant Jacobian of ``forward_noise``) with the
    forward's roughness added: standard_error becomes sqrt(data^2 + roughness^2), the data's
    alone stays as standard_error_data, the roughness's as standard_error_forward_noise; the
    data's standard errors with the derivative (``derivative``: ``analyze`` with J) as
    standard_error_derivative; under forward_noise the settings, the lines, the agreement of the
    secant and the derivative per parameter and the secant Gauss-Newton step from the fit
    (physical units); flags.derivative_disagrees lists the parameters whose secant column has a
    cosine under DERIVATIVE_COSINE with the derivative's or a norm off by more than
    DERIVATIVE_NORM_RATIO either way, flags.secant_step_exceeds_standard_error those the secant
    Gauss-Newton step would move by more than their standard error (the fit has not settled at
    the stations' scale)."""
    span = np.asarray(span, float)
    rough = np.asarray(noise["sigma"], float) * span
    data = np.array([out["standard_error"][n] for n in names])
    total = np.sqrt(data ** 2 + np.where(np.isfinite(rough), rough, 0.0) ** 2)
    secant_step = np.asarray(noise["secant_step"], float) * span
    agreement = dict(zip(names, noise["agreement"]))
    disagree = [n for n, a in agreement.items()
                if not (a["cosine"] >= DERIVATIVE_COSINE and 1 / DERIVATIVE_NORM_RATIO <= a["norm_ratio"] <= DERIVATIVE_NORM_RATIO)]
    return {
        **out,
        "standard_error": {n: float(x) for n, x in zip(names, total)},
        "standard_error_data": {n: float(x) for n, x in zip(names, data)},
        "standard_error_forward_noise": {n: float(x) for n, x in zip(names, rough)},
        "standard_error_derivative": dict(derivative["standard_error"]),
        "forward_noise": {"relative_step": float(step), "points": int(points), "lines": noise["lines"],
                          "at": {n: float(t) for n, t in zip(names, np.asarray(theta, float))},
                          "agreement": agreement,
                          "secant_step": {n: float(x) for n, x in zip(names, secant_step)}},
        "flags": {**out["flags"], "derivative_disagrees": disagree,
                  "secant_step_exceeds_standard_error": [n for n, x, se in zip(names, secant_step, total) if abs(x) > se]},
    }


def _lag_window(r, floor: int, cap: int) -> int:
    """Sokal's automatic window on the raw autocorrelation of one term's residuals r [n]."""
    n = r.size
    c0 = float(r @ r)
    if cap < 1:
        return 0
    if not c0 > 0:
        return int(min(max(floor, 0), cap))
    lags = np.arange(1, cap + 1)
    rho = np.array([r[: n - k] @ r[k:] for k in lags]) / c0
    tau = 1.0 + 2.0 * np.cumsum(rho)
    ok = lags >= WINDOW_FACTOR * tau
    k = int(lags[np.argmax(ok)]) if ok.any() else cap
    return int(min(max(k, floor), cap))


def _range_sums(u_prefix, n, d, lo, hi):
    """Σ H[c + d, c] over columns c in [lo, hi] (arrays), H = Q Qᵀ of one term; u_prefix[|d|]
    holds the prefix sums of Q[c + |d|]·Q[c]."""
    ad = np.abs(d)
    lo = np.where(d < 0, lo + d, lo)  # for d < 0 index by the row c + d (the smaller index)
    hi = np.where(d < 0, hi + d, hi)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, n - 1 - ad)
    out = u_prefix[ad, np.maximum(hi + 1, 0)] - u_prefix[ad, np.minimum(lo, n)]
    return np.where(hi >= lo, out, 0.0)


def _autocovariances(q, res, starts, sizes, lags):
    """Unbiased γ_b(0..K_b) of every term (concatenated) and the matrices C_t = Qᵀ T_t Q."""
    ks = [np.arange(k + 1) for k in lags]
    unknown = sum(k + 1 for k in lags)
    pq = q.shape[1]
    cmat = np.empty((unknown, pq, pq))
    amat = np.empty((unknown, pq, pq))
    moments = np.empty(unknown)
    o = 0
    for s, n, kk in zip(starts, sizes, ks):
        qb, rb = q[s:s + n], res[s:s + n]
        for k in kk:
            a = qb[: n - k].T @ qb[k:]
            amat[o + k] = a
            cmat[o + k] = a if k == 0 else a + a.T
            moments[o + k] = rb[: n - k] @ rb[k:]
        o += kk.size
    system = np.einsum("sab,tba->st", amat, cmat)  # tr(S_k H T_(b', j) H), all pairs of terms
    o = 0
    for s, n, kk in zip(starts, sizes, ks):
        qb = q[s:s + n]
        kmax = int(kk[-1])
        u = np.zeros((2 * kmax + 1, n + 1))
        for d in range(min(2 * kmax + 1, n)):
            u[d, 1:n - d + 1] = np.cumsum(np.einsum("ip,ip->i", qb[d:], qb[: n - d]))
            u[d, n - d + 1:] = u[d, n - d]
        k, j = np.meshgrid(kk, kk, indexing="ij")
        pos = j > 0
        # tr(S_k H T_j) + tr(S_k T_j H), written as sums along diagonals of H
        t1a = _range_sums(u, n, k - j, j, np.minimum(n - 1 - k + j, n - 1))
        t1b = np.where(pos, _range_sums(u, n, k + j, 0 * k, n - 1 - k - j), 0.0)
        t2a = np.where(pos, t1b, t1a)
        t2b = np.where(pos, _range_sums(u, n, k - j, np.maximum(0, j - k), n - 1 - k), 0.0)
        block = np.where(k == j, n - k, 0).astype(float) - (t1a + t1b + t2a + t2b)
        system[o:o + kk.size, o:o + kk.size] += block
        o += kk.size
    try:
        gamma = np.linalg.solve(system, moments)
    except np.linalg.LinAlgError:
        gamma = np.linalg.lstsq(system, moments, rcond=None)[0]
    return gamma, cmat


def analyze(jac, res, names, lower, upper, blocks=None, min_lags=None) -> dict:
    """Identifiability report from J [M, P] (w.r.t. z) and residuals r [M] at the fit.

    blocks: the lengths of the independent terms (curves) r is made of, in order (default one
    block of M); the residual autocorrelation is estimated and used within each only.
    min_lags: per block, the least lag window (e.g. the filter's reach in samples; default 0).

    Returns a JSON-ready dict: sensitivity, standard_error (physical units, allowing for the
    residuals' serial correlation; the independent figure where the residuals have fewer degrees
    of freedom than there are blocks), standard_error_independent (the σ² (JᵀJ)⁻¹ figure, which
    assumes independent residuals), effective_points (M_eff), autocorrelation (per block: points,
    lags K, correlation_time τ, effective_points), correlation [P, P], residual_variance σ²,
    degrees_of_freedom M - P, condition_number (of J), flags {correlated_pairs, insensitive}.
    """
    jac = np.asarray(jac, float)
    res = np.asarray(res, float)
    m, p = jac.shape
    sizes = [m] if blocks is None else [int(b) for b in blocks]
    if sum(sizes) != m or any(b < 1 for b in sizes):
        raise ValueError(f"analyze: blocks {sizes} must be positive lengths summing to the {m} residuals")
    floors = [0] * len(sizes) if min_lags is None else [max(int(k), 0) for k in min_lags]
    if len(floors) != len(sizes):
        raise ValueError(f"analyze: min_lags {floors} must give one lag per block ({len(sizes)})")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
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
    se_ind = np.sqrt(s2 * np.diag(inv)) * span

    keep = w > floor
    lags = [_lag_window(res[s:s + n], f, (n - 1) // 3) for s, n, f in zip(starts, sizes, floors)]
    while sum(k + 1 for k in lags) > dof and max(lags) > 0:  # more unknowns than residuals carry
        lags[int(np.argmax(lags))] -= 1
    if dof > 0 and sum(k + 1 for k in lags) <= dof:
        q = jac @ v[:, keep] / np.sqrt(w[keep])  # orthonormal basis of J's identifiable columns
        gamma, cmat = _autocovariances(q, res, starts, sizes, lags)
        taus, o = [], 0
        for k in lags:
            g = gamma[o:o + k + 1]
            taus.append(max((g[0] + 2 * g[1:].sum()) / g[0], 1.0) if g[0] > 0 else 1.0)
            o += k + 1
        meat = np.einsum("t,tab->ab", gamma, cmat)
        mw, mv = np.linalg.eigh(0.5 * (meat + meat.T))
        meat = (mv * np.maximum(mw, 0.0)) @ mv.T
        white = sum(max(gamma[o], 0.0) * cmat[o] for o in np.cumsum([0] + [k + 1 for k in lags[:-1]]))
        tau_mean = m / sum(n / t for n, t in zip(sizes, taus))
        vk, vf = v[:, keep] / np.sqrt(w[keep]), v[:, ~keep]
        unident = (s2 * tau_mean / floor) * (vf @ vf.T)
        cov = vk @ meat @ vk.T + unident
        cov_white = vk @ white @ vk.T + unident
        se = np.sqrt(np.maximum(np.diag(cov), np.diag(cov_white))) * span
    else:  # fewer residual degrees of freedom than terms: only the independent figure is left
        taus = [1.0 if dof > 0 else float("nan")] * len(sizes)
        se = se_ind
    pairs = [[names[i], names[j], float(corr[i, j])]
             for i in range(p) for j in range(i + 1, p) if abs(corr[i, j]) > CORRELATION_LIMIT]
    smax = float(sens.max()) if sens.size else 0.0
    insensitive = [names[j] for j in range(p) if not sens[j] > INSENSITIVE_RTOL * smax]
    return {
        "scaled_space": "z = (value - lower) / (upper - lower)",
        "sensitivity": {n: float(s) for n, s in zip(names, sens)},
        "standard_error": {n: float(s) for n, s in zip(names, se)},
        "standard_error_independent": {n: float(s) for n, s in zip(names, se_ind)},
        "effective_points": float(sum(n / t for n, t in zip(sizes, taus))),
        "autocorrelation": {
            "points": sizes, "lags": lags, "correlation_time": [float(t) for t in taus],
            "effective_points": [float(n / t) for n, t in zip(sizes, taus)],
        },
        "correlation": corr.tolist(),
        "residual_variance": s2,
        "degrees_of_freedom": dof,
        "condition_number": float(np.sqrt(wmax / max(float(w.min()), floor))) if w.size else float("nan"),
        "flags": {"correlated_pairs": pairs, "insensitive": insensitive},
    }


def filter_reach(term) -> int:
    """Lags (samples of the term's grid) over which its filter correlates white noise: a moving
    average of n samples n - 1, a Butterworth low-pass one period of its cutoff, none 0."""
    f = term.filter
    h = term.spacing
    if f.kind == "moving_average" and f.window > 0:
        n = max(1, round(f.window / h))
        return n if n % 2 == 0 else n - 1  # the odd sample count of the filter, less one
    if f.kind == "butterworth" and f.cutoff > 0:
        return int(np.ceil(1.0 / (f.cutoff * h)))
    return 0


@partial(jax.jit, static_argnums=(0, 1))
def _jacobian_and_residuals(obj, mode: str, data, z):
    f = lambda v: (lambda r: (r, r))(obj.residuals_fraction(v, data))
    return jacobian(f, mode, has_aux=True)(z)


@partial(jax.jit, static_argnums=0)
def _residuals(obj, data, z):
    return obj.residuals_fraction(z, data)


def report(objective, data, theta, mode: str = "forward", evaluated=None, uncertainty=None,
           residuals_at=None) -> dict:
    """``analyze`` at physical parameters theta [P] of an ``optimize.Objective`` with its target
    data; J by ``gradients.jacobian`` in ``mode`` (forward: P tangents, the cheap choice while
    P < M; reverse: M cotangents), or ``evaluated`` = (J [M, P] w.r.t. the bound fractions z,
    r [M]) where the caller has them at theta already. The blocks are the objective's terms
    (``points`` residuals each, in order), their least lag windows the filters' reach.
    uncertainty: a ``job.UncertaintySpec``; with forward_noise the forward runs at stations
    noise_step x |θ| apart (``forward_noise``): the standard errors then use its response there
    (the secant Jacobian) and add its roughness (``combine``);
    residuals_at: z -> r [M] for its runs (default the objective's, compiled). Adds relative
    standard errors (SE / |θ|)."""
    space = objective.space
    if evaluated is None:
        jac, res = _jacobian_and_residuals(objective, mode, data, jnp.asarray(space.fraction(theta)))
    else:
        jac, res = evaluated
    terms = objective.terms
    at_fit = partial(analyze, res=res, names=space.names, lower=space.lower, upper=space.upper,
                     blocks=[t.points for t in terms], min_lags=[filter_reach(t) for t in terms])
    out = at_fit(jac)
    if uncertainty is not None and uncertainty.forward_noise:
        if residuals_at is None:
            residuals_at = lambda z: _residuals(objective, data, jnp.asarray(z))
        span = np.asarray(space.upper, float) - np.asarray(space.lower, float)
        step = uncertainty.noise_step * np.abs(np.asarray(theta, float)) / span
        noise = forward_noise(residuals_at, space.fraction(theta), jac, res, step, uncertainty.noise_points)
        out = combine(at_fit(noise["secant_jacobian"]), out, noise, space.names, span, uncertainty.noise_step,
                      uncertainty.noise_points, theta)
    out["relative_standard_error"] = {
        n: (se / abs(t) if t != 0 else float("inf")) for (n, se), t in zip(out["standard_error"].items(), np.asarray(theta, float))
    }
    return out
