"""The calibration engine on toy forward models (the drilling scene does not exist yet).

The scanned toy is a "drilling-like" explicit model: a tool advancing at an accelerating feed
pushes, through a contact spring, a damped chain of 6 masses with saturating springs
f(δ) = A tanh(E δ / A) + H δ (initial stiffness E, strength A), the last one tied to the
ground. Its "thrust" is the contact force and its "torque" μ R thrust + a constant, both against
tool travel (non-uniformly sampled: the feed accelerates). Parameters: chain.E (N/m),
chain.A (N), contact.mu (-) (no scene fields, so their units are the toy's own). The forward function object is shared by all tests, so the
compiled gradient and update functions of ``calibrate`` are reused (they are cached on it).
"""
import argparse
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.calibration import (
    CalibrationError, JobError, calibrate, checkpointed_scan, choose_mode, load_job, make_objective, read_curve_csv,
    read_log,
)
from spg_jax.calibration import cli as calib_cli
from spg_jax.calibration import identifiability, optimize
from spg_jax.calibration.gradients import FORWARD_MAX_PARAMS, forward_value_and_grad, with_mode
from spg_jax.calibration.job import FilterSpec, parse_unit
from spg_jax.calibration.loss import CurveTerm, TermData, mse, shape_divergence, soft_dtw

# ----------------------------------------------------------------------------- the toy model

N_DOF, N_STEPS, DT = 6, 400, 5e-5          # masses, steps, s
MASS, HARD, DAMP, RADIUS, K_CONTACT = 1e-3, 2e3, 10.0, 5e-3, 2e5   # kg, N/m, N s/m, m, N/m
FEED, TAU = 0.25, 4e-3                     # m/s final feed, s feed ramp time
SEGMENT = 20                               # checkpointed segment (sqrt(400))
TRUE = {"chain.E": 1.0e5, "chain.A": 20.0, "contact.mu": 0.4}
START = {"chain.E": 1.3e5, "chain.A": 26.0, "contact.mu": 0.52}   # every parameter 30 % off
BOUNDS = {"chain.E": (3e4, 3e5), "chain.A": (5.0, 100.0), "contact.mu": (0.1, 1.0)}
UNITS = {"chain.E": "N/m", "chain.A": "N", "contact.mu": "-"}


def toy_forward(p):
    """{E, A, mu} -> {"thrust": (travel [400] m, force [400] N), "torque": (travel, N m)}."""
    E, A, mu = p["chain.E"], p["chain.A"], p["contact.mu"]

    def step(c):
        u, v, t = c
        t = t + DT
        travel = FEED * (t - TAU * (1 - jnp.exp(-t / TAU)))
        contact = K_CONTACT * (travel - u[0])
        d = jnp.concatenate([u[:-1] - u[1:], u[-1:]])   # spring stretches, the last to the ground
        f = A * jnp.tanh(E * d / A) + HARD * d
        force = jnp.concatenate([jnp.zeros(1), f[:-1]]) - f - DAMP * v
        v = v + DT * force.at[0].add(contact) / MASS
        return (u + DT * v, v, t), (travel, contact)

    zeros = jnp.zeros(N_DOF)
    _, (travel, thrust) = checkpointed_scan(step, (zeros, zeros, jnp.zeros(())), N_STEPS, SEGMENT)
    return {"thrust": (travel, thrust), "torque": (travel, mu * RADIUS * thrust + 1e-3)}


_toy_jit = jax.jit(toy_forward)


def write_target(path, noise=0.0, seed=0, params=TRUE):
    """CSV of the toy's curves at ``params`` (every 2nd step, travel in mm, torque in N mm),
    plus Gaussian noise of ``noise`` x the curve's RMS."""
    c = _toy_jit({k: jnp.asarray(v) for k, v in params.items()})
    x = np.asarray(c["thrust"][0])[::2]
    rng = np.random.default_rng(seed)
    cols = []
    for name in ("thrust", "torque"):
        y = np.asarray(c[name][1])[::2]
        cols.append(y + noise * np.sqrt(np.mean(y ** 2)) * rng.standard_normal(y.size))
    np.savetxt(path, np.stack([x * 1e3, cols[0], cols[1] * 1e3], axis=1), delimiter=",",
               header="# toy drilling curves\ntravel_mm,thrust_N,torque_N_mm", comments="")
    return path


def toy_job(folder, method="lbfgs", max_iter=30, start=START, metric="mse", mode="auto", target="target.csv"):
    """Job dict fitting the toy's three parameters to ``target`` (moving average of 0.2 mm)."""
    return {
        "name": "toy", "scene": "toy",
        "parameter": [{"name": n, "start": start[n], "lower": BOUNDS[n][0], "upper": BOUNDS[n][1], "unit": UNITS[n]}
                      for n in TRUE],
        "target": [{"name": "t1", "file": target, "abscissa": "travel_mm", "points": 100,
                    "curves": {"thrust": "thrust_N", "torque": "torque_N_mm"},
                    "filter": {"kind": "moving_average", "window": 2e-4}}],
        "optimizer": {"method": method, "max_iter": max_iter},
        "loss": {"metric": metric},
        "gradient": {"mode": mode},
    }


