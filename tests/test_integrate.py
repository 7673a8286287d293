"""Explicit time loop: waves, vibration, objectivity, BCs, time step, conservation, gradients."""
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.analysis import bar_wave
from spg_jax.integrate import Model, advance, init_state, make_step
from spg_jax.scene import SceneError, load_scene
from spg_jax.runner import SimulationError, run, simulate
from spg_jax.integrate import masses
from spg_jax.parameters import with_values
from spg_jax.problem import make_static, material_params, run_params, setup
from spg_fixtures import assembled_stiffness, lam_mu

BLOCK = {
    "name": "block",
    "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [0.005, 0.005, 0.005], "spacing": 0.001},
    "material": {"model": "elastic", "density": 7800.0, "E": 2.0e11, "nu": 0.3},
    "spg": {"total_lagrangian": True},  # kernel updates are tested in test_kernel_update.py
    "time": {"end_time": 2.0e-6},
    "output": {"frames": 2},
}


def block_scene(**over):
    return load_scene(BLOCK, overrides=over)


@lru_cache(maxsize=None)
def bar_result(precision="f64"):
    problem = setup("bar_wave", precision=precision)
    return problem, run(problem, progress=False)


def test_bar_wave_speed_and_stress_jump():
    problem, res = bar_result()
    assert problem.particles.X[:, 0].max() / problem.scene["geometry"]["spacing"] + 1 <= 40  # <= 40 along
    m = bar_wave(problem.scene, res.history)
    # acceptance of the issue: speed within 2 %, stress jump within 3 % of rho c v
    assert abs(m["wave_speed_error"]) < 0.02, m
    assert abs(m["stress_jump_error"]) < 0.03, m
    # the pressure probe at the same station and window against rho c_P v (1 + nu) / (3 (1 - nu)):
    # the same plateau (lateral stresses nu / (1 - nu) sigma_xx in uniaxial strain), same 3 %
    assert abs(m["pressure_jump_error"]) < 0.03, m
    assert res.summary["energy_error"] < 0.02


def test_bar_wave_runs_in_float32():
    problem, res = bar_result("f32")
    assert res.state.x.dtype == jnp.float32
    m = bar_wave(problem.scene, res.history)
    # float32 round-off (1e-7 relative) is far below the discretization error of the f64 run
    _, ref = bar_result()
    m64 = bar_wave(problem.scene, ref.history)
    assert abs(m["wave_speed_m_s"] / m64["wave_speed_m_s"] - 1) < 1e-3
    assert abs(m["stress_jump_Pa"] / m64["stress_jump_Pa"] - 1) < 1e-3


@lru_cache(maxsize=None)
def cantilever_bar():
    """Fixed-free confined bar, 20 particles along x, first-mode initial velocity."""
    L = 0.038
    scene = load_scene("bar_wave", overrides={
        "geometry.hi": [L, 0.004, 0.004], "bc.0.velocity": ["free", "free", "free"], "bc.0.fixed": ["x"],
        "probe": [{"name": "tip_u_m", "set": {"plane": {"axis": "x", "value": L}}, "quantity": "displacement", "component": "x"}],
        "time.end_time": 1.0e-4, "output.frames": 1,
    })
    problem = setup(scene)
    X = problem.particles.X
    v0 = np.zeros_like(X)
    v0[:, 0] = 0.1 * np.sin(np.pi * X[:, 0] / (2 * L))
    return problem, L, v0


def test_free_vibration_frequency_and_energy_drift():
    problem, L, v0 = cantilever_bar()
    m = problem.scene["material"]
    lam, mu = lam_mu(m["E"], m["nu"])
    c = np.sqrt((lam + 2 * mu) / m["density"])
    f_exact = c / (4 * L)  # fixed-free rod in uniaxial strain
    n_steps = int(10.5 / f_exact / problem.dt)
    state, rec = simulate(problem, None, jnp.asarray(v0), n_steps)
    t = np.asarray(rec["time_s"])
    u = np.asarray(rec["tip_u_m"])
    s = np.sign(u[1:])
    ups = np.flatnonzero((np.sign(u[:-1]) < 0) & (s > 0))  # upward zero crossings
    tz = t[ups] - u[ups] * (t[ups + 1] - t[ups]) / (u[ups + 1] - u[ups])
    f_num = (len(tz) - 1) / (tz[-1] - tz[0])
    assert len(tz) >= 9
    assert abs(f_num / f_exact - 1) < 0.03, (f_num, f_exact)
    # every recorded energy is at t^{n+1/2} (the kinetic one from the half-step velocity, the
    # stored ones averaged between t^n and t^{n+1}), so their sum is consistent as recorded
    e = np.asarray(rec["kinetic_energy_J"]) + np.asarray(rec["internal_energy_J"]) + np.asarray(rec["stabilization_energy_J"])
    # no damping: the total drifts less than 1 % over 10 periods (central difference is symplectic)
    assert np.abs(e - e[0]).max() < 0.01 * e[0]


