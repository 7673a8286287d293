"""Heat: conduction against analytic solutions, its conservation and stable step, friction and
plastic heating in the energy balance, time scaling, and gradients through the coupling."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from spg_jax import thermal
from spg_jax.parameters import with_values
from spg_jax.problem import run_params, setup
from spg_jax.runner import run, simulate
from spg_jax.scene import SceneError
from spg_fixtures import assert_relative_jvps_match_central_differences

H = 1.0e-3  # m, particle spacing of the conduction scenes
T_ROOM = 293.15
ALPHA_304 = 16.2 / (8000.0 * 500.0)  # m^2/s, diffusivity of aisi304_m2 (k / (rho cp))
FEED = 1.6667e-3  # m/s


def plane(axis, value):
    return {"plane": {"axis": axis, "value": value}}


def bar(length, thermal_bc, end_time, time_scale, library="aisi304_m2", **extra):
    """A 3 x 3 mm bar along z of ``length`` m at rest, conduction only (no load: time scaling
    leaves the mechanics at rest and only speeds up the clock)."""
    return {
        "name": "conduction_bar",
        "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [3 * H, 3 * H, length], "spacing": H},
        "material": {"model": "johnson_cook", "library": library},
        "spg": {"FS": 1e11, "total_lagrangian": True},
        "thermal": {"enabled": True, **extra},
        "thermal_bc": thermal_bc,
        "time": {"end_time": end_time, "time_scale": time_scale},
        "output": {"frames": 0},
    }


def test_semi_infinite_conduction_matches_erfc():
    """The ``conduction`` scene: surface held at T_s from T_0, 40 particles through the depth: T = T_s + (T_0 - T_s)
    erf(z / (2 sqrt(alpha t))). At t = 6 s the profile reaches 4 sqrt(alpha t) = 20 mm, half the
    39 mm depth, so the far end does not feel it (erfc(3.9) = 4e-8). Tolerance 2 % of the
    temperature step (the acceptance bar; measured 0.5 %, at the second layer, where the held face
    meets the first free layer)."""
    hot = T_ROOM + 100.0
    p = setup("conduction")  # the built-in verification scene: this bar
    res = run(p, progress=False)
    assert res.summary["in_tolerance"] and res.summary["max_error"] < 0.02
    t = res.history["time_s"][-1]
    z = p.particles.X[:, 2]
    exact = hot + (T_ROOM - hot) * erf(z / (2.0 * np.sqrt(ALPHA_304 * t)))
    error = np.abs(np.asarray(res.state.history["T"]) - exact) / 100.0
    assert error.max() < 0.02, error.max()
    # the heat that came in through the face is the heat the bar holds
    h = res.history
    np.testing.assert_allclose(h["heat_J"][-1], -h["boundary_heat_J"][-1], rtol=1e-12)
    # and it is the analytic influx rho cp A 2 (T_s - T_0) sqrt(alpha t / pi) less what the held
    # face's half cells (held at T_s from the start) hold, rho cp A (T_s - T_0) h / 2, within 1 %
    # (measured 0.1 %; without the half cells the influx is 9 % more)
    rho_c_area = 8000.0 * 500.0 * (3 * H) ** 2
    influx = rho_c_area * 100.0 * (2.0 * np.sqrt(ALPHA_304 * t / np.pi) - 0.5 * H)
    assert abs(h["heat_J"][-1] / influx - 1) < 0.01, h["heat_J"][-1] / influx


def linear_ends(length, layers):
    """[[thermal_bc]] holding the linear profile from T_ROOM + 100 (z = 0) to T_ROOM (z = length)
    on the first ``layers`` particle layers at each end."""
    out = []
    for i in range(layers):
        for z in (i * H, length - i * H):
            out.append({"name": f"z{z:g}", "set": plane("z", z), "kind": "temperature",
                        "temperature": T_ROOM + 100.0 * (1.0 - z / length)})
    return out


def test_steady_linear_profile_is_exact_away_from_held_faces():
    """From a uniform bar to the steady state between held ends: the linear profile, exact to
    1e-8 of the temperature difference when the temperature is held on the three layers within
    one support of each end. The RK functions reproduce the linear field and the nodal sums of
    their gradients vanish wherever the evaluation points see a symmetric lattice. Held on the
    end faces alone, the layers next to them see the boundary's one-sided functions (nodal
    integration's boundary defect) and the steady profile is off by 3.5e-3 of the difference
    (measured); bounded here at 1e-2."""
    length = 12 * H
    # 25 diffusion times L^2 / (pi^2 alpha) = 3.6 s: the transient decays to exp(-25) = 1e-11
    exact_run = setup(bar(length, linear_ends(length, 3), end_time=90.0, time_scale=2e6))
    # 8 diffusion times: the transient is down to 3e-4, below the 3.5e-3 defect
    faces_run = setup(bar(length, linear_ends(length, 1), end_time=30.0, time_scale=2e6))
    for p, tol in ((exact_run, 1e-8), (faces_run, 1e-2)):
        T = np.asarray(run(p, progress=False).state.history["T"])
        linear = T_ROOM + 100.0 * (1.0 - p.particles.X[:, 2] / length)
        error = np.abs(T - linear).max() / 100.0
        assert error < tol, (tol, error)
    assert error > 1e-3  # the face-only bar does show the boundary defect


def test_conduction_conserves_heat_and_is_symmetric():
    """sum_I (K T)_I = 0 and <K a, b> = <a, K b> for random fields and a random deformation."""
    p = setup(bar(6 * H, [], end_time=1.0, time_scale=1e5))
    rng = np.random.default_rng(1)
    F = jnp.asarray(np.eye(3) + 0.2 * rng.standard_normal((p.n, 3, 3)))
    a, b = (jnp.asarray(rng.standard_normal(p.n)) for _ in range(2))
    Ka, Kb = (thermal.conduction(p.ops, F, f, 16.2) for f in (a, b))
    assert abs(float(jnp.sum(Ka))) < 1e-13 * float(jnp.sum(jnp.abs(Ka)))
    assert abs(float(jnp.dot(Ka, b) - jnp.dot(a, Kb))) < 1e-13 * abs(float(jnp.dot(Ka, b)))
    assert float(jnp.dot(Ka, a)) > 0  # positive for a non-constant field


def test_critical_step_bounds_the_forward_euler_limit():
    """The set-up's estimate is 0.99 of 2 / lambda_max (dense eigenvalues of C^-1/2 (K + H)
    C^-1/2, convection included); forward Euler grows a random field just above the exact limit
    and not at the estimate."""
    bcs = [{"name": "held", "set": plane("z", 0.0), "kind": "temperature"},
           {"name": "air", "set": plane("z", 6 * H), "kind": "convection", "h": 5.0e4}]
    p = setup(bar(6 * H, bcs, end_time=1.0, time_scale=1e5))
    arr = p.ctx_arrays["thermal"]
    capacity = 8000.0 * 500.0 * p.particles.volume
    free = ~arr["fixed"]
    columns = [np.asarray(thermal.conduction(p.ops, None, jnp.asarray(e), 16.2)) for e in np.eye(p.n)]
    op = (np.stack(columns, 1) + np.diag(arr["convection"])) / np.sqrt(np.outer(capacity, capacity))
    lam = np.linalg.eigvalsh(0.5 * (op + op.T)[np.ix_(free, free)]).max()
    assert 0.985 < p.dt_thermal_critical / (2.0 / lam) <= 0.99 + 1e-9
    setup_arrays = thermal.ThermalSetup(**{k: jnp.asarray(v) for k, v in arr.items()})
    rng = np.random.default_rng(2)
    T0 = jnp.asarray(T_ROOM + rng.standard_normal(p.n))

    def spread(dt, n=400):
        T, _ = thermal.heat_step(p.ops, setup_arrays, None, T0, jnp.asarray(capacity), 16.2, n * dt, n)
        return float(jnp.max(jnp.abs(T - T_ROOM)))

    assert spread(p.dt_thermal_critical) < 1.0
    assert spread(1.02 * 2.0 / lam) > 10.0


def test_convective_cooling_of_a_small_block_follows_the_lumped_solution():
    """A 2 mm copper cube cooling in air: at Biot h (V / A) / k = 2e-3 it cools uniformly,
    T = T_amb + (T_0 - T_amb) exp(-h A t / (rho c V)) (lumped capacitance; its error is of the
    order of the Biot number). The heat it holds (its mean temperature) within 1 % of the excess
    (measured 0.16 %); each particle within 3 % (measured 1.4 %: on 3 x 3 x 3 particles the
    corners, with three times the faces' surface per volume, run ahead of the conduction that
    evens them out)."""
    h = 2000.0
    scene = bar(2 * H, [{"name": "air", "set": {"all": True}, "kind": "convection", "h": h}], end_time=1.0,
                time_scale=5e5, library="ofhc_copper", initial_temperature=T_ROOM + 100.0)
    scene["geometry"]["hi"] = [2 * H, 2 * H, 2 * H]
    p = setup(scene)
    res = run(p, progress=False)
    t = res.history["time_s"][-1]
    rate = h * 6 * (2 * H) ** 2 / (8960.0 * 383.0 * (2 * H) ** 3)
    excess = 100.0 * math.exp(-rate * t)
    assert excess < 20.0  # it really cooled
    np.testing.assert_allclose(res.history["heat_J"][-1], 8960.0 * 383.0 * (2 * H) ** 3 * (excess - 100.0), rtol=0.01)
    T = np.asarray(res.state.history["T"])
    assert np.abs(T - T_ROOM - excess).max() / excess < 0.03
    np.testing.assert_allclose(res.history["boundary_heat_J"][-1], -res.history["heat_J"][-1], rtol=1e-12)


# ----------------------------------------------------------------------------- heating by a tool

def small_drill(time_scale=1600.0, travel=0.3e-3, end_time=None, **thermal_extra):
    """A 6 mm disk, 1 mm thick, clamped and held at room temperature at its rim, drilled by the
    default friction drill (COF 0.3) from 0.1 mm above it."""
    rim = {"cylinder": {"axis": "z", "center": [0.0, 0.0], "r_min": 3e-3}}
    return {
        "name": "small_drill",
        "geometry": {"shape": "cylinder", "radius": 3e-3, "length": 1e-3, "axis": "z", "base": [0, 0, -1e-3],
                     "axis_node": True, "spacing": 0.5e-3},
        "material": {"model": "johnson_cook", "library": "aisi304_m2"},
        "spg": {"KERNEL": 1, "SMSTEP": 15, "FS": 1e11, "plastic_stabilization": "shared_yield"},
        "time": {"end_time": end_time or (0.1e-3 + travel) / FEED, "time_scale": time_scale,
                 "mass_scaling_dt": 1.2e-6},
        "bc": [{"name": "clamp", "set": rim, "fixed": ["x", "y", "z"]}],
        "tool": {"enabled": True, "origin": [0, 0, 0.1e-3], "rpm": 3000.0, "feed": FEED, "FS": 0.3, "FD": 0.3},
        "thermal": {"enabled": True, **thermal_extra},
        "thermal_bc": [{"name": "rim", "set": rim, "kind": "temperature"}],
        "output": {"frames": 1},
    }


@pytest.fixture(scope="module")
def drilled():
    """The small disk drilled 0.3 mm deep at time_scale 1600: (RunResult, Problem)."""
    p = setup(small_drill(1600.0))
    return run(p, progress=False), p


def test_friction_and_plastic_heat_close_the_energy_balance(drilled):
    """The workpiece receives heat_partition of the friction work (exactly, step by step), holds
    the heat the ledger books (conduction conserves it), and kinetic + internal + stabilization
    + the contact penalty's energy + friction work = the tool's work within 1 %. In that sum the heat is the friction work
    (all of it: the tool's share and the workpiece's) and the Taylor-Quinney share of the plastic
    work inside the internal energy."""
    res, p = drilled
    h = res.history
    np.testing.assert_allclose(h["friction_heat_J"], 0.5 * h["friction_work_J"], rtol=1e-9)
    assert h["friction_heat_J"][-1] > 0.1 and h["plastic_heat_J"][-1] > 0.01
    assert np.abs(h["heat_balance_J"]).max() < 1e-12 * h["heat_J"][-1]
    total = (h["kinetic_energy_J"] + h["internal_energy_J"] + h["stabilization_energy_J"] + h["contact_energy_J"]
             + h["friction_work_J"])
    assert abs(total[-1] / h["tool_work_J"][-1] - 1) < 0.01
    # the heat is where the tool works: the hottest particle is on the entry face, near the axis
    T = np.asarray(res.state.history["T"])
    hottest = int(np.argmax(T))
    assert np.hypot(*p.particles.X[hottest, :2]) < 1.5e-3
    assert h["surface_max_temperature_K"][-1] == h["max_temperature_K"][-1] > T_ROOM + 100.0
    assert res.summary["max_temperature_K"] == h["max_temperature_K"].max()


@pytest.mark.slow
def test_heat_flows_over_physical_time_at_any_time_scale(drilled):
    """Conduction runs on the physical clock: the conduction bar at time_scale 1e5 and 2e5 has
    the same temperatures at the same physical time, to the explicit update's own difference
    (its steps differ two-fold; 1e-3 of the temperature step, measured 4e-4), where the model
    clock would diffuse half as far. Drilling at 1600 and 3200 puts the same heat into the disk
    at the same travel as far as the mechanics gives the same friction work (inertia differs):
    heat and peak temperature within 5 % at 0.29 mm (measured 2.4 and 2.8 % at 0.6 mm)."""
    hot = [{"name": "hot", "set": plane("z", 0.0), "kind": "temperature", "temperature": T_ROOM + 100.0}]
    T = [np.asarray(run(setup(bar(20 * H, hot, end_time=3.0, time_scale=s)), progress=False).state.history["T"])
         for s in (1e5, 2e5)]
    assert np.abs(T[1] - T[0]).max() / 100.0 < 1e-3
    assert np.abs(T[0] - T_ROOM).max() > 10.0
    fast, faster = drilled[0], run(setup(small_drill(3200.0)), progress=False)
    at = lambda res, column: np.interp(0.29e-3, res.history["tool_travel_m"], res.history[column])
    for column in ("heat_J", "max_temperature_K"):
        assert abs(at(faster, column) / at(fast, column) - 1) < 0.05, column


@pytest.mark.slow  # 37 s: the suite's time budget; the friction-limit gradient test stays in the default suite
def test_gradients_through_the_thermal_coupling():
    """d(heat content, hottest temperature) / d(conductivity, heat partition, yield A, friction
    FS) after 30 steps of drilling (the tip 50 um deep from the start, kernel updates every 15
    steps): jvp against central differences in float64, 1e-5 (measured 1e-8)."""
    scene = small_drill()
    scene["tool"]["origin"] = [0, 0, -0.05e-3]
    p = setup(scene)
    base = run_params(p)
    names = ("material.conductivity", "tool.heat_partition", "material.A", "tool.FS")
    x0 = np.array([16.2, 0.5, 205e6, 0.3])

    def outputs(x):
        params = with_values(base, dict(zip(names, x)), "johnson_cook")
        state, rec = simulate(p, params, n_steps=30)
        T = state.history["T"]
        return jnp.stack([rec["heat_J"][-1], jnp.sum(T * jax.nn.softmax(T))])

    # relative step 1e-5: at 1e-4 the difference of the plastic heat crosses kinks of the
    # piecewise-smooth yield (a particle yielding a step earlier): 2e-4 off for A
    assert_relative_jvps_match_central_differences(jax.jit(outputs), x0, names, step=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- scene checks

def test_thermal_scenes_are_validated():
    with pytest.raises(SceneError, match="johnson_cook"):
        setup({**bar(2 * H, [], 1.0, 1e5), "material": {"model": "elastic"}})
    with pytest.raises(SceneError, match="h > 0"):
        setup(bar(2 * H, [{"set": {"all": True}, "kind": "convection"}], 1.0, 1e5))
    with pytest.raises(SceneError, match="thermal.enabled = false"):
        setup({**bar(2 * H, [{"set": {"all": True}}], 1.0, 1e5), "thermal": {"enabled": False}})
    with pytest.raises(SceneError, match="stable step"):
        setup(bar(6 * H, [], 1.0, 1e7, substeps=1))
    inner = {"box": [[1e-3, 1e-3, 1e-3], [2e-3, 2e-3, 2e-3]]}
    scene = bar(3 * H, [{"set": inner, "kind": "convection", "h": 10.0}], 1.0, 1e5)
    with pytest.raises(SceneError, match="surface"):
        setup(scene)


@pytest.mark.slow
def test_an_interrupted_thermal_run_resumes_to_the_same_temperatures(tmp_path, monkeypatch):
    """Stopped by SIGTERM after its second chunk, the conduction run resumes from its checkpoint
    (temperatures and the heat ledger in it) to the uninterrupted history, and its resolved
    scene.toml (with the [[thermal_bc]] table) sets it up again."""
    import signal

    from spg_fixtures import signal_at_chunk

    overrides = ["output.chunk_steps=60", "output.checkpoint_chunks=2", "time.end_time=3.0"]
    whole = run(setup("conduction", overrides=overrides), progress=False)
    signal_at_chunk(monkeypatch, 2, signal.SIGTERM)
    out = tmp_path / "run"
    assert run(setup("conduction", overrides=overrides), out, progress=False).summary["status"] == "interrupted"
    monkeypatch.undo()
    resumed = run(setup(out / "scene.toml"), out, progress=False, mode="resume")
    assert resumed.summary["status"] == "completed"
    for column in ("heat_J", "boundary_heat_J", "T_z3mm_K", "max_temperature_K"):
        np.testing.assert_allclose(resumed.history[column], whole.history[column], rtol=1e-12, err_msg=column)
    np.testing.assert_array_equal(np.asarray(resumed.state.history["T"]), np.asarray(whole.state.history["T"]))


def test_friction_limit_follows_the_softening_and_has_gradients():
    """With tool.VC the friction force on a particle is at most VC V^(2/3) (1 - T*^m): a hot
    contact carries less shear. One drilling step's friction power, with the limit active at the
    particle in contact: jvp in VC and in T_melt (through the thermal factor) against central
    differences, float64, 1e-6."""
    from spg_jax.integrate import friction_limit, make_step
    from spg_jax.problem import make_static
    from spg_jax.materials import thermal_factor

    scene = small_drill()
    scene["tool"]["origin"] = [0, 0, -0.05e-3]
    scene["tool"]["VC"] = 40e6
    p = setup(scene)
    static, base = make_static(p), run_params(p)
    state, _ = simulate(p, base, n_steps=30)
    limit = np.asarray(friction_limit(p.model, static, base, state))
    factor = np.asarray(thermal_factor(base.material, state.history["T"]))
    np.testing.assert_allclose(limit, 40e6 * np.asarray(static.volume) ** (2 / 3) * factor, rtol=1e-14)
    assert factor.min() < 1.0  # the contact is above room temperature: the factor acts
    step = make_step(p.model)
    names = ("tool.VC", "material.T_melt")

    def power(x):
        params = with_values(base, dict(zip(names, x)), "johnson_cook")
        return step(static, params, state)[1]["friction_power_W"]

    f = jax.jit(power)
    x0 = np.array([40e6, 1673.0])
    for i in range(2):
        e = np.zeros(2)
        e[i] = x0[i]
        _, tangent = jax.jvp(f, (jnp.asarray(x0),), (jnp.asarray(e),))
        fd = (f(jnp.asarray(x0 + 1e-6 * e)) - f(jnp.asarray(x0 - 1e-6 * e))) / 2e-6
        assert abs(float(tangent)) > 0, names[i]
        np.testing.assert_allclose(float(tangent), float(fd), rtol=1e-6, err_msg=names[i])


def _flat_tool(path, radius=1.0e-3, height=1.0e-3, sides=24):
    """A closed prism of ``sides`` sides (radius, height; m) written as STL: the tool frame's flat
    face at z = 0, the axis +z."""
    import meshio

    t = 2.0 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros(sides)], 1)
    pts = np.concatenate([ring, ring + [0.0, 0.0, height], [[0.0, 0.0, 0.0], [0.0, 0.0, height]]])
    b, c = 2 * sides, 2 * sides + 1
    tris = []
    for i in range(sides):
        j = (i + 1) % sides
        tris += [[b, j, i], [c, sides + i, sides + j], [i, j, sides + j], [i, sides + j, sides + i]]
    meshio.write_points_cells(path, pts, [("triangle", np.asarray(tris))])
    return path


def test_a_block_under_a_spinning_flat_tool_heats_by_mu_n_v_times_the_partition(tmp_path):
    """The top face of a held block (2 x 2 x 2 particles, 0.5 mm) under a flat tool that spins
    at 3000 rad/s and presses down: every particle in contact sits at R = 0.35 mm from the axis,
    so it slides at v = omega R, and the face's normal force is the thrust N. The workpiece's
    friction heat is then heat_partition x mu x N x v, summed over the steps: within 1e-6, the
    regularized Coulomb law's mu N v / sqrt(1 + (v_eps / v)^2) being 4.4e-7 below it at v_eps
    1e-3 m/s, and equal to that to round-off (the particles are at rest: all the friction power
    is dissipated)."""
    h, omega, mu, partition = 0.5e-3, 3000.0, 0.3, 0.4
    scene = {
        "name": "spun_block",
        "geometry": {"shape": "box", "lo": [-h / 2, -h / 2, -h], "hi": [h / 2, h / 2, 0.0], "spacing": h},
        "material": {"model": "johnson_cook", "library": "aisi304_m2"},
        "spg": {"total_lagrangian": True},
        "time": {"end_time": 2.0e-6},
        "bc": [{"name": "held", "set": {"all": True}, "fixed": ["x", "y", "z"]}],
        "tool": {"enabled": True, "shape": "mesh", "path": str(_flat_tool(tmp_path / "flat.stl")),
                 "origin": [0.0, 0.0, 5.0e-6], "rpm": omega * 60.0 / (2.0 * np.pi), "feed": 10.0, "FS": mu, "FD": mu,
                 "heat_partition": partition, "v_eps": 1.0e-3},
        "thermal": {"enabled": True},
        "output": {"frames": 1},
    }
    res = run(setup(scene), progress=False, write_frames=False)
    h_ = res.history
    assert h_["contact_particles"].max() == 4 and h_["thrust_N"].max() > 0
    dt = np.diff(np.concatenate([[0.0], h_["time_s"]]))
    v = omega * np.hypot(h / 2, h / 2)  # m/s
    expected = partition * mu * np.cumsum(h_["thrust_N"] * v * dt)
    np.testing.assert_allclose(h_["friction_heat_J"], expected, rtol=1e-6, atol=1e-6 * expected[-1])
    regularized = expected / np.sqrt(1.0 + (1.0e-3 / v) ** 2)
    np.testing.assert_allclose(h_["friction_heat_J"], regularized, rtol=1e-9, atol=1e-12 * expected[-1])
    assert expected[-1] > 0