def errors(params):
    return {k: params[k] / TRUE[k] - 1 for k in TRUE}


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("calib")
    write_target(d / "target.csv")
    write_target(d / "noisy.csv", noise=0.05, seed=1)
    return d


@pytest.fixture(scope="module")
def lbfgs_fit(folder):
    """The uninterrupted L-BFGS fit of the noise-free target, with outputs."""
    return calibrate(load_job(toy_job(folder), folder=folder), toy_forward, folder / "lbfgs", progress=False)


# ----------------------------------------------------------------------------- gradients


def test_checkpointed_scan_equals_a_plain_scan_in_values_and_gradients():
    def step(c):
        x, v = c
        a = -jnp.sin(x) - 0.1 * v + 0.3 * jnp.cos(0.7 * x[::-1])
        return (x + 0.05 * v, v + 0.05 * a), jnp.sum(x * x)

    def run(p, scan):
        carry, ys = scan(step, (p * jnp.linspace(0.1, 1.0, 4), jnp.zeros(4)))
        return jnp.sum(carry[0]) + jnp.sum(ys * jnp.linspace(0, 1, ys.size))

    plain = lambda step, c: jax.lax.scan(lambda c, _: step(c), c, None, length=37)
    ref_v, ref_g = jax.value_and_grad(run)(1.3, plain)
    # 37 steps: segments of 5 leave a remainder of 2; one segment longer than the run
    for segment in (5, 100):
        v, g = jax.value_and_grad(run)(1.3, lambda step, c: checkpointed_scan(step, c, 37, segment))
        # the same operations in the same order: equal to rounding
        assert float(v) == pytest.approx(float(ref_v), rel=1e-14)
        assert float(g) == pytest.approx(float(ref_g), rel=1e-12)
    _, ys = checkpointed_scan(step, (jnp.ones(4), jnp.zeros(4)), 37, 5)
    assert ys.shape == (37,)


def test_checkpointed_scan_stores_far_less_than_a_plain_scan():
    """Compiled temp memory of one reverse gradient, 1024 steps of a 2000-dof chain: the plain
    scan stores every step's residuals, the sqrt(n) scheme ~2 sqrt(n) carries."""
    n, dofs = 1024, 2000

    def step(c):
        x, v = c
        lap = jnp.roll(x, 1) - 2 * x + jnp.roll(x, -1)
        return (x + 0.1 * v, v + 0.1 * (lap - x ** 3)), x[0]

    def loss(p, scan):
        _, ys = scan(step, (p * jnp.sin(jnp.linspace(0, 3, dofs)), jnp.zeros(dofs)))
        return jnp.sum(ys ** 2)

    def temp(scan):
        return jax.jit(jax.grad(lambda p: loss(p, scan))).lower(1.0).compile().memory_analysis().temp_size_in_bytes

    plain = temp(lambda s, c: jax.lax.scan(lambda c, _: s(c), c, None, length=n))
    ckpt = temp(lambda s, c: checkpointed_scan(s, c, n))
    assert plain > n * dofs * 8          # at least one stored [dofs] float64 array per step
    assert ckpt < plain / 8              # 2 sqrt(1024) = 64 carries instead of ~1024 residual sets


def test_forward_value_and_grad_sequential_and_batched_tangents():
    """Both tangent schedules give the value and the analytic gradient of a smooth function to
    round-off (float64): f(u) = sum(u^2 sin u), df/du = 2 u sin u + u^2 cos u."""
    u = jnp.asarray([0.3, -1.2, 2.5], jnp.float64)
    exact = 2 * u * jnp.sin(u) + u**2 * jnp.cos(u)
    f = lambda v: jnp.sum(v**2 * jnp.sin(v))
    for tangents in ("sequential", "batched"):
        value, grad = forward_value_and_grad(f, tangents)(u)
        np.testing.assert_allclose(float(value), float(f(u)), rtol=1e-15)
        np.testing.assert_allclose(np.asarray(grad), np.asarray(exact), rtol=1e-13)
    with pytest.raises(ValueError, match="sequential' or 'batched"):
        forward_value_and_grad(f, "parallel")


def test_auto_mode_rule_and_override():
    assert choose_mode("auto", FORWARD_MAX_PARAMS) == "forward"
    assert choose_mode("auto", FORWARD_MAX_PARAMS + 1) == "reverse"
    assert choose_mode("reverse", 1) == "reverse" and choose_mode("forward", 50) == "forward"
    with pytest.raises(ValueError, match="not one of"):
        choose_mode("adjoint", 2)


