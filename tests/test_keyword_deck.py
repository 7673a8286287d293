"""LS-DYNA keyword decks as scenes (``spg_jax.keyword_deck``, ``spg-jax import``, ``spg-jax run DECK.k``).

* The Taylor bar deck ``decks/taylor_bar.k`` (written from the built-in scene by
  ``decks/make_decks.py``, mm-ms-kg units) sets up the very problem of the built-in scene run
  with what a deck says (LS-DYNA's updated-Lagrangian kernel, the hexahedra's nodal volumes):
  particles, volumes, material, boundary arrays and time step equal to round-off; the slow test
  runs both and compares the histories.
* The public decks that ship with ``lsdyna-mesh-reader`` import: node and solid-element counts
  equal that library's (an independent C++ reader), keywords not understood are listed, and a
  solid part of one of them, given an SPG section and an elastic material, runs stably.
* Bad decks get errors that name the card and field.
"""
import json
import math
from collections import Counter
from pathlib import Path

import lsdyna_mesh_reader as mesh_reader  # the test extra: an independent reader of nodes and elements
import numpy as np
import pytest

from spg_jax import cli
from spg_jax.keyword_deck import DeckError, import_deck, inventory, parse_units, write_scene
from spg_jax.problem import setup
from spg_jax.scene import SceneError

REPO = Path(__file__).resolve().parents[1]
DECK = REPO / "decks" / "taylor_bar.k"
# what the deck cannot say: spg-jax's total-Lagrangian kernel and the curved rim volumes
AS_THE_DECK_SAYS = ["spg.total_lagrangian=false", "geometry.curved_volume=false"]


@pytest.fixture(scope="module")
def taylor_scene(tmp_path_factory):
    imported = import_deck(DECK)
    return imported, write_scene(imported, tmp_path_factory.mktemp("taylor") / "scene.toml")[0]


