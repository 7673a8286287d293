"""Standard errors of ``calibration.identifiability`` with serially correlated residuals."""
import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.calibration import identifiability
from spg_jax.calibration.job import FilterSpec
from spg_jax.calibration.loss import CurveTerm, TermData
from spg_jax.calibration.optimize import Objective, ParameterSpace

TRUTH = np.array([1.0, 2.0])


def _line(m):
    """Design of y = a + b x on m uniform points of [0, 1]: J [m, 2]."""
    x = np.linspace(0.0, 1.0, m)
    return np.stack([np.ones(m), x], axis=1)


def _moving_average_noise(rng, m, width):
    """Stationary white noise through a centred width-sample moving average: [m]."""
    return np.convolve(rng.standard_normal(m + width - 1), np.ones(width) / width, mode="valid")


def _fit(jac, y):
    """Least squares of y on jac: (estimate, residuals y - jac estimate)."""
    est = np.linalg.lstsq(jac, y, rcond=None)[0]
    return est, y - jac @ est


def _analyze_line(jac, res, **kw):
    # r = y - J a is the residual of the fit; its Jacobian w.r.t. a is -J, and bounds (0, 1)
    # make z = a, so the standard errors are those of a and b themselves
    return identifiability.analyze(-jac, res, ("a", "b"), (0.0, 0.0), (1.0, 1.0), **kw)


def _se(rep, key="standard_error"):
    return np.array(list(rep[key].values()))


def test_coverage_of_a_line_fit_to_moving_average_noise():
    """400 least-squares fits of a line to 300 points of white noise through an 11-sample moving
    average: the truth lies within 2 reported SE in about 95 % of the fits, and within 2 of the
    independent-residual SE in far fewer (about 45 %: that SE is some 3.4 times too small)."""
    m, width, trials = 300, 11, 400
    rng = np.random.default_rng(20240611)
    jac = _line(m)
    hits, hits_ind, meff = np.zeros(2), np.zeros(2), []
    for _ in range(trials):
        est, res = _fit(jac, jac @ TRUTH + 0.1 * _moving_average_noise(rng, m, width))
        rep = _analyze_line(jac, res)
        hits += np.abs(est - TRUTH) < 2 * _se(rep)
        hits_ind += np.abs(est - TRUTH) < 2 * _se(rep, "standard_error_independent")
        meff.append(rep["effective_points"])
    cover, cover_ind = hits / trials, hits_ind / trials
    # nominal 2-sigma coverage 0.954; the binomial spread of 400 trials is sqrt(.95 .05 / 400)
    # = 0.011, and with ~27 effective points the SE estimate itself is uncertain (+-25 %), which
    # costs about 2 points of coverage (0.93-0.94 measured over 1000s of trials): 0.90-0.99 is
    # 3 binomial sigma below that and 4 above the nominal value
    assert np.all((cover > 0.90) & (cover < 0.99)), cover
    # independent residuals assumed: ~0.45 expected (SE too small by sqrt(11)), far below
    assert np.all(cover_ind < 0.8), cover_ind
    assert np.all(cover - cover_ind > 0.3)
    # an 11-sample moving average has integrated autocorrelation time 11: M_eff ~ 300 / 11 = 27
    assert 300 / 11 * 0.7 < np.mean(meff) < 300 / 11 * 1.4


def test_white_noise_agrees_with_the_independent_figure():
    """Without a filter the correlation-aware SE is the independent one within ~20 % on average
    (measured: 4 % higher, its floor at the white-noise figure), and M_eff is close to M."""
    m, trials = 200, 100
    rng = np.random.default_rng(7)
    jac = _line(m)
    ratio, meff = [], []
    for _ in range(trials):
        _, res = _fit(jac, jac @ TRUTH + 0.1 * rng.standard_normal(m))
        rep = _analyze_line(jac, res)
        ratio.append(_se(rep) / _se(rep, "standard_error_independent"))
        meff.append(rep["effective_points"])
    # never (noticeably) below the independent figure: the floor is white noise of the term's
    # own variance estimate, which differs from Σr²/(M - P) by a fraction of a percent
    assert np.min(ratio) > 0.99
    ratio = np.mean(ratio, axis=0)
    assert np.all(np.abs(ratio - 1.0) < 0.2), ratio
    assert 0.8 * m < np.mean(meff) <= m


