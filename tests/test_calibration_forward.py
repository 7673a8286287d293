"""The simulator's forward model for calibration jobs (``spg_jax.calibration.forward``).

Default suite (float64, conftest):

* d(mean torque)/d(COF) and d(mean thrust)/d(yield A) of a short drilling run (the
  quick_uniform preset, tip started just clear of the plate's particles, 0.3 mm of travel, 210 fixed
  steps in 7 Eulerian kernel intervals with bond checks) in forward mode, against central
  finite differences;
* the gradient of a calibration loss (thrust and torque, mse) with respect to A and
  COF through ``calibrate``'s compiled gradient in forward and in reverse mode (checkpointed
  scan), against central differences, and the two modes against each other; on the tiny
  clamped plate of ``test_tool_step`` (243 particles, 390 steps: the reverse compile of the
  drilling step with kernel updates takes ~4 min on 2 cores, so the drilling version is slow);
* the time abscissa (physical time of a sped-up run), the refusal of unfittable fields and
  the job checks of ``make_forward``.

Default suite, one forward model: the forward's records equal ``runner.run``'s history step
for step (short drilling run: adaptive steps, kernel rebuilds, bond checks, contact), and a
whole fit on the small plate recovers A and COF from 30 % off.

Slow (``-m slow``): the drilling loss gradient in both modes, and the recovery of A and COF
from 30 % off on the data set ``calibration/drilling_quick`` (the built-in scene over the whole
plunge; noise-free within 2 %, 5 % noise within 5 % and within 3 reported standard errors,
<= 30 iterations; the joint job of two process conditions within 2 %), whose targets are
regenerated when stale. ``SPG_CALIB_DATASET=DIR`` runs the recovery on another folder with a
``generate.py`` of the same form.

Compiled functions are shared through module-scoped fixtures (one set-up and one compile per
forward and mode).
"""
import dataclasses
import json
import os
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.calibration import JobError, calibrate, load_job, make_forward, make_objective
from spg_jax.calibration import cli as calib_cli
from spg_jax.calibration import optimize
from spg_jax.calibration.forward import SimulatorForward, fittable_fields, make_scene_forward
from spg_jax.calibration.job import ParameterSpec
from spg_jax.scene import load_scene
from spg_jax.scenes import square_plate

REPO = Path(__file__).resolve().parents[1]
DATASET = Path(os.environ.get("SPG_CALIB_DATASET", REPO / "calibration" / "drilling_quick"))

TRUE = {"material.A": 205.0e6, "tool.COF": 0.2}
START = {"material.A": 266.5e6, "tool.COF": 0.14}        # +30 %, -30 %
BOUNDS = {"material.A": (1.0e8, 5.0e8), "tool.COF": (0.05, 0.6)}
UNITS = {"material.A": "Pa", "tool.COF": "-"}


# PIECEWISE: the forward is smooth between small jumps. The stabilization stiffness of a particle
# switches between its elastic value and the plastic tangent (integrate.material_update: scale
# H / (3 G + H) while it yields, 1 while elastic), and in the drilling run bonds break and the
# kernel is rebuilt; in discrete time the step at which a particle switches is an integer
# function of the parameters, so the curves jump where it changes (measured: ~1e-8 of the mean
# thrust of the drilling run, ~2e-4 of the plate's loss). The AD gradient is the exact
# derivative of the smooth pieces (what a gradient-based fit can use); a difference quotient
# agrees with it only when its interval holds no jump, so the steps below are small, with
# round-off still far below the tolerances.


def specs(values):
    return [ParameterSpec(n, values[n], *BOUNDS[n], UNITS[n]) for n in TRUE]


def theta(values):
    return {n: jnp.asarray(v) for n, v in values.items()}


# ----------------------------------------------------------------------------- scenes

# Short drilling run: the quick_uniform preset with the settings the test relies on pinned (the preset
# is being tuned), on the 12 x 12 mm plate clamped on its lateral faces that the scene had before
# it became the whole disk (the data set's geometry, calibration/drilling_quick). The
# plate is a box lattice with a particle on the tool axis; the
# test moves the axis half a spacing off it in x and y, between four top particles at r =
# 0.354 mm (so friction makes torque), and starts the 90° tip cone 0.32 mm below the top face:
# clear of them by 0.034 mm of travel. The run stops at 0.3 mm: 210 steps of 1.07 us (model
# time at the base step, more as the adaptive step shrinks), Eulerian kernel intervals of 30
# steps with bond checks.
DRILL_FEED = 1.6667e-3  # m/s, the scene's tool.feed
DRILL_OVERRIDES = {
    "geometry.spacing": 0.5e-3, "time.time_scale": 800.0, "time.mass_scaling_dt": 1.2e-6, "spg.SMSTEP": 30,
    "spg.capacity_headroom": 1.25, "tool.origin": [2.5e-4, 2.5e-4, -3.2e-4], "time.end_time": 0.3e-3 / DRILL_FEED,
    **square_plate(6.0e-3),
}