def test_the_shipped_deck_is_what_make_decks_writes(tmp_path):
    """decks/taylor_bar.k and its mesh are current: regenerated from the scene, byte for byte."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_decks", REPO / "decks" / "make_decks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for path in module.taylor_bar("quick", tmp_path):
        assert path.read_text() == (REPO / "decks" / path.name).read_text(), f"{path.name} is stale: run decks/make_decks.py"


def test_taylor_bar_deck_sets_up_the_scene_it_was_written_from(taylor_scene):
    imported, toml = taylor_scene
    end = ["time.end_time=2e-6"]
    a = setup(str(toml), end)
    b = setup("taylor_bar", end + AS_THE_DECK_SAYS, preset="quick")
    assert a.n == b.n == 1271
    np.testing.assert_allclose(a.particles.X, b.particles.X, rtol=0, atol=1e-18)       # m (mm in the deck)
    np.testing.assert_allclose(a.particles.volume, b.particles.volume, rtol=1e-14)
    np.testing.assert_allclose(a.base_mass, b.base_mass, rtol=1e-14)
    for key in ("bc_mask", "bc_entry"):
        np.testing.assert_array_equal(a.ctx_arrays[key], b.ctx_arrays[key])
    # Johnson-Cook through G and the EOS's bulk modulus and back: round-off
    for k in ("density", "E", "nu", "A", "B", "n", "C", "m", "T_melt", "T_room", "eps_dot0", "cp"):
        assert a.scene["material"][k] == pytest.approx(b.scene["material"][k], rel=1e-14), k
    for sec, keys in (("spg", ("DX", "DY", "DZ", "ISPLINE", "KERNEL", "SMSTEP", "IDAM", "plastic_stabilization")),
                      ("wall", ("enabled", "method", "point", "normal")), ("initial", ("velocity",))):
        for k in keys:
            assert a.scene[sec][k] == b.scene[sec][k], (sec, k)
    assert a.dt == pytest.approx(b.dt, rel=1e-12) and a.model.adaptive_dt and b.model.adaptive_dt
    assert a.scene["time"]["safety"] == 0.9 and a.scene["output"]["frames"] == b.scene["output"]["frames"]
    # the deck's *SET_NODE_LIST is the scene's plane selection
    assert imported.mesh.point_data["node_set:1"].sum() == 41


@pytest.mark.slow  # two Taylor-bar compiles, ~70 s
def test_taylor_bar_deck_runs_the_histories_of_the_scene(taylor_scene):
    from spg_jax.runner import run

    _, toml = taylor_scene
    end = ["time.end_time=4e-6"]
    a = run(setup(str(toml), end), progress=False, write_frames=False)
    b = run(setup("taylor_bar", end + AS_THE_DECK_SAYS, preset="quick"), progress=False, write_frames=False)
    assert a.summary["n_steps"] == b.summary["n_steps"] > 20
    for k in ("kinetic_energy_J", "internal_energy_J", "stabilization_energy_J", "wall_force_N", "time_s", "max_eps_p"):
        x, y = np.asarray(a.history[k]), np.asarray(b.history[k])
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * np.abs(y).max(), err_msg=k)
    np.testing.assert_allclose(np.asarray(a.state.x), np.asarray(b.state.x), rtol=0, atol=1e-15)


def test_cli_runs_a_deck_into_its_run_folder_with_a_d3plot(tmp_path, capsys):
    """spg-jax run DECK.k: the imported scene in the run folder, and (output.d3plot) a d3plot
    that lasso-python reads back with the VTU frames' fields: coordinates, velocities, and the
    element means of stress and effective plastic strain, to single precision."""
    import meshio
    from lasso.dyna import ArrayType, D3plot

    out = tmp_path / "run"
    assert cli.main(["run", str(DECK), "--out", str(out), "--set", "time.end_time=1e-6", "--set", "output.frames=2",
                     "--set", "output.d3plot=true", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "1271 nodes, 960 solid elements" in err and "imported" in err
    assert (out / "imported" / "scene.toml").is_file() and (out / "imported" / "scene_mesh.vtu").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["n_particles"] == 1271
    # the run's resolved scene names the imported mesh, so the folder resumes and reruns
    assert str(out / "imported" / "scene_mesh.vtu") in (out / "scene.toml").read_text()
    d3 = D3plot(str(out / "d3plot"))
    frames = sorted((out / "frames").glob("*.vtu"))
    assert len(frames) >= 2 and d3.arrays[ArrayType.global_timesteps].size == len(frames)  # one state per frame
    last = meshio.read(frames[-1])
    hexes = meshio.read(out / "imported" / "scene_mesh.vtu").cells_dict["hexahedron"]
    assert d3.arrays[ArrayType.element_solid_node_indexes].shape == (960, 8)
    np.testing.assert_array_equal(d3.arrays[ArrayType.element_solid_node_indexes], hexes)
    np.testing.assert_allclose(d3.arrays[ArrayType.global_timesteps][-1], 1e-6, rtol=1e-6)
    x = d3.arrays[ArrayType.node_displacement][-1]   # d3plot's "displacement": current coordinates
    np.testing.assert_allclose(x, last.points, rtol=0, atol=1e-7 * np.abs(last.points).max())
    v = np.asarray(last.point_data["velocity_m_s"])
    np.testing.assert_allclose(d3.arrays[ArrayType.node_velocity][-1], v, rtol=0, atol=1e-6 * np.abs(v).max())
    sigma = np.asarray(last.point_data["stress_Pa"]).reshape(-1, 3, 3)
    voigt = np.stack([sigma[:, i, j] for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))], axis=1)
    expected = voigt[hexes].mean(axis=1)
    got = d3.arrays[ArrayType.element_solid_stress][-1][:, 0, :]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * np.abs(expected).max())
    eps = np.asarray(last.point_data["effective_plastic_strain"])[hexes].mean(axis=1)
    np.testing.assert_allclose(d3.arrays[ArrayType.element_solid_effective_plastic_strain][-1][:, 0], eps,
                               rtol=1e-6, atol=1e-9)
    assert cli.main(["import", str(DECK), "--out", str(tmp_path / "scene.toml")]) == 0
    assert cli.main(["import", str(DECK), "--out", str(tmp_path / "scene.toml")]) == 2  # exists, no --overwrite
    assert cli.main(["run", "taylor_bar", "--units", "mm-ms-kg"]) == 2  # --units is for decks


DRILL = REPO / "decks" / "drilling.k"


def test_drilling_deck_imports_its_rigid_tool_motion_and_friction(tmp_path):
    """decks/drilling.k: the SPG disk clamped at the rim, the tetrahedral rigid tool's closed
    outward surface (every edge in two triangles, the enclosed volume that of its tetrahedra),
    its tip at the scene tool's origin, rpm and feed those of the scene sped up as the deck says,
    the friction of its contact card."""
    from spg_jax.scene import load_scene

    got = import_deck(DRILL)
    scene = load_scene("drilling", preset="quick_uniform")  # the preset decks/drilling.k was written at
    speedup = 100.0  # decks/make_decks.py DRILLING_SPEEDUP
    tool = got.scene["tool"]
    assert tool["rpm"] == pytest.approx(scene["tool"]["rpm"] * speedup, rel=1e-12)
    assert tool["feed"] == pytest.approx(scene["tool"]["feed"] * speedup, rel=1e-12)
    assert (tool["FS"], tool["FD"]) == (0.2, 0.2) and tool["origin"] == pytest.approx(scene["tool"]["origin"])
    tris = got.tool_mesh.cells_dict["triangle"]
    edges = Counter(tuple(sorted(e)) for t in tris for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])))
    assert set(edges.values()) == {2}  # closed
    x = got.tool_mesh.points
    enclosed = np.sum(np.einsum("ij,ij->i", x[tris[:, 0]], np.cross(x[tris[:, 1]], x[tris[:, 2]]))) / 6.0
    radius = scene["tool"]["cylinder_diameter"] / 2.0
    assert enclosed == pytest.approx(np.pi * radius ** 2 * (radius / 3.0 + 4.5e-3), rel=0.03)  # cone + cylinder, 24 facets
    assert got.mesh.point_data["node_set:1"].sum() == np.sum(np.hypot(*got.mesh.points[:, :2].T) >= 0.009 * (1 - 1e-9))
    assert got.scene["bc"] == [{"name": "spc_set_1", "set": {"node_set": "1"}, "fixed": ["x", "y", "z"]}]
    paths = write_scene(got, tmp_path / "drill.toml")
    assert [p.name for p in paths] == ["drill.toml", "drill_mesh.vtu", "drill_tool.stl"]


@pytest.mark.slow  # ~3 min: 1,566 steps of the 4,580-particle disk
def test_drilling_deck_runs_and_reports_thrust_and_torque(tmp_path):
    from spg_jax.output import read_history_csv

    out = tmp_path / "drill"
    # 0.3 mm of travel at the deck's 2.67 mm/s x 100: the tip (0.1 mm above the sheet) 0.2 mm in
    assert cli.main(["run", str(DRILL), "--out", str(out), "--set", "time.end_time=1.8e-3", "--no-frames",
                     "--quiet"]) == 0
    h = read_history_csv(out / "history.csv")
    assert h["tool_travel_m"][-1] == pytest.approx(3.0e-4, rel=1e-3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and abs(summary["energy_error"]) < 0.02
    # thrust and torque rise once the tip is in the sheet, as the scene's quick run at the same depth
    touching = h["tool_travel_m"] > 1.5e-4
    assert h["thrust_N"][touching].max() > 50.0 and h["torque_Nm"][touching].max() > 0.0


def test_units_convert_to_si():
    u = parse_units("mm-ms-kg")
    assert (u.length, u.time, u.mass) == (1e-3, 1e-3, 1.0)
    assert u.stress == pytest.approx(1e9) and u.velocity == pytest.approx(1.0) and u.density == pytest.approx(1e9)
    u = parse_units("mm-s-t")
    assert u.stress == pytest.approx(1e6) and u.density == pytest.approx(1e12)
    u = parse_units("in-s-lbf*s^2/in")
    assert u.stress == pytest.approx(6894.757, rel=1e-6)  # psi
    assert parse_units("m-s-kg-c").temperature_offset == 273.15
    with pytest.raises(DeckError, match="length 'furlong' is not one of"):
        parse_units("furlong-s-kg")
    with pytest.raises(DeckError, match="give LENGTH-TIME-MASS"):
        parse_units("mm")


# ----------------------------------------------------------------------------- public decks

@pytest.mark.parametrize("name", ["birdball", "joint_screw", "bracket", "wheel"])
def test_public_decks_read_as_lsdyna_mesh_reader_reads_them(name):
    from lsdyna_mesh_reader import examples

    path = getattr(examples, name)
    ref = mesh_reader.Deck(path)
    got = inventory(path)
    assert got["nodes"] == sum(len(s.nid) for s in ref.node_sections)
    assert got["solid_elements"] == sum(len(s.eid) for s in ref.element_solid_sections)
    assert got["not_understood"]  # each of them holds keywords spg-jax does not run (shells, contacts, ...)
    assert all(n not in got["not_understood"] for n in ("NODE", "PART"))


def _one_part_deck(tmp_path, part: int) -> Path:
    """birdball's solid part ``part`` (inch, s, lbf s^2/in) with an SPG section and an elastic
    material of its *MAT_PLASTIC_KINEMATIC's RO, E, PR, moving at 500 in/s onto a rigid wall
    0.01 in below it: what a user switching a part to SPG writes."""
    import warnings

    from ansys.dyna.core import Deck
    from lsdyna_mesh_reader import examples

    deck = Deck()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        deck.import_file(examples.birdball)
    nodes = next(k.nodes for k in deck.keywords if type(k).__name__ == "Node")
    elements = next(k.elements for k in deck.keywords if type(k).__name__ == "ElementSolid")
    mat = next(k for k in deck.keywords if type(k).__name__ == "MatPlasticKinematic" and int(k.mid) == 3)
    mine = elements[elements["pid"] == part]
    used = np.unique(mine[[f"n{i}" for i in range(1, 9)]].to_numpy())
    xyz = nodes.set_index("nid").loc[used, ["x", "y", "z"]].to_numpy(float)
    lines = ["*KEYWORD", "*CONTROL_TERMINATION", "1.0", "*PART", "ball", f"{part},1,1", "*SECTION_SOLID_SPG", "1,47",
             "1.6,1.6,1.6", "*MAT_ELASTIC", f"1,{float(mat.ro)!r},{float(mat.e)!r},{float(mat.pr)!r}",
             "*INITIAL_VELOCITY_GENERATION",
             f"{part},2,0.0,0.0,0.0,-500.0", "0.0,0.0,0.0,0.0,0.0,0.0", "*RIGIDWALL_PLANAR", "0",
             f"0.0,0.0,{float(xyz[:, 2].min()) - 0.01!r},0.0,0.0,1.0", "*NODE"]
    lines += [f"{int(n)},{float(x)!r},{float(y)!r},{float(z)!r}" for n, (x, y, z) in zip(used, xyz)]
    lines += ["*ELEMENT_SOLID"] + [",".join(str(int(v)) for v in row) for row in
                                  mine[["eid", "pid"] + [f"n{i}" for i in range(1, 9)]].to_numpy()]
    lines += ["*END", ""]
    path = tmp_path / "ball.k"
    path.write_text("\n".join(lines))
    return path


@pytest.mark.slow  # ~40 s: set-up and compile of an 800-particle elastic run
def test_a_solid_part_of_a_public_deck_runs_stably_as_spg(tmp_path):
    from spg_jax.runner import run

    imported = import_deck(_one_part_deck(tmp_path, 3), units="in-s-lbf*s^2/in")
    toml = write_scene(imported, tmp_path / "ball.toml")[0]
    probe = setup(str(toml))
    problem = setup(str(toml), [f"time.end_time={300 * probe.dt!r}"])
    res = run(problem, progress=False, write_frames=False)
    assert res.summary["status"] == "completed" and res.summary["n_steps"] >= 300
    assert abs(res.summary["energy_error"]) < 0.01
    assert math.isfinite(res.summary["energy"]["kinetic_energy_J"]) and np.all(np.isfinite(np.asarray(res.state.v)))
    assert np.max(np.asarray(res.history["wall_force_N"])) > 0  # it reached the wall and bounced on it


# ----------------------------------------------------------------------------- bad decks


def _deck(tmp_path, text: str, name="bad.k") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


HEAD = "*KEYWORD\n*CONTROL_UNITS\nm,sec,kg,k\n*CONTROL_TERMINATION\n1e-5\n"
MESH = ("*NODE\n" + "\n".join(f"{i + 1},{x},{y},{z}" for i, (z, y, x) in enumerate(np.ndindex(2, 2, 2))) +
        "\n*ELEMENT_SOLID\n1,1,1,2,4,3,5,6,8,7\n")
GOOD = ("*PART\nblock\n1,1,1\n*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n*MAT_ELASTIC\n1,7800.0,2.0e11,0.3\n")


@pytest.mark.parametrize("body, message", [
    (MESH.replace("1,1,1,2,4,3,5,6,8,7", "1,1,1,2,4,3,5,6,8,9") + GOOD,
     r"\*ELEMENT_SOLID element 1: node 9 is not defined by any \*NODE"),
    (MESH + "*PART\nblock\n1,7,1\n*MAT_ELASTIC\n1,7800.0,2.0e11,0.3\n",
     r"\*PART 1 \(block\): SECID = 7 has no \*SECTION_SOLID_SPG"),
    (MESH + "*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n*MAT_ELASTIC\n1,7800.0,2.0e11,0.3\n",
     r"elements of part 1: no \*PART 1"),
    (MESH + GOOD.replace("*MAT_ELASTIC\n1,7800.0,2.0e11,0.3\n",
                         "*MAT_JOHNSON_COOK\n1,7800.0,8e10,2.08e11,0.3,,1.0\n3e8,0.0,1.0,0.0,1.0,1800.0,293.0,1.0\n"),
     r"\*MAT_JOHNSON_COOK 1 VP = 1.0: this option is not available"),
    (MESH + GOOD.replace("1.6,1.6,1.6\n", "1.6,1.6,1.6\n1,1e11,,3\n"),
     r"\*SECTION_SOLID_SPG 1 ITB = 3: MC-SPG \(ITB 3\) is not available"),
    (MESH + GOOD.replace("*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n", "*SECTION_SOLID\n1,2\n"),
     r"\*SECTION_SOLID 1 ELFORM = 2: spg-jax's finite elements are ELFORM 1"),
    (MESH.replace("1,1,1,2,4,3,5,6,8,7", "1,1,1,2,4,4,5,6,8,8") + GOOD.replace(
        "*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n", "*SECTION_SOLID\n1,1\n"),
     r"element 1 of a finite-element part .* 8-node hexahedra with 8 distinct nodes"),
    (MESH + GOOD.replace("*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n", "*SECTION_SOLID\n1,1\n*HOURGLASS\n1,6\n")
     .replace("block\n1,1,1", "block\n1,1,1,0,1"), r"\*HOURGLASS 1 IHQ = 6: spg-jax's hourglass control is"),
    (MESH + GOOD.replace("*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n", "*SECTION_SOLID\n1,1\n") +
     "*MAT_ADD_EROSION\n1,,1e9\n", r"\*MAT_ADD_EROSION 1 MXPRES = 1000000000.0: spg-jax erodes on .* \(EFFEPS\) only"),
    (MESH + GOOD + "*SET_NODE_LIST\n1\n1,2,3,4,5,6,7,8\n*BOUNDARY_SPC_SET\n1,0,1,1,1\n",
     r"drops fields of 1 comma-separated lines .* fixed 10-column format"),
    (MESH + GOOD + "*BOUNDARY_SPC_SET\n4,0,1,1,1\n", r"\*BOUNDARY_SPC_SET 4 NSID = 4: no \*SET_NODE 4"),
    (MESH.replace("*NODE\n1,0,0,0", "*NODE\n1,zero,0,0") + GOOD, r"\*NODE could not be read by the keyword reader"),
])
def test_bad_decks_are_refused_naming_the_card_and_field(tmp_path, body, message):
    with pytest.raises(DeckError, match=message):
        import_deck(_deck(tmp_path, HEAD + body + "*END\n"))


def test_a_tetrahedron_of_a_finite_element_part_is_a_constant_strain_element(tmp_path):
    """*ELEMENT_SOLID in LS-DYNA's tetrahedron form (nodes 4-8 equal) under *SECTION_SOLID: the
    scene's fem body is that tetrahedron, set up as a collapsed hexahedron with a quarter of its
    mass (rho V, V = 1/6 of the unit cube's corner tetrahedron) at each of its four nodes."""
    body = (MESH.replace("1,1,1,2,4,3,5,6,8,7", "1,1,1,2,3,5,5,5,5,5")
            + GOOD.replace("*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n", "*SECTION_SOLID\n1,1\n"))
    got = import_deck(_deck(tmp_path, HEAD + body + "*END\n", "tet.k"))
    scene_path, _ = write_scene(got, tmp_path / "tet.toml")
    problem = setup(str(scene_path), {"time.end_time": 1e-7})
    assert problem.n_elements == 1 and problem.n == 4
    np.testing.assert_allclose(problem.base_mass, 7800.0 / 6 / 4, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(problem.assembly.elements)[0][[2, 3]], np.asarray(
        problem.assembly.elements)[0][2])  # corners 2 and 3 are one node, the top face the apex


@pytest.mark.parametrize("ihq, expected", [(0, 1), (1, 1), (2, 2), (3, 3), (4, 4), (5, 4)])
def test_hourglass_cards_choose_the_viscous_or_the_stiffness_form(tmp_path, ihq, expected):
    """*HOURGLASS IHQ 0-3 (LS-DYNA's viscous forms; 0 is its default, IHQ 1) import as fem.IHQ
    1-3, the viscous form, IHQ 1 with a note on its vectors; IHQ 4 as the stiffness form, and
    IHQ 5 (the stiffness form with exact volume integration, which spg-jax's IHQ 4 is) as it,
    with a note."""
    body = (MESH + GOOD.replace("*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n", "*SECTION_SOLID\n1,1\n")
            .replace("block\n1,1,1", "block\n1,1,1,0,1") + f"*HOURGLASS\n1,{ihq},0.12\n")
    got = import_deck(_deck(tmp_path, HEAD + body + "*END\n", "hourglass.k"))
    assert got.scene["fem"]["IHQ"] == expected and got.scene["fem"]["QM"] == 0.12
    assert any("IHQ 1 runs as spg-jax's viscous form" in n for n in got.notes) == (expected == 1)
    assert any("IHQ 5 runs as spg-jax's stiffness form" in n for n in got.notes) == (ihq == 5)


BC_DECK = """*KEYWORD
*CONTROL_UNITS
mm,ms,kg,k
*CONTROL_TERMINATION
0.01
*CONTROL_TIMESTEP
0.0,0.8,0,0.0,-1.0e-5
*NODE
1,0,0,0
2,1,0,0
3,0,1,0
4,1,1,0
5,0,0,1
6,1,0,1
7,0,1,1
8,1,1,1
*ELEMENT_SOLID
1,1,1,2,4,3,5,6,8,7
*PART
block
1,1,1
*SECTION_SOLID_SPG
1,47
,,,0,1,,5
*MAT_ELASTIC
1,7.8e-6,200.0,0.3
*SET_NODE_LIST_GENERATE
2
         5         8
*BOUNDARY_SPC_NODE
1,0,1,1,1
2,0,0,1,1
*BOUNDARY_PRESCRIBED_MOTION_SET
2,3,0,7,2.0
*DEFINE_CURVE
7
0.0,0.0
0.001,1.0
1.0,1.0
*INITIAL_VELOCITY
0
1.0,0.0,0.0
*END
"""


def test_constraints_motions_velocities_and_mass_scaling_map_onto_the_scene(tmp_path):
    """A block in mm-ms-kg: SPC on two nodes (xyz, yz), the top face (a generated node set)
    moved at 2 mm/ms x a curve ramped over 0.001 ms, an initial velocity of 1 mm/ms, DT2MS -1e-5
    ms with TSSFAC 0.8, SPG blanks taking LS-DYNA's KERNEL 1 defaults (DX 1.8)."""
    got = import_deck(_deck(tmp_path, BC_DECK.replace("*SET_NODE_LIST_GENERATE", "*set_node_list_generate")))
    # (keyword names are case-insensitive)
    bcs = {b["name"]: b for b in got.scene["bc"]}
    assert bcs["motion_set_2_z"]["velocity"] == ["free", "free", pytest.approx(2.0)]      # m/s
    assert bcs["motion_set_2_z"]["ramp"] == pytest.approx(1e-6)                            # s
    assert bcs["spc_node_xyz"]["fixed"] == ["x", "y", "z"] and bcs["spc_node_yz"]["fixed"] == ["y", "z"]
    assert got.mesh.point_data["node_set:2"].tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    assert got.mesh.point_data["node_set:spc_node_yz"].tolist() == [0, 1, 0, 0, 0, 0, 0, 0]
    assert got.scene["initial"]["velocity"] == [pytest.approx(1.0), 0.0, 0.0]
    assert got.scene["time"] == {"end_time": pytest.approx(1e-5), "safety": 0.8, "mass_scaling_dt": pytest.approx(8e-9)}
    assert (got.scene["spg"]["DX"], got.scene["spg"]["KERNEL"], got.scene["spg"]["SMSTEP"]) == (1.8, 1, 5)
    assert got.scene["material"] == {"model": "elastic", "density": pytest.approx(7800.0), "E": pytest.approx(2e11),
                                     "nu": 0.3}
    toml = write_scene(got, tmp_path / "bc.toml")[0]
    probe = ['probe=[{name = "top_vz_m_s", set = {node_set = "2"}, quantity = "velocity", component = "z"}, '
             '{name = "block_vx_m_s", set = {part = 1}, quantity = "velocity", component = "x"}]']
    probed = setup(str(toml), probe)  # probes name the imported sets too
    assert [p[0] for p in probed.model.probes] == ["top_vz_m_s", "block_vx_m_s"]
    with pytest.raises(SceneError, match=r"the mesh has no node_set '9' .* its sets: \['node_set:2'"):
        setup(str(toml), ['probe=[{name = "p", set = {node_set = "9"}, quantity = "velocity"}]'])
    problem = setup(str(toml))  # the scene sets up: the sets resolve
    mask = np.asarray(problem.ctx_arrays["bc_mask"])
    assert mask[0].tolist() == [True, True, True] and mask[1].tolist() == [False, True, True]
    assert mask[4:, 2].all() and not mask[4:, :2].any()


def test_tetrahedra_and_degenerate_hexahedra_keep_the_volume(tmp_path):
    """The unit cube as six tetrahedra, three in LS-DYNA's degenerate form (nodes 4-8 equal),
    three with 4 node fields, two of them inverted (the orientation is repaired); and a prism as
    a hexahedron with repeated nodes (trilinear, exact): the particle volumes sum to the solids'."""
    kuhn = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))
    lines = []
    for e, t in enumerate(kuhn):
        t = [n + 1 for n in t]
        if e in (1, 4):
            t[1], t[2] = t[2], t[1]
        row = t + [t[3]] * 4 if e % 2 == 0 else t
        lines.append(",".join(str(v) for v in [e + 1, 1, *row]))
    cube = "*NODE\n" + "\n".join(f"{i + 1},{x},{y},{z}" for i, (z, y, x) in enumerate(np.ndindex(2, 2, 2)))
    body = cube + "\n*ELEMENT_SOLID\n" + "\n".join(lines) + "\n"
    got = import_deck(_deck(tmp_path, HEAD + body + GOOD + "*END\n", "tets.k"))
    assert got.mesh.cells_dict["tetra"].shape == (6, 4)
    problem = setup(str(write_scene(got, tmp_path / "tets.toml")[0]))
    assert problem.particles.volume.sum() == pytest.approx(1.0, rel=1e-14)
    # the prism of nodes 1 2 4 (z = 0) and 5 6 8 (z = 1) as the hexahedron 1 2 4 4 5 6 8 8: volume 1/2
    wedge = cube + "\n*ELEMENT_SOLID\n1,1,1,2,4,4,5,6,8,8\n"
    got = import_deck(_deck(tmp_path, HEAD + wedge + GOOD + "*END\n", "wedge.k"))
    problem = setup(str(write_scene(got, tmp_path / "wedge.toml")[0]))
    assert problem.n == 6 and problem.particles.volume.sum() == pytest.approx(0.5, rel=1e-14)


