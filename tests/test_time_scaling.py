"""Time and mass scaling (``time.time_scale``, ``time.mass_scaling_dt``): the scaled model, the
physical-time history, the quasi-static warning, and the contact stiffness at the last step."""
import dataclasses
import warnings
from functools import lru_cache

import numpy as np
import pytest

from spg_jax.integrate import make_step
from spg_jax.scene import SceneError
from spg_jax.summary import EnergyWarning, OutputWarning, ScalingWarning, run_warnings, summarize
from spg_jax.integrate import prescribed_velocity, tool_motion
from spg_jax.problem import make_static, run_params, setup
from spg_jax.runner import run
from test_tool_step import plate

FEED, RPM, END = 1.25, 7500.0, 4.0e-4  # physical process of the scaled plate (m/s, 1/min, s)
SCALE = 4.0


def scaled_plate(ts, feed, rpm, end, **extra):
    scene = plate(feed=feed, rpm=rpm, FS=0.2, FD=0.2)
    # rate-independent material: the scaled and the sped-up model are then the same model
    scene["material"] = {**scene["material"], "C": 0.0}
    scene["time"] = {"end_time": end, "time_scale": ts, **extra}
    return scene


@lru_cache(maxsize=None)
def plate_run(ts, feed, rpm, end):
    problem = setup(scaled_plate(ts, feed, rpm, end))
    return problem, run(problem, progress=False, write_frames=False)


def test_time_scaling_is_the_sped_up_process_reported_in_physical_time():
    """time_scale = 4 on (feed, rpm, end) runs exactly the model of (4 feed, 4 rpm, end / 4) at
    time_scale 1 (bit for bit: same steps, same forces); only the report differs: time x 4,
    power / 4, forces, travel and work unchanged."""
    p_scaled, scaled = plate_run(SCALE, FEED, RPM, END)
    p_fast, fast = plate_run(1.0, FEED * SCALE, RPM * SCALE, END / SCALE)
    assert p_scaled.n_steps == p_fast.n_steps and p_scaled.dt == p_fast.dt
    hs, hf = scaled.history, fast.history
    assert hs["thrust_N"].max() > 0 and hs["torque_Nm"].max() > 0  # the tool cut in and turned
    for k in ("thrust_N", "torque_Nm", "tool_travel_m", "external_work_J", "tool_work_J", "friction_work_J"):
        np.testing.assert_array_equal(hs[k], hf[k], err_msg=k)
    np.testing.assert_allclose(hs["time_s"], SCALE * hf["time_s"], rtol=1e-15)
    np.testing.assert_array_equal(hs["model_time_s"], hf["time_s"])
    np.testing.assert_allclose(hs["tool_power_W"], hf["tool_power_W"] / SCALE, rtol=1e-15)
    assert hs["time_s"][-1] == pytest.approx(END, rel=1e-12)  # the physical end time
    # travel = feed x physical time of the contact evaluation (t^n, the start of the last step)
    assert hs["tool_travel_m"][-1] == pytest.approx(FEED * (END - SCALE * p_scaled.dt), rel=1e-9)
    s = scaled.summary
    assert s["time_scale"] == SCALE and fast.summary["time_scale"] == 1.0
    assert s["mass_scale"] == 1.0 and s["added_mass_fraction"] == 0.0 and s["mass_error"] == 0.0


def test_the_rate_term_sees_the_physical_rate_unless_asked_otherwise():
    for physical, expected in ((True, SCALE), (False, 1.0)):
        problem = setup(scaled_plate(SCALE, FEED, RPM, END, rate_physical=physical))
        assert float(make_static(problem).rate_scale) == expected


def test_prescribed_velocities_and_times_are_scaled():
    scene = scaled_plate(SCALE, FEED, RPM, END)
    scene["bc"].append({"name": "pull", "set": {"plane": {"axis": "x", "value": 0.002}},
                        "velocity": [0.5, "free", "free"], "ramp": 1e-4, "stop": 3e-4})
    scene["initial"] = {"velocity": [0.0, 0.0, -0.1]}
    problem = setup(scene)
    a = problem.ctx_arrays
    static, params = make_static(problem), run_params(problem)
    v = np.asarray(prescribed_velocity(static, params, 2e-4 / SCALE))  # model time past the ramp, before the stop
    pulled = a["bc_mask"][:, 0] & (v[:, 0] != 0)
    assert pulled.any()
    np.testing.assert_allclose(v[pulled, 0], 0.5 * SCALE)
    np.testing.assert_allclose(a["bc_ramp_s"][pulled, 0], 1e-4 / SCALE)
    np.testing.assert_allclose(a["bc_stop_s"][pulled, 0], 3e-4 / SCALE)
    assert float(np.ravel(tool_motion(static, params).feed)[0]) == pytest.approx(FEED * SCALE)
    from spg_jax.problem import initial_state
    np.testing.assert_allclose(np.asarray(initial_state(problem, params).v), np.broadcast_to([0.0, 0.0, -0.1 * SCALE],
                                                                                              (problem.n, 3)))
    assert problem.n_steps * problem.dt == pytest.approx(END / SCALE, rel=1e-12)


