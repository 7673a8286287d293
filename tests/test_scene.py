"""Scene schema, validation messages, presets, ``--set`` overrides and mesh-file geometry.

Every rejected input must raise SceneError with a message that names the field, the value and
what is allowed. The tests that need ``setup`` share one tiny geometry (a 4 x 4 x 4 particle box,
1 mm spacing) so that its kernel operators and time-step estimate compile once.
"""
import math

import meshio
import numpy as np
import pytest

from spg_jax.particles import box_mesh
from spg_jax.scene import (
    LISTS, SECTIONS, TOP, SceneError, apply_override, describe, load_scene, parse_override, validate,
)
from spg_jax.runner import run
from spg_jax.problem import setup
from spg_fixtures import with_sections

H = 1.0e-3  # m, lattice spacing of the tiny box
TINY = {
    "name": "tiny",
    "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [3 * H, 3 * H, 3 * H], "spacing": H},
    "spg": {"total_lagrangian": True},  # steps exactly as asked (kernel updates round to SMSTEP)
    "time": {"end_time": 4.0e-7},
    "output": {"frames": 1},
    "bc": [{"name": "clamp", "set": {"plane": {"axis": "x", "value": 0.0}}, "fixed": ["x", "y", "z"]}],
}


def scene(**sections):
    """The tiny scene with sections replaced/updated: scene(material={"E": 1.0})."""
    return with_sections(TINY, **sections)


@pytest.fixture(scope="module")
def tiny_problem():
    return setup(scene())


# ----------------------------------------------------------------------------- structure


def test_defaults_are_filled_and_validation_is_idempotent():
    s = load_scene(scene())
    assert s["material"]["E"] == 2.0e11 and s["spg"]["DX"] == 1.6 and s["time"]["safety"] == 0.9
    assert s["bc"][0]["velocity"] == ["free", "free", "free"] and s["probe"] == []
    assert validate(s) == s
    assert load_scene(s) == s


def test_unknown_top_level_key():
    with pytest.raises(SceneError, match=r"unknown key 'materials'; allowed top-level keys: \[") as e:
        load_scene(scene(materials={"E": 1.0e11}))
    for key in (*SECTIONS, *LISTS, *TOP, "preset"):
        assert repr(key) in str(e.value)


@pytest.mark.parametrize("section, entry", [("material", "youngs_modulus"), ("time", "dt_s"), ("spg", "dx")])
def test_unknown_key_in_a_section_lists_the_allowed_keys(section, entry):
    with pytest.raises(SceneError, match=rf"unknown key {section}\.{entry}; allowed keys: \[") as e:
        load_scene(scene(**{section: {entry: 1.0}}))
    for key in SECTIONS[section]:
        assert repr(key) in str(e.value)


def test_unknown_key_in_a_list_item_names_the_item():
    bad = scene()
    bad["bc"][0]["speed"] = 1.0
    with pytest.raises(SceneError, match=r"unknown key bc\.0\.speed; allowed keys: \[.*'velocity'"):
        load_scene(bad)


@pytest.mark.parametrize("section, key, value, expected", [
    ("material", "E", "steel", "float"),
    ("material", "E", True, "float"),
    ("spg", "ISPLINE", 1.5, "int"),
    ("output", "frames", "ten", "int"),
    ("geometry", "lo", 0.0, "list"),
    ("material", "heating", "yes", "bool"),
])
def test_wrong_type_names_field_value_and_expected_type(section, key, value, expected):
    with pytest.raises(SceneError, match=rf"{section}\.{key} = {value!r} has the wrong type: expected {expected}"):
        load_scene(scene(**{section: {key: value}}))


def test_a_section_that_is_not_a_table():
    with pytest.raises(SceneError, match=r"geometry must be a table, got 5"):
        load_scene(scene(geometry=5))
    with pytest.raises(SceneError, match=r"bc must be an array of tables \(\[\[bc\]\]\)"):
        load_scene(scene(bc={"set": {"all": True}}))