def test_units_must_be_given_once_and_unknown_keywords_are_listed(tmp_path):
    plain = _deck(tmp_path, "*KEYWORD\n*CONTROL_TERMINATION\n1e-5\n" + MESH + GOOD + "*END\n", "plain.k")
    with pytest.raises(DeckError, match=r"does not say its units .* --units mm-ms-kg"):
        import_deck(plain)
    with pytest.raises(DeckError, match="declares its units by \\*CONTROL_UNITS"):
        import_deck(_deck(tmp_path, HEAD + MESH + GOOD + "*END\n"), units="m-s-kg")
    extra = _deck(tmp_path, HEAD + MESH + GOOD + "*CONTROL_ENERGY\n2,2,2,2\n*END\n", "extra.k")
    got = import_deck(extra)
    assert got.not_understood == {"CONTROL_ENERGY": 1} and "*CONTROL_ENERGY" in got.report()
    with pytest.raises(DeckError, match=r"does not understand \(strict\): \*CONTROL_ENERGY"):
        import_deck(extra, strict=True)
    # the block: 1 m cube of steel, SI
    assert got.mesh.points.shape == (8, 3) and got.scene["material"]["E"] == 2.0e11


def _tool_deck(motion: str) -> str:
    """A 1 mm SPG cube and a rigid 1 mm cube of six tetrahedra at x in [2, 3] mm (part 2), moved
    by the *BOUNDARY_PRESCRIBED_MOTION_RIGID cards ``motion`` (mm-ms-kg)."""
    kuhn = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))
    corners = [(x, y, z) for z, y, x in np.ndindex(2, 2, 2)]
    nodes = MESH.split("\n*ELEMENT_SOLID")[0] + "\n" + "\n".join(
        f"{9 + i},{2 + x},{y},{z}" for i, (x, y, z) in enumerate(corners))
    tets = "\n".join(f"{10 + e},2,{','.join(str(9 + n) for n in t)}" for e, t in enumerate(kuhn))
    return ("*KEYWORD\n*CONTROL_UNITS\nmm,ms,kg,k\n*CONTROL_TERMINATION\n0.01\n" + nodes +
            "\n*ELEMENT_SOLID\n1,1,1,2,4,3,5,6,8,7\n" + tets + "\n" +
            "*PART\nblock\n1,1,1\n*SECTION_SOLID_SPG\n1,47\n1.6,1.6,1.6\n*MAT_ELASTIC\n1,7.8e-6,200.0,0.3\n"
            "*PART\ntool\n2,2,2\n*SECTION_SOLID\n2,1\n*MAT_RIGID\n2,7.8e-6,200.0,0.3\n" + motion +
            "*DEFINE_CURVE\n1\n0.0,1.0\n1.0,1.0\n*DEFINE_CURVE\n2\n0.0,0.0\n0.005,1.0\n0.01,1.0\n*END\n")