def test_clamped_boundary_holds():
    """Clamped coefficients stay exactly put; the RK field there stays within 1 % of the peak."""
    problem, L, v0 = cantilever_bar()
    state, rec = simulate(problem, None, jnp.asarray(v0), 300)
    clamp = problem.ctx_arrays["members"]["piston"]
    u = np.asarray(state.x - state.x_ref)
    assert np.abs(u[clamp, 0]).max() == 0.0
    from spg_jax.smoothing import smooth

    u_bar = np.asarray(smooth(problem.ops, jnp.asarray(u)))
    # the smoothed field is not interpolating: its value at the clamp is O(a^2 u'') (RK
    # reproduces the linear part exactly); 1 % of the peak displacement bounds it here
    assert np.abs(u_bar[clamp, 0]).max() < 0.01 * np.abs(u[:, 0]).max()


def test_a_velocity_history_drives_the_prescribed_face():
    """bc.curve shapes a prescribed velocity in physical time: the block's top face moves at
    1 m/s x a factor that rises 0 -> 1 over 1 us and falls to -0.5 at 2 us, held after; at
    time_scale 2 the model moves twice as fast over half the time. Its displacement probe is
    the exact integral of the history, but for the steps across the two kinks (midpoint
    velocities: within the slope's jump x dt^2 / 8 each, 2e-10 m against 2.5e-7 m here). The
    declared bc velocity stays a run parameter: d(final displacement)/d(bc.0.velocity.z) by jvp
    through the chunk equals the central difference (float64)."""
    top = {"plane": {"axis": "z", "value": 0.005}}
    scene = block_scene(**{
        "time.time_scale": 2.0, "time.end_time": 3.0e-6, "time.dt": 1.0e-8,
        "bc": [{"name": "top", "set": top, "velocity": ["free", "free", 1.0],
                "curve": [[0.0, 0.0], [1.0e-6, 1.0], [2.0e-6, -0.5]]},
               {"name": "base", "set": {"plane": {"axis": "z", "value": 0.0}}, "fixed": ["x", "y", "z"]}],
        "probe": [{"name": "top_uz_m", "set": top, "quantity": "displacement", "component": "z"}]})
    res = run(setup(scene), progress=False, write_frames=False)
    t, u = res.history["time_s"], res.history["top_uz_m"]  # physical time
    exact = np.where(t < 1e-6, t ** 2 / 2e-6,
                     np.where(t < 2e-6, 0.5e-6 + (t - 1e-6) - 0.75 * (t - 1e-6) ** 2 / 1e-6,
                              0.5e-6 + 0.25e-6 - 0.5 * (t - 2e-6)))
    dt = t[1] - t[0]  # physical s per step
    kinks = (1.0 + 1.5 + 1.5) / 1e-6  # m/s^2: the jumps of the slope at 0, 1 and 2 us
    np.testing.assert_allclose(u, exact, rtol=0, atol=kinks * dt ** 2 / 8)
    assert t[-1] == pytest.approx(3.0e-6, rel=1e-12) and res.summary["status"] == "completed"
    from spg_jax.integrate import run_chunk
    from spg_jax.problem import initial_state

    problem = setup(scene)
    static, params = make_static(problem), run_params(problem)
    state0 = initial_state(problem, params)

    @jax.jit
    def final(v):
        _, rec = run_chunk(problem.model, static, with_values(params, {"bc.0.velocity.z": v}, "elastic"), state0,
                           problem.n_steps)
        return rec["top_uz_m"][-1]

    v0 = jnp.asarray(1.0)
    _, tangent = jax.jvp(final, (v0,), (jnp.ones_like(v0),))
    # the face's displacement is linear in the velocity (no truncation error), and it is a
    # difference of positions near 5 mm, whose round-off (~1e-18 m a step) a 1e-2 step keeps
    # below 1e-7 of the central difference
    fd = (final(v0 * (1 + 1e-2)) - final(v0 * (1 - 1e-2))) / 2e-2
    assert abs(float(tangent)) > 0
    np.testing.assert_allclose(float(tangent), float(fd), rtol=1e-6)


def test_free_flight_conserves_momentum():
    problem = setup(block_scene())
    rng = np.random.default_rng(0)
    v0 = jnp.asarray(rng.standard_normal((problem.n, 3)))
    params = material_params(problem.scene, jnp.float64)
    static, prm = make_static(problem), run_params(problem)
    step = jax.jit(make_step(problem.model))
    s = init_state(problem.model, jnp.asarray(problem.particles.X), v0, params)
    m = np.asarray(masses(static, prm))[:, None]
    p0 = (m * np.asarray(s.v)).sum(0)
    L0 = np.cross(np.asarray(s.x), m * np.asarray(s.v)).sum(0)  # mixed x^n x v^{n+1/2}: exact for leapfrog
    for _ in range(50):
        x_before = np.asarray(s.x)
        s, _ = step(static, prm, s)
    p = (m * np.asarray(s.v)).sum(0)
    L = np.cross(x_before, m * np.asarray(s.v)).sum(0)
    scale = (m * np.abs(np.asarray(s.v))).sum()
    assert np.abs(p - p0).max() < 1e-12 * scale
    assert np.abs(L - L0).max() < 1e-12 * scale * 0.005
    assert float(jnp.abs(s.sigma).max()) > 0  # the run did deform the block