# ----------------------------------------------------------------------------- ranges


@pytest.mark.parametrize("section, key, value, allowed", [
    ("geometry", "spacing", 0.0, r"\(0\.0, inf\)"),
    ("geometry", "spacing", -1.0e-3, r"\(0\.0, inf\)"),
    ("material", "density", 0.0, r"\(0\.0, inf\)"),
    ("material", "density", -7850.0, r"\(0\.0, inf\)"),
    ("material", "E", 0.0, r"\(0\.0, inf\)"),
    ("material", "E", -2.0e11, r"\(0\.0, inf\)"),
    ("material", "E", math.inf, r"\(0\.0, inf\)"),
    ("material", "nu", 0.5, r"\(-1\.0, 0\.5\)"),
    ("material", "nu", -1.0, r"\(-1\.0, 0\.5\)"),
    ("material", "nu", 0.7, r"\(-1\.0, 0\.5\)"),
    ("spg", "DX", 0.9, r"\(1\.0, inf\)"),
    ("spg", "DY", 0.9, r"\(1\.0, inf\)"),
    ("spg", "DZ", 0.9, r"\(1\.0, inf\)"),
    ("time", "end_time", 0.0, r"\(0\.0, inf\)"),
    ("time", "dt", -1.0e-7, r"\[0\.0, inf\)"),
    ("time", "safety", 1.5, r"\(0\.0, 1\.0\]"),
])
def test_out_of_range_names_field_value_and_range(section, key, value, allowed):
    with pytest.raises(SceneError, match=rf"{section}\.{key} = {value!r} is outside the allowed range {allowed}") as e:
        load_scene(scene(**{section: {key: value}}))
    assert f"unit {SECTIONS[section][key].unit}" in str(e.value)


def test_nan_is_rejected():
    with pytest.raises(SceneError, match=r"material\.E = nan is outside the allowed range"):
        load_scene(scene(material={"E": math.nan}))


@pytest.mark.parametrize("section, key, value", [
    ("material", "nu", 0.499), ("material", "nu", -0.99), ("spg", "DX", 1.01), ("time", "safety", 1.0),
    ("material", "E", 7), ("time", "dt", 0.0),
])
def test_values_just_inside_the_range_are_accepted(section, key, value):
    s = load_scene(scene(**{section: {key: value}}))
    assert s[section][key] == value and isinstance(s[section][key], float)


def test_bc_stop_may_be_infinite_but_not_zero():
    s = load_scene(scene(bc=[{"set": {"all": True}, "fixed": ["x"], "stop": "inf"}]))
    assert s["bc"][0]["stop"] == math.inf
    with pytest.raises(SceneError, match=r"bc\.0\.stop = 0\.0 is outside the allowed range \(0\.0, inf\]"):
        load_scene(scene(bc=[{"set": {"all": True}, "fixed": ["x"], "stop": 0.0}]))


@pytest.mark.parametrize("ispline", [3, -1])
def test_ispline_outside_the_lsdyna_options(ispline):
    with pytest.raises(SceneError, match=rf"spg\.ISPLINE = {ispline} is not one of the allowed values \[0, 1, 2\]"):
        load_scene(scene(spg={"ISPLINE": ispline}))


def test_vectors_need_three_finite_numbers():
    with pytest.raises(SceneError, match=r"initial\.velocity = \[1\.0, 0\.0\] is not a list of three finite numbers"):
        load_scene(scene(initial={"velocity": [1.0, 0.0]}))
    with pytest.raises(SceneError, match=r"initial\.velocity = \[inf, 0\.0, 0\.0\] is not a list of three finite"):
        load_scene(scene(initial={"velocity": [math.inf, 0.0, 0.0]}))
    with pytest.raises(SceneError, match=r"bc\.0\.velocity = \[1\.0, 'fre', 'free'\] is not .* \"free\""):
        load_scene(scene(bc=[{"set": {"all": True}, "velocity": [1.0, "fre", "free"]}]))