def test_a_rigid_tool_along_x_with_a_spin_curve_keeps_its_place(tmp_path):
    """*BOUNDARY_PRESCRIBED_MOTION_RIGID along x (DOF 1, +2 m/s) and about x (DOF 5, 100 rad/s
    x a curve ramped over 5 us): the spindle axis is -x (the feed moves the tool along -axis),
    the tip on the line through the tool's centre of mass at its leading face, the spin
    right-handed about the axis (-100 rad/s), the ramp a tool.rpm_curve. The set-up's tool
    surface at t = 0 lies on the deck's tool nodes (round-off), and its pose follows the curve."""
    import jax.numpy as jnp

    from spg_jax.integrate import tool_motion
    from spg_jax.problem import make_static, run_params

    deck = _deck(tmp_path, _tool_deck("*BOUNDARY_PRESCRIBED_MOTION_RIGID\n2,1,0,1,2.0\n"
                                      "*BOUNDARY_PRESCRIBED_MOTION_RIGID\n2,5,0,2,0.1\n"), "tool.k")
    got = import_deck(deck)
    tool = got.scene["tool"]
    assert tool["axis"] == [-1.0, 0.0, 0.0] and tool["feed"] == pytest.approx(2.0)
    assert tool["origin"] == pytest.approx([3e-3, 0.5e-3, 0.5e-3], rel=1e-12)
    assert tool["rpm"] == pytest.approx(-100.0 * 60.0 / (2.0 * np.pi), rel=1e-12)
    assert tool["rpm_curve"] == [[0.0, 0.0], [pytest.approx(5e-6), 1.0], [pytest.approx(1e-5), 1.0]]
    assert "feed_curve" not in tool and any("held at its last value" in n for n in got.notes)
    problem = setup(str(write_scene(got, tmp_path / "tool.toml")[0]))
    static = make_static(problem)
    pose = tool_motion(static, run_params(problem)).pose(jnp.asarray(0.0))
    vertices = np.asarray(static.tool_geometry.vertices).reshape(-1, 3)
    world = np.asarray(pose.origin) + vertices @ np.asarray(pose.rotation).T
    deck_nodes = 1e-3 * np.array([(2 + x, y, z) for z, y, x in np.ndindex(2, 2, 2)], float)
    assert np.abs(world[:, None, :] - deck_nodes[None]).sum(axis=2).min(axis=1).max() < 1e-15
    later = tool_motion(static, run_params(problem)).pose(jnp.asarray(8e-6))
    assert float(later.angle) == pytest.approx(-100.0 * (2.5e-6 + 3e-6), rel=1e-12)  # the ramp's integral
    assert np.asarray(later.origin) == pytest.approx([3e-3 + 2.0 * 8e-6, 0.5e-3, 0.5e-3], rel=1e-12)
    with pytest.raises(DeckError, match=r"and/or a spin about it .*got \{'translation': 'x', 'rotation': 'z'\}"):
        import_deck(_deck(tmp_path, _tool_deck("*BOUNDARY_PRESCRIBED_MOTION_RIGID\n2,1,0,1,2.0\n"
                                               "*BOUNDARY_PRESCRIBED_MOTION_RIGID\n2,7,0,2,0.1\n"), "skew.k"))
    # the same tool in metres: 1,000 x the extent against the 0.5 mm contact margin
    huge = _tool_deck("*BOUNDARY_PRESCRIBED_MOTION_RIGID\n2,1,0,1,2.0\n").replace("mm,ms,kg", "m,ms,kg")
    with pytest.raises(SceneError, match=r"tool: .* would hold .* cells .* large against its margin; raise tool.margin"):
        setup(str(write_scene(import_deck(_deck(tmp_path, huge, "huge.k")), tmp_path / "huge.toml")[0]))


