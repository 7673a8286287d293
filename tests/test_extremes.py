"""Stability at the extremes: every scenario either runs stably (energy balance
within 5 %, every field finite, no mass lost) or stops with a message that names the cause.
The outcomes, with measured numbers, are tabulated in docs/stability.md.

Most scenarios use one small elastic block (6 x 6 x 6 particles at 1 mm, total-Lagrangian kernel)
pushed on its face x = 0 at 1 m/s for ``PUSH_TIME`` (15 us) and then held:
an impulsive start, which excites every mode of the lattice, followed by free vibration. All
block runs use the same chunk length (``CHUNK``), so that runs with the same model and array
shapes share one compiled chunk.

"The energy check" below is ``run``'s own: it raises SimulationError once |E_kin + E_int +
E_stab - E_0 - W_ext| exceeds output.energy_tolerance (default 0.05, the issue's 5 %) of the
energy scale, so a run that returns has passed it at every step; the tests also assert the
reported maximum.
"""
from __future__ import annotations

import copy
import math
import time
import warnings
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.integrate import advance, init_state, run_chunk
from spg_jax.scene import SceneError, load_scene
from spg_jax.integrate import masses
from spg_jax.problem import (check_tool_speed, initial_state, make_static, material_params, run_params, setup,
                             tool_sweep_per_step)
from spg_jax.runner import RunMonitor, RunResult, SimulationError, run
from spg_jax.status import CONTACT_UNRESOLVED
from spg_jax.summary import ScalingWarning, separated_particles
from spg_fixtures import assembled_stiffness, lam_mu

H = 1.0e-3  # m, lattice spacing of the block
E_STEEL, NU = 2.0e11, 0.3
ENERGY_TOL = 0.05  # the criterion, = output.energy_tolerance (the run's own check)
CHUNK = 100  # steps per jitted chunk of every block run (shared compilation)
PUSH_TIME = 15.0e-6  # s the face is pushed for (then held): ~100 automatic steps

BLOCK = {
    "name": "extreme_block",
    "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [5 * H, 5 * H, 5 * H], "spacing": H},
    "material": {"model": "elastic", "density": 7800.0, "E": E_STEEL, "nu": NU},
    "spg": {"total_lagrangian": True},
    "time": {"end_time": 2.0e-5},
    "bc": [],
    # the most compressive axial stress of any particle, every step (Pa)
    "probe": [{"name": "sxx_min_Pa", "set": {"all": True}, "quantity": "stress", "component": "xx", "reduce": "min"}],
    "output": {"frames": 0, "chunk_steps": CHUNK},
}


def push(stop: float = PUSH_TIME):
    """The face x = 0 pushed at 1 m/s until ``stop`` (s), then held (a 15 um pulse)."""
    return [{"name": "push", "set": {"plane": {"axis": "x", "value": 0.0}}, "velocity": [1.0, "free", "free"],
             "stop": stop}]


def block(**over) -> dict:
    raw = copy.deepcopy(BLOCK)
    raw["bc"] = push()
    return load_scene(raw, overrides=over)


def timed_run(problem):
    t0 = time.perf_counter()
    res = run(problem, progress=False, write_frames=False)
    return res, time.perf_counter() - t0


def assert_stable(res, label: str) -> float:
    """The verdict 'ran stably': completed, energy error <= 5 %, every state field and history
    column finite, no mass lost. Returns the energy error (and prints it for docs/stability.md)."""
    s, st = res.summary, res.state
    assert s["status"] == "completed"
    assert s["energy_error"] <= ENERGY_TOL
    for a in (st.x, st.v, st.sigma, st.F, st.q, *st.history.values()):
        assert np.all(np.isfinite(np.asarray(a))), label
    for k, v in res.history.items():
        assert np.all(np.isfinite(v)), (label, k)
    assert s["mass_error"] == 0.0
    print(f"\n[extremes] {label}: energy error {s['energy_error']:.3%}, {s['n_steps']} steps, "
          f"{s['n_particles']} particles, dt {s['model_dt_s']:.4g} s (critical {s['model_dt_critical_s']:.4g} s)")
    return s["energy_error"]


