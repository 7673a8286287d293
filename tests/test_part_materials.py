"""Parts with their own material: the scene's [[part]] material table, the masses of interface
nodes between materials, the stable step, a wave crossing an impedance jump against the
reflection coefficient of elastic waves, gradients through a part's material, the parameter
names."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.calibration.forward import fittable_fields
from spg_jax.cli import parameter_table
from spg_jax.integrate import run_chunk
from spg_jax.parameters import locate, scalar_names, with_values
from spg_jax.problem import initial_state, make_static, run_params, setup
from spg_jax.runner import run
from spg_jax.scene import SceneError, load_scene, material_tables, part_materials
from spg_fixtures import assert_relative_jvps_match_central_differences

L, H, WIDTH = 0.078, 2.0e-3, 0.004  # the bar_wave scene's half length, spacing, width (m)
RHO, E = 8000.0, 193.0e9  # its material (kg/m^3, Pa)


def _bar(section: str, material: dict, extra: dict | None = None):
    """The bar_wave scene with a second bar [L, 2L] (section, own material) sharing the
    interface nodes, a 6 us pulse from the piston (the SPG/FEM interface test's set-up)."""
    over = {"bc.0.ramp": 3.0e-6, "bc.0.stop": 6.0e-6, "time.end_time": 22.0e-6, "time.dt": 2.3e-7, "probe": [],
            "part": [{"name": "far", "section": section, "shape": "box", "lo": [L, 0.0, 0.0],
                      "hi": [2 * L, WIDTH, WIDTH], "spacing": H, "material": material}], **(extra or {})}
    problem = setup("bar_wave", over)
    return problem, run(problem, None, progress=False, write_frames=False)


def test_a_part_material_replaces_the_scenes_fields_and_keeps_the_rest():
    scene = load_scene("bar_wave", {"part": [
        {"name": "a", "shape": "box", "lo": [L, 0, 0], "hi": [2 * L, WIDTH, WIDTH], "spacing": H},
        {"name": "b", "shape": "box", "lo": [2 * L, 0, 0], "hi": [3 * L, WIDTH, WIDTH], "spacing": H,
         "material": {"E": 7.0e10, "density": 2700.0}}]})
    tables = material_tables(scene)
    assert part_materials(scene) == (0, 1) and len(tables) == 2
    assert tables[1]["E"] == 7.0e10 and tables[1]["density"] == 2700.0 and tables[1]["nu"] == tables[0]["nu"]
    assert "part.1.material.E" in scalar_names(scene) and "part.0.material.E" not in scalar_names(scene)
    assert "part.1.material.density" in fittable_fields(scene)
    assert locate("part.1.material.E", "elastic")[:3] == ("material", "E", ())


@pytest.mark.parametrize("material, words", [
    ({"model": "johnson_cook"}, "every part has the scene's material model"),
    ({"heating": True}, "setting of the whole scene"),
    ({"Young": 1.0}, "unknown key part.0.material.Young"),
    ({"E": -1.0}, "part.0.material.E"),
    ({"library": "nonesuch"}, "part.0.material.library"),
])
def test_a_part_material_the_scene_cannot_take_is_refused_with_the_reason(material, words):
    with pytest.raises(SceneError, match=words):
        load_scene("bar_wave", {"part": [{"name": "a", "shape": "box", "lo": [L, 0, 0], "hi": [2 * L, WIDTH, WIDTH],
                                          "spacing": H, "material": material}]})


@pytest.mark.parametrize("section", ["fem", "spg"])
def test_interface_nodes_carry_each_materials_share_and_the_stiffer_part_sets_the_step(section):
    """A node on the interface of two materials has rho_1 V_1 + rho_2 V_2 (its shares); a far
    bar four times stiffer has waves twice as fast, so (at equal spacing) half the stable step."""
    over = {"probe": [], "part": [{"name": "far", "section": section, "shape": "box", "lo": [L, 0, 0],
                                   "hi": [2 * L, WIDTH, WIDTH], "spacing": H, "material": {"density": 3 * RHO}}]}
    p = setup("bar_wave", over)
    x = p.particles.X[:, 0]
    near, far, shared = x < L - 1e-9, x > L + 1e-9, np.abs(x - L) < 1e-9
    np.testing.assert_allclose(p.base_mass.sum(), (RHO + 3 * RHO) * L * WIDTH ** 2, rtol=1e-12)
    half = p.particles.volume[shared] / 2  # each side's share of an interface node
    np.testing.assert_allclose(p.base_mass[shared], (RHO + 3 * RHO) * half, rtol=1e-12)
    np.testing.assert_allclose(p.base_mass[far].sum() + 0.75 * p.base_mass[shared].sum(),
                               3 * RHO * L * WIDTH ** 2, rtol=1e-12)
    np.testing.assert_allclose(p.base_mass[near] / p.particles.volume[near], RHO, rtol=1e-12)
    np.testing.assert_allclose(p.base_mass[far] / p.particles.volume[far], 3 * RHO, rtol=1e-12)
    same = setup("bar_wave", {**over, "part": [{**over["part"][0], "material": {}}]})
    stiff = setup("bar_wave", {**over, "part": [{**over["part"][0], "material": {"E": 4 * E}}]})
    ratio = stiff.dt_critical / same.dt_critical
    # the step of the stiffer part, halved; for SPG the interface particles' mixed rows (half
    # of each material's mass share next to a stiff row) lower it a little further
    assert 0.40 < ratio <= 0.5 * (1 + 1e-6), ratio


@pytest.mark.parametrize("section", ["fem", "spg"])
def test_a_wave_crossing_an_impedance_jump_reflects_the_elastic_share(section):
    """A pulse in the bar (impedance Z1 = rho c) meets a bar of twice the density and twice the
    modulus (same wave speed, Z2 = 2 Z1), sharing the interface nodes. Plane elastic waves reflect
    the fraction R^2 = ((Z2 - Z1) / (Z2 + Z1))^2 = 1/9 of the energy that reaches the interface
    and transmit 1 - R^2. The reflected wave is the velocity of the run minus that of the same
    bars in one material (linearity), its energy twice its kinetic energy (a travelling wave);
    the transmitted energy is twice the far bar's kinetic energy. The share of the reflection
    in what reached the interface (the dispersive tail of the 6 us pulse, about 5 % of the work,
    has not yet) is within 2 % of R^2: the same interface between equal materials reflects
    under 2 % of the energy (test_hexahedron), an amplitude the few-percent error bounds."""
    ratio = 2.0
    coupled, res_c = _bar(section, {"density": ratio * RHO, "E": ratio * E})
    reference, res_r = _bar(section, {})
    near = coupled.particles.X[:, 0] < L - 1e-9
    m = np.asarray(coupled.base_mass)
    dv = np.asarray(res_c.state.v) - np.asarray(res_r.state.v)
    reflected = np.sum(m[near] * np.sum(dv[near] ** 2, axis=1))
    v = np.asarray(res_c.state.v)
    transmitted = np.sum(m[~near] * np.sum(v[~near] ** 2, axis=1))
    work = res_c.history["external_work_J"][-1]
    assert 0.9 * work < reflected + transmitted <= work  # most of the pulse has met the interface
    r2 = ((ratio - 1) / (ratio + 1)) ** 2
    share = reflected / (reflected + transmitted)
    assert abs(share / r2 - 1) < 0.02, (share, r2)
    # the piston work is the same: the reflection has not come back to it
    np.testing.assert_allclose(work, res_r.history["external_work_J"][-1], rtol=1e-9)


def _two_material_impact(**spg):
    """A Johnson-Cook block hitting a rigid wall: an SPG lower half and a hexahedral upper half
    of its own (stiffer, lighter, softer-yielding) material, sharing the nodes of the plane
    between them; spg: the SPG settings (default: the initial kernel throughout)."""
    h = 1.0e-3
    box = lambda z0, z1: {"shape": "box", "lo": [0, 0, z0 * h], "hi": [3 * h, 3 * h, z1 * h], "spacing": h}
    return {
        "name": "impact", "geometry": box(0, 2),
        "part": [{"name": "top", "section": "fem", **box(2, 4),
                  "material": {"density": 7800.0, "E": 2.0e11, "A": 3.0e8}}],
        "material": {"model": "johnson_cook", "density": 8960.0, "E": 1.17e11, "nu": 0.35, "A": 4.0e8, "B": 1.0e8,
                     "n": 1.0, "C": 0.0},
        "initial": {"velocity": [0.0, 0.0, -150.0]}, "spg": spg or {"total_lagrangian": True},
        "wall": {"enabled": True, "method": "kinematic"}, "time": {"end_time": 4.0e-6},
    }


def _energy_gradient(scene: dict, name: str, value: float, n_steps: int):
    """(jvp, central difference) of the internal + hourglass energy after n_steps fixed steps
    with respect to the scalar name at value (float64, relative step 1e-4)."""
    problem = setup(scene)
    problem = dataclasses.replace(problem, model=dataclasses.replace(problem.model, adaptive_dt=False))
    assert problem.n_elements == 18 and problem.assembly.n_materials == 2
    static, params = make_static(problem), run_params(problem)
    state0 = initial_state(problem, params)
    layout = part_materials(problem.scene)

    @jax.jit
    def energy(v):
        p = with_values(params, {name: v}, "johnson_cook", layout)
        _, rec = run_chunk(problem.model, static, p, state0, n_steps)
        return rec["internal_energy_J"][-1] + rec["hourglass_energy_J"][-1]

    x0 = jnp.asarray(value)
    _, tangent = jax.jit(lambda v: jax.jvp(energy, (v,), (jnp.ones_like(v),)))(x0)
    step = 1e-4 * value
    return float(tangent), float((energy(x0 + step) - energy(x0 - step)) / (2 * step))


# only the part's A runs in the default suite (its 15-minute budget); the others are slow tests
@pytest.mark.parametrize("name, value", [
    pytest.param("material.A", 4.0e8, marks=pytest.mark.slow), ("part.0.material.A", 3.0e8),
    pytest.param("part.0.material.density", 7800.0, marks=pytest.mark.slow),
    pytest.param("part.0.material.E", 2.0e11, marks=pytest.mark.slow)])
def test_gradient_through_a_parts_own_material_matches_central_differences(name, value):
    """d(internal + hourglass energy after 40 steps of a plastic impact)/d(a field of one of the
    two materials): jvp against central differences in float64."""
    tangent, fd = _energy_gradient(_two_material_impact(), name, value, 40)
    assert abs(fd) > 0
    np.testing.assert_allclose(tangent, fd, rtol=1e-5)


@pytest.mark.slow  # about 15 s: the in-loop rebuild compiled for the primal and the tangent
def test_gradient_through_two_materials_with_kernel_updates_matches_central_differences():
    """As above with the SPG half's kernel rebuilt every 5 steps (updated Lagrangian; the step
    re-estimate sees each particle's moduli): d(energy after 20 steps)/d(the element part's E)."""
    tangent, fd = _energy_gradient(_two_material_impact(KERNEL=0, SMSTEP=5), "part.0.material.E", 2.0e11, 20)
    assert abs(fd) > 0
    np.testing.assert_allclose(tangent, fd, rtol=1e-5)


def test_names_of_a_parts_material_address_its_own_values():
    problem = setup(_two_material_impact())
    params = run_params(problem)
    layout = part_materials(problem.scene)
    np.testing.assert_array_equal(params.material.A, [4.0e8, 3.0e8])
    changed = with_values(params, {"part.0.material.A": 3.5e8, "material.B": 2.0e8}, "johnson_cook", layout)
    np.testing.assert_array_equal(changed.material.A, [4.0e8, 3.5e8])
    np.testing.assert_array_equal(changed.material.B, [2.0e8, 1.0e8])
    with pytest.raises(KeyError, match="part 1"):
        with_values(params, {"part.1.material.A": 1.0}, "johnson_cook", layout)
    row = next(line for line in parameter_table(problem.scene).splitlines() if line.startswith("part.0.material.A "))
    assert "3e+08" in row and "Pa" in row and "yes" in row  # value, unit, fittable
    one = run_params(setup("bar_wave", {"probe": []}))
    with pytest.raises(KeyError, match="one material"):
        with_values(one, {"part.0.material.E": 1.0}, "elastic", ())


T_ROOM, K_304 = 293.15, 16.2  # K; W/(m K), aisi304_m2's conductivity


def _two_material_bar(section: str, end_time: float):
    """A 3 x 3 x 12 mm AISI 304 bar, its lower half of section (material 0), its upper half a
    hexahedral part of its own material (k2 = 3 k1, density 4000 kg/m^3, cp 900 J/(kg K)), end
    faces held 100 K apart, conduction only (time_scale 2e6)."""
    h, length = 1.0e-3, 12.0e-3
    box = lambda z0, z1: {"shape": "box", "lo": [0.0, 0.0, z0], "hi": [3 * h, 3 * h, z1], "spacing": h}
    ends = [{"name": f"z{z:g}", "set": {"plane": {"axis": "z", "value": z}}, "kind": "temperature",
             "temperature": T_ROOM + 100.0 * (1.0 - z / length)} for z in (0.0, length)]
    return {"name": "two_material_bar", "geometry": {**box(0.0, length / 2), "section": section},
            "part": [{"name": "upper", "section": "fem", **box(length / 2, length),
                      "material": {"conductivity": 3 * K_304, "density": 4000.0, "cp": 900.0}}],
            "material": {"model": "johnson_cook", "library": "aisi304_m2"},
            "spg": {"FS": 1e11, "total_lagrangian": True}, "thermal": {"enabled": True}, "thermal_bc": ends,
            "time": {"end_time": end_time, "time_scale": 2e6}, "output": {"frames": 0}}


@pytest.mark.parametrize("section, tolerance", [("fem", 1e-8),
                                                pytest.param("spg", 2e-2, marks=pytest.mark.slow)])
def test_steady_conduction_through_two_materials_meets_at_the_series_temperature(section, tolerance):
    """A 3 x 3 x 12 mm AISI 304 bar (k1 = 16.2 W/(m K)) whose upper half is a part of its own
    material (k2 = 3 k1, and another density and heat capacity), end faces held 100 K apart:
    the steady flux is continuous, so each half is linear and the interface sits at
    T_i = (k1 T_0 + k2 T_L) / (k1 + k2), 25 K above the cold end. Hexahedra in both halves hold
    linear fields exactly (1e-8 of the difference after 25 decay times of the slowest mode, as
    the single-material bar in test_thermal_fem); with the lower half as SPG particles, the
    SPG/FEM interface's own defect (the particles' support ends there as at a free surface:
    1.6 % of the difference at the interface nodes with k2 = k1, 1.3 % here) is held to the 2 %
    of the conduction tests across an interface. The heat ledger closes to round-off."""
    length, k1 = 12.0e-3, K_304
    scene = _two_material_bar(section, 90.0)
    p = setup(scene)
    assert p.assembly.n_materials == 2
    res = run(p, progress=False)
    z = p.particles.X[:, 2]
    t_i = T_ROOM + 100.0 * k1 / (k1 + 3 * k1)
    exact = np.where(z < length / 2, T_ROOM + 100.0 + (t_i - T_ROOM - 100.0) * z / (length / 2),
                     t_i + (T_ROOM - t_i) * (z - length / 2) / (length / 2))
    T = np.asarray(res.state.history["T"])
    assert np.abs(T - exact).max() / 100.0 < tolerance, np.abs(T - exact).max() / 100.0
    hist = res.history
    assert abs(hist["heat_balance_J"][-1]) < 1e-9 * np.abs(hist["boundary_heat_J"]).max()


@pytest.mark.slow  # about 28 s (eight runs for the differences): the default suite's time
def test_gradients_through_conduction_in_two_materials():
    """d(heat content, temperature at mid-height of the upper half, heat out through the held
    faces) after 5 s of the two-material bar (SPG lower half) / d(each half's conductivity, the
    upper half's cp and density): jvp against central differences in float64 (1e-5)."""
    p = setup(_two_material_bar("spg", 5.0))
    base, static = run_params(p), make_static(p)
    state0 = initial_state(p, base)
    layout = part_materials(p.scene)
    names = ("material.conductivity", "part.0.material.conductivity", "part.0.material.cp",
             "part.0.material.density")
    x0 = np.array([K_304, 3 * K_304, 900.0, 4000.0])
    probe = jnp.asarray(np.abs(p.particles.X[:, 2] - 9.0e-3) < 1e-9)

    def outputs(x):
        params = with_values(base, dict(zip(names, x)), "johnson_cook", layout)
        state, rec = run_chunk(p.model, static, params, state0, p.n_steps)
        T = state.history["T"]
        return jnp.stack([rec["heat_J"][-1], jnp.sum(jnp.where(probe, T, 0.0)), rec["boundary_heat_J"][-1]])

    assert_relative_jvps_match_central_differences(jax.jit(outputs), x0, names, step=1e-5, rtol=1e-5)