def _taylor_deck_with_finite_elements(tmp_path, upper_half: bool) -> Path:
    """decks/make_decks.py's Taylor bar with *SECTION_SOLID (ELFORM 1) and *HOURGLASS IHQ 4,
    QM 0.1: the whole bar, or (upper_half) the elements whose centroid lies above mid-length
    as part 2 next to the SPG part 1, the same material (mm-ms-kg)."""
    import importlib.util

    from spg_jax.particles import cylinder_mesh

    spec = importlib.util.spec_from_file_location("make_decks", REPO / "decks" / "make_decks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    deck, mesh = module.taylor_bar("quick", tmp_path)
    fem = "*SECTION_SOLID\n2,1\n*HOURGLASS\n1,4,0.1\n"
    text = deck.read_text()
    if upper_half:
        g = load_scene_raw("taylor_bar")
        points, cells = cylinder_mesh(g["radius"], g["length"], g["spacing"], g["axis"], g["base"])
        upper = points[cells["hexahedron"]].mean(axis=1)[:, 2] > g["base"][2] + g["length"] / 2
        lines = mesh.read_text().split("\n")
        start = lines.index("*ELEMENT_SOLID") + 1
        for e in np.flatnonzero(upper):
            eid, _, rest = lines[start + e].split(",", 2)
            lines[start + e] = f"{eid},2,{rest}"
        mesh.write_text("\n".join(lines))
        text = text.replace("*SECTION_SOLID_SPG", fem + "*PART\nupper half\n2,2,1,1,1\n*SECTION_SOLID_SPG")
        card = text[text.index("*INITIAL_VELOCITY_GENERATION"):text.index("*RIGIDWALL_PLANAR")]
        text = text.replace(card, card + card.replace("\n1,2,", "\n2,2,"))  # the same velocity for part 2
    else:
        head, tail = text.split("*SECTION_SOLID_SPG")
        text = head.replace("copper bar\n1,1,1,1", "copper bar\n1,2,1,1,1") + fem + "*MAT_JOHNSON_COOK" + tail.split(
            "*MAT_JOHNSON_COOK", 1)[1]
        text = text.replace("*RIGIDWALL_PLANAR", "*MAT_ADD_EROSION\n$ mid, excl, mxpres, mneps, effeps\n1,,,,0.4\n"
                            "*RIGIDWALL_PLANAR")
    deck.write_text(text)
    return deck


def load_scene_raw(name):
    from spg_jax.scene import load_scene

    return load_scene(name, preset="quick")["geometry"]


@pytest.mark.parametrize("upper_half", [False, True])
def test_finite_element_parts_of_a_deck_set_up_the_scenes_parts(tmp_path, upper_half):
    """*SECTION_SOLID parts are hexahedral finite elements: the Taylor deck as finite elements
    sets up the built-in scene with geometry.section = fem, and with its upper half as a
    finite-element part the scene split there by geometry.fem_cells (the interface nodes shared).
    *MAT_ADD_EROSION's EFFEPS is fem.EFFEPS. The model, the static arrays and the parameters are
    those of the scene to round-off, so the run (one pure chunk function of the three) is too."""
    import jax

    from spg_jax.problem import make_static, run_params

    imported = import_deck(_taylor_deck_with_finite_elements(tmp_path, upper_half))
    assert imported.scene["fem"] == {"IHQ": 4, "QM": 0.1, **({} if upper_half else {"EFFEPS": 0.4})}
    # what the deck does not say: the scene's probes and its adaptive step (a deck's step follows
    # the kernel updates only); its SPG stabilization option: an SPG part's is shared_yield, a
    # deck without SPG parts keeps the scene default (unused)
    over = ["time.end_time=2e-6", "geometry.curved_volume=false", "probe=[]", "time.adaptive=false",
            f"spg.plastic_stabilization={'shared_yield' if upper_half else 'tangent'}"]
    if upper_half:
        assert imported.fem_mesh is not None and imported.scene["spg"]["KERNEL"] == 0
        g = load_scene_raw("taylor_bar")
        over += [f"geometry.fem_cells={{box = [[-1, -1, {g['base'][2] + g['length'] / 2}], [1, 1, 1]]}}"]
        over += AS_THE_DECK_SAYS[:1] + ["spg.FS=1e11", "spg.STRETCH=1e10"]  # the deck's blanks: no failure
    else:
        assert imported.fem_mesh is None and imported.scene["geometry"]["section"] == "fem"
        over += ["geometry.section=fem", "fem.EFFEPS=0.4"]
    toml = write_scene(imported, tmp_path / "fem.toml")[0]
    a = setup(str(toml), ["time.end_time=2e-6"])
    b = setup("taylor_bar", over, preset="quick")
    assert a.model == b.model and a.n_elements == b.n_elements > 0 and a.n == b.n
    assert a.assembly.n_spg == b.assembly.n_spg == (0 if not upper_half else a.assembly.n_spg) and (
        a.assembly.n_spg > 0) == upper_half
    for name, x, y in (("static", make_static(a), make_static(b)), ("params", run_params(a), run_params(b))):
        for (path, u), v in zip(jax.tree_util.tree_leaves_with_path(x), jax.tree_util.tree_leaves(y)):
            if jax.tree_util.keystr(path) == ".material.conductivity":
                continue  # a deck's conductivity is *MAT_THERMAL's, not read: unused without heat
            u, v = np.asarray(u), np.asarray(v)
            if u.dtype.kind == "f" and v.size:
                np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12 * max(np.abs(v).max(), 1e-300),
                                           err_msg=f"{name}{jax.tree_util.keystr(path)}")
            else:
                np.testing.assert_array_equal(u, v, err_msg=f"{name}{jax.tree_util.keystr(path)}")