def test_blocks_do_not_share_autocorrelation():
    """Two independent terms, each with its own line (block-diagonal J) and its own noise level
    and filter: analysed together with their block lengths, each keeps exactly the SE it has
    analysed alone; treated as one block the figures change (lags across the boundary and one
    autocorrelation pooled over both)."""
    rng = np.random.default_rng(3)
    n1, n2 = 180, 120
    j1, j2 = _line(n1), _line(n2)
    _, r1 = _fit(j1, j1 @ TRUTH + 0.1 * _moving_average_noise(rng, n1, 15))
    _, r2 = _fit(j2, j2 @ TRUTH + 0.02 * _moving_average_noise(rng, n2, 5))
    jac = np.zeros((n1 + n2, 4))
    jac[:n1, :2], jac[n1:, 2:] = -j1, -j2
    res = np.concatenate([r1, r2])
    names = ("a1", "b1", "a2", "b2")
    both = identifiability.analyze(jac, res, names, (0.0,) * 4, (1.0,) * 4, blocks=[n1, n2])
    alone1, alone2 = _analyze_line(j1, r1), _analyze_line(j2, r2)
    np.testing.assert_allclose(_se(both), np.concatenate([_se(alone1), _se(alone2)]), rtol=1e-9)
    assert both["autocorrelation"]["points"] == [n1, n2]
    assert both["effective_points"] == pytest.approx(alone1["effective_points"] + alone2["effective_points"], rel=1e-9)
    one = identifiability.analyze(jac, res, names, (0.0,) * 4, (1.0,) * 4)
    assert np.max(np.abs(_se(one) / _se(both) - 1.0)) > 0.1
    with pytest.raises(ValueError, match="blocks"):
        identifiability.analyze(jac, res, names, (0.0,) * 4, (1.0,) * 4, blocks=[n1, n2 + 1])


def test_an_unidentifiable_pair_keeps_a_huge_finite_variance():
    """Two parameters entering only as their sum (identical columns): finite output, a huge SE
    for both (as the independent-residual figure has), a normal one for the third."""
    rng = np.random.default_rng(11)
    m = 200
    x = np.linspace(0.0, 1.0, m)
    jac = np.stack([np.ones(m), np.ones(m), x], axis=1)
    res = 0.1 * _moving_average_noise(rng, m, 9)
    res = res - jac @ np.linalg.lstsq(jac, res, rcond=None)[0]  # residuals of a least-squares fit
    rep = identifiability.analyze(jac, res, ("p", "q", "s"), (0.0,) * 3, (1.0,) * 3)
    se, se_ind = _se(rep), _se(rep, "standard_error_independent")
    assert np.all(np.isfinite(se)) and np.all(np.isfinite(se_ind))
    assert se[0] > 1e5 * se[2] and se[1] > 1e5 * se[2]
    assert se_ind[0] > 1e5 * se_ind[2]
    assert se[2] > se_ind[2]  # the identifiable one still sees the correlation
    assert np.isfinite(rep["effective_points"]) and rep["effective_points"] > 0
    assert rep["correlation"][0][1] < -0.95


def _two_term_objective():
    """An Objective with two moving-average-filtered terms of 40 and 60 points, and its data."""
    def forward(p):
        x = jnp.linspace(0.0, 1.0, 400)
        return {"f": (x, p["a"] + p["b"] * x), "g": (x, p["a"] * (1.0 + x ** 2))}

    ma = FilterSpec("moving_average", 0.1)
    terms = (CurveTerm("t:f", "f", "N", 0.0, 1.0, 40, 0.5, ma),
             CurveTerm("t:g", "g", "N", 0.0, 1.0, 60, 0.5, FilterSpec()))
    space = ParameterSpace(("a", "b"), (0.0, 0.0), (4.0, 4.0), ("-", "-"))
    obj = Objective(forward, space, terms, "mse", 1.0)
    rng = np.random.default_rng(5)
    curves = forward({"a": jnp.asarray(1.0), "b": jnp.asarray(2.0)})
    data = {}
    for t in terms:
        x, y = curves[t.curve]
        target = np.interp(t.grid, np.asarray(x), np.asarray(y)) * (1 + 0.01 * rng.standard_normal(t.points))
        data[t.name] = TermData(jnp.asarray(target), jnp.asarray(np.sqrt(np.mean(target ** 2))), jnp.asarray(0.0))
    return obj, data


