"""The ``spg-jax`` command as a new user runs it: listing scenes and fields, a short run of the
headline scene and its outputs, and the exit codes and messages of bad input.

``main`` is called in-process (compiles are shared with the other tests); one test runs the
installed entry point in a subprocess.
"""
import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import numpy as np
import pytest

from spg_jax.cli import main
from spg_jax.output import read_history_csv
from spg_jax.scene import describe

END_TIME = 2.0e-6  # s: a few steps of bar_wave
FRAMES = 2
SUMMARY_KEYS = ("scene", "n_particles", "n_steps", "model_dt_s", "wall_s", "compile_s", "particle_steps_per_s",
                "precision", "device", "status", "energy_error")
FRAME_FIELDS = ("displacement_m", "velocity_m_s", "stress_Pa", "effective_plastic_strain")


@pytest.fixture(scope="module")
def bar_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "bar_wave"
    rc = main(["run", "bar_wave", "--out", str(out), "--quiet",
               "--set", f"time.end_time={END_TIME}", "--set", f"output.frames={FRAMES}"])
    return rc, out


@pytest.fixture(scope="module")
def summary(bar_run):
    return json.loads((bar_run[1] / "summary.json").read_text())


# ----------------------------------------------------------------------------- scenes


def test_scenes_lists_bar_wave_with_its_description(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    line = next(line for line in out.splitlines() if line.split()[0] == "bar_wave")
    assert "Elastic wave in a laterally confined bar" in line
    assert "40 particles along the bar" in line  # the whole description, on one line


def test_scenes_fields_prints_every_field_with_its_unit(capsys):
    assert main(["scenes", "--fields"]) == 0
    out = capsys.readouterr().out
    assert out.strip() == describe().strip()
    for header in ("[geometry]", "[material]", "[spg]", "[time]", "[initial]", "[output]", "[[bc]]", "[[probe]]"):
        assert header in out.splitlines()
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ")}
    assert "[Pa]" in rows["E"] and "[kg/m^3]" in rows["density"] and "[s]" in rows["end_time"]
    assert "1.6" in rows["DX"] and "[-]" in rows["DX"]


def test_scenes_parameters_lists_what_a_study_can_vary_and_a_job_fit(capsys):
    """One row per scalar run parameter, with the scene's value (an override shows) and its
    declared unit; the fittable column follows the calibration forward's rules."""
    assert main(["scenes", "drilling", "--preset", "quick", "--set", "tool.rpm=2000", "--parameters"]) == 0
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows["tool.rpm"][1:4] == ["2000", "1/min", "yes"]
    assert rows["material.A"][1:4] == ["2.05e+08", "Pa", "yes"]
    assert rows["initial.velocity.z"][1:3] == ["0", "m/s"]
    assert "wall.alpha" not in rows and rows["tool.FS"][3] == "yes"  # the drilling scene has a tool, no wall
    assert main(["scenes", "--parameters"]) == 2


def test_entry_point_in_a_subprocess_lists_bar_wave():
    exe = Path(sys.executable).with_name("spg-jax")
    cmd = [str(exe), "scenes"] if exe.is_file() else [sys.executable, "-m", "spg_jax.cli", "scenes"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
    assert any(line.startswith("bar_wave ") and "Elastic wave" in line for line in proc.stdout.splitlines())


def test_python_m_runs_the_command_and_a_closed_pipe_is_no_error():
    """``python -m spg_jax`` is the command; ``spg-jax scenes | head -1`` ends quietly."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(f"{sys.executable} -m spg_jax scenes | head -1", shell=True, capture_output=True,
                          text=True, timeout=120, env=env)
    assert proc.stdout.startswith("bar_wave ") and proc.stderr == "", proc.stderr
    version = subprocess.run([sys.executable, "-m", "spg_jax", "--version"], capture_output=True, text=True,
                             timeout=120, env=env)
    import spg_jax
    assert version.returncode == 0 and version.stdout.strip() == f"spg-jax {spg_jax.__version__}"


def test_scenes_name_prints_the_resolved_scene_as_runnable_toml(capsys, tmp_path):
    import tomllib

    from spg_jax.scene import load_scene

    assert main(["scenes", "bar_wave", "--set", "material.E=1e9"]) == 0
    text = capsys.readouterr().out
    (tmp_path / "resolved.toml").write_text(text)
    again = load_scene(tmp_path / "resolved.toml")
    assert again["material"]["E"] == 1e9 and tomllib.loads(text)["geometry"]["spacing"] == 0.002
    assert {k: v for k, v in again.items() if k != "preset"} == {
        k: v for k, v in load_scene("bar_wave", ["material.E=1e9"]).items() if k != "preset"}
    assert main(["scenes", "no_such_scene"]) == 2


def test_the_end_of_run_report_and_its_warnings_go_to_stdout(tmp_path, capsys):
    """Captured output is no terminal: the report (status, energy error, the analysis's
    headline results) and each warning are printed all the same. Mass scaling in a run without
    time scaling is warned."""
    rc = main(["run", "bar_wave", "--out", str(tmp_path / "out"), "--no-frames", "--set", f"time.end_time={END_TIME}",
               "--set", "time.mass_scaling_dt=6e-7"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "bar_wave completed" in out and "energy error" in out and "wave_speed_m_s" in out
    assert "mass scaling" in out and "warning: mass scaling added" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert any("without time scaling" in w for w in summary["warnings"])


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main([])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["run", "bar_wave", "--precision", "f16"])
    assert e.value.code == 2 and "invalid choice: 'f16'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "scenes" in capsys.readouterr().out


# ----------------------------------------------------------------------------- a short run


def test_run_returns_0_and_writes_summary(bar_run, summary):
    rc, out = bar_run
    assert rc == 0
    for key in SUMMARY_KEYS:
        assert key in summary, key
    assert summary["scene"] == "bar_wave" and summary["status"] == "completed"
    assert summary["n_particles"] == 40 * 3 * 3
    assert summary["precision"] == "f64" and isinstance(summary["device"], str) and summary["device"]
    assert summary["n_steps"] * summary["model_dt_s"] == pytest.approx(END_TIME, rel=1e-12)
    assert 0 < summary["model_dt_s"] <= summary["model_dt_critical_s"]
    assert summary["wall_s"] > 0 and summary["compile_s"] > 0
    assert summary["particle_steps_per_s"] == pytest.approx(
        summary["n_particles"] * summary["n_steps"] / summary["wall_s"], rel=1e-9)
    assert math.isfinite(summary["energy_error"])
    # the scene's analysis is merged in: c_P = sqrt((lambda + 2 mu) / rho) of AISI 304
    E, nu, rho = 193.0e9, 0.29, 8000.0
    c_p = math.sqrt(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu)) / rho)
    assert summary["wave_speed_analytic_m_s"] == pytest.approx(c_p, rel=1e-12)
    assert summary["stress_jump_analytic_Pa"] == pytest.approx(-rho * c_p * 1.0, rel=1e-12)


def test_run_writes_history_csv(bar_run, summary):
    h = read_history_csv(bar_run[1] / "history.csv")
    for col in ("step", "time_s", "kinetic_energy_J", "internal_energy_J", "stabilization_energy_J",
                "external_work_J", "energy_error", "v_x_at_20mm_m_s", "stress_xx_at_20mm_Pa"):
        assert col in h, col
    n = summary["n_steps"]
    assert h["time_s"].shape == (n,)
    np.testing.assert_allclose(h["time_s"], summary["model_dt_s"] * np.arange(1, n + 1), rtol=1e-9)
    np.testing.assert_array_equal(h["step"], np.arange(n))
    # the piston pushes at 1 m/s: it does work and the bar gains kinetic and strain energy
    assert np.all(h["external_work_J"] > 0) and h["kinetic_energy_J"][-1] > 0 and h["internal_energy_J"][-1] > 0


def test_run_writes_history_png(bar_run):
    png = (bar_run[1] / "history.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_run_writes_paraview_frames(bar_run, summary):
    out = bar_run[1]
    datasets = ET.parse(out / "particles.pvd").getroot().findall("./Collection/DataSet")
    assert len(datasets) == FRAMES + 1  # the initial frame and one per chunk
    times = [float(d.get("timestep")) for d in datasets]
    np.testing.assert_allclose(times, np.linspace(0.0, END_TIME, FRAMES + 1), rtol=1e-12, atol=0)
    meshes = [meshio.read(out / d.get("file")) for d in datasets]
    n = summary["n_particles"]
    for mesh in meshes:
        assert mesh.points.shape == (n, 3)
        for field in FRAME_FIELDS:
            assert field in mesh.point_data, field
            assert np.all(np.isfinite(mesh.point_data[field]))
        assert mesh.point_data["stress_Pa"].shape == (n, 9)
        assert mesh.point_data["displacement_m"].shape == (n, 3)
    first, last = meshes[0], meshes[-1]
    assert np.all(first.point_data["displacement_m"] == 0.0)
    # the piston face x = 0 moves at exactly its prescribed 1 m/s: u_x = v t there
    X = last.points - last.point_data["displacement_m"]
    piston = np.abs(X[:, 0]) < 1e-9
    assert piston.sum() == 9
    np.testing.assert_allclose(last.point_data["velocity_m_s"][piston, 0], 1.0, rtol=1e-12)
    np.testing.assert_allclose(last.point_data["displacement_m"][piston, 0], END_TIME * 1.0, rtol=1e-9)
    np.testing.assert_allclose(last.points, first.points + last.point_data["displacement_m"], atol=1e-15)


def test_short_chunks_write_the_requested_frames(tmp_path):
    """output.chunk_steps = 1 (a host check every step) still writes output.frames frames after
    the initial one, at the first step at or past each of the equal intervals of END_TIME (so
    within one step dt_s of k END_TIME / FRAMES), the last at END_TIME."""
    out = tmp_path / "bar_wave"
    assert main(["run", "bar_wave", "--out", str(out), "--quiet", "--set", f"time.end_time={END_TIME}",
                 "--set", f"output.frames={FRAMES}", "--set", "output.chunk_steps=1"]) == 0
    dt = json.loads((out / "summary.json").read_text())["model_dt_s"]
    times = [float(d.get("timestep")) for d in ET.parse(out / "particles.pvd").getroot().findall("./Collection/DataSet")]
    targets = np.linspace(0.0, END_TIME, FRAMES + 1)
    assert len(times) == FRAMES + 1
    assert np.all(np.array(times) >= targets * (1 - 1e-9)) and np.all(np.array(times) - targets <= dt * (1 + 1e-9))
    assert times[-1] == pytest.approx(END_TIME, rel=1e-12)


TINY_TOML = """\
description = "a 4 x 4 x 4 particle cube, clamped at x = 0, moving in z"
[geometry]
hi = [0.003, 0.003, 0.003]
spacing = 0.001
[time]
end_time = 4e-7
[output]
frames = 1
[initial]
velocity = [0.0, 0.0, 0.5]
[[bc]]
name = "clamp"
set = { plane = { axis = "x", value = 0.0 } }
fixed = ["x", "y", "z"]
"""


# slow (about 30 s: compiles the float32 step); default-suite time. Float32 runs stay in the default suite
# through test_integrate.py::test_bar_wave_runs_in_float32
@pytest.mark.slow
def test_run_a_scene_file_in_f32_into_the_default_folder(tmp_path, monkeypatch, capsys):
    (tmp_path / "cube.toml").write_text(TINY_TOML)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "cube.toml", "--precision", "f32", "--quiet", "--no-frames"]) == 0
    out = tmp_path / "runs" / "cube"  # runs/<scene name>; a file without a name is named after it
    s = json.loads((out / "summary.json").read_text())
    assert s["precision"] == "f32" and s["status"] == "completed" and s["n_particles"] == 64
    assert s["scene"] == "cube"
    assert (out / "history.csv").is_file() and (out / "history.png").is_file()
    assert not (out / "particles.pvd").exists()  # --no-frames
    captured = capsys.readouterr()
    assert "spg-jax: cube: 64 particles" in captured.err and ", f32 -> runs/cube" in captured.err
    assert "particles.pvd" not in captured.out


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("item, message", [
    ("material.E", "--set 'material.E': expected key=value, e.g. material.E=2.0e11"),
    ("material.nu=0.5", "material.nu = 0.5 is outside the allowed range (-1.0, 0.5)"),
    ("spg.DX=0.9", "spg.DX = 0.9 is outside the allowed range (1.0, inf)"),
    ("bc.9.fixed=['x']", "--set bc.9.fixed: bc.9 is not an existing list item"),
    ("material.youngs=1e11", "unknown key material.youngs; allowed keys: ["),
])
def test_bad_set_exits_2_with_the_error_on_stderr(tmp_path, capsys, item, message):
    rc = main(["run", "bar_wave", "--out", str(tmp_path / "out"), "--quiet", "--set", item])
    assert rc == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("spg-jax: error: ") and message in captured.err
    assert captured.out == ""
    assert not (tmp_path / "out").exists()


def test_time_step_above_critical_exits_2_naming_time_dt(tmp_path, capsys):
    rc = main(["run", "bar_wave", "--out", str(tmp_path / "out"), "--quiet", "--set", "time.dt=1e-5"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "spg-jax: error: time.dt = 1e-05 s exceeds the critical time step" in err
    assert "allowed: 0 < dt <= " in err
    assert not (tmp_path / "out").exists()


def test_unknown_scene_exits_2_listing_the_builtin_ones(capsys):
    assert main(["run", "bar_wav"]) == 2
    err = capsys.readouterr().err
    assert "scene 'bar_wav' is neither a .toml file nor a built-in scene" in err and "'bar_wave'" in err
    assert main(["run", "bar_wave", "--preset", "quick"]) == 2
    assert "preset 'quick' not defined by this scene; available: []" in capsys.readouterr().err