def test_ascii_databases_history_nodes_and_lower_case_includes(tmp_path):
    """The block of BC_DECK with its node set in an *INCLUDEd file written in lower case (LS-DYNA
    ignores case; ansys-dyna-core reads upper case only, the import mends it), and LS-DYNA's
    ASCII outputs: *DATABASE_SPCFORC gives a reaction-force probe per constrained component,
    *DATABASE_NODOUT the displacements and velocities of the *DATABASE_HISTORY_NODE nodes (two
    lines of ids: the reader keeps one, the import reads both), *DATABASE_GLSTAT a note (every
    step is in history.csv), *DATABASE_BINARY_D3PLOT d3plot output. The top node's probe follows
    its prescribed motion, ramped over 1 us: u_z(t) = 2 m/s x (t - 0.5 us), exact but in the step
    across the ramp's kink (leapfrog's midpoint velocities: within slope x dt^2 / 8)."""
    from spg_jax.runner import run

    (tmp_path / "sets.k").write_text("*keyword\n*set_node_list_generate\n2\n         5         8\n*end\n")
    text = BC_DECK.replace("*SET_NODE_LIST_GENERATE\n2\n         5         8\n", "*INCLUDE\nsets.k\n")
    text = text.replace("*END", "*DATABASE_SPCFORC\n1e-4\n*DATABASE_NODOUT\n1e-4\n*DATABASE_GLSTAT\n1e-4\n"
                        "*DATABASE_BINARY_D3PLOT\n0.005\n*DATABASE_HISTORY_NODE\n         1         2\n         8\n*END")
    got = import_deck(_deck(tmp_path, text, "outputs.k"))
    assert got.not_understood == {}
    probes = {p["name"]: p for p in got.scene["probe"]}
    assert {"spc_node_xyz_reaction_x_N", "spc_node_xyz_reaction_z_N", "spc_node_yz_reaction_y_N"} <= set(probes)
    assert "spc_node_yz_reaction_x_N" not in probes
    assert [n for n in probes if n.startswith("node_")] == [
        f"node_{i}_{q}_{c}_{u}" for i in (1, 2, 8) for q, u in (("displacement", "m"), ("velocity", "m_s")) for c in "xyz"]
    assert got.mesh.point_data["node_set:history_node_8"].tolist() == [0] * 7 + [1]
    assert got.mesh.point_data["node_set:2"].tolist() == [0, 0, 0, 0, 1, 1, 1, 1]  # from the include
    assert got.scene["output"] == {"frames": 2, "d3plot": True}
    assert any(n.startswith("*DATABASE_GLSTAT (DT 1e-07 s): history.csv has the global energies") for n in got.notes)
    toml = write_scene(got, tmp_path / "outputs.toml")[0]
    res = run(setup(str(toml), ["output.d3plot=false", "time.end_time=2e-6"]), progress=False, write_frames=False)
    h = res.history
    t, dt = h["time_s"], h["time_s"][1] - h["time_s"][0]
    np.testing.assert_allclose(h["node_8_displacement_z_m"], 2.0 * np.where(t < 1e-6, t ** 2 / 2e-6, t - 0.5e-6),
                               rtol=1e-12, atol=2.0 / 1e-6 * dt ** 2 / 8)
    assert np.all(h["node_1_velocity_x_m_s"] == 0.0) and "spc_node_xyz_reaction_z_N" in h