def monitored_run(problem, v0) -> RunResult:
    """``run`` from the initial velocity field v0 [N, 3] (m/s; a scene only has uniform ones):
    the same chunks and the same host checks (RunMonitor: non-finite values, energy balance), no
    kernel regrowth (not needed by these runs)."""
    static, params = make_static(problem), run_params(problem)
    state = initial_state(problem, params, jnp.asarray(v0, problem.dtype))
    monitor = RunMonitor(problem, masses(static, params), state)
    compiled = run_chunk.lower(problem.model, static, params, state, n_steps=problem.chunk_steps).compile()
    t0 = time.perf_counter()
    for _ in range(problem.n_steps // problem.chunk_steps):
        state, rec = compiled(static, params, state)
        monitor.check(rec, state)
    summary, hist = monitor.finish(state, time.perf_counter() - t0, 0.0, "completed", None)
    return RunResult(summary, hist, state, None)


@lru_cache(maxsize=None)
def reference_problem():
    """The pushed block at its defaults (DX 1.6, automatic step)."""
    return setup(block())


@lru_cache(maxsize=None)
def reference_block():
    """The pushed block at its defaults, run: the yardstick of the extremes."""
    problem = reference_problem()
    return problem, timed_run(problem)[0]


# ----------------------------------------------------------------------------- support size DX


def test_support_of_one_spacing_is_refused():
    """DX = 1.0 (LS-DYNA's bound): the window is zero at the edge of its support, so the nearest
    neighbours get no weight and every moment matrix is singular. The scene is refused when it
    is loaded (before any check the setup died in numpy with a bare 'Singular matrix')."""
    with pytest.raises(SceneError, match=r"spg\.DX = 1\.0 is outside the allowed range \(1\.0, inf\): a support of one nodal spacing .* singular"):
        block(**{"spg.DX": 1.0, "spg.DY": 1.0, "spg.DZ": 1.0})
    with pytest.raises(SceneError, match=r"spg\.DZ = 1\.0 is outside the allowed range"):  # one axis is enough
        block(**{"spg.DZ": 1.0})
    with pytest.raises(SceneError, match=r"spg\.DX = 0\.9 is outside the allowed range"):
        block(**{"spg.DX": 0.9})


def test_support_barely_above_one_spacing_is_refused():
    """DX = 1.05: neighbours at one spacing get the weight w(0.95) ~ 1e-5 of the centre, the
    moment matrices are near singular and every particle falls back to Shepard functions. That
    run used to complete with a 0.3 % energy error while the pushed block carried 2.5 % of the
    stress of the DX = 1.6 block (1.5 MPa against 63 MPa): garbage, returned silently."""
    with pytest.raises(SceneError, match=r"216 of 216 particles have no linear basis .* raise spg\.DX"):
        setup(block(**{"spg.DX": 1.05, "spg.DY": 1.05, "spg.DZ": 1.05}))


@pytest.mark.slow
def test_wide_support_runs_stably():
    """DX = 2.5 (125 neighbours, far beyond LS-DYNA's 1.4-1.8): a stiffer, smoother kernel with
    a larger critical step; it must run the pulse stably and carry the same wave stress.

    The stress check: behind the wave front of a 1 m/s push the axial stress is rho c_P v in
    uniaxial strain (4.6e7 Pa for this steel); the peak |sigma_xx| of both kernels is that value
    times the same O(1) factor of the discrete front (overshoot, the lateral free surfaces), so
    DX = 2.5 must reach it within a factor 2 of the DX = 1.6 block (a kernel without a linear
    basis carries orders of magnitude less, see the test above).
    """
    problem = setup(block(**{"spg.DX": 2.5, "spg.DY": 2.5, "spg.DZ": 2.5}))
    assert problem.neighbor_capacity == 125 and problem.degenerate == 0
    res, wall = timed_run(problem)
    assert_stable(res, f"DX 2.5 ({wall:.1f} s)")
    _, ref = reference_block()
    peak = lambda r: -float(r.history["sxx_min_Pa"].min())
    print(f"[extremes] peak compression: DX 2.5 {peak(res):.4g} Pa, DX 1.6 {peak(ref):.4g} Pa")
    assert 0.5 < peak(res) / peak(ref) < 2.0


# ----------------------------------------------------------------------------- time step


@lru_cache(maxsize=None)
def exact_critical_step():
    """(scene, dt_exact): 2 / omega_max of the assembled stabilized stiffness of the pushed block
    (free dofs only: the pushed face's x components are prescribed)."""
    problem = reference_problem()
    lam, mu = lam_mu(E_STEEL, NU)
    K = assembled_stiffness(problem.ops, lam, mu, problem.particles.volume)
    free = ~problem.ctx_arrays["bc_mask"].reshape(-1)
    minv = 1 / np.sqrt(np.repeat(problem.base_mass, 3))[free]
    w2 = np.linalg.eigvalsh(minv[:, None] * K[np.ix_(free, free)] * minv[None, :]).max()
    return problem.scene, 2 / np.sqrt(w2)


def at_fraction_of_critical(fraction: float, n_steps: int = 2000, **over) -> dict:
    """The pushed block at dt = fraction x the exact critical step for n_steps; ``over``: output
    fields."""
    scene, dt_exact = exact_critical_step()
    dt = fraction * dt_exact
    return {**scene, "time": {**scene["time"], "dt": dt, "end_time": n_steps * dt},
            "output": {**scene["output"], **over}}


def test_time_step_just_below_the_critical_one_runs_stably_with_the_energy_balanced():
    """dt = 0.99 x the exact critical step (the estimate's safety 0.9 removed), 2000 steps of the
    pulse. setup accepts the step (the power estimate is an upper estimate of the exact step: a
    Rayleigh quotient approaches omega_max^2 from below) and the run completes: bounded, finite,
    and energy-balanced.

    The check balances leapfrog's conserved energy (kinetic 1/2 v^{n-1/2}.M v^{n+1/2}). The
    half-step kinetic energy 1/2 |v^{n+1/2}|^2 that the history also records weights a mode of
    frequency omega by 1 / (1 - (omega dt / 2)^2), 50 at omega dt = 1.98: balanced with it the
    pulse, which excites the top modes, showed a 6.7 % "error" here and the run was stopped.
    Tolerances: the block is linear up to its geometric nonlinearity, so the balance is exact up
    to terms of relative size ~ strain: below 1e-4 at 1 m/s (strain 2e-4; measured 1.8e-5) and
    below 1e-6 at 1/100 of the amplitude (measured 1.8e-7: linear in the amplitude, as such a
    term must be; an instability would not scale so).
    """
    _, dt_exact = exact_critical_step()
    problem = setup(at_fraction_of_critical(0.99))
    assert problem.dt == pytest.approx(0.99 * dt_exact, rel=1e-9) and problem.n_steps == 2000
    errors, ke = {}, {}
    for v in (1.0, 0.01):
        scene = at_fraction_of_critical(0.99)
        scene["bc"] = [{**scene["bc"][0], "velocity": [v, "free", "free"]}]
        res = run(setup(scene), progress=False, write_frames=False)
        h = res.history
        errors[v] = res.summary["energy_error"]
        ke[v] = h["kinetic_energy_J"] / v**2
        for col in h.values():
            assert np.all(np.isfinite(col))
    print(f"\n[extremes] dt 0.99 x critical: max energy error {errors[1.0]:.3e} "
          f"(at 1/100 amplitude {errors[0.01]:.3e})")
    assert errors[1.0] < 1e-4 and errors[0.01] < 1e-6
    # bounded: the kinetic energy of the last 500 steps stays below the largest of the first 1500
    assert ke[1.0][-500:].max() <= ke[1.0][:1500].max()


def test_time_step_above_the_critical_one_is_refused_or_stopped():
    """dt = 1.05 x the exact critical step: setup refuses it (naming time.dt and the estimate);
    forced through (check_dt=False) the run must stop, naming the instability (the top mode grows
    by 1.88 per step at omega dt = 2.1, from round-off to O(1) within ~60 steps)."""
    scene, dt_exact = exact_critical_step()
    over = {**scene, "time": {**scene["time"], "dt": 1.05 * dt_exact, "end_time": 2000 * 1.05 * dt_exact}}
    with pytest.raises(SceneError, match=r"time\.dt = .* exceeds the critical time step"):
        setup(over)
    with pytest.raises(SimulationError, match=r"(energy balance error|non-finite) .* at step \d+ .*unstable") as e:
        run(setup(over, check_dt=False), progress=False, write_frames=False)
    print(f"\n[extremes] dt 1.05 x critical: {e.value}")


# ----------------------------------------------------------------------------- particles, stiffness


@pytest.mark.slow
def test_particles_jittered_by_30_percent_run_stably():
    """Interior particles moved by up to 30 % of the spacing on every axis (geometry.jitter; the
    faces stay flat): the RK functions stay linearly complete (no Shepard fallback) and the pulse
    runs stably."""
    problem = setup(block(**{"geometry.jitter": 0.3}))
    assert problem.degenerate == 0
    res, wall = timed_run(problem)
    assert_stable(res, f"jitter 0.3 ({wall:.1f} s)")


def test_young_modulus_raised_tenfold_runs_stably_at_a_shorter_step():
    """E x 10: the automatic step follows the stiffness. Every term of K (lambda, mu and the
    stabilization kappa ~ mu) scales with E, so omega_max^2 scales by exactly 10 (the power
    iteration starts from the same seed): dt_crit / sqrt(10) to round-off."""
    ref, _ = reference_block()
    problem = setup(block(**{"material.E": 10 * E_STEEL}))
    assert problem.dt_critical == pytest.approx(ref.dt_critical / math.sqrt(10.0), rel=1e-9)
    res, wall = timed_run(problem)
    assert_stable(res, f"E x 10 ({wall:.1f} s)")


# ----------------------------------------------------------------------------- plasticity


def plastic_block(**material):
    """Johnson-Cook 4340 steel (rate term off), pushed at 20 m/s (rho c v = 0.9 GPa, beyond the
    792 MPa yield: a plastic wave) for 9 us (0.18 mm, 3.6 % of the block), then held; adaptive
    step (the pushed layer compresses)."""
    stop = 9.0e-6
    raw = copy.deepcopy(BLOCK)
    raw["bc"] = [{**push(stop)[0], "velocity": [20.0, "free", "free"]}]
    over = {"material.model": "johnson_cook", "material.library": "steel_4340", "material.C": 0.0,
            "time.adaptive": True, **{f"material.{k}": v for k, v in material.items()}}
    return load_scene(raw, overrides=over)


@pytest.mark.parametrize("label, material", [
    ("B 0 (perfect plasticity)", {"B": 0.0}),
    # H = B = E: hardening as stiff as the elastic response (the elastoplastic tangent is E/2)
    ("B = E, n 1 (very strong hardening)", {"B": E_STEEL, "n": 1.0}),
])
def test_plasticity_extremes_run_stably(label, material):
    """Near-perfect plasticity: the stabilization follows the tangent, kappa G H / (3G + H), so
    with B = 0 it vanishes in the plastic zone. Very strong hardening: the tangent nearly elastic.
    Both must run stably; the first must flow plastically (eps_p > 0), the second less."""
    problem = setup(plastic_block(**material))
    res, wall = timed_run(problem)
    assert_stable(res, f"{label} ({wall:.1f} s)")
    assert float(np.max(res.state.history["eps_p"])) > 0.0


# ----------------------------------------------------------------------------- rigid rotation


def test_ten_turns_of_rigid_rotation_make_no_stress():
    """Ten full turns of prescribed rigid rotation about z (0.5 degree per step, 7,200 steps)
    through the real step (``advance``: smoothed gradient, Hughes-Winget update).

    For an exact rotation increment, dF = R_{n+1} - R_n and dL = dF F_mid^-1 is exactly skew
    (a Cayley transform) and the Hughes-Winget rotation is exactly R_{n+1} R_n^T, so zero stress
    must stay zero and a pre-stress must come back to itself after whole turns: only round-off
    may remain. Scale: the stress of a strain of 1e-9 (E 1e-9 = 200 Pa) — 7,200 steps of
    float64 round-off (~1e-16 strain each) stay far below it, while one step of a non-objective
    update (strain ~ (0.5 deg)^2 / 2 = 4e-5) would give 8 MPa.
    """
    problem = reference_problem()
    params = material_params(problem.scene, jnp.float64)
    # the rotation is imposed through the velocity handed to advance (the bc of the scene plays
    # no part there), as in test_integrate.test_rigid_rotation_is_objective
    static, prm = make_static(problem), run_params(problem)
    model = problem.model
    X = jnp.asarray(problem.particles.X)
    c = X.mean(0)
    n_steps, turns = 7200, 10
    theta = 2 * np.pi * turns / n_steps

    def rot(a):
        ca, sa = jnp.cos(a), jnp.sin(a)
        z, o = jnp.zeros_like(a), jnp.ones_like(a)
        return jnp.array([[ca, -sa, z], [sa, ca, z], [z, z, o]])

    pre = jnp.diag(jnp.array([1e8, -5e7, 2e7]))

    @jax.jit
    def spin(s0, s_pre):
        def body(k, states):
            target = (X - c) @ rot((k + 1) * theta).T + c
            return tuple(advance(model, static, prm, s, (target - s.x) / static.dt, jnp.zeros_like(s.x))[0] for s in states)
        return jax.lax.fori_loop(0, n_steps, body, (s0, s_pre))

    s0 = init_state(model, X, jnp.zeros_like(X), params)
    s_pre = s0.__class__(**{**s0.__dict__, "sigma": jnp.broadcast_to(pre, s0.sigma.shape)})
    t0 = time.perf_counter()
    s0, s_pre = spin(s0, s_pre)
    wall = time.perf_counter() - t0
    scale = 1e-9 * E_STEEL  # Pa
    spurious = float(jnp.abs(s0.sigma).max())
    back = float(jnp.abs(s_pre.sigma - pre).max())
    print(f"\n[extremes] 10 turns: max |sigma| {spurious:.3g} Pa, pre-stress error {back:.3g} Pa, "
          f"max |x - X| {float(jnp.abs(s0.x - X).max()):.3g} m ({wall:.1f} s)")
    assert spurious < scale
    assert back < scale
    # after whole turns the body is back where it started and F is back to the identity
    assert float(jnp.abs(s0.x - X).max()) < 1e-9 * H
    assert float(jnp.abs(s0.F - jnp.eye(3)).max()) < 1e-9
    assert int(s0.status) == 0 and int(s_pre.status) == 0


# ----------------------------------------------------------------------------- bond failure


def stretched_block_scene(rate: float = 200.0):
    """Every particle's x velocity prescribed as rate (x - x_c) (one bc per lattice plane), y and
    z free: a homogeneous uniaxial stretch at ``rate`` 1/s, which the linearly complete kernel
    reproduces exactly, so every bond sees the same strain. Bond failure on the maximum shear
    strain (IDAM 3, elastic) at FS = 1e-3, STRETCH 1: reached at 0.2 % axial strain (10 us)."""
    raw = copy.deepcopy(BLOCK)
    xc = 2.5 * H
    raw["bc"] = [{"name": f"layer_{i}", "set": {"plane": {"axis": "x", "value": i * H}},
                  "velocity": [rate * (i * H - xc), "free", "free"]} for i in range(6)]
    return load_scene(raw, overrides={"spg.IDAM": 3, "spg.FS": 1.0e-3, "spg.STRETCH": 1.0, "time.end_time": 3.0e-5})


@pytest.mark.slow
def test_more_than_half_of_all_bonds_broken_stays_finite_and_balanced():
    """A hard homogeneous stretch breaks every bond with an axial offset: on the 6^3 lattice with
    the 3 x 3 x 3 neighbourhood (DX 1.6) that is 2560 of the 3880 bonds (10 x 16 x 16 ordered
    pairs with dx = +-1 of 16^3 - 216; 66 %). Those bonds are stretched (stretch^2 of a (1, 1, 1)
    bond grows by (2 - 4 nu) eps > 0), those in the lattice planes are not (they shorten by the
    Poisson contraction or keep their length), and the strain is the same everywhere, so the
    first bond check past FS breaks exactly those 2560 at once. Each particle is then left with
    the neighbours of its own plane (no linear basis: inactive, no forces): the planes' particles
    drift on with the lateral velocity they had, those that converge pass each other (fragments
    have no contact) and later checks break some in-plane bonds too. The run must stay finite,
    balance its energy and keep all its mass."""
    problem = setup(stretched_block_scene())
    res, wall = timed_run(problem)
    assert_stable(res, f"bonds broken ({wall:.1f} s)")
    s, broken = res.summary, res.history["broken_bonds"]
    assert broken[np.flatnonzero(broken > 0)[0]] == 2560
    assert s["broken_fraction"] > 0.5 and s["broken_fraction"] >= 2560 / 3880
    # every bond with an axial offset is broken at the end
    ks = res.state.kernel
    idx, valid, alive = (np.asarray(a) for a in (ks.idx, ks.valid, ks.alive))
    X = problem.particles.X
    rows = np.arange(problem.n)[:, None]
    axial = valid & (idx != rows) & (np.abs(X[idx, 0] - X[rows, 0]) > 0.5 * H)
    assert axial.sum() == 2560 and not alive[axial].any()
    assert s["mass_kg"] == pytest.approx(problem.base_mass.sum(), rel=1e-15)
    print(f"[extremes] broken fraction: {2560 / 3880:.4f} at the first failure (step "
          f"{int(np.flatnonzero(broken > 0)[0])}), {s['broken_fraction']:.4f} at the end")


# ----------------------------------------------------------------------------- tool speed


def drill_block(feed: float, rpm: float = 3000.0, **over):
    """The block with the default friction drill 0.1 mm above its top face (z = 5 mm)."""
    raw = copy.deepcopy(BLOCK)
    raw["bc"] = [{"name": "base", "set": {"plane": {"axis": "z", "value": 0.0}}, "fixed": ["x", "y", "z"]}]
    raw["tool"] = {"enabled": True, "origin": [2.5 * H, 2.5 * H, 5.1 * H], "feed": feed, "rpm": rpm}
    return load_scene(raw, overrides=over)


def test_tool_faster_than_one_spacing_per_step_is_refused():
    """A plunge faster than one particle spacing per step: the penalty contact only acts on
    particles found inside the tool at the start of a step, so such a tool passes particle
    layers undetected. setup refuses it, naming the fields and the numbers; the time scale
    counts (it multiplies the feed)."""
    ok = setup(drill_block(feed=5.0))  # 5 m/s: 0.8 um per step, far below the spacing
    dt = ok.dt
    fast = 1.5 * H / dt  # m/s: 1.5 spacings per step
    with pytest.raises(SceneError, match=r"tool\.feed = .* x time\.time_scale = 1 moves the tool .* per time step "
                                         r".*more than one particle spacing \(0\.001 m\)"):
        setup(drill_block(feed=fast))
    with pytest.raises(SceneError, match=r"time\.time_scale = 2 moves the tool"):  # 0.75 spacing x 2
        setup(drill_block(feed=0.5 * fast, **{"time.time_scale": 2.0}))
    # the spin of a tool of revolution does not move its surface: a 10^6 rpm drill is accepted
    setup(drill_block(feed=5.0, rpm=1.0e6))


def test_shipped_drilling_settings_pass_the_tool_speed_check():
    """The drilling scene at its default, quick and paper settings: feed x time_scale x dt is
    orders of magnitude below the spacing (dt <= time.mass_scaling_dt when that is set, so the
    check at mass_scaling_dt bounds the one setup makes)."""
    for preset in (None, "quick", "paper"):
        scene = load_scene("drilling", preset=preset)
        dt = scene["time"]["mass_scaling_dt"]
        sweep, _ = tool_sweep_per_step(scene, dt, {})
        check_tool_speed(scene, dt, scene["geometry"]["spacing"], {})
        assert sweep < 1e-2 * scene["geometry"]["spacing"], preset
        # ... and 10x the paper's rpm too (the spin does not move the drill's surface)
        tenfold = {**scene, "tool": {**scene["tool"], "rpm": 10 * scene["tool"]["rpm"]}}
        check_tool_speed(tenfold, dt, scene["geometry"]["spacing"], {})


def test_mesh_tool_counts_its_rim_speed(tmp_path):
    """A triangle-surface tool need not be of revolution: its surface sweeps at feed + omega
    r_max, which the check adds (r_max from the vertices)."""
    import meshio

    from spg_jax.contact import FrictionDrill

    pts, tris = FrictionDrill().surface_mesh(n_theta=16)
    path = tmp_path / "drill.stl"
    meshio.write_points_cells(path, pts, [("triangle", tris)])
    scene = drill_block(feed=0.0, **{"tool.shape": "mesh", "tool.path": str(path), "tool.rpm": 1.0})
    from spg_jax.problem import tool_fields

    ctx = tool_fields(scene, jnp.float64)
    r_max = float(np.sqrt(pts[:, 0] ** 2 + pts[:, 1] ** 2).max())  # the collar, 5 mm
    dt = 1e-7
    rpm = 2.0 * H / dt / r_max * 60 / (2 * np.pi)  # rim at 2 spacings per step
    fast = {**scene, "tool": {**scene["tool"], "rpm": rpm}}
    sweep, what = tool_sweep_per_step(fast, dt, ctx)
    assert sweep == pytest.approx(2.0 * H, rel=1e-9) and "rim speed" in what
    with pytest.raises(SceneError, match=r"tool\.rpm = .* more than one particle spacing"):
        check_tool_speed(fast, dt, H, ctx)


# ----------------------------------------------------------------------------- drilling extremes (slow)


FEED = 100e-3 / 60  # m/s, the paper's plunge


def drilling_engage(**over):
    """The drilling scene at its quick_uniform preset's scaling, coarsened to 1 mm (the whole disk in 795
    particles, 3 layers) and stopped after 0.6 mm of travel: the tip (starting 0.1 mm above the plate) is
    0.5 mm into it, the first contact with bond failure and kernel updates."""
    base = {"geometry.spacing": 1.0e-3, "time.end_time": 0.6e-3 / FEED, "output.frames": 0}
    return load_scene("drilling", preset="quick_uniform", overrides={**base, **over})


@lru_cache(maxsize=None)
def drilling_run(**over):
    problem = setup(drilling_engage(**over))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ScalingWarning)
        try:
            res, wall = timed_run(problem)
        except SimulationError as e:
            return problem, e, [], 0.0
    return problem, res, [str(w.message) for w in caught], wall