def test_bc_and_probe_consistency():
    with pytest.raises(SceneError, match=r"bc\.0\.fixed = \['x', 'w'\]: components must be among"):
        load_scene(scene(bc=[{"set": {"all": True}, "fixed": ["x", "w"]}]))
    with pytest.raises(SceneError, match=r"bc\.0\.set is empty"):
        load_scene(scene(bc=[{"fixed": ["x"]}]))
    with pytest.raises(SceneError, match=r"bc\.0\.curve shapes a prescribed velocity, but bc\.0\.velocity prescribes none"):
        load_scene(scene(bc=[{"set": {"all": True}, "fixed": ["x"], "curve": [[0.0, 1.0], [1e-6, 0.0]]}]))
    with pytest.raises(SceneError, match=r"bc\.0\.curve = .* is not a history whose times start at t >= 0"):
        load_scene(scene(bc=[{"set": {"all": True}, "velocity": [1.0, "free", "free"], "curve": [[-1.0, 1.0]]}]))
    with pytest.raises(SceneError, match=r"probe\.0\.component = 'x': use xx, yy, zz, xy, yz or zx for stress"):
        load_scene(scene(probe=[{"set": {"all": True}, "quantity": "stress", "component": "x"}]))


@pytest.mark.parametrize("hi", [[3 * H, 0.0, 3 * H], [3 * H, 3 * H, -H]])
def test_box_hi_must_exceed_lo(hi):
    with pytest.raises(SceneError, match=r"geometry\.hi = \[.*\] must exceed geometry\.lo = \[0\.0, 0\.0, 0\.0\]") as e:
        load_scene(scene(geometry={"hi": hi}))
    assert str(hi) in str(e.value)


def test_cylinder_fine_radius_must_be_inside_the_radius():
    with pytest.raises(SceneError, match=r"geometry\.fine_radius = 0\.002 m must be below geometry\.radius = 0\.002 m"):
        load_scene(scene(geometry={"shape": "cylinder", "radius": 2e-3, "fine_radius": 2e-3}))
    load_scene(scene(geometry={"shape": "cylinder", "radius": 2e-3, "fine_radius": 1e-3}))


def test_time_step_above_critical_is_refused_and_a_smaller_one_is_used(tiny_problem):
    crit = tiny_problem.dt_critical
    assert 0 < tiny_problem.dt <= 0.9 * crit * (1 + 1e-12)  # automatic: safety x critical
    with pytest.raises(SceneError, match=r"time\.dt = \S+ s exceeds the critical time step") as e:
        setup(scene(time={"dt": 1.5 * crit}))
    assert f"{1.5 * crit:.4g}" in str(e.value) and f"0 < dt <= {crit:.4g} s" in str(e.value)
    small = 0.5 * crit
    p = setup(scene(time={"dt": small, "end_time": 4 * small}))
    assert p.dt == pytest.approx(small, rel=1e-9)
    assert p.n_steps == 4
    assert p.dt_critical == pytest.approx(crit, rel=1e-9)


def test_set_material_E_reaches_the_physics(tiny_problem):
    """Four times the stiffness halves the critical step: the override reached the model."""
    p = setup(scene(), overrides=["material.E=8.0e11"])
    assert p.scene["material"]["E"] == 8.0e11
    assert p.dt_critical == pytest.approx(0.5 * tiny_problem.dt_critical, rel=1e-6)


def test_bc_set_that_selects_no_particle_shows_the_set():
    bad = scene(bc=[{"name": "clamp", "set": {"plane": {"axis": "x", "value": 0.5}}, "fixed": ["x"]}])
    with pytest.raises(SceneError, match=r"bc\.0 \(clamp\)\.set: .*'plane': \{'axis': 'x', 'value': 0\.5\}.* selects no particle"):
        setup(bad)


def test_probe_set_that_selects_no_particle_shows_the_set():
    bad = scene(probe=[{"name": "v_m_s", "set": {"box": [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]}}])
    with pytest.raises(SceneError, match=r"probe\.0 \(v_m_s\)\.set: .*'box'.* selects no particle"):
        setup(bad)