def test_an_interrupted_deck_run_resumes_to_the_uninterrupted_history(tmp_path, monkeypatch):
    """spg-jax run DECK.k stopped by SIGTERM at its third chunk (exit 130) resumes from the run
    folder alone (its scene.toml names the imported mesh) to the history of an uninterrupted run
    of the same deck, bit for bit."""
    import signal

    from spg_fixtures import signal_at_chunk
    from spg_jax.output import read_history_csv

    deck = _deck(tmp_path, BC_DECK, "block.k")
    sets = ["--set", "time.end_time=1e-6", "--set", "output.chunk_steps=10", "--no-frames", "--quiet"]
    assert cli.main(["run", str(deck), "--out", str(tmp_path / "whole")] + sets) == 0
    signal_at_chunk(monkeypatch, 3, signal.SIGTERM)
    out = tmp_path / "stopped"
    assert cli.main(["run", str(deck), "--out", str(out)] + sets) == 130
    monkeypatch.undo()
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    assert cli.main(["run", "--resume", str(out), "--quiet"]) == 0
    whole, resumed = (read_history_csv(p / "history.csv") for p in (tmp_path / "whole", out))
    assert list(whole) == list(resumed) and whole["time_s"].size > 30
    for k in whole:
        np.testing.assert_array_equal(resumed[k], whole[k], err_msg=k)