@pytest.mark.slow
@pytest.mark.parametrize("label, over", [
    ("paper rpm", {}),
    ("10 x rpm", {"tool.rpm": 30000.0}),
    ("COF 0", {"tool.FS": 0.0, "tool.FD": 0.0}),
    ("COF 1.0", {"tool.FS": 1.0, "tool.FD": 1.0}),
])
def test_drilling_extremes_run_stably(label, over):
    problem, res, warned, wall = drilling_run(**over)
    assert not isinstance(res, SimulationError), res
    assert_stable(res, f"drilling {label} ({wall:.1f} s, {problem.n} particles)")
    h = res.history
    assert h["thrust_N"].max() > 0  # the tip is in the plate
    print(f"[extremes] drilling {label}: peak thrust {h['thrust_N'].max():.4g} N, peak torque "
          f"{h['torque_Nm'].max():.4g} N m, friction work {h['friction_work_J'][-1]:.4g} J, "
          f"kinetic/internal {res.summary['kinetic_to_internal_max']:.3g}, warnings {warned}")


# ----------------------------------------------------------------------------- float32, 1e6 steps (slow)


def free_block_problem(precision: str, n_steps: int, window: int):
    """4 x 4 x 4 particles (the smallest block with interior particles), free, at the automatic
    step (0.9 x the critical one, unrounded) for n_steps in chunks of ``window``; and its
    initial velocity field [N, 3] (m/s): linear, stretch along x and contraction along y,
    0.13 m/s at the faces, no net momentum."""
    raw = copy.deepcopy(BLOCK)
    raw["geometry"] = {**raw["geometry"], "hi": [3 * H, 3 * H, 3 * H]}
    problem = setup(load_scene(raw, overrides={"output.precision": precision}))
    dt = problem.scene["time"]["safety"] * problem.dt_critical
    problem = setup(load_scene(raw, overrides={
        "output.precision": precision, "time.dt": dt, "time.end_time": n_steps * dt, "output.chunk_steps": window}))
    assert problem.n == 64 and problem.n_steps == n_steps
    X = problem.particles.X
    c = X.mean(0)
    v0 = 100.0 * np.stack([X[:, 0] - c[0], -(X[:, 1] - c[1]), 0.0 * X[:, 2]], axis=1)
    return problem, v0 - v0.mean(0)