# The clamped plate of test_tool_step with the tool axis between four particles (lever arm
# 0.354 mm, so friction makes torque), its tip 0.32 mm below the top face (contact after
# 0.034 mm), sped up 4 x (time.time_scale: model feed 5 m/s, physical 1.25 m/s). It stops at
# 0.16 mm of travel: beyond ~0.17 mm the coarse total-Lagrangian plate under the spinning tip
# turns chaotic (a 1e-13 change of A grows to 1e-3 of the thrust by 0.3 mm), where no
# derivative describes a finite difference; up to 0.16 mm the response stays linear (1e-13 ->
# 7e-14, 1e-6 -> 7e-7 of the thrust).
PLATE_TOML = """
name = "press_offset"
[geometry]
shape = "box"
lo = [-0.002, -0.002, -0.001]
hi = [0.002, 0.002, 0.0]
spacing = 0.5e-3
[material]
library = "aisi304_m2"
model = "johnson_cook"
[spg]
total_lagrangian = true
[tool]
enabled = true
origin = [2.5e-4, 2.5e-4, -3.2e-4]
feed = 1.25
rpm = 7500.0
[[bc]]
name = "base"
set = { plane = { axis = "z", value = -0.001 } }
fixed = ["x", "y", "z"]
[time]
end_time = 1.28e-4
time_scale = 4.0
"""
PLATE_FEED, PLATE_TS = 1.25, 4.0


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("calib_forward")
    (d / "plate.toml").write_text(PLATE_TOML)
    return d


@pytest.fixture(scope="module")
def drill():
    """(forward, jitted primal) of the short drilling run, parameters A and COF."""
    fwd = make_scene_forward("drilling", specs(TRUE), ["thrust", "torque"], "travel", "quick_uniform", DRILL_OVERRIDES)
    return fwd, jax.jit(fwd)


@pytest.fixture(scope="module")
def plate(folder):
    """(forward, jitted primal) of the plate, parameters A and COF, against tool travel."""
    fwd = make_scene_forward(str(folder / "plate.toml"), specs(TRUE), ["thrust", "torque"], "travel", check=False)
    return fwd, jax.jit(fwd)


def plate_job(folder, target="plate_target.csv", **changes):
    job = {
        "name": "plate", "scene": "plate.toml",
        "parameter": [{"name": n, "start": START[n], "lower": BOUNDS[n][0], "upper": BOUNDS[n][1], "unit": UNITS[n]}
                      for n in TRUE],
        # the first contact is at 0.034 mm; torque in N mm to exercise the unit conversion
        "target": [{"name": "press", "file": target, "abscissa": "travel_mm", "range": [4.0e-5, 1.55e-4],
                    "points": 100, "curves": {"thrust": "thrust_N", "torque": "torque_N_mm"}}],
        "optimizer": {"method": "lbfgs", "max_iter": 30},
    }
    job.update(changes)
    return job


@pytest.fixture(scope="module")
def plate_target(folder, plate):
    """Target CSV of the plate at the true values (every step)."""
    _, f = plate
    c = f(theta(TRUE))
    x, thrust = (np.asarray(a) for a in c["thrust"])
    torque = np.asarray(c["torque"][1])
    np.savetxt(folder / "plate_target.csv", np.stack([x * 1e3, thrust, torque * 1e3], 1), delimiter=",",
               header="travel_mm,thrust_N,torque_N_mm", comments="")
    return c


# ----------------------------------------------------------------------------- drilling gradients


