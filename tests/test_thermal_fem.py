"""Heat in finite elements: the temperature as a nodal field over SPG particles and hexahedra,
conduction through the elements against analytic solutions, its conservation and stable step,
the elements' plastic heat, and gradients through a mixed body."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from spg_jax import thermal
from spg_jax.integrate import node_temperature, run_chunk
from spg_jax.parameters import with_values
from spg_jax.problem import hex_mesh, initial_state, make_static, run_params, setup
from spg_jax.runner import run
from spg_fixtures import assert_relative_jvps_match_central_differences

H = 1.0e-3  # m, node spacing
T_ROOM = 293.15
ALPHA_304 = 16.2 / (8000.0 * 500.0)  # m^2/s, diffusivity of aisi304_m2
UPPER_HALF = lambda z: {"box": [[-1.0, -1.0, z], [1.0, 1.0, 1.0]]}  # cells with centroid above z (m)


def bar(length, thermal_bc, end_time, time_scale, **geometry):
    """A 3 x 3 mm AISI 304 bar along z at rest, conduction only; geometry: section or fem_cells."""
    return {
        "name": "conduction_bar",
        "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [3 * H, 3 * H, length], "spacing": H, **geometry},
        "material": {"model": "johnson_cook", "library": "aisi304_m2"},
        "spg": {"FS": 1e11, "total_lagrangian": True},
        "thermal": {"enabled": True},
        "thermal_bc": thermal_bc,
        "time": {"end_time": end_time, "time_scale": time_scale},
        "output": {"frames": 0},
    }


# the bar as hexahedra alone: slow, for the suite's time budget (the interface case covers the elements too)
@pytest.mark.parametrize("overrides", [
    {"geometry.fem_cells": {"box": [[-1.0, -1.0, -1.0], [1.0, 1.0, 10.0e-3]]}},
    pytest.param({"geometry.section": "fem"}, marks=pytest.mark.slow)], ids=["first_10mm_fem", "all_fem"])
def test_conduction_into_elements_and_across_an_interface_matches_erfc(overrides):
    """The ``conduction`` scene (surface held 100 K above from t = 0, 40 nodes through the
    depth, 6 s) with its first 10 mm as hexahedra on SPG particles, and with the bar as
    hexahedra: T = T_s + (T_0 - T_s) erf(z / (2 sqrt(alpha t))) at every node within 2 % of the
    step (the acceptance bar of the SPG bar; measured 0.56 % and 0.12 %), and the heat the bar
    holds is the heat that came in through the face, to round-off."""
    p = setup("conduction", overrides)
    assert p.model.fem and p.n_elements > 0
    res = run(p, progress=False)
    z = p.particles.X[:, 2]
    exact = T_ROOM + 100.0 + (-100.0) * erf(z / (2.0 * np.sqrt(ALPHA_304 * 6.0)))
    error = np.abs(np.asarray(res.state.history["T"]) - exact).max() / 100.0
    assert error < 0.02, error
    h = res.history
    np.testing.assert_allclose(h["heat_J"][-1], -h["boundary_heat_J"][-1], rtol=1e-12)


def test_steady_linear_profile_in_elements_is_exact_with_held_end_faces():
    """Hexahedra between end faces held 100 K apart reach the linear profile exactly (1e-8 of
    the difference after 25 diffusion times, where the transient is down to exp(-25)): full
    integration gives a linear field its exact flux, so the elements have none of the SPG
    particles' boundary defect (3.5e-3 on the same bar held on its end faces alone)."""
    length = 12 * H
    ends = [{"name": f"z{z:g}", "set": {"plane": {"axis": "z", "value": z}}, "kind": "temperature",
             "temperature": T_ROOM + 100.0 * (1.0 - z / length)} for z in (0.0, length)]
    p = setup(bar(length, ends, end_time=90.0, time_scale=2e6, section="fem"))
    T = np.asarray(run(p, progress=False).state.history["T"])
    linear = T_ROOM + 100.0 * (1.0 - p.particles.X[:, 2] / length)
    assert np.abs(T - linear).max() / 100.0 < 1e-8