def test_kinematic_wall_stops_the_face_and_balances_momentum():
    """Oblique impact of an elastic block on the kinematic wall (``wall.method = "kinematic"``).

    Conservation laws, to round-off (1e-12 of the momentum scale): the wall is frictionless, so
    the tangential momentum is that of the start; the normal momentum changes by exactly the
    impulse the wall reports (sum of wall_force_N x dt). No particle ends a step behind the wall
    (1e-12 of the block size), the wall never pulls (force >= 0), and the impact creates no
    energy (kinetic + internal never exceeds the initial kinetic energy).
    """
    problem = setup(block_scene(**{"wall.enabled": True, "wall.method": "kinematic"}))
    assert problem.model.wall == "kinematic"
    params = material_params(problem.scene, jnp.float64)
    static, prm = make_static(problem), run_params(problem)
    step = jax.jit(make_step(problem.model))
    v0 = jnp.zeros((problem.n, 3)).at[:, 0].set(3.0).at[:, 2].set(-50.0)
    s = init_state(problem.model, jnp.asarray(problem.particles.X), v0, params)
    m = np.asarray(masses(static, prm))[:, None]
    p0 = (m * np.asarray(s.v)).sum(0)
    ke0 = 0.5 * float((m * np.asarray(s.v) ** 2).sum())
    impulse, z_min, f_min, energy_max = 0.0, np.inf, np.inf, 0.0
    for _ in range(60):
        s, rec = step(static, prm, s)
        impulse += float(rec["wall_force_N"]) * problem.dt
        z_min, f_min = min(z_min, float(s.x[:, 2].min())), min(f_min, float(rec["wall_force_N"]))
        energy_max = max(energy_max, float(rec["kinetic_energy_J"] + rec["internal_energy_J"]))
    p = (m * np.asarray(s.v)).sum(0)
    scale = float((m * np.abs(np.asarray(v0))).sum())
    assert impulse > 0.1 * scale  # the block did hit the wall
    assert abs(p[0] - p0[0]) < 1e-12 * scale and abs(p[1] - p0[1]) < 1e-12 * scale
    assert abs((p[2] - p0[2]) - impulse) < 1e-12 * scale
    assert z_min > -1e-12 * 0.005 and f_min >= 0.0
    assert energy_max <= ke0 * (1 + 1e-12)


def test_rigid_rotation_is_objective():
    """Prescribed rigid rotation by 120 degrees: zero stress stays zero, a pre-stress co-rotates."""
    problem = setup(block_scene())
    params = material_params(problem.scene, jnp.float64)
    static, prm = make_static(problem), run_params(problem)
    model = problem.model
    X = jnp.asarray(problem.particles.X)
    c = X.mean(0)
    n_steps = 240
    theta = 2 * np.pi / 3 / n_steps

    def rot(a):
        return jnp.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])

    pre = jnp.diag(jnp.array([1e8, -5e7, 2e7]))
    s0 = init_state(model, X, jnp.zeros_like(X), params)
    s_pre = s0.__class__(**{**s0.__dict__, "sigma": jnp.broadcast_to(pre, s0.sigma.shape)})
    adv = jax.jit(lambda s, v: advance(model, static, prm, s, v, jnp.zeros_like(v))[0])
    for k in range(n_steps):
        target = (X - c) @ rot((k + 1) * theta).T + c
        s0 = adv(s0, (target - s0.x) / static.dt)
        s_pre = adv(s_pre, (target - s_pre.x) / static.dt)
    assert float(jnp.abs(s0.sigma).max()) < 1e-6 * 1e8  # Pa: round-off of a 2e11 Pa modulus
    R = rot(2 * np.pi / 3)
    np.testing.assert_allclose(np.asarray(s_pre.sigma), np.broadcast_to(R @ pre @ R.T, s_pre.sigma.shape), atol=1e-4 * 1e8)


