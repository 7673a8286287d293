"""The user notebooks in ``notebooks/`` run top to bottom and produce their plots.

Each notebook is executed in a fresh ``python3`` Jupyter kernel through ``nbclient`` (what
``pytest --nbmake`` does), with

* ``SPG_JAX_NOTEBOOK_SMALL=1``: the notebook's first code cell then picks its smallest settings
  (tiny particle counts, few steps); every other cell is the same as at the default settings;
* ``SPG_JAX_NOTEBOOK_OUT``: a temporary folder instead of ``runs/notebooks/``, so that the test
  neither reads stale files nor overwrites the outputs of a user's default-size run.

The working directory is ``notebooks/`` (as under nbmake). After the run the test checks that
every plot the notebook lists in its ``results.json`` is a non-empty PNG, that the plots were also
shown inline, and a few physical numbers the notebook stored there (``check_*`` below). Each
notebook gets ``TIMEOUT_S`` per cell.

``02_calibration`` is marked slow: even at its smallest settings a fit compiles the drilling
forward run, its forward-mode tangents (loss gradient, L-BFGS line search, identifiability
Jacobian) several times, a few minutes on 2 cores; run it with ``-m slow``. ``03_speed_accuracy``
(about 60 s) is slow too, for the default suite's 15-minute budget.
"""
import json
import math
import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
TIMEOUT_S = 600  # per cell (s): far above the measured times, to catch a hang, not a slow machine
MIN_PNG_BYTES = 5_000

# the references the notebooks compare with (spg_jax.analysis.TAYLOR_REFERENCE at 80 us)
TAYLOR_LENGTH_MM, TAYLOR_RADIUS_MM = 21.43, 7.233


def execute(name: str, out_root: Path, monkeypatch) -> dict:
    """Run notebooks/NAME.ipynb at its smallest settings; returns its results.json."""
    monkeypatch.setenv("SPG_JAX_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("SPG_JAX_NOTEBOOK_OUT", str(out_root))
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), f"{name}: commit it without outputs"
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()  # raises CellExecutionError (with the traceback) when a cell fails
    out = out_root / name
    results = json.loads((out / "results.json").read_text())
    assert results["small"] is True
    for plot in results["plots"]:
        png = out / plot
        assert png.is_file(), f"{name}: {plot} was not written"
        assert png.stat().st_size > MIN_PNG_BYTES, f"{name}: {plot} is (nearly) empty"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{name}: {plot} is no PNG"
    shown = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert shown >= len(results["plots"]) - 1, f"{name}: only {shown} figures shown inline"  # history.png is only saved
    return results


def check_friction_drilling(r: dict, out: Path):
    assert r["status"] == "completed"
    # the tool reached the plate (its tip starts 0.1 mm above): it pushes and is braked
    assert r["peak_thrust_N"] > 50.0 and r["peak_thrust_filtered_N"] > 0.0
    assert r["peak_torque_Nm"] > 0.0 and r["peak_torque_filtered_Nm"] > 0.0
    assert r["final_travel_mm"] == pytest.approx(r["expected_travel_mm"], rel=0.01)  # feed x end time
    assert r["max_eps_p"] > 0.0  # the plate yields under the tip
    assert r["mass_error"] == 0.0 and r["added_mass_fraction"] >= 0.0 and r["time_scale"] > 1.0
    # the ParaView index lists every frame, at increasing physical times up to the end time
    assert r["n_frames"] >= 2 and Path(r["pvd"]).is_file()
    times = [float(t) for t in re.findall(r'<DataSet timestep="([^"]+)"', Path(r["pvd"]).read_text())]
    assert len(times) == r["n_frames"] == len(list((out / "frames").glob("particles_*.vtu")))
    assert times[0] == 0.0 and all(b > a for a, b in zip(times, times[1:]))
    assert times[-1] == pytest.approx(r["end_time_s"], rel=0.01)  # physical time (s)


