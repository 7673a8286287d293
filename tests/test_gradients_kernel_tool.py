"""Gradients through kernel updates and through the rotating tool's friction, against central
finite differences in float64 (fixed steps: the adaptive step is not differentiated)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.integrate import run_chunk
from spg_jax.problem import initial_state, make_static, material_params, run_params, setup
from test_tool_step import plate

H = 1.0e-3


def fixed_steps(problem):
    return dataclasses.replace(problem, model=dataclasses.replace(problem.model, adaptive_dt=False))


# slow (about 90 s: the gradient through in-loop kernel rebuilds compiles the rebuild twice); default-suite time
@pytest.mark.slow
def test_gradient_through_kernel_updates_matches_finite_differences():
    """d(reaction of a compressed JC block)/d(yield A) with an updated-Lagrangian kernel rebuilt
    every 5 steps (4 rebuilds, new searches and shape functions inside the scan)."""
    scene = {
        "name": "g", "geometry": {"shape": "box", "lo": [0, 0, 0], "hi": [3 * H, 3 * H, 3 * H], "spacing": H},
        "material": {"model": "johnson_cook", "density": 7800.0, "E": 2.0e11, "nu": 0.3, "A": 2.0e8, "B": 5.0e8,
                     "n": 0.5, "C": 0.0},
        "spg": {"KERNEL": 0, "SMSTEP": 5},
        "bc": [{"name": "base", "set": {"plane": {"axis": "z", "value": 0.0}}, "fixed": ["x", "y", "z"]},
               {"name": "push", "set": {"plane": {"axis": "z", "value": 3 * H}}, "velocity": ["free", "free", -20.0]}],
        "probe": [{"name": "f", "set": {"plane": {"axis": "z", "value": 0.0}}, "quantity": "reaction_force", "component": "z"}],
        "time": {"end_time": 1e-5},
    }
    problem = fixed_steps(setup(scene))
    base = material_params(problem.scene, problem.dtype)
    v0 = jnp.zeros((problem.n, 3))

    def reaction(A):
        params = run_params(problem, dataclasses.replace(base, A=A))
        _, rec = run_chunk(problem.model, make_static(problem), params, initial_state(problem, params, v0), 20)
        return jnp.sum(rec["f"])

    A0 = jnp.asarray(2.0e8)
    g = jax.grad(reaction)(A0)
    h = 1e-4 * A0  # central difference: truncation O(h^2) ~ 1e-8 relative, round-off ~1e-12/1e-4
    fd = (reaction(A0 + h) - reaction(A0 - h)) / (2 * h)
    assert abs(float(fd)) > 0
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


def test_gradient_of_torque_with_respect_to_friction_matches_finite_differences():
    problem = fixed_steps(setup(plate(FS=0.2, FD=0.2, v_eps=1.0, origin=[0.0, 0.0, -2.0e-5])))
    static, params = make_static(problem), run_params(problem)
    s0 = initial_state(problem, params, jnp.zeros((problem.n, 3)))

    def torque(fs):
        tp = dataclasses.replace(params.contact, fs=fs, fd=fs)
        _, rec = run_chunk(problem.model, static, dataclasses.replace(params, contact=tp), s0, 40)
        return jnp.sum(rec["torque_Nm"])

    mu = jnp.asarray(0.2)
    g = jax.grad(torque)(mu)
    h = 1e-5
    fd = (torque(mu + h) - torque(mu - h)) / (2 * h)
    assert float(fd) > 0  # more friction, more resisting torque
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


def test_gradient_through_graded_bond_failure_matches_finite_differences():
    """d(kinetic energy of a block pulled apart)/d(yield A) with graded bond failure (FS 0.02,
    band 1: the bonds fade while eps_p crosses 0.01-0.03), total-Lagrangian kernel, two checks
    with fading bonds inside the scan. The failure quantity is differentiated, so A also acts
    through the bond weights; the check asserts that it does (weights strictly inside (0, 1)).
    Forward mode (jvp), whose primal output also gives the finite differences: one compile."""
    from test_kernel_update import block
    geometry = {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [3 * H, 3 * H, 3 * H], "spacing": H}
    problem = fixed_steps(setup(block(geometry=geometry, spg={"total_lagrangian": True, "SMSTEP": 5, "FS": 0.02,
                                                              "failure_band": 1.0})))
    base = material_params(problem.scene, problem.dtype)
    X = jnp.asarray(problem.particles.X)
    v0 = (X - X.mean(0)) @ jnp.diag(jnp.array([4.0e4, -2.0e4, -2.0e4]))  # 1/s, isochoric stretch

    @jax.jit
    def tangent(A):
        def run(A):
            params = run_params(problem, dataclasses.replace(base, A=A))
            s, _ = run_chunk(problem.model, make_static(problem), params, initial_state(problem, params, v0), 10)
            return jnp.sum(problem.base_mass[:, None] * s.v**2), s.kernel.bond
        return jax.jvp(run, (A,), (jnp.ones_like(A),), has_aux=True)

    A0 = jnp.asarray(2.0e8)
    value, g, bond = tangent(A0)
    w = np.asarray(bond)[np.asarray(problem.kernel_build.mask)]
    assert np.any((w > 0) & (w < 1))  # failure is in play
    h = 1e-4 * A0  # central difference: truncation O(h^2) ~ 1e-8 relative, round-off ~1e-12/1e-4
    fd = (tangent(A0 + h)[0] - tangent(A0 - h)[0]) / (2 * h)
    assert abs(float(fd)) > 0
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


@pytest.mark.slow  # 19 s: the suite's time budget; the friction gradient through the same tool stays
def test_gradients_with_respect_to_the_tool_spin_and_feed_match_finite_differences():
    """d(torque)/d(tool.rpm) and d(thrust)/d(tool.feed): the spindle speed and the plunge speed
    are run parameters (``MotionParams``, physical values, the step applies time_scale), so the
    tool's pose and surface velocity carry their derivative. 40 fixed steps of the clamped plate,
    the tip pressed 20 um in; relative FD steps of 1e-6 stay inside one smooth piece of the
    contact, and 1e-5 bounds truncation and round-off."""
    from spg_jax.parameters import with_values

    problem = fixed_steps(setup(plate(FS=0.2, FD=0.2, v_eps=1.0, origin=[0.0, 0.0, -2.0e-5])))
    static, params = make_static(problem), run_params(problem)
    s0 = initial_state(problem, params, jnp.zeros((problem.n, 3)))

    def sums(rpm, feed):
        p = with_values(params, {"tool.rpm": rpm, "tool.feed": feed}, "johnson_cook")
        _, rec = run_chunk(problem.model, static, p, s0, 40)
        return jnp.sum(rec["torque_Nm"]), jnp.sum(rec["thrust_N"])

    rpm, feed = jnp.asarray(30000.0), jnp.asarray(5.0)
    jac = jax.jacfwd(lambda p: jnp.stack(sums(p[0], p[1])))(jnp.stack([rpm, feed]))  # one compile, two tangents
    g_rpm, g_feed = jac[0, 0], jac[1, 1]
    fd_rpm = (sums(rpm * (1 + 1e-6), feed)[0] - sums(rpm * (1 - 1e-6), feed)[0]) / (2e-6 * rpm)
    fd_feed = (sums(rpm, feed * (1 + 1e-6))[1] - sums(rpm, feed * (1 - 1e-6))[1]) / (2e-6 * feed)
    assert float(fd_rpm) != 0.0 and float(fd_feed) > 0  # a faster plunge presses harder
    np.testing.assert_allclose(float(g_rpm), float(fd_rpm), rtol=1e-5)
    np.testing.assert_allclose(float(g_feed), float(fd_feed), rtol=1e-5)