def test_report_takes_the_blocks_and_filter_reach_from_the_terms():
    obj, data = _two_term_objective()
    rep = identifiability.report(obj, data, np.array([1.0, 2.0]))
    ac = rep["autocorrelation"]
    assert ac["points"] == [40, 60]
    # 0.1 over a spacing of 1/39: 3.9 -> 4 samples, made odd: 5, so it reaches 4 lags
    assert identifiability.filter_reach(obj.terms[0]) == 4 and identifiability.filter_reach(obj.terms[1]) == 0
    assert ac["lags"][0] >= 4
    for key in ("standard_error", "standard_error_independent", "relative_standard_error"):
        assert all(np.isfinite(v) and v > 0 for v in rep[key].values())
    assert 0 < rep["effective_points"] <= 100


# ----------------------------------------------------------------------------- the forward's roughness

def test_ecnoise_recovers_the_level_of_white_noise_on_a_smooth_function():
    """noise_level on 9 stations 1e-3 apart of exp(x) sin(3x) + N(0, sigma^2), sigma = 1e-6 (the
    smooth part's second differences, 1e-5, exceed it; its third, 3e-8, do not): over 500 draws
    the median estimate is sigma within 15 % and 90 % lie within [0.3, 2.5] sigma (Moré & Wild
    report estimates within a factor of a few from 7-9 stations); a constant gives 0, and a
    steep smooth function without noise is reported as "smooth", not as noise."""
    rng = np.random.default_rng(0)
    x = 0.3 + 1e-3 * np.arange(9)
    sigma = 1e-6
    found = [identifiability.noise_level(np.exp(x) * np.sin(3 * x) + sigma * rng.standard_normal(9))
             for _ in range(500)]
    ratio = np.array([s for s, _, _ in found]) / sigma
    assert all(status == "ok" for _, _, status in found)
    assert 0.85 < np.median(ratio) < 1.15
    assert 0.3 < np.quantile(ratio, 0.05) and np.quantile(ratio, 0.95) < 2.5
    assert identifiability.noise_level(np.ones(9)) == (0.0, 0, "constant")
    assert identifiability.noise_level(np.exp(np.arange(9)))[2] == "smooth"


def _rough_linear_model(amplitude, cell=1e-4, m=200):
    """(J [m, 2], residuals_at): r(z) = J z - y + amplitude n(z), n a standard normal vector that
    jumps at every cell of z (piecewise constant: events that move with the parameters)."""
    jac = np.stack([np.linspace(0, 1, m), np.sin(np.linspace(0, 3, m))], 1)
    y = jac @ np.array([0.4, 0.6])

    def residuals_at(z):
        key = np.floor(np.asarray(z) / cell).astype(np.int64) % 100003
        return jac @ np.asarray(z) - y + amplitude * np.random.default_rng(key.tolist()).standard_normal(m)

    return jac, residuals_at