def test_loss_gradient_forward_and_reverse_match_finite_differences(folder, lbfgs_fit):
    """The compiled gradient of ``calibrate`` (cached on the objective by the fit above) in both
    modes, reverse through the checkpointed scan, against central differences of the loss."""
    obj, data = make_objective(load_job(toy_job(folder), folder=folder), toy_forward)
    u = jnp.asarray(obj.space.scaled([START[n] for n in TRUE]))
    vg_f = lambda u: optimize._value_and_grad(obj, "forward", data, u)
    v_f, g_f = vg_f(u)
    v_r, g_r = optimize._value_and_grad(obj, "reverse", data, u)
    # jax.grad of the forward-mode wrapper (what optax's line search calls) gives the same
    g_w = jax.jit(jax.grad(with_mode(lambda u: obj.loss(u, data), "forward")))(u)
    h = 1e-5  # scaled space, O(1) per parameter: truncation ~h^2 (third derivative) ~1e-10, rounding ~1e-16 / h
    fd = np.array([(vg_f(u.at[i].add(h))[0] - vg_f(u.at[i].add(-h))[0]) / (2 * h) for i in range(u.size)])
    assert float(v_r) == pytest.approx(float(v_f), rel=1e-12)
    for i in range(u.size):
        assert abs(g_f[i]) > 1e-3  # every parameter matters at the start
        assert float(g_f[i]) == pytest.approx(fd[i], rel=1e-4)
        assert float(g_r[i]) == pytest.approx(fd[i], rel=1e-4)
    # two exact derivatives of the same function: equal to rounding accumulated over 400 steps
    np.testing.assert_allclose(g_r, g_f, rtol=1e-10)
    np.testing.assert_allclose(g_w, g_f, rtol=1e-12)


# ----------------------------------------------------------------------------- recovery


def test_lbfgs_recovers_the_parameters_and_writes_its_outputs(lbfgs_fit, folder):
    res = lbfgs_fit
    assert res.iterations <= 30 and res.converged
    assert all(abs(e) < 0.02 for e in errors(res.params).values()), errors(res.params)
    assert all(abs(e) > 0.29 for e in errors(res.start).values())  # the start was 30 % off
    fit = json.loads((folder / "lbfgs" / "fit.json").read_text())
    for key in ("fitted", "loss", "initial_loss", "iterations", "wall_s", "gradient_mode", "identifiability"):
        assert key in fit
    assert fit["gradient_mode"] == "forward" and fit["gradient_mode_requested"] == "auto"  # 3 parameters
    assert fit["loss"] < 1e-6 * fit["initial_loss"]
    assert fit["identifiability"]["flags"] == {"correlated_pairs": [], "insensitive": []}
    assert (folder / "lbfgs" / "fit.png").stat().st_size > 10_000


def test_adam_recovers_the_parameters(folder):
    res = calibrate(load_job(toy_job(folder, method="adam"), folder=folder), toy_forward, progress=False,
                    report_identifiability=False)
    assert res.iterations == 30
    assert all(abs(e) < 0.02 for e in errors(res.params).values()), errors(res.params)


class UnstableBelow:
    """The toy forward, but its run 'goes unstable' (NaN curves) for E below ``limit``, and its
    ``recover`` (what the simulator forward does for an unusable evaluation) names the cause."""

    def __init__(self, limit):
        self.limit, self.asked = limit, []

    def __call__(self, p):
        bad = p["chain.E"] < self.limit
        return {c: (x, jnp.where(bad, jnp.nan, y)) for c, (x, y) in toy_forward(p).items()}

    def recover(self, theta):
        self.asked.append(theta["chain.E"])
        raise JobError(f"non-finite velocity at chain.E = {theta['chain.E']:.4g}")


def test_an_unusable_iterate_ends_the_fit_as_failed_with_its_cause(folder, capsys):
    """An iterate where the run stops (here: E below 1.2e5, on the way from 1.3e5 to the true
    1e5): the fit asks the forward to recover, hears the cause, and ends as failed keeping the
    best finite iterate, instead of raising out of the fit."""
    fwd = UnstableBelow(1.2e5)
    job = load_job(toy_job(folder, method="adam", max_iter=30), folder=folder)
    res = calibrate(job, fwd, progress=True, report_identifiability=False)
    assert res.status == "failed" and "non-finite loss" in res.reason
    assert fwd.asked and min(fwd.asked) < 1.2e5
    assert res.params["chain.E"] >= 1.2e5 and math.isfinite(res.loss)
    assert "is not usable: non-finite velocity" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["lbfgs", "adam"])
def test_recovery_from_noisy_curves(folder, method):
    job = load_job(toy_job(folder, method=method, target="noisy.csv"), folder=folder)
    res = calibrate(job, toy_forward, progress=False, report_identifiability=False)
    assert res.iterations <= 30
    assert all(abs(e) < 0.05 for e in errors(res.params).values()), errors(res.params)