# ----------------------------------------------------------------------------- materials library


def test_material_library_fills_fields_under_the_given_ones():
    s = load_scene(scene(material={"library": "aisi304_m2"}))
    assert s["material"]["model"] == "johnson_cook"
    assert (s["material"]["E"], s["material"]["density"], s["material"]["A"]) == (193.0e9, 8000.0, 205.0e6)
    s = load_scene(scene(material={"library": "aisi304_m2", "E": 1.0e11, "model": "elastic"}))
    assert s["material"]["E"] == 1.0e11 and s["material"]["model"] == "elastic" and s["material"]["nu"] == 0.29
    with pytest.raises(SceneError, match=r"material\.library = 'aisi305' is not a named material set; available: \[.*'aisi304_m2'"):
        load_scene(scene(material={"library": "aisi305"}))


# ----------------------------------------------------------------------------- overrides


@pytest.mark.parametrize("item, key, value", [
    ("material.E=2.0e11", "material.E", 2.0e11),
    ("material.E=2e11", "material.E", 2.0e11),
    ("time.end_time=.5e-6", "time.end_time", 5.0e-7),
    (" time.end_time = 1e-6 ", "time.end_time", 1.0e-6),
    ("output.frames=3", "output.frames", 3),
    ('bc.0.velocity=[2.0,"free","free"]', "bc.0.velocity", [2.0, "free", "free"]),
    ("geometry.lo=[0, 0, 0]", "geometry.lo", [0, 0, 0]),
    ("material.model=johnson_cook", "material.model", "johnson_cook"),
    ('geometry.shape="mesh"', "geometry.shape", "mesh"),
    ("output.precision=f32", "output.precision", "f32"),
    ("material.heating=true", "material.heating", True),
    ("material.heating=false", "material.heating", False),
    ("bc.0.stop=inf", "bc.0.stop", math.inf),
    ("name=a=b", "name", "a=b"),
])
def test_parse_override(item, key, value):
    k, v = parse_override(item)
    assert k == key and v == value and type(v) is type(value)


@pytest.mark.parametrize("item", ["material.E", "material.E 2e11", "=2e11", "material..E=1"])
def test_bad_set_strings(item):
    with pytest.raises(SceneError, match=r"--set .*material\.E=2\.0e11"):
        parse_override(item)


def test_set_reaches_builtin_scene_fields():
    s = load_scene("bar_wave", ["material.E=2.0e11", "spg.DX=1.8", 'bc.0.velocity=[2.0,"free","free"]',
                                "geometry.lo.1=0.001"])
    assert s["material"]["E"] == 2.0e11 and load_scene("bar_wave")["material"]["E"] == 193.0e9
    assert s["spg"]["DX"] == 1.8 and s["spg"]["DY"] == 1.6
    assert s["bc"][0]["velocity"] == [2.0, "free", "free"]
    assert s["geometry"]["lo"] == [0.0, 0.001, 0.0]
    assert load_scene("bar_wave", {"time.end_time": 1e-6})["time"]["end_time"] == 1e-6


def test_set_value_is_validated():
    with pytest.raises(SceneError, match=r"material\.nu = 0\.5 is outside the allowed range \(-1\.0, 0\.5\)"):
        load_scene("bar_wave", ["material.nu=0.5"])
    with pytest.raises(SceneError, match=r"unknown key material\.EE; allowed keys"):
        load_scene("bar_wave", ["material.EE=1e11"])


@pytest.mark.parametrize("item, message", [
    ("bc.7.velocity=[1.0,0.0,0.0]", r"--set bc\.7\.velocity: bc\.7 is not an existing list item \(bc has 5 items, indices 0\.\.4\)"),
    ("bc.first.fixed=['x']", r"--set bc\.first\.fixed: bc\.first is not an existing list item"),
    ("geometry.lo.3=1.0", r"--set geometry\.lo\.3: geometry\.lo\.3 is not an existing list item"),
    ("material.E.x=1.0", r"--set material\.E\.x: material\.E = 193000000000\.0 is a value, not a table"),
])
def test_set_on_something_that_does_not_exist(item, message):
    with pytest.raises(SceneError, match=message):
        load_scene("bar_wave", [item])