def test_time_step_estimate_below_exact_and_overstep_detected():
    scene = block_scene(**{"bc": [{"name": "push", "set": {"plane": {"axis": "x", "value": 0.0}}, "velocity": [1.0, "free", "free"]}]})
    problem = setup(scene)
    m = scene["material"]
    lam, mu = lam_mu(m["E"], m["nu"])
    K = assembled_stiffness(problem.ops, lam, mu, problem.particles.volume)
    free = ~problem.ctx_arrays["bc_mask"].reshape(-1)
    minv = 1 / np.sqrt(np.repeat(problem.base_mass, 3))[free]
    w2 = np.linalg.eigvalsh(minv[:, None] * K[np.ix_(free, free)] * minv[None, :]).max()
    dt_exact = 2 / np.sqrt(w2)
    assert problem.dt <= dt_exact
    assert problem.dt_critical == pytest.approx(dt_exact, rel=0.05)  # power iteration is close
    over = setup({**scene, "time": {**scene["time"], "dt": 1.05 * dt_exact, "end_time": 400 * dt_exact}}, check_dt=False)
    with pytest.raises(SimulationError, match="unstable"):
        run(over, progress=False)
    with pytest.raises(SceneError, match="exceeds the critical time step"):
        setup({**scene, "time": {**scene["time"], "dt": 1.05 * problem.dt_critical}})


def test_mass_scaling_reaches_target_and_reports_added_mass():
    problem = setup(block_scene())
    target = 2.0 * problem.dt
    scaled = setup(block_scene(**{"time.mass_scaling_dt": target}))
    assert scaled.dt == pytest.approx(target, rel=1e-6) or scaled.dt <= target
    assert 0.9 * scaled.dt_critical >= target * (1 - 1e-9)
    frac = scaled.added_mass.sum() / scaled.base_mass.sum()
    assert frac > 0.5  # doubling dt needs roughly 4x the stiffest particles' mass
    res = run(scaled, progress=False)
    assert res.summary["added_mass_fraction_by_part"]["part_0"] == pytest.approx(frac)
    assert res.summary["status"] == "completed"


def test_gradients_match_finite_differences():
    """d(output)/dE, d(output)/d(initial.velocity.y) and d(output)/d(bc.0.velocity.x) (the
    declared run parameters, ``parameters.with_values``) of a short elastic run against central
    differences."""
    scene = block_scene(**{"bc": [{"name": "push", "set": {"plane": {"axis": "x", "value": 0.0}}, "velocity": [1.0, "free", "free"]}]})
    problem = setup(scene)
    base = run_params(problem)
    far = problem.particles.X[:, 0] > 0.004

    def output(E, v_scale, push):
        p = with_values(base, {"material.E": E, "initial.velocity.y": v_scale, "bc.0.velocity.x": push}, "elastic")
        state, rec = simulate(problem, p, None, 60)
        return jnp.sum(jnp.where(far[:, None], state.x - state.x_ref, 0.0)[:, 0]) + jnp.sum(rec["kinetic_energy_J"])

    E0, s0, b0 = 2.0e11, 0.3, 1.0
    gE, gs, gb = jax.grad(output, argnums=(0, 1, 2))(E0, s0, b0)
    hE, hs, hb = 1e-4 * E0, 1e-4, 1e-4
    fdE = (output(E0 + hE, s0, b0) - output(E0 - hE, s0, b0)) / (2 * hE)
    fds = (output(E0, s0 + hs, b0) - output(E0, s0 - hs, b0)) / (2 * hs)
    fdb = (output(E0, s0, b0 + hb) - output(E0, s0, b0 - hb)) / (2 * hb)
    # central differences: truncation O(h^2) ~ 1e-8 relative, round-off ~1e-16/1e-4
    assert float(gE) == pytest.approx(float(fdE), rel=1e-5)
    assert float(gs) == pytest.approx(float(fds), rel=1e-5)
    assert float(gb) == pytest.approx(float(fdb), rel=1e-5) and abs(float(gb)) > 0


def test_step_compiles_only_declared_components():
    """A scene without prescribed motion does not trace the BC code; elastic traces no JC."""
    problem = setup(block_scene())
    params = material_params(problem.scene, jnp.float64)
    static, prm = make_static(problem), run_params(problem)
    s = init_state(problem.model, jnp.asarray(problem.particles.X), jnp.zeros((problem.n, 3)), params)

    def primitives(jaxpr, found):
        for e in jaxpr.eqns:
            found.add(e.primitive.name)
            for v in e.params.values():  # nested jit / scan / cond bodies
                for sub in v if isinstance(v, (list, tuple)) else [v]:
                    if hasattr(sub, "eqns"):
                        primitives(sub, found)
                    elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                        primitives(sub.jaxpr, found)
        return found

    def eqns(model, prm=prm, st=s):
        jaxpr = jax.make_jaxpr(lambda c, p, st: make_step(model)(c, p, st))(static, prm, st).jaxpr
        return len(jaxpr.eqns), primitives(jaxpr, set())

    n_free, prims_free = eqns(Model())
    n_bc, _ = eqns(Model(prescribed_motion=True))
    n_wall, _ = eqns(Model(wall="penalty"))
    assert n_bc > n_free and n_wall > n_free
    # Johnson-Cook's rate term (log) and Newton loop (a fixed-count scan) are not in the
    # elastic step ...
    assert "log" not in prims_free and "scan" not in prims_free
    # ... but are in the Johnson-Cook one
    from spg_jax.materials import JohnsonCookOptions
    from spg_jax.materials.library import load_material, make_params

    jc = make_params(load_material("copper_taylor_bilinear"), jnp.float64)
    jc_model = Model(material="johnson_cook", jc_options=JohnsonCookOptions())
    jc_state = init_state(jc_model, s.x, s.v, jc)
    _, prims_jc = eqns(jc_model, run_params(problem, jc), jc_state)
    assert {"log", "scan"} <= prims_jc