# slow (about 100 s: forward and reverse compiles of the drilling run); default-suite time. The torque/COF
# gradient of a drilling run is also checked by test_gradients_kernel_tool.py in the default suite.
@pytest.mark.slow
def test_drilling_torque_and_thrust_gradients_match_finite_differences(drill):
    """d(mean torque)/d(COF) and d(mean thrust)/d(A) of the short drilling run, forward mode."""
    fwd, f = drill
    assert fwd.unit_steps == 30 and fwd.model.kernel.idam == 1
    assert fwd.model.adaptive_dt  # the forward adapts its step as spg-jax run does (not differentiated)

    def means(curves):
        return jnp.stack([jnp.mean(curves["thrust"][1]), jnp.mean(curves["torque"][1])])

    A0, mu0 = TRUE["material.A"], TRUE["tool.COF"]
    c0 = f(theta(TRUE))
    moved = np.asarray(fwd.genuine(jax.jit(fwd.run)(theta(TRUE))[1]))
    x = np.asarray(c0["thrust"][0])[moved]
    assert x[0] == 0.0 and np.all(np.diff(x) > 0) and x[-1] == pytest.approx(0.3e-3, rel=0.01)
    thrust = np.asarray(c0["thrust"][1])[moved]
    assert np.all(np.isfinite(thrust))
    assert np.all(thrust[x < 0.03e-3] == 0.0) and np.all(thrust[x > 0.04e-3] > 0.0)  # contact from 0.034 mm
    assert thrust[-1] > 100.0 and np.asarray(c0["torque"][1])[-1] > 0.0  # the tip is in the plate
    jac = jax.jit(jax.jacfwd(lambda a, mu: means(fwd({"material.A": a, "tool.COF": mu})), argnums=(0, 1)))
    dA, dmu = (np.asarray(j) for j in jac(jnp.asarray(A0), jnp.asarray(mu0)))
    # central differences with relative steps h/θ = 1e-6. Truncation ~ C (h/θ)^2 with C ~ 30
    # (measured here: 3.3e-5 at 1e-3, 2.9e-8 at 1e-4, the h^2 scaling), i.e. 3e-11; round-off
    # ~ 1e-13 / ((h/θ) θ q'/q) (the run's relative rounding ~1e-13, elasticity θ q'/q ~ 0.5),
    # measured 2.6e-8 at 1e-7, so ~3e-9 at 1e-6. Why not 1e-4 .. 1e-3: the run is piecewise
    # smooth with small jumps (PIECEWISE above), and at the fit's start values (A +30 %, COF
    # -30 %) a step of 1e-4 already straddled one (error 9e-5), 1e-5 .. 1e-7 none (< 4e-8).
    # Both errors are far below the 1e-4 asked for. The steps adapt (not differentiated) on the
    # step ladder (integrate.STEP_LEVELS), which these small changes do not move.
    hA, hm = 1e-6 * A0, 1e-6 * mu0
    fd_A = (means(f(theta({**TRUE, "material.A": A0 + hA}))) - means(f(theta({**TRUE, "material.A": A0 - hA})))) / (2 * hA)
    fd_mu = (means(f(theta({**TRUE, "tool.COF": mu0 + hm}))) - means(f(theta({**TRUE, "tool.COF": mu0 - hm})))) / (2 * hm)
    print(f"relative error against central differences: d/dA {np.abs(dA / np.asarray(fd_A) - 1)}, "
          f"d/dCOF {np.abs(dmu / np.asarray(fd_mu) - 1)}")
    assert dA[0] > 0          # a higher yield stress: more thrust
    assert dmu[1] > 0         # more friction: more torque
    np.testing.assert_allclose(dA[0], float(fd_A[0]), rtol=1e-4)   # d thrust / d A
    np.testing.assert_allclose(dmu[1], float(fd_mu[1]), rtol=1e-4)  # d torque / d COF
    # the cross terms too
    np.testing.assert_allclose(dA[1], float(fd_A[1]), rtol=1e-4)
    np.testing.assert_allclose(dmu[0], float(fd_mu[0]), rtol=1e-4)


# ----------------------------------------------------------------------------- loss gradients


@pytest.fixture(scope="module")
def plate_objective(folder, plate, plate_target):
    fwd, _ = plate
    job = load_job(plate_job(folder), folder=folder)
    return make_objective(job, fwd)