def test_mixed_conduction_conserves_heat_is_symmetric_and_its_stable_step_holds():
    """The body's conduction over SPG particles and hexahedra sharing an interface: sum (K T) = 0
    and <K a, b> = <a, K b> to 1e-13 for random fields, deformed particles and moved nodes, K a
    linear field on the undeformed mesh leaves no flux at interior element nodes, and the
    set-up's stable step is 0.985-0.99 of the dense limit 2 / lambda_max(C^-1 K) (the
    Lanczos margin, as for SPG alone)."""
    p = setup(bar(6 * H, [], end_time=1.0, time_scale=1e5, fem_cells=UPPER_HALF(3 * H)))
    n_spg = p.ops.volume.shape[0]
    assert 0 < n_spg < p.n and p.n_elements == 9 * 3
    mesh = hex_mesh(p.assembly, jnp.float64)
    rng = np.random.default_rng(1)
    X = p.particles.X
    x = jnp.asarray(X + 0.1 * H * rng.standard_normal(X.shape))
    F = jnp.asarray(np.eye(3) + 0.2 * rng.standard_normal((n_spg, 3, 3)))
    a, b = (jnp.asarray(rng.standard_normal(p.n)) for _ in range(2))
    Ka, Kb = (thermal.body_conduction(p.ops, F, f, 16.2, mesh, x) for f in (a, b))
    assert abs(float(jnp.sum(Ka))) < 1e-13 * float(jnp.sum(jnp.abs(Ka)))
    assert abs(float(jnp.dot(Ka, b) - jnp.dot(a, Kb))) < 1e-13 * abs(float(jnp.dot(Ka, b)))
    assert float(jnp.dot(Ka, a)) > 0
    # a linear field: no flux at the nodes only elements use, away from the bar's faces
    linear = jnp.asarray(X @ np.array([1.0, -2.0, 3.0]) / H)
    K_lin = np.asarray(thermal.body_conduction(p.ops, None, linear, 16.2, mesh, jnp.asarray(X)))
    inner = (np.arange(p.n) >= n_spg) & np.all((X[:, :2] > 0.5 * H) & (X[:, :2] < 2.5 * H), axis=1) & (X[:, 2] < 5.5 * H)
    assert inner.sum() == 8 and np.abs(K_lin[inner]).max() < 1e-12 * np.abs(K_lin).max()
    capacity = 8000.0 * 500.0 * p.particles.volume
    column = jax.jit(jax.vmap(lambda e: thermal.body_conduction(p.ops, None, e, 16.2, mesh, jnp.asarray(X))))
    op = np.asarray(column(jnp.eye(p.n))).T / np.sqrt(np.outer(capacity, capacity))
    lam = np.linalg.eigvalsh(0.5 * (op + op.T)).max()
    assert 0.985 < p.dt_thermal_critical / (2.0 / lam) <= 0.99 + 1e-9


def compressed_block(thermal_enabled, r=100.0, end_time=2.0e-3, time_scale=100.0):
    """A 4 mm AISI 304 cube, its upper half hexahedra on SPG particles below, every node driven
    by the affine velocity (r x / 2, r y / 2, -r z) (r in 1/s, physical; by default to 20 %
    compression in end_time s at time_scale): a uniform plastic flow, insulated.
    thermal_enabled: heat conduction; else adiabatic heating (material.heating) of each
    particle and element on its own."""
    coords = [i * H for i in range(5)]
    bcs = []
    for c, axis, factor in ((0, "x", 0.5), (1, "y", 0.5), (2, "z", -1.0)):
        for value in coords:
            velocity = ["free"] * 3
            velocity[c] = factor * r * value
            bcs.append({"name": f"{axis}{value:g}", "set": {"plane": {"axis": axis, "value": value}},
                        "velocity": velocity})
    return {
        "name": "compressed_block",
        "geometry": {"shape": "box", "lo": [0.0] * 3, "hi": [4 * H] * 3, "spacing": H, "fem_cells": UPPER_HALF(2 * H)},
        "material": {"model": "johnson_cook", "library": "aisi304_m2", "heating": not thermal_enabled},
        "spg": {"FS": 1e11, "total_lagrangian": True},
        "thermal": {"enabled": thermal_enabled},
        "bc": bcs,
        "time": {"end_time": end_time, "time_scale": time_scale, "rate_physical": True},
        "output": {"frames": 0},
    }