def test_set_on_a_list_the_scene_does_not_have():
    with pytest.raises(SceneError, match=r"--set probe\.0\.name: the scene has no probe list"):
        load_scene(scene(), ["probe.0.name=v_m_s"])


def test_apply_override_creates_missing_sections():
    raw = {}
    apply_override(raw, "time.end_time", 1e-6)
    assert raw == {"time": {"end_time": 1e-6}}


# ----------------------------------------------------------------------------- presets


def test_presets_from_a_dict():
    base = scene(preset={"quick": {"time": {"end_time": 1.0e-6}, "material": {"E": 1.0e11}}})
    assert load_scene(base)["time"]["end_time"] == 4.0e-7
    quick = load_scene(base, preset="quick")
    assert quick["time"]["end_time"] == 1.0e-6 and quick["material"]["E"] == 1.0e11
    both = load_scene(base, ["time.end_time=3e-6"], preset="quick")  # --set wins over the preset
    assert both["time"]["end_time"] == 3.0e-6 and both["material"]["E"] == 1.0e11
    with pytest.raises(SceneError, match=r"preset 'slow' not defined by this scene; available: \['quick'\]"):
        load_scene(base, preset="slow")
    with pytest.raises(SceneError, match=r"preset 'quick' not defined by this scene; available: \[\]"):
        load_scene(scene(), preset="quick")


def test_presets_from_a_toml_file(tmp_path):
    path = tmp_path / "with_presets.toml"
    path.write_text(
        '[geometry]\nhi = [0.003, 0.003, 0.003]\nspacing = 0.001\n'
        '[preset.quick]\ntime.end_time = 1e-6\n"bc.0.velocity" = [3.0, "free", "free"]\n'
        '[preset.coarse.geometry]\nspacing = 0.0015\n'
        '[[bc]]\nset = { all = true }\n'
    )
    s = load_scene(path, preset="quick")
    assert s["time"]["end_time"] == 1e-6 and s["bc"][0]["velocity"] == [3.0, "free", "free"]
    assert s["name"] == "with_presets"  # a scene file without a name is named after the file
    assert load_scene(path, preset="coarse")["geometry"]["spacing"] == 0.0015
    with pytest.raises(SceneError, match=r"preset 'fine' not defined by this scene; available: \['coarse', 'quick'\]"):
        load_scene(path, preset="fine")


def test_preset_that_is_not_a_table():
    with pytest.raises(SceneError, match=r"preset = \{'quick': 5\}: presets must be named tables"):
        load_scene(scene(preset={"quick": 5}))


# ----------------------------------------------------------------------------- files