def test_levenberg_marquardt_steps_on_textbook_problems():
    """The module alone. A linear least-squares problem: the first step is the exact solution
    (the normal equations), accepted with gain ratio 1. Rosenbrock's function as residuals
    r = (10 (y - x²), 1 - x) from (-1.2, 1): the minimum (1, 1) to 1e-10 within 30 evaluations.
    A trial that raises the loss is rejected, the iterate kept and the next step four times
    shorter (the trust radius), whatever its length was."""
    from spg_jax.calibration import levenberg_marquardt as lm

    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((20, 3)), rng.standard_normal(20)
    x0 = np.zeros(3)
    st = lm.init(x0, a @ x0 - b, a)
    step = lm.propose(st)
    np.testing.assert_allclose(x0 + step, np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-10)
    _, accepted, rho = lm.update(st, step, a @ (x0 + step) - b, a)
    assert accepted and rho == pytest.approx(1.0, rel=1e-10)

    def rosen(v):
        return np.array([10.0 * (v[1] - v[0] ** 2), 1.0 - v[0]]), np.array([[-20.0 * v[0], 10.0], [-1.0, 0.0]])

    st = lm.init(np.array([-1.2, 1.0]), *rosen(np.array([-1.2, 1.0])))
    for evaluations in range(1, 31):
        step = lm.propose(st)
        st, accepted, _ = lm.update(st, step, *rosen(st.x + step))
        if float(st.residual @ st.residual) < 1e-24:
            break
    np.testing.assert_allclose(st.x, [1.0, 1.0], atol=1e-10)
    assert evaluations < 30
    bad = lm.init(np.zeros(2), np.ones(2), np.eye(2))
    step = lm.propose(bad)
    kept, accepted, rho = lm.update(bad, step, np.full(2, 5.0), np.eye(2))
    assert not accepted and rho < 0
    np.testing.assert_array_equal(kept.x, bad.x)
    shorter = lm.propose(kept)
    assert np.linalg.norm(kept.scale * shorter) == pytest.approx(0.25 * np.linalg.norm(bad.scale * step), rel=1e-9)


@pytest.fixture(scope="module")
def marquardt_fit(folder):
    """The uninterrupted Levenberg–Marquardt fit of the noise-free target, with outputs."""
    return calibrate(load_job(toy_job(folder, method="levenberg_marquardt"), folder=folder), toy_forward,
                     folder / "marquardt", progress=False)


def test_levenberg_marquardt_recovers_the_parameters_in_few_evaluations(marquardt_fit, folder, lbfgs_fit):
    """Every iteration is one Jacobian evaluation (no line search). Its identifiability report
    comes from the Jacobian of its own best iterate and equals the one evaluated afresh."""
    res = marquardt_fit
    assert res.converged and res.iterations <= 8, (res.status, res.reason, res.iterations)  # L-BFGS: 13 + searches
    # the minimum L-BFGS finds (5e-5 off in E: the target's every-2nd-step sampling, resampled linearly)
    for n in TRUE:
        assert res.params[n] == pytest.approx(lbfgs_fit.params[n], rel=1e-6)
    assert all(abs(e) < 1e-4 for e in errors(res.params).values()), errors(res.params)
    assert all(abs(e) > 0.29 for e in errors(res.start).values())
    assert res.loss < 1e-8 * res.initial_loss
    log = read_log(folder / "marquardt" / "log.jsonl")
    assert log[0]["accepted"] and all({"accepted", "gain_ratio", "radius"} <= set(r) for r in log[1:])
    accepted = [r["loss"] for r in log if r["accepted"]]
    assert accepted == sorted(accepted, reverse=True)  # an accepted step never raises the loss
    obj, data = make_objective(load_job(toy_job(folder, method="levenberg_marquardt"), folder=folder), toy_forward)
    fresh = identifiability.report(obj, data, np.array([res.params[n] for n in TRUE]))
    for n in TRUE:
        assert res.identifiability["sensitivity"][n] == pytest.approx(fresh["sensitivity"][n], rel=1e-8)
    fit = json.loads((folder / "marquardt" / "fit.json").read_text())
    assert fit["optimizer"]["method"] == "levenberg_marquardt" and fit["gradient_mode"] == "forward"
    # fit.json's term losses come from the iterates' residuals, no forward run: those of a fresh one
    for key, record in (("initial_loss_terms", res.history[0]), ("loss_terms", res.history[res.best_iteration])):
        fresh = obj.loss_terms(jnp.asarray(record["scaled"]), data)[1]
        for name, value in fit[key].items():
            assert value == pytest.approx(float(fresh[name]), rel=1e-8), (key, name)


def test_levenberg_marquardt_noisy_fit_covers_the_truth_within_its_standard_errors(folder):
    job = load_job(toy_job(folder, method="levenberg_marquardt", target="noisy.csv"), folder=folder)
    res = calibrate(job, toy_forward, progress=False)
    assert res.iterations <= 30
    assert all(abs(e) < 0.05 for e in errors(res.params).values()), errors(res.params)
    se = res.identifiability["standard_error"]
    assert all(abs(res.params[n] - TRUE[n]) < 3 * se[n] for n in TRUE), (errors(res.params), se)


