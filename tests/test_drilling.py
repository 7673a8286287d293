"""The built-in friction-drilling scene (docs/drilling.md) from the command line: its set-up,
its outputs, and (slow) the shape of the thrust and torque curves of the quick preset."""
import json
from functools import lru_cache

import numpy as np
import pytest

from spg_jax.cli import main
from spg_jax.output import read_history_csv
from spg_jax.problem import setup

FEED = 100e-3 / 60  # m/s, the scene's physical plunge speed


@pytest.mark.parametrize("preset, fine_radius", [("quick", 3.5e-3), ("quick_uniform", 0.0)])
def test_quick_presets_are_the_paper_process_sped_up(preset, fine_radius):
    p = setup("drilling", preset=preset)
    s, t = p.scene, p.scene["tool"]
    # the paper's process and SPG settings (docs/drilling.md)
    assert t["rpm"] == 3000.0 and t["feed"] == pytest.approx(FEED, rel=1e-4) and t["FS"] == t["FD"] == 0.2
    assert s["spg"]["KERNEL"] == 1 and s["spg"]["FS"] == 0.4 and s["spg"]["DX"] == 1.6
    assert s["material"]["E"] == 193e9 and s["material"]["A"] == 205e6
    # the test's plate: the whole disk, 18 mm across and 1.5 mm thick, top face at z = 0
    g = s["geometry"]
    assert g["shape"] == "cylinder" and g["radius"] == 9.0e-3 and g["length"] == 1.5e-3
    assert g["base"][2] + g["length"] == 0.0 and g["fine_radius"] == fine_radius  # quick: graded beyond 3.5 mm
    # the tip starts above the plate; the feed per revolution is kept by the time scaling
    assert t["origin"][2] > 0.0 and t["origin"][:2] == g["base"][:2]
    ts = s["time"]["time_scale"]
    assert ts > 1 and p.end_time == pytest.approx(s["time"]["end_time"] / ts, rel=1e-12)
    # the perimeter is clamped through the thickness, nothing else: every particle on the rim
    # circle, and the rim is the outermost ring of the O-grid (the next ring is a spacing inside)
    clamped = p.ctx_arrays["bc_mask"].all(axis=1)
    r = np.hypot(p.particles.X[:, 0], p.particles.X[:, 1])
    np.testing.assert_array_equal(clamped, np.isclose(r, 9.0e-3, rtol=1e-12, atol=0.0))
    assert clamped.sum() > 0 and r[~clamped].max() < 9.0e-3 - 0.5 * s["geometry"]["spacing"]


def test_paper_preset_is_fine_where_the_tool_works_and_graded_outside():
    """The paper preset: the paper's 0.2 mm spacing wherever the tool forms the hole (out to its
    cylinder's radius and a spacing beyond), coarser in proportion to r outside, the whole disk's
    volume and its clamped rim kept; about a third of the uniform 0.2 mm disk's particles (what
    that costs in accuracy: docs/drilling_grading.md)."""
    from spg_jax.contact.drill import FrictionDrill
    from spg_jax.particles import cylinder_node_count
    from spg_jax.problem import build_particles
    from spg_jax.scene import load_scene

    scene = load_scene("drilling", preset="paper")
    g = scene["geometry"]
    ps = build_particles(scene)
    r = np.hypot(ps.X[:, 0], ps.X[:, 1])
    in_plane = ps.spacing[:, :2].max(axis=1)
    tool_zone = r < FrictionDrill().cylinder_diameter / 2 + g["spacing"]
    assert g["spacing"] == 0.2e-3 and in_plane[tool_zone].max() < 1.2 * g["spacing"]
    assert ps.spacing[:, 2].max() <= g["spacing"]  # the layers through the thickness are kept everywhere
    rim = np.isclose(r, g["radius"], rtol=1e-12, atol=0.0)
    assert rim.sum() > 0 and in_plane[rim].min() > 2.0 * g["spacing"]  # graded: coarser at the rim
    # the nodal volumes fill the section, the polygon inscribed in the rim circle, times the thickness
    sides = rim.sum() // np.unique(ps.X[rim, 2]).size
    polygon = 0.5 * sides * g["radius"] ** 2 * np.sin(2 * np.pi / sides)
    np.testing.assert_allclose(ps.volume.sum(), polygon * g["length"], rtol=1e-12)
    uniform = cylinder_node_count(g["radius"], g["length"], g["spacing"], None, g["axis_node"])
    assert ps.n < 0.4 * uniform


@lru_cache(maxsize=None)
def cli_run(out, *extra):
    code = main(["run", "drilling", "--preset", "quick", "--out", str(out), "--quiet", *extra])
    assert code == 0
    return json.loads((out / "summary.json").read_text()), read_history_csv(out / "history.csv")