def test_scene_files_that_cannot_be_read(tmp_path):
    with pytest.raises(SceneError, match=r"scene file '.*missing\.toml' not found; built-in scenes: \[.*'bar_wave'"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(SceneError, match=r"scene 'bar_wav' is neither a \.toml file nor a built-in scene; built-in: \[.*'bar_wave'"):
        load_scene("bar_wav")
    bad = tmp_path / "bad.toml"
    bad.write_text("[material]\nE = = 2e11\n")
    with pytest.raises(SceneError, match=r"scene file '.*bad\.toml' is not valid TOML: .*line 2"):
        load_scene(bad)


def test_describe_lists_every_section_field_and_unit():
    text = describe()
    lines = text.splitlines()
    assert "SI" in lines[0]
    headers = {**{f"[{s}]": SECTIONS[s] for s in SECTIONS}, **{f"[[{s}]]": LISTS[s] for s in LISTS}, "(top level)": TOP}
    for header, schema in headers.items():
        assert header in lines, header
        start = lines.index(header) + 1
        block = lines[start:start + len(schema)]
        for row, (key, field) in zip(block, schema.items()):
            assert row.split()[0] == key and f"[{field.unit}]" in row and field.doc in row
    assert "[kg/m^3]  mass density" in text and "[Pa]  Young's modulus" in text and "[m/s]" in text
    assert "[preset.NAME]" in text


# ----------------------------------------------------------------------------- mesh geometry


def _box_tets(n=3, h=1.0):
    """A cube of n^3 cells of size h split into 6 positively oriented tetrahedra each."""
    pts, cells = box_mesh([0.0, 0.0, 0.0], [n * h] * 3, h)
    hexes = cells["hexahedron"]
    kuhn = [[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]]
    tets = hexes[:, kuhn].reshape(-1, 4)
    x = pts[tets]
    neg = np.linalg.det(x[:, 1:] - x[:, :1]) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return pts, tets


def _mesh_scene(path, **extra):
    return scene(geometry={"shape": "mesh", "path": str(path), **extra})


def test_empty_mesh_file_names_the_geometry(tmp_path):
    path = tmp_path / "empty.inp"  # a mesh without points or cells (Abaqus input)
    meshio.write(path, meshio.Mesh(np.zeros((0, 3)), []))
    with pytest.raises(SceneError, match=r"geometry: .*empty\.inp has no volume cells") as e:
        setup(_mesh_scene(path))
    assert str(path) in str(e.value)


def test_zero_byte_mesh_file_names_the_geometry(tmp_path):
    path = tmp_path / "zero.vtu"
    path.write_bytes(b"")
    with pytest.raises(SceneError, match=r"geometry\.path = '.*zero\.vtu': the mesh file .* is empty \(0 bytes\)"):
        load_scene(_mesh_scene(path))


@pytest.mark.parametrize("content", ["<VTKFile>", "garbage"])
def test_unreadable_vtu_mesh_file_names_the_geometry(tmp_path, content):
    path = tmp_path / "broken.vtu"
    path.write_text(content)
    try:
        setup(_mesh_scene(path))
    except SystemExit as e:  # keep pytest running: report as an ordinary failure
        pytest.fail(f"setup raised SystemExit({e.code})")
    except SceneError as e:
        assert "geometry" in str(e) and str(path) in str(e)
    else:
        pytest.fail("no error for an unreadable mesh file")


def test_surface_only_mesh_file_names_the_geometry(tmp_path):
    path = tmp_path / "surface.vtu"
    meshio.write(path, meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(SceneError, match=r"geometry: .*surface\.vtu has no volume cells \(supported: hexahedron, tetra\)"):
        setup(_mesh_scene(path))


def test_flat_mesh_file_names_the_geometry(tmp_path):
    pts, tets = _box_tets(n=2, h=H)
    pts = pts.copy()
    pts[:, 2] = 0.0  # squash the box into a plane: every tetrahedron has zero volume
    path = tmp_path / "flat.vtu"
    meshio.write(path, meshio.Mesh(pts, [("tetra", tets)]))
    with pytest.raises(SceneError, match=r"geometry: .*tetra element \d+ has volume .*zero-volume \(degenerate\)"):
        setup(_mesh_scene(path))


def test_missing_mesh_file_is_a_scene_error(tmp_path):
    with pytest.raises(SceneError, match=r"geometry\.path = '.*nowhere\.vtu': no such mesh file"):
        load_scene(_mesh_scene(tmp_path / "nowhere.vtu"))
    with pytest.raises(SceneError, match=r"geometry\.path is empty: shape = 'mesh' needs a mesh file"):
        load_scene(scene(geometry={"shape": "mesh"}))
    toml = tmp_path / "s.toml"
    toml.write_text('[geometry]\nshape = "mesh"\npath = "parts/cube.vtu"\n')
    with pytest.raises(SceneError, match=r"geometry\.path = 'parts/cube\.vtu': no such mesh file \(relative to '.*'\)"):
        load_scene(toml)


def test_tetrahedral_mesh_file_scene_runs(tmp_path):
    """A cube written in mm, read with scale = 1e-3 and a path relative to the scene file."""
    pts, tets = _box_tets(n=3, h=1.0)
    (tmp_path / "parts").mkdir()
    meshio.write(tmp_path / "parts" / "cube_mm.vtu", meshio.Mesh(pts, [("tetra", tets)]))
    toml = tmp_path / "tet_cube.toml"
    toml.write_text(
        '[geometry]\nshape = "mesh"\npath = "parts/cube_mm.vtu"\nscale = 1e-3\n'
        '[time]\nend_time = 4e-7\n[output]\nframes = 1\n[initial]\nvelocity = [0.0, 0.0, 0.5]\n'
        '[[bc]]\nname = "clamp"\nset = { plane = { axis = "x", value = 0.0 } }\nfixed = ["x", "y", "z"]\n'
    )
    problem = setup(toml)
    assert problem.scene["geometry"]["path"] == str(tmp_path / "parts" / "cube_mm.vtu")
    assert problem.n == 64
    np.testing.assert_allclose(problem.particles.X.max(axis=0), [3 * H] * 3, rtol=1e-12)
    np.testing.assert_allclose(problem.particles.spacing, H, rtol=1e-12)
    assert problem.particles.volume.sum() == pytest.approx((3 * H) ** 3, rel=1e-12)
    result = run(problem, tmp_path / "out", progress=False, write_frames=False)
    s = result.summary
    assert s["status"] == "completed" and s["scene"] == "tet_cube"
    assert s["n_particles"] == 64 and s["n_steps"] >= problem.n_steps >= 3  # adaptive with kernel updates
    assert s["mass_kg"] == pytest.approx(7850.0 * (3 * H) ** 3, rel=1e-12)
    assert (tmp_path / "out" / "summary.json").is_file()
    h = result.history
    assert h["time_s"][-1] == pytest.approx(4e-7, rel=1e-9)
    assert h["internal_energy_J"][-1] > 0  # the clamp holds the moving cube back: it strains
    v = np.asarray(result.state.v)
    clamped = np.abs(problem.particles.X[:, 0]) < 1e-12
    assert clamped.sum() == 16 and np.all(v[clamped] == 0.0) and np.all(np.isfinite(v))


def test_wall_penalty_stability_rule_and_kinematic_method():
    """The penalty wall's (2 safety)^2 + alpha < 4 rule is enforced; the kinematic wall has no
    stiffness, so alpha does not apply to it; an unknown method is refused with the choices."""
    wall = {"enabled": True, "alpha": 0.9}
    with pytest.raises(SceneError, match=r"wall\.alpha = 0\.9 with time\.safety = 0\.9 is unstable"):
        load_scene(scene(wall=wall))
    assert load_scene(scene(wall={**wall, "method": "kinematic"}))["wall"]["method"] == "kinematic"
    with pytest.raises(SceneError, match=r"wall\.method = 'rigid' is not one of the allowed values \['penalty', 'kinematic'\]"):
        load_scene(scene(wall={"enabled": True, "method": "rigid"}))


def test_taylor_bar_particles_carry_the_cylinders_mass():
    """geometry.curved_volume (the Taylor scene's): the particles' volume is pi R^2 L, not the
    inscribed polygon's (2.5 % less at the quick preset's 16 rim nodes)."""
    from spg_jax.problem import build_particles

    scene = load_scene("taylor_bar", preset="quick")
    assert scene["geometry"]["curved_volume"] is True
    exact = math.pi * 3.2e-3**2 * 32.4e-3
    assert build_particles(scene).volume.sum() == pytest.approx(exact, rel=1e-12)
    polygon = build_particles(load_scene("taylor_bar", {"geometry.curved_volume": False}, preset="quick"))
    assert polygon.volume.sum() == pytest.approx(exact * 16 / (2 * math.pi) * math.sin(2 * math.pi / 16), rel=1e-12)