def test_forward_noise_measures_the_fit_error_a_rough_model_gives():
    """A linear model whose residuals jump by amplitude a x n (n standard normal, new at every
    1e-4 cell of z): a fit there is off by A a n, A = (JᵀJ)⁻¹Jᵀ, of standard deviation
    a sqrt(diag(A Aᵀ)). forward_noise (9 stations 1e-3 apart along each line) estimates it:
    median over 40 fits within 20 %; without the jumps, and with a smooth curvature, it reads
    no noise (1e-12)."""
    jac, rough = _rough_linear_model(1e-3)
    pinv = np.linalg.pinv(jac)
    truth = 1e-3 * np.sqrt(np.diag(pinv @ pinv.T))
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(40):
        z0 = np.array([0.4, 0.6]) + 1e-2 * rng.standard_normal(2)
        out = identifiability.forward_noise(rough, z0, jac, rough(z0), np.full(2, 1e-3), 9)
        ratios.append(np.asarray(out["sigma"]) / truth)
    assert np.all(np.abs(np.median(ratios, axis=0) - 1) < 0.2), np.median(ratios, axis=0)
    _, smooth = _rough_linear_model(0.0)
    curved = lambda z: smooth(z) + 0.3 * float(np.dot(z, z)) * jac[:, 0]
    for model in (smooth, curved):
        z0 = np.array([0.41, 0.62])
        out = identifiability.forward_noise(model, z0, jac, model(z0), np.full(2, 1e-3), 9)
        assert max(out["sigma"]) < 1e-12, out


def test_the_secant_jacobian_gives_the_response_a_chattering_derivative_overstates():
    """A linear model r = J z - y (y with white noise) plus a chatter a sin(w z_0) u (a = 1e-5,
    w = 1e6, u random): over a station step (1e-3) the chatter changes r by 1 % of J's response,
    but its derivative a w cos(w z_0) u is up to 10 x J's first column (10 x at the fit) and
    points elsewhere, as the tangent of a chattering contact does. forward_noise's secant Jacobian (9 stations along
    each line) is J to 1 % (the chatter's share over the stations, 1.4e-4 / (1e-3 sqrt(60))
    against |J_j| = 14), it flags the first column as disagreeing with the derivative and leaves
    the second; the standard errors from the secant are those of the true J within 5 %, those
    from the derivative under a third of the first's."""
    rng = np.random.default_rng(3)
    m, a, w = 200, 1e-5, 1e6
    jac = rng.standard_normal((m, 2))
    u = rng.standard_normal(m)
    y = jac @ np.array([0.4, 0.6]) + 1e-2 * rng.standard_normal(m)
    z_fit = np.linalg.lstsq(jac, y, rcond=None)[0]
    residuals_at = lambda z: jac @ np.asarray(z) - y + a * np.sin(w * (z[0] - z_fit[0])) * u
    derivative = jac.copy()
    derivative[:, 0] += a * w * u  # the chatter's derivative at the fit, where its phase is 0
    out = identifiability.forward_noise(residuals_at, z_fit, derivative, residuals_at(z_fit), np.full(2, 1e-3), 9)
    secant = out["secant_jacobian"]
    np.testing.assert_allclose(np.linalg.norm(secant - jac, axis=0) / np.linalg.norm(jac, axis=0), 0.0, atol=0.01)
    (first, second) = out["agreement"]
    assert first["cosine"] < 0.2 and first["norm_ratio"] < 0.2
    assert second["cosine"] > 0.999 and abs(second["norm_ratio"] - 1) < 1e-3
    se = {name: np.array(list(identifiability.analyze(j, residuals_at(z_fit), ["z0", "z1"], [0, 0], [1, 1])
                              ["standard_error"].values())) for name, j in
          (("true", jac), ("secant", secant), ("derivative", derivative))}
    np.testing.assert_allclose(se["secant"], se["true"], rtol=0.05)
    assert se["derivative"][0] < se["true"][0] / 3
    names, r = ["z0", "z1"], residuals_at(z_fit)
    rep = identifiability.combine(identifiability.analyze(secant, r, names, [0, 0], [1, 1]),
                                  identifiability.analyze(derivative, r, names, [0, 0], [1, 1]), out, names,
                                  np.ones(2), 1e-3, 9, z_fit)
    assert rep["flags"]["derivative_disagrees"] == ["z0"]
    np.testing.assert_allclose(list(rep["standard_error_derivative"].values()), se["derivative"])
    # at the least-squares fit of the smooth model the secant Gauss-Newton step is the chatter's share
    assert rep["flags"]["secant_step_exceeds_standard_error"] == []