@pytest.mark.slow  # ~1 min: keeps the default suite within its 15 min on 2 cores
def test_loss_gradient_forward_and_reverse_match_finite_differences(plate_objective):
    """∇_u L of calibrate's compiled gradient (u: the optimizer's scaled parameters, θ = lo +
    (hi - lo) sigmoid(u), so ∂L/∂u_i = ∂L/∂θ_i dθ_i/du_i: one per fitted parameter) in forward
    and reverse mode, against central differences of the loss in u."""
    obj, data = plate_objective
    u = jnp.asarray(obj.space.scaled([START[n] for n in obj.space.names]))
    v_f, g_f = optimize._value_and_grad(obj, "forward", data, u)
    v_r, g_r = optimize._value_and_grad(obj, "reverse", data, u)
    loss = jax.jit(obj.loss)
    # h = 1e-6 in u (θ steps of 3.6e-7 of A, 4.6e-7 of COF, relative): truncation ~h^2 |L'''| /
    # (6 |L'|) ~ 1e-12, round-off ~1e-13 L / (h |∂L/∂u|) ~ 4e-7 for A (L = 0.015, ∂L/∂u_A =
    # -3.5e-3; the run's relative rounding ~1e-13), so 1e-4 bounds both. Larger steps straddle
    # jumps of the piecewise smooth run (PIECEWISE): with h = 1e-4 the difference quotient in A
    # was 6.6 x the derivative, with 1e-5 60 x (COF: 4e-2, 3e-10 off); 1e-6 .. 1e-8 agreed to
    # < 5e-6 in both.
    h = 1e-6
    fd = np.array([(loss(u.at[i].add(h), data) - loss(u.at[i].add(-h), data)) / (2 * h) for i in range(u.size)])
    assert float(v_f) > 1e-3  # 30 % off: far from the optimum
    assert float(v_r) == pytest.approx(float(v_f), rel=1e-12)
    for i, name in enumerate(obj.space.names):
        assert abs(float(g_f[i])) > 1e-3, name   # both parameters matter
        assert float(g_f[i]) == pytest.approx(fd[i], rel=1e-4), name
        assert float(g_r[i]) == pytest.approx(fd[i], rel=1e-4), name
    # two exact derivatives of the same computation: equal up to the rounding of 390 steps
    np.testing.assert_allclose(np.asarray(g_r), np.asarray(g_f), rtol=1e-9)