def test_free_block_keeps_its_energy_under_the_check():
    """The free 4 x 4 x 4 block vibrating in its fundamental mode (omega dt ~ 0.7), float64, 2000
    steps with the energy check on. Balanced with the half-step kinetic energy it was stopped at
    step ~22 (+19.6 %: the record swings by (omega dt)^2 / 2 x E_kin); balanced with leapfrog's
    conserved energy the run completes. Tolerance 1e-4: the block is linear up to geometric
    terms of the size of its strain (1.3e-4 at the faces' 0.13 m/s)."""
    problem, v0 = free_block_problem("f64", 2000, 500)
    res = monitored_run(problem, v0)
    print(f"\n[extremes] free block, 2000 f64 steps: energy error {res.summary['energy_error']:.2e}")
    assert res.summary["energy_error"] < 1e-4


@pytest.mark.slow
def test_million_steps_of_a_free_elastic_block_in_float32():
    """The free block of ``free_block_problem`` in float32 for 1e6 steps, the energy check on.

    Drift: in exact arithmetic leapfrog conserves the balanced energy of this linear block
    (``energy_balance_J``; geometric nonlinearity aside, 1e-4 of E_0 at most), so its change
    between the first and the last 5 % of the run (means over 50,000 steps each) is the secular
    drift of round-off. Round-off of relative size eps_32 = 1.2e-7 per step gives sqrt(1e6)
    eps_32 = 1.2e-4 as a random walk and 1e6 eps_32 = 0.12 if every step erred the same way; the
    assertion is the issue's 5 %, the measured value goes to docs/stability.md.
    """
    n_steps, window = 1_000_000, 50_000
    problem, v0 = free_block_problem("f32", n_steps, window)
    assert problem.dtype == jnp.float32
    t0 = time.perf_counter()
    res = monitored_run(problem, v0)  # checks non-finite values and the energy every chunk
    wall = time.perf_counter() - t0
    state, hist = res.state, res.history
    e = hist["energy_balance_J"]
    e0 = 0.5 * float(np.sum(problem.base_mass * np.sum(v0 * v0, axis=1)))  # J, at rest stress-free
    drift = float((e[-window:].mean() - e[:window].mean()) / e0)
    swing = float(np.abs(e - e0).max() / e0)
    print(f"\n[extremes] float32 1e6 steps ({problem.n} particles, {wall:.1f} s): drift of the mean energy "
          f"{drift:+.3e} of E_0; balanced energy within {swing:.2e} of E_0")
    assert int(state.step) == n_steps
    for a in (state.x, state.v, state.sigma, state.F, state.q):
        assert np.all(np.isfinite(np.asarray(a)))
    assert np.all(np.isfinite(e)) and float(np.asarray(state.x).dtype.itemsize) == 4
    assert abs(drift) <= ENERGY_TOL