def rough_toy_forward(p):
    """The toy with a forward's roughness: its thrust scaled by 1 + 3e-3 sin(...) of a phase that
    turns several times per 0.2 % change of any parameter, outside the derivative (as the
    simulator's step ladder and kernel rebuilds are: ``stop_gradient``)."""
    out = toy_forward(p)
    phase = 3e4 * p["chain.E"] / TRUE["chain.E"] + 2e4 * p["chain.A"] / TRUE["chain.A"] + 1e4 * p["contact.mu"]
    jitter = 1.0 + 3e-3 * jax.lax.stop_gradient(jnp.sin(phase))
    travel, thrust = out["thrust"]
    return {"thrust": (travel, thrust * jitter), "torque": out["torque"]}


def test_standard_errors_include_the_forward_roughness(folder):
    """A Levenberg-Marquardt fit of the noise-free target with the rough toy lands off the truth
    by what the roughness makes of it, which the residuals' standard errors alone do not cover.
    With ``uncertainty.forward_noise`` the report adds the roughness's (ECnoise along each
    parameter's line, 9 stations 0.2 % apart: 3 x 8 more runs): standard_error =
    sqrt(data^2 + roughness^2), and the truth lies within 3 of it."""
    raw = toy_job(folder, method="levenberg_marquardt")
    raw["uncertainty"] = {"forward_noise": True, "noise_step": 2e-3, "noise_points": 9}
    job = load_job(raw, folder=folder)
    res = calibrate(job, rough_toy_forward, progress=False)
    ident = res.identifiability
    data, rough, total = (ident[k] for k in ("standard_error_data", "standard_error_forward_noise", "standard_error"))
    for n in TRUE:
        assert total[n] == pytest.approx(math.hypot(data[n], rough[n]), rel=1e-12)
        assert abs(res.params[n] - TRUE[n]) < 3 * total[n], (n, errors(res.params), total)
    assert any(abs(res.params[n] - TRUE[n]) > 3 * data[n] for n in TRUE)  # the data's alone miss it
    assert len(ident["forward_noise"]["lines"]) == len(TRUE)
    # the jitter is outside the derivative: the stations' secant agrees with it
    assert ident["flags"]["derivative_disagrees"] == [] and set(ident["standard_error_derivative"]) == set(TRUE)


def test_levenberg_marquardt_needs_the_mse_loss_and_forward_mode(folder):
    with pytest.raises(JobError, match="needs loss.metric = 'mse', got 'shape'"):
        load_job(toy_job(folder, method="levenberg_marquardt", metric="shape"), folder=folder)
    with pytest.raises(JobError, match="gradient.mode must be 'auto' or 'forward', got 'reverse'"):
        load_job(toy_job(folder, method="levenberg_marquardt", mode="reverse"), folder=folder)
    job = load_job(toy_job(folder, method="levenberg_marquardt"), folder=folder)
    with pytest.raises(JobError, match="gradient.mode must be"):
        job.replace(gradient={"mode": "reverse"})


# ----------------------------------------------------------------------------- resume


def test_interrupted_levenberg_marquardt_fit_resumes_on_its_trajectory(folder, marquardt_fit):
    """Stopped after 3 evaluations and resumed: the saved trust region and Jacobian make it the
    uninterrupted trajectory (same trials, same accept / reject decisions)."""
    out = folder / "marquardt_resume"
    job = load_job(toy_job(folder, method="levenberg_marquardt", max_iter=3), folder=folder)
    first = calibrate(job, toy_forward, out, progress=False, report_identifiability=False)
    assert first.status == "max_iter" and first.iterations == 3
    res = calibrate(job.replace(optimizer={"max_iter": 30}), toy_forward, out, progress=False,
                    report_identifiability=False)
    log = read_log(out / "log.jsonl")
    assert len(log) == len(marquardt_fit.history) and res.iterations == marquardt_fit.iterations
    for a, b in zip(log, marquardt_fit.history):
        np.testing.assert_allclose(a["scaled"], b["scaled"], rtol=1e-10, atol=1e-12)
        assert a["accepted"] == b["accepted"]


def test_interrupted_fit_resumes_from_the_logged_iterate(folder, lbfgs_fit):
    out = folder / "resume"
    job = load_job(toy_job(folder, max_iter=4), folder=folder)
    first = calibrate(job, toy_forward, out, progress=False, report_identifiability=False)
    assert first.status == "max_iter" and first.iterations == 4
    res = calibrate(job.replace(optimizer={"max_iter": 30}), toy_forward, out, progress=False,
                    report_identifiability=False)
    log = read_log(out / "log.jsonl")
    assert [r["iteration"] for r in log] == list(range(len(log)))  # consecutive, no restart from scratch
    assert len(log) == len(lbfgs_fit.history) and res.iterations == lbfgs_fit.iterations
    # the restored L-BFGS memory and line-search state make it the uninterrupted trajectory
    for a, b in zip(log, lbfgs_fit.history):
        np.testing.assert_allclose(a["scaled"], b["scaled"], rtol=1e-10, atol=1e-12)
    assert res.wall_s >= log[4]["wall_s"]
    assert json.loads((out / "fit.json").read_text())["resumed_after"] == 4


