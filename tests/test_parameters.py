"""The run parameters (``spg_jax.parameters``): one declaration per parameter, from which the
scene schema, the calibration's fittable names and the scalar addresses derive."""
import dataclasses

import jax.numpy as jnp
import pytest

from spg_jax.calibration import JobError, load_job
from spg_jax.calibration.forward import fittable_fields, make_scene_forward
from spg_jax.calibration.job import ParameterSpec
from spg_jax.parameters import GROUPS, RunParams, locate, scalar_names, scene_fields, with_values
from spg_jax.problem import initial_state, run_params, setup
from spg_jax.scene import LISTS, SECTIONS, load_scene

PUSHED = {
    "name": "pushed", "geometry": {"shape": "box", "lo": [0.0] * 3, "hi": [2e-3] * 3, "spacing": 1e-3},
    "initial": {"velocity": [0.0, 0.0, -1.0]},
    "bc": [{"name": "base", "set": {"plane": {"axis": "z", "value": 0.0}}, "fixed": ["z"]},
           {"name": "push", "set": {"plane": {"axis": "x", "value": 0.0}}, "velocity": [2.0, "free", 0.5]}],
    "time": {"end_time": 1e-6},
}


def test_the_scene_schema_holds_the_declared_fields_themselves():
    """Every field of every parameter group is the very ``Field`` its pytree declares (one
    declaration: unit, range, meaning), in the scene section the group lives in."""
    for model in ("elastic", "johnson_cook"):
        for name, (group, field, spec) in scene_fields(model).items():
            section, key = name.split(".")
            table = LISTS[section] if section in LISTS else SECTIONS[section]
            assert table[key] is spec, name
            assert group in {f.name for f in dataclasses.fields(RunParams)}, group
    assert set(GROUPS) | {"material"} == {f.name for f in dataclasses.fields(RunParams)}
    assert SECTIONS["tool"]["feed"].unit == "m/s" and SECTIONS["tool"]["rpm"].unit == "1/min"


def test_scalar_names_address_scalars_vector_components_and_prescribed_bc_components():
    scene = load_scene(PUSHED)
    names = scalar_names(scene)
    assert {"material.E", "initial.velocity.z"} <= set(names)
    # the pushed block has no tool and no wall: none of their parameters is listed
    assert not [n for n in names if n.startswith(("tool.", "wall."))]
    with_both = scalar_names(load_scene({**PUSHED, "tool": {"enabled": True}, "wall": {"enabled": True}}))
    assert {"tool.feed", "tool.rpm", "tool.FS", "wall.alpha"} <= set(with_both)
    # the push entry prescribes x and z; y is free, and the base entry only holds (no velocity)
    assert [n for n in names if n.startswith("bc.")] == ["bc.1.velocity.x", "bc.1.velocity.z"]
    assert locate("bc.1.velocity.z", "elastic")[:3] == ("motion", "bc_velocity", (1, 2))
    assert locate("initial.velocity.y", "elastic")[:3] == ("motion", "initial_velocity", (1,))
    assert locate("tool.FS", "elastic")[:3] == ("contact", "fs", ())
    assert locate("initial.velocity.z", "elastic")[3].unit == "m/s"
    for bad in ("initial.velocity", "material.A", "geometry.spacing", "bc.1.velocity.w"):
        with pytest.raises(KeyError):
            locate(bad, "elastic")  # a vector as a whole, another model's field, a set-up field


def test_with_values_sets_what_the_scene_would_set():
    """Parameters set through ``with_values`` equal those of the scene set up with the same
    values: the motion group carries the physical velocities, the initial state applies them."""
    problem = setup(PUSHED)
    params = with_values(run_params(problem), {"initial.velocity.x": 0.25, "bc.1.velocity.z": -0.75,
                                               "material.E": 1.5e11}, "elastic")
    scene = {**PUSHED, "initial": {"velocity": [0.25, 0.0, -1.0]},
             "bc": [PUSHED["bc"][0], {**PUSHED["bc"][1], "velocity": [2.0, "free", -0.75]}],
             "material": {"E": 1.5e11}}
    ref = run_params(setup(scene))
    for a, b in zip(jax_leaves(params), jax_leaves(ref)):
        assert jnp.array_equal(a, b)
    v = initial_state(problem, params).v
    assert jnp.all(v == jnp.asarray([0.25, 0.0, -1.0]))


def jax_leaves(tree):
    import jax
    return jax.tree_util.tree_leaves(tree)


def test_calibration_fits_velocities_by_their_scalar_names(tmp_path):
    """The fittable names of a scene include the tool's spin and feed, the initial velocity's
    components and the prescribed bc components; a free component is refused with the reason,
    and the unit of a component is its vector's."""
    drilling = load_scene("drilling", preset="quick")
    fit = fittable_fields(drilling)
    assert {"tool.feed", "tool.rpm", "initial.velocity.z", "tool.COF"} <= set(fit)
    pushed = load_scene(PUSHED)
    assert {"bc.1.velocity.x", "bc.1.velocity.z"} <= set(fittable_fields(pushed))
    assert "tool.feed" not in fittable_fields(pushed)
    spec = lambda name, start, lo, hi: ParameterSpec(name, start, lo, hi, "m/s")
    with pytest.raises(JobError, match="free component is no parameter"):
        make_scene_forward(PUSHED, [spec("bc.1.velocity.y", 1.0, 0.0, 2.0)], [], "time", check=False)
    with pytest.raises(JobError, match="no tool"):
        make_scene_forward(PUSHED, [spec("tool.feed", 1.0, 0.5, 2.0)], [], "time", check=False)
    fwd = make_scene_forward(PUSHED, [spec("bc.1.velocity.z", 0.6, 0.1, 1.0), spec("initial.velocity.z", -0.5, -2.0, 0.0)],
                             [], "time", check=False)
    # the set-up ran at the start values (the vector with its component set) ...
    assert fwd.problem.scene["bc"][1]["velocity"] == [2.0, "free", 0.6]
    assert fwd.problem.scene["initial"]["velocity"] == [0.0, 0.0, -0.5]
    # ... and the forward's parameters follow theta
    params = fwd.params({"bc.1.velocity.z": jnp.asarray(0.8), "initial.velocity.z": jnp.asarray(-1.5)})
    assert params.motion.bc_velocity.tolist() == [[0.0, 0.0, 0.0], [2.0, 0.0, 0.8]]
    assert params.motion.initial_velocity.tolist() == [0.0, 0.0, -1.5]
    raw = {"scene": "drilling", "preset": "quick",
           "parameter": [{"name": "tool.feed", "start": 1.7e-3, "lower": 1e-3, "upper": 3e-3, "unit": "mm/min"}],
           "target": [{"file": "t.csv"}]}
    (tmp_path / "t.csv").write_text("travel_mm,thrust_N\n0,0\n1,1\n")
    with pytest.raises(JobError, match="declares it in 'm/s'"):
        load_job(raw, folder=tmp_path)