@pytest.mark.slow  # ~20 s; the Taylor bar's band is checked by the deck and FE tests and test_tradeoff
def test_taylor_bar_coarse_trend_and_mass():
    """Coarse Taylor bar (quick preset): the bar shortens, the face mushrooms, mass is exact,
    the face stays on the wall and the face's reactions balance the momentum.

    The coarse run is far from converged (3 particles per radius); the acceptance band of
    the reference band (docs/references.md) is checked by the benchmark at finer spacing. Here: the trend, plastic flow,
    the energy balance (kinetic + internal + stabilization - contact work, 2 % of the impact
    energy) and mass.
    """
    from spg_jax.analysis import taylor_bar

    problem = setup("taylor_bar", preset="quick", overrides={"output.frames": 1})
    res = run(problem, progress=False)
    m = taylor_bar(problem.scene, res.history)
    # 3 particles per radius is far from converged: accept 5 % around the reference
    # (7.23 mm, 21.43 mm); the acceptance band itself is checked by the slow test and benchmark
    assert 0.95 * 21.43 < m["final_length_mm"] < 1.05 * 21.43
    assert 0.95 * 7.23 < m["final_radius_mm"] < 1.05 * 7.23
    assert m["max_eps_p"] > 1.0
    assert res.summary["energy_error"] < 0.02
    assert res.summary["mass_kg"] == pytest.approx(8930.0 * problem.particles.volume.sum(), rel=1e-12)
    # the cylinder's mass (geometry.curved_volume), not the inscribed polygon's
    assert res.summary["mass_kg"] == pytest.approx(8930.0 * np.pi * 3.2e-3**2 * 32.4e-3, rel=1e-12)
    # the shared-yield stabilization keeps every particle within reach of its kernel neighbours
    # (with the tangent-scaled one 2 particles slid through their neighbours at this spacing,
    # docs/benchmarks.md)
    assert problem.scene["spg"]["plastic_stabilization"] == "shared_yield"
    assert res.summary["separated_particles"] == 0
    # adaptive step: it shrank with the compression and the run ends exactly at 80 us
    assert res.summary["physical_end_time_s"] == pytest.approx(80e-6, rel=1e-9)
    assert res.summary["model_dt_min_s"] < 0.8 * res.summary["model_dt_s"]
    length = res.history["top_z_m"] - res.history["bottom_z_m"]
    t = res.history["time_s"]
    at = lambda t_us: length[np.searchsorted(t, t_us * 1e-6)]
    # shortening slows down but continues (elastic waves add ~0.1 mm wiggles on top)
    assert 32.4e-3 > at(10) > at(20) > at(40) > length[-1] - 1e-4
    # the 12 us check point of the references (docs/benchmarks.md): the face has spread part of the way, and the impact
    # end is in compression below the uniaxial-strain shock pressure rho c_P v of the contact
    lam, mu = lam_mu(117e9, 0.35)
    shock = 8930.0 * np.sqrt((lam + 2 * mu) / 8930.0) * 227.0
    assert 3.2 < m["radius_at_12us_mm"] < m["final_radius_mm"]
    assert 0.0 < m["impact_end_peak_pressure_at_12us_GPa"] * 1e9 < shock
    # the roller on the impact face (the FE references' wall): the face stays on the plane, and
    # the wall's push plus the roller's pull is the impulse that took the bar's momentum
    on_face = np.abs(problem.particles.X[:, 2]) < 1e-9
    assert np.max(np.abs(np.asarray(res.state.x)[on_face, 2])) < 1e-12
    assert np.min(res.history["roller_force_N"]) < 0.0  # it held the face where the wall would let go
    # (the forces act over the velocity interval dt_v = (dt^{n-1/2} + dt^{n+1/2}) / 2, the first
    # step's is dt; internal forces sum to zero, so the balance is exact to rounding)
    dt = np.diff(np.concatenate([[0.0], t]))
    active = dt > 0  # records after the end time are steps that did nothing
    dt = dt[active]
    dt_v = np.concatenate([dt[:1], 0.5 * (dt[1:] + dt[:-1])])
    impulse = np.sum((res.history["wall_force_N"] + res.history["roller_force_N"])[active] * dt_v)
    mass = problem.base_mass + problem.added_mass
    momentum_lost = float(np.sum(mass) * 227.0 + np.sum(mass * np.asarray(res.state.v)[:, 2]))
    assert impulse == pytest.approx(momentum_lost, rel=1e-9)