def test_resume_without_optimizer_state_continues_from_the_logged_parameters(folder):
    out = folder / "resume_lost_state"
    job = load_job(toy_job(folder, method="adam", max_iter=3), folder=folder)
    calibrate(job, toy_forward, out, progress=False, report_identifiability=False)
    (out / "state.npz").unlink()
    with open(out / "log.jsonl", "a") as f:
        f.write('{"iteration": 4, "loss"')  # a line torn by a kill mid-write is dropped
    res = calibrate(job.replace(optimizer={"max_iter": 6}), toy_forward, out, progress=False,
                    report_identifiability=False)
    log = read_log(out / "log.jsonl")
    assert [r["iteration"] for r in log] == list(range(7)) and res.iterations == 6
    assert log[4]["loss"] < log[0]["loss"]  # continued from iterate 3, not from the start


def test_resume_refuses_a_different_job(folder):
    out = folder / "resume_other"
    job = load_job(toy_job(folder, method="adam", max_iter=1), folder=folder)
    calibrate(job, toy_forward, out, progress=False, report_identifiability=False)
    other = toy_job(folder, method="adam", max_iter=2)
    other["loss"]["normalize"] = "range"
    with pytest.raises(CalibrationError, match="different job.*loss differs"):
        calibrate(load_job(other, folder=folder), toy_forward, out, progress=False)
    res = calibrate(load_job(other, folder=folder), toy_forward, out, progress=False, resume=False,
                    report_identifiability=False)
    assert len(read_log(out / "log.jsonl")) == res.iterations + 1 == 3


# ----------------------------------------------------------------------------- losses


def _shape_term(x, y):
    scale = float(np.sqrt(np.mean(y ** 2)))
    term = CurveTerm("t:thrust", "thrust", "N", float(x[0]), float(x[-1]), x.size, 1.0, FilterSpec())
    gamma = 1.0 / (x.size - 1) ** 2
    pts = term.normalized_points(jnp.asarray(y), scale)
    data = TermData(jnp.asarray(y), jnp.asarray(scale), soft_dtw(pts, pts, gamma))
    return term, data, gamma


def test_soft_dtw_matches_its_recursion():
    rng = np.random.default_rng(0)
    p, q, gamma = rng.standard_normal((7, 2)), rng.standard_normal((9, 2)), 0.3
    cost = ((p[:, None] - q[None]) ** 2).sum(-1)
    r = np.full((8, 10), np.inf)
    r[0, 0] = 0.0
    for i in range(1, 8):
        for j in range(1, 10):
            prev = np.array([r[i - 1, j - 1], r[i - 1, j], r[i, j - 1]])
            r[i, j] = cost[i - 1, j - 1] - gamma * np.log(np.sum(np.exp(-(prev - prev.min()) / gamma))) + prev.min()
    assert float(soft_dtw(jnp.asarray(p), jnp.asarray(q), gamma)) == pytest.approx(r[7, 9], rel=1e-13)


def test_shape_loss_tolerates_shifts_is_zero_for_identical_curves_and_differentiable():
    """A thrust-like rise: a shift δ = 1 % of the window and an amplitude error ε with the same
    MSE. MSE cannot tell them apart; the shape metric charges the shift far less."""
    x = np.linspace(0.0, 1.0, 120)
    f = lambda x: np.tanh((x - 0.3) / 0.03) + 1.0 + 0.3 * x
    y = f(x)
    term, data, gamma = _shape_term(x, y)
    scale = float(data.scale)
    shape = jax.jit(lambda v: shape_divergence(term, data, v, gamma))
    shifted = f(x - 0.01)
    eps = math.sqrt(float(mse(jnp.asarray(shifted), jnp.asarray(y), scale)))  # same MSE as the shift
    scaled = y * (1 + eps)
    assert float(mse(jnp.asarray(scaled), jnp.asarray(y), scale)) == pytest.approx(eps ** 2, rel=1e-9)
    assert abs(float(shape(jnp.asarray(y)))) < 1e-12          # zero for identical curves
    assert float(shape(jnp.asarray(shifted))) < 0.1 * float(shape(jnp.asarray(scaled)))
    assert float(shape(jnp.asarray(shifted))) > 0
    # differentiable: the gradient along a direction agrees with central differences
    v = jnp.asarray(shifted)
    d = jnp.asarray(np.random.default_rng(4).standard_normal(x.size))
    g = jax.grad(shape)(v)
    h = 1e-6  # truncation ~h^2, rounding ~1e-16 / h relative to a loss of ~1e-4
    fd = (shape(v + h * d) - shape(v - h * d)) / (2 * h)
    assert float(jnp.vdot(g, d)) == pytest.approx(float(fd), rel=1e-5)