@pytest.mark.filterwarnings("ignore::spg_jax.summary.ScalingWarning")  # the first-contact transient
def test_first_contact_outputs(tmp_path_factory):
    """0.35 mm of travel (the tip 0.25 mm into the plate): every output the issue names."""
    out = tmp_path_factory.mktemp("drill_short")
    end = 0.35e-3 / FEED  # s of physical time
    s, h = cli_run(out, "--no-frames", "--set", f"time.end_time={end!r}")
    for key in ("peak_thrust_N", "peak_torque_Nm", "time_scale", "mass_scale", "added_mass_fraction", "mass_error",
                "kinetic_to_internal_max", "max_eps_p"):
        assert key in s, key
    for col in ("time_s", "tool_travel_m", "thrust_N", "torque_Nm", "thrust_filtered_N", "torque_filtered_Nm",
                "kinetic_energy_J", "internal_energy_J", "broken_bonds", "broken_fraction"):
        assert col in h, col
    assert (out / "history.png").stat().st_size > 0
    # physical time and travel: the tool advanced at the physical feed
    assert h["time_s"][-1] == pytest.approx(end, rel=1e-9)
    assert h["tool_travel_m"][-1] == pytest.approx(FEED * h["time_s"][-1], rel=1e-2)  # travel at t^n of the last step
    # the tip is in the plate: it pushes (thrust > 0) and the spindle drives the friction (torque > 0)
    assert s["peak_thrust_N"] > 0 and s["peak_torque_Nm"] > 0
    assert s["mass_error"] == 0.0 and s["status"] == "completed"
    assert s["mass_scale"] == pytest.approx(1 + s["added_mass_fraction"])


@pytest.mark.slow
def test_quick_preset_thrust_and_torque_have_the_shape_of_a_drilling_test(tmp_path_factory):
    """The README's headline run: thrust rises as the tip enters, peaks and falls after
    breakthrough; torque rises as the forming cone and cylinder engage; no mass is lost; the
    plastic strain exceeds FS (docs/drilling.md, findings 1 and 6)."""
    out = tmp_path_factory.mktemp("drill_quick")
    s, h = cli_run(out)
    x = h["tool_travel_m"] * 1e3  # mm
    thrust, torque = h["thrust_filtered_N"], h["torque_filtered_Nm"]
    # the tip (1 mm cone) passes the 1.5 mm plate between 0.1 and ~2.6 mm of travel: the thrust
    # peak lies there
    k = int(np.argmax(np.where(x < 3.0, thrust, -np.inf)))
    assert 1.0 < x[k] < 3.0
    # after breakthrough it falls: at least 10 % below the peak within the next 2 mm (only the
    # radial pushing of the slender forming cone is left; 10 % is far above the filtered noise,
    # ~2 %)
    after = (x > x[k]) & (x < x[k] + 2.0)
    assert thrust[after].min() < 0.9 * thrust[k]
    # ... and does not exceed that peak later (no boundary build-up)
    assert thrust[x > x[k] + 2.0].max() < 1.05 * thrust[k]
    # torque rises as the forming cone and the cylinder engage: twice its value at the thrust
    # peak by the end, and rising on average over the last 3 mm
    assert torque[-1] > 2.0 * torque[k]
    late = x > x[-1] - 3.0
    assert np.polyfit(x[late], torque[late], 1)[0] > 0
    # particles keep straining after their bonds fail: eps_p beyond FS = 0.4 (the paper: >= 0.7)
    assert s["max_eps_p"] > 0.7
    assert s["mass_error"] == 0.0 and s["broken_bonds"] > 0
    # quasi-static despite the scaling: no scaling warning (the others it may carry: the
    # stabilization share, 0.21 here, and the torque still rising at the end of the plunge)
    assert s["kinetic_to_internal_max"] < 0.1 and not [w for w in s["warnings"] if "too aggressive" in w]
    assert any("torque_filtered_Nm lies at the end" in w for w in s["warnings"]) == (int(np.argmax(torque)) == torque.size - 1)


@pytest.mark.parametrize("preset, variant", [("quick", "q04g35s"), ("quick_uniform", "u05")])
def test_quick_presets_are_the_discretizations_whose_errors_are_documented(preset, variant):
    """docs/drilling_grading.md measured each disk against the uniform 0.2 mm one; the presets are
    exactly those runs (so the errors the docs give for them hold)."""
    import importlib.util
    from pathlib import Path

    from spg_jax.scene import load_scene

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "drilling_grading.py"
    spec = importlib.util.spec_from_file_location("drilling_grading", path)
    grading = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(grading)
    def physics(scene):  # spg.capacity_headroom only sizes the neighbour arrays (same results)
        scene = {k: v for k, v in scene.items() if k != "preset"}
        return {**scene, "spg": {k: v for k, v in scene["spg"].items() if k != "capacity_headroom"}}

    assert physics(load_scene("drilling", preset=preset)) == physics(grading.resolved(variant))
    if preset == "quick":  # the very run, its headroom included
        assert {k: v for k, v in load_scene("drilling", preset=preset).items() if k != "preset"} == grading.resolved(variant)