def check_calibration(r: dict, out: Path):
    assert r["status"] in ("converged", "max_iter") and r["iterations"] >= 1
    assert r["loss"] < r["initial_loss"]
    # the fit moved towards the true values (from 30 % off)
    mean_err = lambda e: sum(abs(v) for v in e.values()) / len(e)
    assert mean_err(r["fitted_error"]) < mean_err(r["start_error"])
    ident = r["identifiability"]
    for name in r["true"]:
        assert ident["sensitivity"][name] > 0.0
        assert math.isfinite(ident["standard_error"][name]) and ident["standard_error"][name] > 0.0
    corr = ident["correlation"]
    assert corr[0][0] == pytest.approx(1.0) and abs(corr[0][1]) <= 1.0 + 1e-12
    assert (out / "fit" / "fit.json").is_file() and (out / "fit" / "log.jsonl").is_file()


def check_speed_accuracy(r: dict, out: Path):
    runs = r["runs"]
    assert len(runs) >= 2 and {x["precision"] for x in runs} == {"f32", "f64"}
    for x in runs:
        assert x["status"] == "completed", x["label"]
        assert x["wall_s"] > 0.0 and x["particle_steps_per_s"] > 0.0
        # 2 particles per radius and more: within 5 % of the reference (as tests/test_integrate.py
        # accepts for the quick preset)
        assert abs(x["length_error"]) < 0.05 and abs(x["radius_error"]) < 0.05, x
        assert x["energy_error"] < 0.02, x
    f64 = {x["spacing_mm"]: x for x in runs if x["precision"] == "f64" and x["DX"] == 1.6}
    for x in (x for x in runs if x["precision"] == "f32"):
        ref = f64[x["spacing_mm"]]
        # float32 round-off is far below the discretization error (measured at 1.6 mm: 3e-4 in length)
        assert x["final_length_mm"] == pytest.approx(ref["final_length_mm"], rel=1e-3)
        assert x["final_radius_mm"] == pytest.approx(ref["final_radius_mm"], rel=1e-3)


def check_verification(r: dict, out: Path):
    bw = r["bar_wave"]
    assert bw["status"] == "completed"
    # tests/test_integrate.py: wave speed within 2 % of c_P, stress jump within 3 % of rho c_P v
    assert abs(bw["wave_speed_error"]) < 0.02 and abs(bw["stress_jump_error"]) < 0.03, bw
    assert bw["wave_speed_analytic_m_s"] == pytest.approx(5622.68, rel=1e-5)
    assert bw["energy_error"] < 0.02
    assert r["taylor_bar"]
    for t in r["taylor_bar"]:
        # tests/test_integrate.py accepts 5 % around the reference for the coarse quick preset
        assert 0.95 * TAYLOR_LENGTH_MM < t["final_length_mm"] < 1.05 * TAYLOR_LENGTH_MM, t
        assert 0.95 * TAYLOR_RADIUS_MM < t["final_radius_mm"] < 1.05 * TAYLOR_RADIUS_MM, t
        assert t["max_eps_p"] > 1.0 and t["energy_error"] < 0.02, t


NOTEBOOK_CHECKS = [
    pytest.param("01_friction_drilling", check_friction_drilling, id="01_friction_drilling"),
    pytest.param("02_calibration", check_calibration, id="02_calibration", marks=pytest.mark.slow),
    # slow for the default suite's 15-minute budget (about 60 s: two Taylor-bar compiles, f64 and f32)
    pytest.param("03_speed_accuracy", check_speed_accuracy, id="03_speed_accuracy", marks=pytest.mark.slow),
    pytest.param("04_verification", check_verification, id="04_verification"),
]


@pytest.mark.parametrize("name, check", NOTEBOOK_CHECKS)
def test_notebook_runs_and_stores_its_results(name, check, tmp_path, monkeypatch):
    results = execute(name, tmp_path, monkeypatch)
    check(results, tmp_path / name)


def test_every_notebook_is_tested():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(p.values[0] for p in NOTEBOOK_CHECKS)