# ----------------------------------------------------------------------------- identifiability


def _product_forward(p):
    """thrust = a b (1 - exp(-x / 0.2)) + c x: a and b enter only as their product; d not at all."""
    x = jnp.linspace(1e-3, 5e-3, 60)
    s = x / 5e-3
    return {"thrust": (x, p["p.a"] * p["p.b"] * (1 - jnp.exp(-s / 0.2)) + p["p.c"] * s + 0.0 * p["p.d"])}


def test_identifiability_flags_a_product_pair_and_a_dead_parameter(tmp_path):
    truth = {"p.a": 2.0, "p.b": 3.0, "p.c": 1.5, "p.d": 1.0}
    c = _product_forward({k: jnp.asarray(v) for k, v in truth.items()})
    np.savetxt(tmp_path / "prod.csv", np.stack([np.asarray(c["thrust"][0]), np.asarray(c["thrust"][1])], 1),
               delimiter=",", header="travel_m,thrust_N", comments="")
    job = load_job({
        "scene": "toy",
        "parameter": [{"name": n, "start": v * 1.1, "lower": v / 4, "upper": v * 4} for n, v in truth.items()],
        "target": [{"file": "prod.csv", "abscissa": "travel_m", "curves": {"thrust": "thrust_N"}}],
    }, folder=tmp_path)
    obj, data = make_objective(job, _product_forward)
    rep = identifiability.report(obj, data, np.array(list(truth.values())))
    pairs = {(a, b): r for a, b, r in rep["flags"]["correlated_pairs"]}
    assert set(pairs) == {("p.a", "p.b")}
    assert pairs[("p.a", "p.b")] < -0.95       # raising a and lowering b leaves the curve unchanged
    corr = np.array(rep["correlation"])
    assert abs(corr[0, 2]) < 0.95 and abs(corr[1, 2]) < 0.95   # a and c are told apart
    assert rep["flags"]["insensitive"] == ["p.d"]
    assert rep["sensitivity"]["p.c"] > 0.1


def test_standard_errors_of_a_linear_model():
    """Least squares r = J z - y: the independent-residual SE = sqrt(σ² diag((JᵀJ)⁻¹)) x span,
    σ² = |r|² / (M - P); for white residuals the correlation-aware SE is not materially below it
    (its floor is the white-noise variance of the term, estimated with the fit's projection: 1 %)."""
    rng = np.random.default_rng(5)
    jac = rng.standard_normal((50, 2))
    res = rng.standard_normal(50) * 0.1
    rep = identifiability.analyze(jac, res, ("x", "y"), (0.0, 1.0), (2.0, 5.0))
    s2 = res @ res / 48
    cov = s2 * np.linalg.inv(jac.T @ jac)
    naive = np.sqrt(np.diag(cov)) * [2.0, 4.0]
    np.testing.assert_allclose(list(rep["standard_error_independent"].values()), naive, rtol=1e-10)
    assert np.all(np.array(list(rep["standard_error"].values())) >= 0.99 * naive)
    assert rep["correlation"][0][1] == pytest.approx(cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1]), rel=1e-10)
    assert rep["flags"]["correlated_pairs"] == []


# ----------------------------------------------------------------------------- job and CSV


def test_csv_units_in_headers_convert_to_si(tmp_path):
    (tmp_path / "t.csv").write_text("# comment line\ntime_ms,thrust [kN],torque (N mm),travel_um\n1,2,3,4\n2,3,4,5\n")
    t = read_curve_csv(tmp_path / "t.csv")
    np.testing.assert_allclose(t["time_ms"], [1e-3, 2e-3])
    np.testing.assert_allclose(t["thrust [kN]"], [2e3, 3e3])
    np.testing.assert_allclose(t["torque (N mm)"], [3e-3, 4e-3])
    np.testing.assert_allclose(t["travel_um"], [4e-6, 5e-6])
    assert parse_unit("torque_N_m") == ("torque", "N_m", 1.0, "N m")  # the longest unit suffix wins
    with pytest.raises(JobError, match="names no known unit"):
        parse_unit("thrust")


def _bad(job, path, value):
    """Set job[path] (dotted, list items by index) to value."""
    node = job
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    node[keys[-1]] = value
    return job