def test_min_singular_value_closed_form():
    from spg_jax.integrate import min_singular_value

    rng = np.random.default_rng(4)
    F = np.eye(3) + 0.4 * rng.standard_normal((50, 3, 3))
    F[0] = np.eye(3)  # isotropic branch
    F[1] = np.diag([0.5, 1.2, 1.2])  # repeated singular values
    expected = np.linalg.svd(F, compute_uv=False).min()
    # closed-form eigenvalues of F^T F: relative accuracy ~1e-8 near repeated roots (arccos)
    assert float(min_singular_value(jnp.asarray(F))) == pytest.approx(expected, rel=1e-7)
    assert float(min_singular_value(jnp.asarray(F[:2]))) == pytest.approx(0.5, rel=1e-7)


def test_stabilization_scale_follows_the_material_tangent():
    """Elastic step: no scaling; plastic step: H / (3G + H) with H the hardening slope."""
    from spg_jax.integrate import material_update
    from spg_jax.materials import JohnsonCookOptions
    from spg_jax.materials.library import load_material, make_params

    p = make_params(load_material("copper_taylor_bilinear"), jnp.float64)  # H = B = 100 MPa
    model = Model(material="johnson_cook", jc_options=JohnsonCookOptions())
    hist = {"eps_p": jnp.zeros(2)}
    shear = jnp.zeros((2, 3, 3)).at[:, 0, 1].set(1.0).at[:, 1, 0].set(1.0)
    d_eps = jnp.stack([1e-5 * shear[0], 1e-2 * shear[1]])  # elastic, plastic
    _, new, scale = material_update(model, p, jnp.zeros((2, 3, 3)), hist, d_eps, 0 * d_eps, 1e-8, 1.0)
    G = float(p.shear_modulus)
    assert float(new["eps_p"][0]) == 0.0 and float(new["eps_p"][1]) > 0.0
    np.testing.assert_allclose(np.asarray(scale), [1.0, 100e6 / (3 * G + 100e6)], rtol=1e-10)
    _, _, none = material_update(Model(), p, jnp.zeros((2, 3, 3)), {}, d_eps, 0 * d_eps, 1e-8, 1.0)
    assert none is None