def lattice_lists(n: int, h: float, a: float):
    """A cubic n^3 lattice of spacing h (m) with brute-force box neighbour lists of half-width a
    (m), the self slot included: (X [N, 3], idx [N, K], mask [N, K], support [N, 3])."""
    g = np.arange(n) * h
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    inside = np.all(np.abs(X[:, None] - X[None]) < a, axis=-1)
    K = int(inside.sum(1).max())
    idx = np.full((len(X), K), len(X))
    mask = np.zeros((len(X), K), bool)
    for i, row in enumerate(inside):
        js = np.flatnonzero(row)
        idx[i, : js.size], mask[i, : js.size] = js, True
    return X, idx, mask, np.full((len(X), 3), a)


def test_separation_check_finds_a_particle_that_left_its_kernel():
    """``separated_particles`` (the host check of fixed total-Lagrangian runs): a particle moved
    from a corner of a 4^3 lattice until its nearest neighbour is 1.66 h away (support 1.6 h)
    is found, as is one moved 2 supports away; nothing is flagged in the reference
    configuration, under a uniform stretch of 1.5 along x (neighbours along y and z stay at h),
    under 90 % axial compression with the matching lateral stretch, or for the corner moved until
    its nearest neighbour is 1.37 h away."""
    h, a = 1e-3, 1.6e-3
    X, idx, mask, support = lattice_lists(4, h, a)
    assert separated_particles(X, idx, mask, support).size == 0
    assert separated_particles(X * [1.5, 1, 1], idx, mask, support).size == 0
    assert separated_particles(X * [1 / 3.16, 3.16, 0.1], idx, mask, support).size == 0
    corner = int(np.argmax(X.sum(1)))  # (3h, 3h, 3h): nearest neighbours at h, e.g. (2h, 3h, 3h)
    # moved by s along (1, 1, 1): the nearest neighbour is at sqrt((h + s)^2 + 2 s^2)
    for s, found in ((0.3 * h, False), (0.5 * h, True), (2 * a, True)):  # 1.37 h, 1.66 h, 5.5 h
        x = X.copy()
        x[corner] += s
        assert (corner in separated_particles(x, idx, mask, support)) is found, s