def test_time_abscissa_is_physical_time(plate, plate_target):
    """Against time: the physical time t^n x time_scale of each step's contact evaluation, the
    same forces; travel = physical feed x physical time."""
    fwd, _ = plate
    assert fwd.time_scale == PLATE_TS
    by_time = SimulatorForward(fwd.problem, fwd.parameters, "time", fwd.curves)
    c = jax.jit(by_time)(theta(TRUE))
    t, x = np.asarray(c["thrust"][0]), np.asarray(plate_target["thrust"][0])
    assert not fwd.model.adaptive_dt  # a total-Lagrangian kernel without failure: fixed steps
    np.testing.assert_allclose(t, np.arange(fwd.n_steps) * fwd.problem.dt * PLATE_TS, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(x, PLATE_FEED * t, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(np.asarray(c["torque"][1]), np.asarray(plate_target["torque"][1]))
    assert t[-1] == pytest.approx(1.28e-4, rel=0.01)  # the scene's end_time is physical


# ----------------------------------------------------------------------------- job checks


def dummy_job(folder, parameters):
    """A job on the plate scene with a small target file (for the checks before any set-up)."""
    (folder / "dummy.csv").write_text("travel_mm,thrust_N,torque_N_mm\n0,0,0\n0.1,1,1\n0.2,2,2\n")
    return {"scene": "plate.toml", "parameter": parameters,
            "target": [{"file": "dummy.csv", "abscissa": "travel_mm", "curves": {"thrust": "thrust_N"}}]}


def test_unfittable_fields_are_refused_with_the_fittable_list(folder):
    for name in ("geometry.spacing", "spg.DX", "spg.SMSTEP", "time.end_time", "tool.cylinder_diameter"):
        job = load_job(dummy_job(folder, [{"name": name, "start": 1.5, "lower": 1.2, "upper": 2.0}]), folder=folder)
        with pytest.raises(JobError) as e:
            make_forward(job)
        msg = str(e.value)
        assert f"parameter {name!r} cannot be fitted" in msg and "changes shapes or the host set-up" in msg, msg
        assert "'material.A'" in msg and "'tool.COF'" in msg and "'tool.FS'" in msg  # what can be fitted
    job = load_job(dummy_job(folder, [{"name": "material.heating", "start": 0.5, "lower": 0.0, "upper": 1.0}]),
                   folder=folder)
    with pytest.raises(JobError, match="'material.heating' cannot be fitted.*a switch"):
        make_forward(job)
    sc = load_scene(str(folder / "plate.toml"))
    assert {"material.A", "material.E", "tool.COF", "tool.FS", "tool.FD", "tool.DC", "tool.rpm", "tool.feed"} <= set(
        fittable_fields(sc))
    assert "geometry.spacing" not in fittable_fields(sc)


def test_tool_cof_alias_is_accepted_and_sets_both_coefficients(folder, plate, plate_target):
    job = load_job(plate_job(folder), folder=folder)
    assert [p.name for p in job.parameters] == ["material.A", "tool.COF"] and job.parameters[1].unit == "-"
    fwd, _ = plate
    params = fwd.params(theta({"material.A": 3.0e8, "tool.COF": 0.31}))
    assert float(params.contact.fs) == float(params.contact.fd) == 0.31
    assert float(params.material.A) == 3.0e8
    assert float(params.material.shear_modulus) == pytest.approx(193e9 / (2 * 1.29))  # derived from E, nu


def test_parameter_units_and_bounds_are_checked_against_the_scene_declaration(folder):
    """A parameter's unit and bounds are those the scene declares for the field (one declaration:
    unit, range, meaning): a yield stress in MPa or a negative friction bound is refused before
    any run, naming the field, the declared unit and range."""
    mpa = [{"name": "material.A", "start": 250.0, "lower": 100.0, "upper": 500.0, "unit": "MPa"}]
    with pytest.raises(JobError, match=r"'material\.A': unit 'MPa', but the scene declares it in 'Pa'"):
        make_forward(load_job(dummy_job(folder, mpa), folder=folder))
    cof = [{"name": "tool.COF", "start": 0.2, "lower": -0.1, "upper": 0.6}]
    with pytest.raises(JobError, match=r"'tool\.COF': lower = -0\.1 is outside the allowed range \[0\.0, inf\)"):
        make_forward(load_job(dummy_job(folder, cof), folder=folder))


def test_job_abscissa_and_curve_checks(folder):
    params = [{"name": "material.A", "start": 2e8, "lower": 1e8, "upper": 3e8}]
    (folder / "timed.csv").write_text("time_ms,thrust_N\n0,1\n1,2\n2,3\n")
    mixed = dummy_job(folder, params)
    mixed["target"].append({"name": "timed", "file": "timed.csv", "abscissa": "time_ms", "curves": {"thrust": "thrust_N"}})
    with pytest.raises(JobError, match=r"abscissas are in \['m', 's'\].*same kind"):
        make_forward(load_job(mixed, folder=folder))
    unknown = dummy_job(folder, params)
    unknown["target"][0]["curves"] = {"power": "thrust_N"}
    with pytest.raises(JobError, match=r"curve 'power' is not a forward curve.*available: \['thrust', 'torque'\]"):
        make_forward(load_job(unknown, folder=folder))


def test_cli_uses_the_simulator_forward_for_scene_files(folder):
    job = load_job(dummy_job(folder, [{"name": "spg.DX", "start": 1.6, "lower": 1.2, "upper": 2.0}]), folder=folder)
    with pytest.raises(JobError, match="'spg.DX' cannot be fitted"):  # reached calibration.forward
        calib_cli.default_make_forward(job)
    with pytest.raises(calib_cli.ForwardNotAvailable, match="scene 'toy' has no calibration forward model"):
        calib_cli.default_make_forward(dataclasses.replace(job, scene="toy"))


# ----------------------------------------------------------------------------- slow


@pytest.mark.slow
def test_drilling_loss_gradient_forward_and_reverse_match_finite_differences(drill, tmp_path):
    """The loss gradient on the short drilling run (kernel intervals under the checkpointed scan)."""
    fwd, f = drill
    c = f(theta(TRUE))
    x, thrust = (np.asarray(a) for a in c["thrust"])
    np.savetxt(tmp_path / "t.csv", np.stack([x * 1e3, thrust, np.asarray(c["torque"][1])], 1), delimiter=",",
               header="travel_mm,thrust_N,torque_N_m", comments="")
    raw = plate_job(tmp_path, target="t.csv", scene="drilling")
    raw["target"][0]["curves"] = {"thrust": "thrust_N", "torque": "torque_N_m"}
    raw["target"][0]["range"] = [4.0e-5, 2.9e-4]
    # the forward with the scan units the start needs (None: those of the true values suffice)
    obj, data = make_objective(load_job(raw, folder=tmp_path), fwd.recover(START) or fwd)
    u = jnp.asarray(obj.space.scaled([START[n] for n in obj.space.names]))
    t0 = time.perf_counter()
    v_f, g_f = optimize._value_and_grad(obj, "forward", data, u)
    t1 = time.perf_counter()
    v_r, g_r = optimize._value_and_grad(obj, "reverse", data, u)
    t2 = time.perf_counter()
    print(f"drilling loss gradient, compile + run: forward {t1 - t0:.1f} s, reverse {t2 - t1:.1f} s")
    loss = jax.jit(obj.loss)
    h = 1e-6  # as in the plate test
    fd = np.array([(loss(u.at[i].add(h), data) - loss(u.at[i].add(-h), data)) / (2 * h) for i in range(u.size)])
    print(f"relative error against central differences: forward {np.abs(np.asarray(g_f) / fd - 1)}, "
          f"reverse {np.abs(np.asarray(g_r) / fd - 1)}")
    for i, name in enumerate(obj.space.names):
        assert abs(float(g_f[i])) > 1e-3, name
        assert float(g_f[i]) == pytest.approx(fd[i], rel=1e-4), name
        assert float(g_r[i]) == pytest.approx(fd[i], rel=1e-4), name
    np.testing.assert_allclose(np.asarray(g_r), np.asarray(g_f), rtol=1e-9)
    assert float(v_r) == pytest.approx(float(v_f), rel=1e-12)


def _generator():
    """The data set's generate.py as a module (it is a script, not part of the package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("drilling_quick_generate", DATASET / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dataset_forward(tmp_path_factory):
    """(job, forward) of the data set; its targets are regenerated (into a temporary folder, with
    the data set's own generate.py) when the scene or the package's source changed since they
    were written: a stale data set is never fitted and never skipped."""
    gen = _generator()
    folder = DATASET
    saved = DATASET / "fingerprint.json"
    if not saved.is_file() or json.loads(saved.read_text()) != gen.fingerprint(gen.OVERRIDES):
        folder = tmp_path_factory.mktemp("drilling_quick")
        t0 = time.perf_counter()
        assert gen.main(["--out", str(folder)]) == 0
        print(f"targets of {DATASET.name} regenerated in {folder} ({time.perf_counter() - t0:.0f} s): the scene or the "
              f"source changed since they were written")
    job = load_job(folder / "job.toml")
    t0 = time.perf_counter()
    fwd = make_forward(job)
    print(f"{fwd}: set-up and start check {time.perf_counter() - t0:.1f} s")
    return job, fwd, folder


@pytest.mark.slow
@pytest.mark.parametrize("target, tolerance", [("target.csv", 0.02), ("target_noise5.csv", 0.05)])
def test_recovery_of_yield_and_friction_from_30_percent_off(dataset_forward, target, tolerance):
    job, fwd, folder = dataset_forward
    raw = tomllib.loads((folder / "job.toml").read_text())
    raw["target"][0]["file"] = target
    job = load_job(raw, folder=folder)
    t0 = time.perf_counter()
    noisy = "noise" in target
    res = calibrate(job, fwd, progress=True, report_identifiability=noisy)
    errors = {n: res.params[n] / TRUE[n] - 1 for n in TRUE}
    print(f"{target}: {res.status} after {res.iterations} iterations, {time.perf_counter() - t0:.0f} s, "
          f"errors {errors}" + (f", standard errors {res.identifiability['standard_error']}" if noisy else ""))
    assert all(abs(res.start[n] / TRUE[n] - 1) > 0.29 for n in TRUE)  # started 30 % off
    assert res.iterations <= 30
    assert all(abs(e) < tolerance for e in errors.values()), errors
    if noisy:  # the reported uncertainty covers the truth (the standard errors allow for correlated residuals)
        se = res.identifiability["standard_error"]
        assert all(abs(res.params[n] - TRUE[n]) < 3 * se[n] for n in TRUE), (errors, se)


# ----------------------------------------------------------------------------- one forward model


def test_forward_gives_the_run_history_step_for_step(drill):
    """The forward drives the run's own chunk function: the short drilling run (adaptive steps,
    Eulerian kernel rebuilds, bond checks, tool contact) through ``spg-jax run``'s runner and
    through the calibration forward gives the same thrust and torque at the same travel, step
    for step, to 1e-12 (float64; the two compile the same step in different scans, so they may
    differ by round-off only)."""
    from spg_jax.problem import setup
    from spg_jax.runner import run

    fwd, f = drill
    assert fwd.model.adaptive_dt and fwd.model.kernel.idam == 1 and fwd.unit_steps == 30
    problem = setup("drilling", {**DRILL_OVERRIDES, "material.A": TRUE["material.A"], "tool.FS": TRUE["tool.COF"],
                                 "tool.FD": TRUE["tool.COF"]}, "quick_uniform")
    hist = run(problem, progress=False, write_frames=False).history
    state, rec = jax.jit(fwd.run)(theta(TRUE))
    moved = np.asarray(fwd.genuine(rec))
    n = int(moved.sum())
    assert n == hist["step"].size and moved[:n].all() and not moved[n:].any()
    for key in ("tool_travel_m", "thrust_N", "torque_Nm", "model_time_s" if "model_time_s" in hist else "time_s"):
        ref = hist[key] if key != "model_time_s" else hist["model_time_s"]
        got = np.asarray(rec["time_s" if key == "model_time_s" else key])[:n]
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max(), err_msg=key)
    dt = np.diff(np.concatenate([[0.0], hist["model_time_s"]]))[:-1]
    assert dt.max() / dt.min() > 1.01  # the steps did adapt
    c = f(theta(TRUE))
    x, y = (np.asarray(a) for a in c["thrust"])
    assert np.all(np.diff(x) > 0) and np.all(np.isfinite(y))
    np.testing.assert_array_equal(y[n:], y[n - 1])  # past the end the curve holds its last value


def test_small_recovery_of_yield_and_friction_from_30_percent_off(folder, plate, plate_target):
    """The whole fit in the default suite, on the small plate (243 particles, 390 steps), with the
    shipped jobs' optimizer: from 30 % off, Levenberg-Marquardt on the forward-mode residual
    Jacobian recovers A and COF of the noise-free targets within 1 % in at most 12 evaluations.
    A wrong Jacobian misleads its steps and a broken optimizer does not move: either fails this
    test (L-BFGS is tested on the toy forward of test_calibration). 1 %: the targets are the
    forward's own curves, so the optimum is exact; the fit stops on xtol (1e-3 relative step)
    well inside it."""
    fwd, _ = plate
    job = load_job(plate_job(folder, optimizer={"method": "levenberg_marquardt", "max_iter": 12, "xtol": 1e-3}),
                   folder=folder)
    res = calibrate(job, fwd, progress=False, report_identifiability=False)
    errors = {n: res.params[n] / TRUE[n] - 1 for n in TRUE}
    assert all(abs(res.start[n] / TRUE[n] - 1) > 0.29 for n in TRUE)
    assert res.iterations <= 12 and res.loss < 1e-3 * res.initial_loss
    assert all(abs(e) < 0.01 for e in errors.values()), errors


def test_conditions_of_one_model_run_as_one_batch_with_the_same_curves(folder, plate, plate_target):
    """Two process conditions of the plate (7500 and 3000 rpm: the same particles, capacities
    and steps) run as one vmapped batch of the joint forward and give the curves each gives
    alone, to round-off."""
    from spg_jax.calibration.forward import JointForward

    fwd, f = plate
    slow = make_scene_forward(str(folder / "plate.toml"), specs(TRUE), ["thrust", "torque"], "travel",
                              overrides={"tool.rpm": 3000.0}, check=False)
    joint = JointForward({"": fwd, "slow/": slow})
    assert [len(g) for g in joint.batches(theta(TRUE))] == [2]
    both = jax.jit(joint)(theta(TRUE))
    alone = {**f(theta(TRUE)), **{"slow/" + c: v for c, v in jax.jit(slow)(theta(TRUE)).items()}}
    assert sorted(both) == sorted(alone) == ["slow/thrust", "slow/torque", "thrust", "torque"]
    for c in alone:
        for a, b in zip(both[c], alone[c]):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12 * np.abs(b).max())
    assert not np.allclose(np.asarray(both["torque"][1]), np.asarray(both["slow/torque"][1]))
    # another feed sweeps another number of contact candidates: the conditions share the larger
    # slot count and still batch
    feed = make_scene_forward(str(folder / "plate.toml"), specs(TRUE), ["thrust", "torque"], "travel",
                              overrides={"tool.feed": 1.5 * fwd.problem.scene["tool"]["feed"]}, check=False)
    assert feed.model.contact_capacity != fwd.model.contact_capacity
    joint = JointForward({"": fwd, "fast/": feed})
    assert [len(g) for g in joint.batches(theta(TRUE))] == [2]
    assert {f.model.contact_capacity for f in joint.forwards.values()} == {max(fwd.model.contact_capacity,
                                                                                feed.model.contact_capacity)}


@pytest.mark.slow  # about 2 min: two forwards and their gradients
def test_small_joint_recovery_of_yield_and_friction_from_30_percent_off(folder, plate, plate_target):
    """The small plate under two process conditions fitted jointly: the scene's 7500 rpm and a
    second test at 3000 rpm (its own target with ``overrides``, its own run). From 30 % off,
    L-BFGS recovers A and COF of the noise-free targets within 1 % in at most 30 iterations."""
    from spg_jax.calibration.forward import JointForward

    slow = {"tool.rpm": 3000.0}
    fwd_slow = make_scene_forward(str(folder / "plate.toml"), specs(TRUE), ["thrust", "torque"], "travel",
                                  overrides=slow)
    c = jax.jit(fwd_slow)(theta(TRUE))
    x, thrust = (np.asarray(a) for a in c["thrust"])
    np.savetxt(folder / "plate_slow.csv", np.stack([x * 1e3, thrust, np.asarray(c["torque"][1]) * 1e3], 1),
               delimiter=",", header="travel_mm,thrust_N,torque_N_mm", comments="")
    assert not np.allclose(np.asarray(c["torque"][1]), np.asarray(plate_target["torque"][1]))  # another test
    raw = plate_job(folder)
    second = dict(raw["target"][0], name="slow", file="plate_slow.csv", overrides=slow)
    raw["target"].append(second)
    job = load_job(raw, folder=folder)
    fwd = make_forward(job)
    assert isinstance(fwd, JointForward) and sorted(fwd.forwards) == ["", "slow/"]
    assert fwd.forwards["slow/"].problem.scene["tool"]["rpm"] == 3000.0
    res = calibrate(job, fwd, progress=False, report_identifiability=False)
    errors = {n: res.params[n] / TRUE[n] - 1 for n in TRUE}
    assert all(abs(res.start[n] / TRUE[n] - 1) > 0.29 for n in TRUE)
    assert res.iterations <= 30 and res.loss < 1e-3 * res.initial_loss
    assert all(abs(e) < 0.01 for e in errors.values()), errors


@pytest.mark.slow
def test_joint_recovery_on_two_process_conditions(dataset_forward):
    """The data set's joint job: the 3000 rpm and 2000 rpm tests of the whole plunge fitted
    together (each its own run) recover A and COF from 30 % off within 2 %, as the single test."""
    _, _, folder = dataset_forward
    job = load_job(folder / "job_joint.toml")
    t0 = time.perf_counter()
    res = calibrate(job, make_forward(job), progress=True, report_identifiability=False)
    errors = {n: res.params[n] / TRUE[n] - 1 for n in TRUE}
    print(f"joint: {res.status} after {res.iterations} iterations, {time.perf_counter() - t0:.0f} s, errors {errors}")
    assert res.iterations <= 30
    assert all(abs(e) < 0.02 for e in errors.values()), errors


@pytest.mark.slow
def test_forward_gives_the_quick_uniform_preset_history_step_for_step():
    """The built-in drilling scene at its quick_uniform preset (the data set's disk), the whole plunge: ``spg-jax run``'s
    history and the calibration forward's records agree step for step to 1e-12 (float64)."""
    from spg_jax.problem import setup
    from spg_jax.runner import run

    fwd = make_scene_forward("drilling", specs(TRUE), ["thrust", "torque"], "travel", "quick_uniform")
    problem = setup("drilling", {"material.A": TRUE["material.A"], "tool.FS": TRUE["tool.COF"],
                                 "tool.FD": TRUE["tool.COF"]}, "quick_uniform")
    hist = run(problem, progress=False, write_frames=False).history
    _, rec = jax.jit(fwd.run)(theta(TRUE))
    n = int(np.asarray(fwd.genuine(rec)).sum())
    assert n == hist["step"].size
    for key, ref in (("tool_travel_m", hist["tool_travel_m"]), ("thrust_N", hist["thrust_N"]),
                     ("torque_Nm", hist["torque_Nm"]), ("time_s", hist["model_time_s"])):
        np.testing.assert_allclose(np.asarray(rec[key])[:n], ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max(),
                                   err_msg=key)