def test_plastic_heat_of_particles_and_elements_meets_at_the_shared_nodes():
    """Uniform plastic compression of the mixed cube: every particle and element heats alike,
    so with the nodal temperature every node, the interface's included, holds the adiabatic
    temperature of an element heated on its own (1e-10 of the rise: a node's heat capacity
    holds its SPG share and V/8 of each element, and each part's heat enters in its own share),
    a uniform field conducts none, and the heat the body holds is the plastic heat booked. With
    adiabatic heating alone, the nodes' output temperature is the same at every node."""
    hot = run(setup(compressed_block(True)), progress=False)
    adiabatic_problem = setup(compressed_block(False))
    adiabatic = run(adiabatic_problem, progress=False)
    T_elements = np.asarray(adiabatic.state.fem.history["T"])
    rise = T_elements.mean() - T_ROOM
    assert rise > 10.0 and np.ptp(T_elements) < 1e-10 * rise  # the flow was uniform and plastic
    T_nodes = np.asarray(hot.state.history["T"])
    np.testing.assert_allclose(T_nodes - T_ROOM, rise, rtol=1e-10)
    # adiabatic alone, the nodes' output temperature: the particles' own, the elements' mean
    T_out = np.asarray(node_temperature(make_static(adiabatic_problem), adiabatic.state))
    np.testing.assert_allclose(T_out - T_ROOM, rise, rtol=1e-10)
    h = hot.history
    np.testing.assert_allclose(h["heat_J"][-1], h["plastic_heat_J"][-1], rtol=1e-10)
    assert abs(h["heat_balance_J"][-1]) < 1e-10 * h["heat_J"][-1]


@pytest.mark.slow  # the default suite's 15-minute budget (about 12 s)
def test_gradients_through_conduction_and_plastic_heat_in_a_mixed_body():
    """d(heat content, hottest node, heat out through the base) / d(conductivity, yield A, heat
    capacity) over the run (34 steps) of the mixed cube compressed by 2 % at 5 1/s on a base
    held at room temperature, conducting every 10 steps (the base takes 0.05 J of the 0.37 J of
    plastic heat): jvp against central differences in float64, 1e-5 (measured 1.2e-6 at worst)."""
    scene = compressed_block(True, r=5.0, end_time=4.0e-3, time_scale=1.0e3)
    scene["thermal_bc"] = [{"name": "base", "set": {"plane": {"axis": "z", "value": 0.0}}, "kind": "temperature"}]
    scene["thermal"]["interval"] = 10
    p = setup(scene)
    base, static = run_params(p), make_static(p)
    state0 = initial_state(p, base)
    names = ("material.conductivity", "material.A", "material.cp")
    x0 = np.array([16.2, float(base.material.A), 500.0])

    def outputs(x):
        params = with_values(base, dict(zip(names, x)), "johnson_cook")
        state, rec = run_chunk(p.model, static, params, state0, p.n_steps)
        T = state.history["T"]
        return jnp.stack([rec["heat_J"][-1], jnp.sum(T * jax.nn.softmax(T)), rec["boundary_heat_J"][-1]])

    assert_relative_jvps_match_central_differences(jax.jit(outputs), x0, names, step=1e-5, rtol=1e-5)