def test_time_scale_below_one_is_refused():
    with pytest.raises(SceneError, match="time.time_scale"):
        setup(scaled_plate(0.5, FEED, RPM, END))


def _warnings(problem, h, status="completed"):
    """(summary, [(category, text)]) of a history, as a run's summary reports them."""
    summary = summarize(problem, h, h["time_s"].size, 1.0, 0.0, status, None)
    return summary, run_warnings(problem, h, summary)


def test_kinetic_energy_warning_of_an_aggressive_scaling():
    problem, res = plate_run(SCALE, FEED, RPM, END)
    h = dict(res.history)
    calm, warned = _warnings(problem, h)
    assert calm["kinetic_to_internal_max"] < 0.1 and not [w for c, w in warned if c is ScalingWarning]
    # the same history with the kinetic energy raised to half the internal energy: warned
    h["kinetic_energy_J"] = 0.5 * h["internal_energy_J"]
    loud, warned = _warnings(problem, h)
    assert loud["kinetic_to_internal_max"] == pytest.approx(0.5)
    assert any(c is ScalingWarning and "too aggressive" in w for c, w in warned)
    # an unscaled run (impact, a dynamic process by nature) is not warned
    unscaled = dataclasses.replace(problem, scene={**problem.scene, "time": {**problem.scene["time"], "time_scale": 1.0}})
    assert not [w for c, w in _warnings(unscaled, h)[1] if c is ScalingWarning]
    # added mass in a run without time scaling changes its dynamics: warned above 5 %
    heavy = dataclasses.replace(unscaled, added_mass=0.06 * unscaled.base_mass)
    assert any(c is ScalingWarning and "without time scaling" in w for c, w in _warnings(heavy, h)[1])
    light = dataclasses.replace(unscaled, added_mass=0.04 * unscaled.base_mass)
    assert not [w for c, w in _warnings(light, dict(res.history))[1] if "without time scaling" in w]
    assert issubclass(ScalingWarning, UserWarning)


def test_stabilization_share_and_a_peak_at_the_end_are_warned():
    problem, res = plate_run(SCALE, FEED, RPM, END)
    h = dict(res.history)
    summary, warned = _warnings(problem, h)
    share = summary["stabilization_share_max"]
    big = h["internal_energy_J"] >= 0.05 * h["internal_energy_J"].max()
    assert share == pytest.approx(np.max(h["stabilization_energy_J"][big] / h["internal_energy_J"][big]))
    # the stabilization energy raised to 20 % of the internal energy: warned
    h["stabilization_energy_J"] = 0.2 * h["internal_energy_J"]
    summary, warned = _warnings(problem, h)
    assert summary["stabilization_share_max"] == pytest.approx(0.2)
    assert any(c is EnergyWarning for c, _ in warned)
    # a thrust still rising at the end of the run: its peak may lie beyond it
    h = dict(res.history)
    for k in ("thrust_N", "thrust_filtered_N"):
        if k in h:
            h[k] = np.linspace(0.0, 1.0, h[k].size)
    edge = [w for c, w in _warnings(problem, h)[1] if c is OutputWarning]
    assert len(edge) == 1 and "thrust" in edge[0] and "end of the run" in edge[0]
    assert not [w for c, w in _warnings(problem, h, status="interrupted")[1] if c is OutputWarning]


def test_mass_scaling_is_reported():
    problem = setup(scaled_plate(1.0, FEED, RPM, 2e-6, mass_scaling_dt=2.0e-7))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScalingWarning)
        s = run(problem, progress=False, write_frames=False).summary
    added = problem.added_mass.sum() / problem.base_mass.sum()
    assert added > 1.0  # 2e-7 s is several times the critical step of the 0.5 mm lattice
    assert s["added_mass_fraction"] == pytest.approx(added) and s["mass_scale"] == pytest.approx(1 + added)
    assert s["mass_kg"] == pytest.approx(problem.base_mass.sum() * (1 + added))


# slow (about 35 s: a drilling run to first contact at two end times); default-suite time
@pytest.mark.slow
def test_the_last_short_step_does_not_stiffen_the_tool_contact():
    """A step cut short to land on the end time keeps the penalty stiffness of the stable step:
    alpha m / dt^2 with the cut step would multiply the contact force by (dt / dt_cut)^2."""
    problem = setup(scaled_plate(1.0, FEED * SCALE, RPM * SCALE, END / SCALE, adaptive=True))
    res = run(problem, progress=False, write_frames=False)
    assert res.history["thrust_N"][-1] > 0
    static, params = make_static(problem), run_params(problem)
    step = make_step(problem.model)
    s = res.state
    thrust = {}
    for left in (10.0, 1e-3):  # steps left to the end time: a full step, a 1/1000 step
        c = dataclasses.replace(static, end_time=s.time + left * static.dt)
        thrust[left] = float(step(c, params, s)[1]["thrust_N"])
    assert thrust[10.0] > 0
    assert thrust[1e-3] == pytest.approx(thrust[10.0], rel=1e-12)