@pytest.mark.slow
def test_taylor_bar_fragment_at_dx_1_8_is_reported():
    """The coarse Taylor bar (quick preset, 1.067 mm) at DX = DY = DZ = 1.8 with the tangent-scaled
    stabilization loses particles through their neighbours. With the unilateral wall one left
    the bar's free top end at ~500 m/s after about 66 us, the length (a max - min of positions)
    followed it to 22 % above the reference and the energy balance stayed at 0.03 %, so the run
    passed silently; with the scene's roller on the face up to 809 particles are out of reach
    of their kernel neighbours from about 25 us. The separation check reports either as a
    SeparationWarning and in the summary. The scene's shared-yield stabilization keeps this bar
    together (docs/benchmarks.md)."""
    from spg_jax.summary import SeparationWarning

    problem = setup("taylor_bar", preset="quick",
                    overrides={"spg.DX": 1.8, "spg.DY": 1.8, "spg.DZ": 1.8, "output.frames": 16,
                               "spg.plastic_stabilization": "tangent"})
    with pytest.warns(SeparationWarning, match="separated from their total-Lagrangian kernel") as w:
        res = run(problem, progress=False, write_frames=False)
    assert res.summary["separated_particles"] >= 1
    print(f"\n[extremes] Taylor bar DX 1.8: {w[0].message}")


