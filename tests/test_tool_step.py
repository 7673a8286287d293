"""The rigid tool inside the SPG time step: a spinning friction drill pressed into a clamped
Johnson–Cook plate (equilibrium of thrust and support reaction, torque sign, energy accounting)."""
from functools import lru_cache

import numpy as np
import pytest

from spg_jax.scene import SceneError, load_scene
from spg_jax.runner import run
from spg_jax.problem import setup

H = 0.5e-3  # m, lattice spacing


def plate(**tool):
    return {
        "name": "press",
        "geometry": {"shape": "box", "lo": [-0.002, -0.002, -0.001], "hi": [0.002, 0.002, 0.0], "spacing": H},
        "material": {"library": "aisi304_m2", "model": "johnson_cook"},
        "spg": {"total_lagrangian": True},
        # tip 0.1 mm above the plate, plunging at 5 m/s (sped up: a contact test, not a process)
        "tool": {"enabled": True, "origin": [0.0, 0.0, 1.0e-4], "feed": 5.0, "rpm": 30000.0, **tool},
        "bc": [{"name": "base", "set": {"plane": {"axis": "z", "value": -0.001}}, "fixed": ["x", "y", "z"]}],
        "probe": [{"name": "base_fz_N", "set": {"plane": {"axis": "z", "value": -0.001}},
                   "quantity": "reaction_force", "component": "z"}],
        "time": {"end_time": 1.0e-4},
        "output": {"frames": 2},
    }


@lru_cache(maxsize=None)
def pressed(fs: float):
    problem = setup(plate(FS=fs, FD=fs))
    return problem, run(problem, progress=False, write_frames=False)


def test_thrust_is_carried_by_the_support_and_energy_balances():
    problem, res = pressed(0.0)
    h, s = res.history, res.summary
    assert s["status"] == "completed"
    assert h["contact_particles"].max() >= 1 and h["thrust_N"][-1] > 0  # the tip indents the plate
    # nearly quasi-static at the end (kinetic energy < 2 % of the work): the base reaction
    # balances the thrust; 5 % covers the remaining inertia of the indentation
    assert h["kinetic_energy_J"][-1] < 2e-2 * h["external_work_J"][-1]
    assert h["base_fz_N"][-1] == pytest.approx(h["thrust_N"][-1], rel=0.05)
    # every force on the particles does work accounted in the balance (the run's own check
    # holds at 5 %; measured 0.2 %)
    assert s["energy_error"] < 0.02
    # the tool delivers the work done on the plate, the friction losses and the penalty energy
    assert h["tool_work_J"][-1] >= h["external_work_J"][-1] + h["friction_work_J"][-1] - 1e-12
    assert s["mass_kg"] == pytest.approx(problem.base_mass.sum(), rel=1e-15)


def test_frictionless_tool_of_revolution_makes_no_torque():
    _, dry = pressed(0.0)
    # normal forces on a surface of revolution pass through the axis: torque is round-off
    assert np.abs(dry.history["torque_Nm"]).max() < 1e-9 * dry.history["thrust_N"].max() * H
    assert dry.history["friction_work_J"][-1] == 0.0