@pytest.mark.parametrize("path, value, message", [
    ("optimizer.method", "sgd",
     r"optimizer.method = 'sgd' is not one of the allowed values \['adam', 'lbfgs', 'levenberg_marquardt'\]"),
    ("optimizer.xtol", -1.0, r"optimizer.xtol = -1.0 is outside the allowed range \[0"),
    ("optimizer.max_iter", -1, r"optimizer.max_iter = -1 is outside the allowed range"),
    ("optimizer.learning_rat", 0.1, r"unknown key optimizer.learning_rat; allowed keys"),
    ("gradient.mode", "adjoint", r"gradient.mode = 'adjoint' is not one of the allowed values"),
    ("loss.metric", "dtw", r"loss.metric = 'dtw' is not one of the allowed values \['mse', 'shape'\]"),
    ("parameter.0.lower", 5e5, r"parameter.0.lower = 500000.0 must be below parameter.0.upper"),
    ("parameter.1.start", 200.0, r"parameter.1.start = 200.0 must lie strictly inside"),
    ("parameter.0.name", "material.EE", r"parameter.0.name = 'material.EE': \[material\] has no field 'EE'"),
    ("parameter.2.name", "mu", r"parameter.2.name = 'mu' is not a dotted scene field path"),
    ("target.0.file", "missing.csv", r"target.0.file: target file .*missing.csv' not found"),
    ("target.0.abscissa", "travel_m", r"target.0.abscissa = 'travel_m' is not a column of 'target.csv'"),
    ("target.0.curves", {"thrust": "thrust_kN"}, r"target.0.curves.thrust = 'thrust_kN' is not a column"),
    ("target.0.weights", {"torq": 1.0}, r"unknown key target.0.weights.torq"),
    ("target.0.filter", {"kind": "median"}, r"target.0.filter.kind = 'median' is not one of the allowed values"),
    ("target.0.filter", {"kind": "butterworth"}, r"target.0.filter.cutoff is missing"),
    ("target.0.filter", {"kind": "butterworth", "cutoff": 1e6}, r"target.0.filter.cutoff = 1e\+06 must be below the Nyquist"),
    ("target.0.range", [0.0, 1.0], r"target.0.range = \[0.0, 1.0\] must satisfy"),
])
def test_job_errors_name_the_field(folder, path, value, message):
    with pytest.raises(JobError, match=message):
        load_job(_bad(toy_job(folder), path, value), folder=folder)


def test_job_file_and_csv_errors(tmp_path, folder):
    (tmp_path / "job.toml").write_text('scene = "toy"\nparameters = []\n')
    with pytest.raises(JobError, match="unknown key parameters; allowed keys"):
        load_job(tmp_path / "job.toml")
    (tmp_path / "back.csv").write_text("travel_mm,thrust_N\n0,1\n2,2\n1,3\n")
    job = toy_job(folder, target=str(tmp_path / "back.csv"))
    job["target"][0]["curves"] = {"thrust": "thrust_N"}
    with pytest.raises(JobError, match="strictly increasing"):
        load_job(job, folder=folder)
    dup = toy_job(folder)
    dup["parameter"].append(dict(dup["parameter"][0]))
    with pytest.raises(JobError, match="'chain.E' is given more than once"):
        load_job(dup, folder=folder)


def test_forward_output_is_checked(folder):
    job = load_job(toy_job(folder), folder=folder)
    with pytest.raises(CalibrationError, match=r"forward returned the curves \['thrust'\].*missing \['torque'\]"):
        calibrate(job, lambda p: {"thrust": toy_forward(p)["thrust"]}, progress=False)
    short = lambda p: {k: (x[:200], y[:200]) for k, (x, y) in toy_forward(p).items()}
    with pytest.raises(CalibrationError, match="does not cover the window"):
        calibrate(job, short, progress=False)


# ----------------------------------------------------------------------------- command line


@pytest.fixture(scope="module")
def job_file(folder):
    """The toy job as a TOML file."""
    text = 'name = "toy_cli"\nscene = "toy"\n[optimizer]\nmethod = "lbfgs"\nmax_iter = 30\n'
    for n in TRUE:
        text += (f'[[parameter]]\nname = "{n}"\nstart = {START[n]}\nlower = {BOUNDS[n][0]}\n'
                 f'upper = {BOUNDS[n][1]}\nunit = "{UNITS[n]}"\n')
    text += ('[[target]]\nname = "t1"\nfile = "target.csv"\nabscissa = "travel_mm"\npoints = 100\n'
             'curves = { thrust = "thrust_N", torque = "torque_N_mm" }\n'
             'filter = { kind = "moving_average", window = 2e-4 }\n')
    (folder / "toy_cli.toml").write_text(text)
    return folder / "toy_cli.toml"


def _parse(argv):
    parser = argparse.ArgumentParser(prog="spg-jax")
    calib_cli.add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_cli_runs_a_job_file_with_a_forward_hook(folder, job_file, capsys):
    args = _parse(["calibrate", str(job_file), "--out", str(folder / "cli"), "--quiet"])
    assert args.func(args, make_forward=lambda job: toy_forward) == 0
    out = capsys.readouterr().out
    assert "converged" in out and "chain.A" in out
    fit = json.loads((folder / "cli" / "fit.json").read_text())
    assert all(abs(fit["fitted"][k] / TRUE[k] - 1) < 0.02 for k in TRUE)


def test_cli_without_a_simulator_forward_says_so(job_file, capsys):
    assert calib_cli.main(_parse(["calibrate", str(job_file), "--quiet"])) == 2
    err = capsys.readouterr().err
    assert "has no calibration forward model yet" in err and "calibrate(job, forward, out_dir)" in err