def test_mesh_tool_deeper_than_its_margin_stops_with_the_cause(tmp_path):
    """A mesh tool evaluates contact only within tool.margin of its surface: a particle deeper
    inside gets no force. That is never silent: the status word's contact bit stops the run
    after the chunk, naming the cause and the field to change (a parametric drill has no
    margin, so the same plunge with it runs)."""
    import meshio

    from spg_jax.contact import FrictionDrill

    pts, tris = FrictionDrill().surface_mesh(n_theta=32)
    path = tmp_path / "drill.stl"
    meshio.write_points_cells(path, pts, [("triangle", tris)])
    # the tip starts 3 mm deep in the block, where the cone is wider than the lattice spacing
    deep = {"tool.origin": [2.5 * H, 2.5 * H, 2.0 * H], "time.end_time": 2.0e-7}
    scene = drill_block(feed=0.0, **{"tool.shape": "mesh", "tool.path": str(path), "tool.margin": 0.1 * H, **deep})
    with pytest.raises(SimulationError, match=r"deeper into the mesh tool than tool\.margin.*raise tool\.margin"):
        run(setup(scene), progress=False, write_frames=False)

    def first_step_status(scene):
        problem = setup(scene)
        params = run_params(problem)
        state = initial_state(problem, params, jnp.zeros((problem.n, 3)))
        return int(run_chunk(problem.model, make_static(problem), params, state, 1)[0].status)

    assert first_step_status(scene) & CONTACT_UNRESOLVED
    # a margin deeper than the plunge resolves every particle: no bit
    wide = drill_block(feed=0.0, **{"tool.shape": "mesh", "tool.path": str(path), "tool.margin": 4.0 * H, **deep})
    assert first_step_status(wide) == 0