def test_a_fall_of_the_adaptive_step_leaves_the_contact_force_unchanged():
    """The penalty force is a function of the penetration (k = alpha m / dt_base^2 with the
    run's fixed base step), not of the adaptive step: compressing one particle far from the tool
    to sigma_min(F) = 0.5 halves the next step, and the recorded thrust of that step must not
    move (bit for bit: same positions, velocities and pose). A stiffness that followed the step
    would quadruple it."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from spg_jax.integrate import make_step, stable_step
    from spg_jax.problem import make_static, run_params

    problem, res = pressed(0.0)
    static, params = make_static(problem), run_params(problem)
    # the last state with F reset to I (the contact force only sees positions and velocities)
    s = dataclasses.replace(res.state, F=jnp.broadcast_to(jnp.eye(3), res.state.F.shape))
    far = int(np.argmin(np.asarray(s.x)[:, 2]))  # on the clamped base, 1 mm below the tip
    squeezed = dataclasses.replace(s, F=s.F.at[far].set(0.5 * jnp.eye(3)))
    assert float(stable_step(static, squeezed)) == pytest.approx(0.5 * float(stable_step(static, s)), rel=1e-12)
    step = jax.jit(make_step(problem.model))
    thrust = float(step(static, params, s)[1]["thrust_N"])
    assert thrust > 0  # the tool is pressed in
    assert float(step(static, params, squeezed)[1]["thrust_N"]) == thrust


def test_tool_fields_are_validated():
    with pytest.raises(SceneError, match="tool.axis"):
        load_scene(plate(axis=[0.0, 0.0, 0.0]))
    with pytest.raises(SceneError, match="tool.path is empty"):
        load_scene(plate(shape="mesh"))
    with pytest.raises(SceneError, match="tool: FrictionDrill needs"):
        setup(plate(tip_diameter=6.0e-3))
    with pytest.raises(SceneError, match=r"tool.rpm_curve = .* is not a history whose times start at t >= 0"):
        load_scene(plate(rpm_curve=[[0.0, 1.0], [0.0, 2.0]]))
    with pytest.raises(SceneError, match=r"tool.feed_curve = .* is not a list of \[time, factor\] pairs"):
        load_scene(plate(feed_curve=[[0.0, 1.0, 2.0]]))


def test_spin_and_feed_histories_drive_the_tool_pose_and_the_speed_check():
    """tool.rpm_curve and tool.feed_curve scale the declared speeds by piecewise-linear factors of
    physical time (as LS-DYNA's load curves with SF): the spin ramps from rest over 40 us, the
    feed falls from 1 to 0 over 50 us and stays there. At time_scale 2, the model pose at model
    time t is the exact integral over physical time 2 t: angle = 2 pi rpm / 60 int f_rpm, travel
    = feed int f_feed (round-off). The run stops feeding after 50 us of physical time: its final
    travel is feed x 25 us. The tool-speed check takes the largest factor."""
    import jax.numpy as jnp

    from spg_jax.integrate import tool_motion
    from spg_jax.problem import make_static, run_params, tool_sweep_per_step

    scene = plate(rpm_curve=[[0.0, 0.0], [4.0e-5, 1.0]], feed_curve=[[0.0, 1.0], [5.0e-5, 0.0]])
    scene["time"] = {"end_time": 1.0e-4, "time_scale": 2.0}
    problem = setup(scene)
    motion = tool_motion(make_static(problem), run_params(problem))
    for t_phys in (1.0e-5, 3.0e-5, 4.5e-5, 8.0e-5):
        pose = motion.pose(jnp.asarray(t_phys / 2.0))
        spin = t_phys ** 2 / 8.0e-5 if t_phys <= 4.0e-5 else 2.0e-5 + (t_phys - 4.0e-5)  # int f_rpm, s
        fed = t_phys - t_phys ** 2 / 1.0e-4 if t_phys <= 5.0e-5 else 2.5e-5  # int f_feed, s
        assert float(pose.angle) == pytest.approx(2.0 * np.pi / 60.0 * 30000.0 * spin, rel=1e-12)
        assert float(1.0e-4 - pose.origin[2]) == pytest.approx(5.0 * fed, rel=1e-12)
        assert float(pose.omega) == pytest.approx(2.0 * np.pi / 60.0 * 30000.0 * 2.0 * min(t_phys / 4.0e-5, 1.0),
                                                  rel=1e-12)  # model time: x time_scale
    res = run(problem, progress=False, write_frames=False)
    assert res.summary["status"] == "completed"
    assert res.history["tool_travel_m"][-1] == pytest.approx(5.0 * 2.5e-5, rel=1e-12)
    doubled = {**problem.scene, "tool": {**problem.scene["tool"], "feed_curve": [[0.0, 2.0]]}}
    assert tool_sweep_per_step(doubled, 1e-8, {})[0] == pytest.approx(2.0 * 5.0 * 2.0 * 1e-8, rel=1e-12)