def test_a_prescribed_motion_curve_becomes_the_bc_velocity_history(tmp_path):
    """A *DEFINE_CURVE that is neither constant nor a ramp from 0 becomes bc.curve: the velocity
    is SF x the curve's largest ordinate, the history its shape in physical time (mm-ms-kg)."""
    shaped = BC_DECK.replace("0.0,0.0\n0.001,1.0\n1.0,1.0\n", "0.0,0.0\n0.001,1.0\n0.002,-0.5\n")
    bcs = {b["name"]: b for b in import_deck(_deck(tmp_path, shaped, "shaped.k")).scene["bc"]}
    bc = bcs["motion_set_2_z"]
    assert bc["velocity"] == ["free", "free", pytest.approx(2.0)] and bc["ramp"] == 0.0
    assert bc["curve"] == [[0.0, 0.0], [pytest.approx(1e-6), 1.0], [pytest.approx(2e-6), -0.5]]


def test_a_finite_element_part_with_its_own_material_becomes_a_part_material(tmp_path):
    """The Taylor deck's upper half as finite elements with *MAT_JOHNSON_COOK 2 (steel-like
    density and yield) instead of the SPG part's copper: the [[part]] gets the mapped fields as
    its own material, and each half's nodes carry their own density."""
    deck = _taylor_deck_with_finite_elements(tmp_path, upper_half=True)
    text = deck.read_text().replace("*PART\nupper half\n2,2,1,1,1", "*PART\nupper half\n2,2,2,1,1")
    card = text[text.index("*MAT_JOHNSON_COOK"):text.index("*EOS_LINEAR_POLYNOMIAL")]
    steel = card.replace("1,8.930000000000001e-06,", "2,7.85e-06,").replace("\n0.4,0.1,", "\n0.35,0.1,")
    deck.write_text(text.replace("*EOS_LINEAR_POLYNOMIAL", steel + "*EOS_LINEAR_POLYNOMIAL"))
    imported = import_deck(deck)
    assert imported.fem_material["density"] == pytest.approx(7850.0, rel=1e-12)
    assert imported.fem_material["A"] == pytest.approx(3.5e8, rel=1e-12)
    assert imported.scene["material"]["density"] == pytest.approx(8930.0, rel=1e-12)
    problem = setup(str(write_scene(imported, tmp_path / "two.toml")[0]), ["time.end_time=2e-7"])
    assert problem.assembly.n_materials == 2
    density = problem.base_mass / problem.particles.volume
    only_elements = np.arange(problem.n) >= problem.assembly.n_spg
    np.testing.assert_allclose(density[only_elements], 7850.0, rtol=1e-12)
    # a particle away from the interface is all copper
    interface = np.isin(np.arange(problem.n), problem.assembly.elements.reshape(-1))
    np.testing.assert_allclose(density[~interface], 8930.0, rtol=1e-12)