def test_shared_yield_stabilization_returns_the_force_with_the_stress():
    """plastic_stabilization = "shared_yield": the stabilization shear tau = |q| / sqrt(V kappa_geo)
    (equal energies 1/2 kappa |r|^2 = tau^2 V / 2G) enters the particle's return mapping. A
    particle in plastic shear flow with a small trial tau returns it in the stress's proportion;
    an elastic one keeps factor 1; without a stabilization (kappa_geo = 0) tau is 0."""
    from spg_jax.integrate import material_update, stabilization_shear_sq
    from spg_jax.materials import JohnsonCookOptions
    from spg_jax.materials.library import load_material, make_params
    from spg_jax.smoothing import SPGOperators

    p = make_params(load_material("copper_taylor_bilinear"), jnp.float64)
    model = Model(material="johnson_cook", jc_options=JohnsonCookOptions(), plastic_stabilization="shared_yield")
    ops = SPGOperators(P=None, D=None, T=None, volume=jnp.asarray([2.0, 2.0, 2.0]), kappa_geo=jnp.asarray([0.5, 0.5, 0.0]),
                       degenerate=None, weight=None)
    q = jnp.asarray([[3.0, 0.0, 4.0], [0.0, 1.0, 0.0], [5.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(stabilization_shear_sq(ops, q)), [25.0, 1.0, 0.0], rtol=1e-15)
    shear = jnp.zeros((2, 3, 3)).at[:, 0, 1].set(1.0).at[:, 1, 0].set(1.0)
    d_eps = jnp.stack([1e-5 * shear[0], 1e-2 * shear[1]])  # elastic, plastic
    tau_sq = jnp.full(2, (1e6) ** 2)  # 1 MPa, far below the 231 MPa shear yield stress
    sigma, new, factor = material_update(model, p, jnp.zeros((2, 3, 3)), {"eps_p": jnp.zeros(2)}, d_eps,
                                         0 * d_eps, 1e-8, 1.0, tau_sq)
    factor = np.asarray(factor)
    assert factor[0] == 1.0 and float(new["eps_p"][0]) == 0.0
    # plastic: both scaled by the same factor, the shear stress to sigma_y(eps_p) / sqrt(3)
    s01 = float(sigma[1, 0, 1])
    G = float(p.shear_modulus)
    np.testing.assert_allclose(s01, factor[1] * 2 * G * 1e-2, rtol=1e-12)
    q_eq = np.sqrt(3 * s01**2 + 3 * factor[1] ** 2 * 1e12)
    np.testing.assert_allclose(q_eq, 400e6 + 100e6 * float(new["eps_p"][1]), rtol=1e-10)


@pytest.mark.slow
def test_taylor_bar_in_acceptance_band():
    """docs/references.md band at 0.8 mm spacing (about a minute on 2 cores)."""
    from spg_jax.analysis import TAYLOR_BAND, taylor_bar

    problem = setup("taylor_bar", overrides={"geometry.spacing": 0.8e-3, "output.frames": 4})
    res = run(problem, progress=False, write_frames=False)
    m = taylor_bar(problem.scene, res.history)
    lo, hi = TAYLOR_BAND["final_radius_mm"]
    assert lo <= m["final_radius_mm"] <= hi
    lo, hi = TAYLOR_BAND["final_length_mm"]
    assert lo <= m["final_length_mm"] <= hi
    # energy balance: kinetic + internal + stabilization - contact work within 2 % of the impact energy
    assert res.summary["energy_error"] < 0.02


def test_heating_is_a_scene_switch():
    """With heating off no temperature is carried; on, plastic work heats the material."""
    piston = [{"name": "push", "set": {"plane": {"axis": "x", "value": 0.0}}, "velocity": [50.0, "free", "free"]}]
    base = {"material.model": "johnson_cook", "material.library": "copper_taylor_bilinear", "bc": piston}
    cold = run(setup(block_scene(**base)), progress=False)
    hot = run(setup(block_scene(**base, **{"material.heating": True})), progress=False)
    assert "T" not in cold.state.history and "max_temperature_K" not in cold.history
    T = np.asarray(hot.state.history["T"])
    assert T.max() > 293.15 and T.min() >= 293.15 - 1e-9
    # heated particles are the plastic ones: dT = beta q d(eps_p) / (rho cp) > 0 only there
    eps = np.asarray(hot.state.history["eps_p"])
    assert np.all((T > 293.15 + 1e-9) == (eps > 0))


@pytest.mark.parametrize("stabilization, wall", [  # the third combination: slow, for the suite's time
    ("shared_yield", "kinematic"),
    *(pytest.param(*c, marks=pytest.mark.slow) for c in (("tangent", "penalty"), ("shared_yield", "penalty")))])
def test_gradients_through_plasticity_and_wall_contact(stabilization, wall):
    """d(output)/dA and d(output)/d(impact speed) of a short Johnson–Cook impact on the wall.

    Covers the radial return, the plastic stabilization (tangent-scaled, or returned with the
    stress) and the wall (penalty, or the kinematic constraint) inside the scan. The output is
    piecewise smooth (elastic/plastic and contact switches); a relative FD step of 1e-6 stays
    inside one smooth piece, and 1e-4 relative bounds its truncation and round-off.
    """
    scene = block_scene(**{
        "material.model": "johnson_cook", "material.library": "copper_taylor_bilinear",
        "wall.enabled": True, "wall.point": [0.0, 0.0, 0.0], "wall.normal": [0.0, 0.0, 1.0],
        "spg.plastic_stabilization": stabilization, "wall.method": wall,
    })
    problem = setup(scene)
    base = material_params(problem.scene, jnp.float64)

    def output(A, speed):
        p = run_params(problem, base.__class__(**{**base.__dict__, "A": A}))
        v0 = jnp.zeros((problem.n, 3)).at[:, 2].set(-speed)
        state, rec = simulate(problem, p, v0, 40)
        return jnp.sum(state.x[:, 2] - state.x_ref[:, 2]) + 1e-3 * jnp.sum(rec["wall_force_N"])

    A0, s0 = 4.0e8, 60.0
    gA, gs = jax.grad(output, argnums=(0, 1))(A0, s0)
    hA, hs = 1e-6 * A0, 1e-6 * s0
    fdA = (output(A0 + hA, s0) - output(A0 - hA, s0)) / (2 * hA)
    fds = (output(A0, s0 + hs) - output(A0, s0 - hs)) / (2 * hs)
    assert float(jnp.max(simulate(problem, run_params(problem, base), jnp.zeros((problem.n, 3)).at[:, 2].set(-s0), 40)[0].history["eps_p"])) > 0
    assert float(gA) == pytest.approx(float(fdA), rel=1e-4)
    assert float(gs) == pytest.approx(float(fds), rel=1e-4)


def test_gradients_with_respect_to_the_penalty_wall_parameters():
    """d(output)/d(wall.alpha) and d(output)/d(wall.damping) of a short elastic impact on the
    penalty wall (``RunParams.wall``, as the calibration forward sets them) against
    central differences. The output is piecewise smooth (contact switches); a relative FD step
    of 1e-6 stays inside one smooth piece, and 1e-4 relative bounds truncation and round-off."""
    import dataclasses

    from spg_jax.calibration.forward import WALL_FIELDS, fittable_fields
    from spg_jax.contact import WallParams
    from spg_jax.integrate import run_chunk
    from spg_jax.problem import initial_state

    scene = block_scene(**{"wall.enabled": True, "wall.point": [0.0, 0.0, 0.0], "wall.normal": [0.0, 0.0, 1.0]})
    assert set(WALL_FIELDS) <= set(fittable_fields(scene))
    problem = setup(scene)
    static, prm = make_static(problem), run_params(problem)
    state = initial_state(problem, prm, jnp.zeros((problem.n, 3)).at[:, 2].set(-20.0))

    def output(alpha, damping):
        s, rec = run_chunk(problem.model, static, dataclasses.replace(prm, wall=WallParams(alpha, damping)), state, 40)
        return jnp.sum(s.x[:, 2] - s.x_ref[:, 2]) + 1e-3 * jnp.sum(rec["wall_force_N"])

    a0, z0 = 0.1, 0.5
    ga, gz = jax.grad(output, argnums=(0, 1))(a0, z0)
    fda = (output(a0 * (1 + 1e-6), z0) - output(a0 * (1 - 1e-6), z0)) / (2e-6 * a0)
    fdz = (output(a0, z0 * (1 + 1e-6)) - output(a0, z0 * (1 - 1e-6))) / (2e-6 * z0)
    assert float(ga) != 0.0 and float(gz) != 0.0  # the wall is hit and both parameters act
    assert float(ga) == pytest.approx(float(fda), rel=1e-4)
    assert float(gz) == pytest.approx(float(fdz), rel=1e-4)


def test_float32_clock_reaches_the_end_time():
    """A float32 run's clock lands within a few ulps of the float64 end time (an
    adaptive Taylor bar in f32 used to stop with "time step collapsed" at t = 8e-05 of 8e-05 s);
    a float64 clock one step short of the end has not reached it."""
    from types import SimpleNamespace

    import numpy as np

    from spg_jax.runner import _reached

    f32 = SimpleNamespace(end_time=80e-6, dtype=np.float32)
    clock = float(np.float32(0.0) + np.sum(np.full(648, np.float32(80e-6 / 648)), dtype=np.float32))
    assert clock != 80e-6 and abs(clock / 80e-6 - 1) < 1e-5  # the float32 sum misses by round-off
    assert _reached(f32, clock)
    f64 = SimpleNamespace(end_time=80e-6, dtype=np.float64)
    assert not _reached(f64, 80e-6 * (1 - 1 / 648))
    assert _reached(f64, 80e-6)


def test_output_frames_do_not_change_an_adaptive_run():
    """The output settings only cut a run into chunks. An adaptive run keeps the step it chose
    whatever output.frames is (the set-up used to shorten it so that whole chunks landed on
    the end time: 1.3 % on the Taylor bar at 0.8 mm between frames 2 and 8, which moved its
    final length by 0.19 mm). The coarse Taylor bar to 15 us (its step shrinks to ~0.6 of the
    initial one) gives the same state to the bit with 1 and 3 frames."""
    import numpy as np

    states = []
    for frames in (1, 3):
        problem = setup("taylor_bar", preset="quick", overrides={"output.frames": frames, "time.end_time": 15e-6})
        res = run(problem, progress=False, write_frames=False)
        states.append((problem.dt, int(res.state.step), np.asarray(res.state.x), float(res.state.time)))
    (dt1, n1, x1, t1), (dt3, n3, x3, t3) = states
    assert dt1 == dt3 and n1 == n3 and t1 == pytest.approx(15e-6, rel=1e-12)
    assert res.summary["model_dt_min_s"] < 0.8 * dt3  # the step did adapt
    np.testing.assert_array_equal(x1, x3)


def test_step_ladder_rounds_down_by_at_most_one_level():
    """The adaptive step's ladder: levels 2^(-k/32), the largest at or below the factor (never
    above it, beyond the 1e-9-level tolerance that keeps round-off below 1 at 1), at most one
    level (2.2 %) below it, and locally constant, so a small parameter change moves no step."""
    from spg_jax.integrate import STEP_LEVELS, step_ladder

    f = np.concatenate([np.linspace(1e-3, 1.0, 20001), [1.0 - 1e-15, 0.5, 0.25]])
    q = np.asarray(step_ladder(jnp.asarray(f)))
    level = 2.0 ** (-1.0 / STEP_LEVELS)
    assert np.all(q <= f * (1 + 1e-9)) and np.all(q > f * level * (1 - 1e-12))
    k = np.log2(q) * STEP_LEVELS
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)  # on the ladder
    assert q[-3] == 1.0 and q[-2] == 0.5 and q[-1] == 0.25
    assert float(step_ladder(jnp.asarray(0.0))) == 0.0
    g = jax.grad(lambda x: step_ladder(x))(jnp.asarray(0.9))
    assert float(g) == 0.0  # piecewise constant
