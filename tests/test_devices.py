"""Batches across devices (``spg_jax.devices``): a study's vmapped batch and a calibration job's
batch of process conditions split over several devices give what one device gives.

The two-device runs use a CPU split into two host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``), which must be set before JAX starts:
they run in a subprocess."""
import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from spg_jax.devices import batch_devices, padded
from spg_jax.scene import SceneError
from spg_jax.study import parse_vary, run_study
from spg_fixtures import free_port, interrupt_when_written

REPO = Path(__file__).resolve().parents[1]
TIMES = {"wall_s", "compile_s"}  # measured, not computed


def two_devices(code: str, timeout: int = 900) -> str:
    """Run ``code`` in a fresh Python whose CPU is split into two devices; returns its stdout."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_device_counts_are_checked_and_batches_padded():
    import jax

    n = len(jax.devices())
    assert len(batch_devices(5)) == min(n, 5) and len(batch_devices(5, 1)) == 1
    for bad in (0, n + 1, 1.5, True):
        with pytest.raises(ValueError, match="device"):
            batch_devices(4, bad)
    assert padded([1, 2, 3], [0, 1]) == [1, 2, 3, 1] and padded([1, 2], [0, 1]) == [1, 2]
    with pytest.raises(SceneError, match="devices"):  # before anything runs
        run_study("bar_wave", parse_vary(["material.E=2e11,2.1e11"]), devices=n + 1)


@pytest.mark.slow  # about 30 s (a subprocess starts JAX and runs two studies): default-suite time
def test_a_study_split_over_two_devices_gives_the_one_device_table(tmp_path):
    """bar_wave at four piston speeds (``bc.0.velocity``, a run parameter: one batch): the
    study on two devices writes the study.csv of the study on one, every computed column equal
    (the members are independent and each device runs the same program on its share; measured
    bit-identical), and each summary records the devices its batch used."""
    two_devices(f"""
        from spg_jax.study import parse_vary, run_study
        vary = parse_vary(['bc.0.velocity=[0.5,"free","free"],[1.0,"free","free"],[1.5,"free","free"],[2.0,"free","free"]'])
        for n in (1, 2):
            run_study("bar_wave", vary, out_dir=r"{tmp_path}/d" + str(n), devices=n)
    """)
    one, two = (list(csv.DictReader(open(tmp_path / f"d{n}" / "study.csv"))) for n in (1, 2))
    assert len(one) == len(two) == 4 and all(r["batched"] == "True" for r in one + two)
    for a, b in zip(one, two):
        assert {k: v for k, v in a.items() if k not in TIMES} == {k: v for k, v in b.items() if k not in TIMES}
    peaks = [float(r["peak_v_x_at_40mm_m_s"]) for r in one]
    assert peaks == sorted(peaks) and peaks[0] > 0  # the members are the four speeds, in order
    for n in (1, 2):
        runs = json.loads((tmp_path / f"d{n}" / "study.json").read_text())["runs"]
        assert {r["summary"]["batch_devices"] for r in runs} == {n}


@pytest.mark.slow  # about 30 s: two set-ups of the small plate's forward and two compiles
def test_process_conditions_split_over_two_devices_give_the_one_device_curves(tmp_path):
    """The small plate at its scene's rpm and at 2000 rpm (one batch of two conditions) through
    ``JointForward`` on two devices and on one: the same curves to 1e-12 (float64)."""
    out = two_devices(f"""
        import jax, numpy as np
        from pathlib import Path
        from test_calibration_forward import PLATE_TOML, TRUE, specs, theta
        from spg_jax.calibration.forward import JointForward, make_scene_forward
        scene = Path(r"{tmp_path}") / "plate.toml"
        scene.write_text(PLATE_TOML)
        make = lambda **ov: make_scene_forward(str(scene), specs(TRUE), ["thrust", "torque"], "travel", overrides=ov,
                                               check=False)
        forwards = {{"": make(), "slow/": make(**{{"tool.rpm": 2000.0}})}}
        curves = {{n: jax.jit(JointForward(forwards, devices=n))(theta(TRUE)) for n in (1, 2)}}
        worst = max(float(np.max(np.abs(np.asarray(curves[1][k][1]) - np.asarray(curves[2][k][1])))
                          / np.max(np.abs(np.asarray(curves[1][k][1])))) for k in curves[1])
        print("WORST", worst, sorted(curves[1]))
    """)
    worst = float(out.split("WORST")[1].split()[0])
    assert worst < 1e-12 and "slow/thrust" in out


def same_table(one: list, other: list, rtol: float) -> None:
    """Every computed column of two study tables equal to rtol (the energy error, a round-off
    quantity itself, to 1e-13 absolute)."""
    assert len(one) == len(other)
    for a, b in zip(one, other):
        assert a.keys() == b.keys()
        for k in a.keys() - TIMES:
            try:
                x, y = float(a[k]), float(b[k])
            except ValueError:
                assert a[k] == b[k], k
                continue
            assert abs(x - y) <= (1e-13 if k == "energy_error" else rtol * max(abs(x), abs(y))), (k, x, y)


@pytest.mark.slow  # about 1 min: two processes start JAX, set up and compile the batch
def test_a_study_shared_by_two_processes_gives_the_one_process_table(tmp_path):
    """Two processes on this machine (``spg-jax --coordinator ... study``, localhost, two host
    devices each: one member per device) run the bar_wave study of the one-process test; process
    0 writes the table, equal to the one-process table to 1e-12 (a batch of one member per
    device is compiled apart from a batch of four: round-off, 1e-16 measured)."""
    vary = '--vary=bc.0.velocity=[0.5,"free","free"],[1.0,"free","free"],[1.5,"free","free"],[2.0,"free","free"]'
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    port = free_port()
    cmd = lambda i, out: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                          "--process-id", str(i), "study", "bar_wave", vary, "--out", str(out), "--quiet"]
    procs = [subprocess.Popen(cmd(i, tmp_path / f"p{i}"), env=env, cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert not (tmp_path / "p1").exists()  # process 0 writes
    single = subprocess.run([sys.executable, "-m", "spg_jax", "study", "bar_wave", vary, "--out", str(tmp_path / "one"),
                             "--quiet", "--devices", "1"], env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert single.returncode == 0, single.stderr[-2000:]
    shared, one = (list(csv.DictReader(open(tmp_path / d / "study.csv"))) for d in ("p0", "one"))
    same_table(shared, one, 1e-12)
    runs = json.loads((tmp_path / "p0" / "study.json").read_text())["runs"]
    assert {r["summary"]["batch_devices"] for r in runs} == {4}


@pytest.mark.slow  # about 1 min: two processes start JAX, set up and compile the batch
def test_a_signal_to_one_process_of_a_shared_study_stops_them_all(tmp_path):
    """SIGINT to process 1 of a two-process study stops both at the same chunk boundary: each
    exits with the interrupted code (130) and process 0 writes the table with every member
    ``interrupted``. (Were only process 1 to stop, process 0 would wait for it in the next
    collective until the timeout.)"""
    vary = '--vary=bc.0.velocity=[0.5,"free","free"],[1.0,"free","free"],[1.5,"free","free"],[2.0,"free","free"]'
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    port = free_port()
    cmd = lambda i: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", str(i), "study", "bar_wave", vary, "--set", "time.end_time=1.6e-3",
                     "--out", str(tmp_path / f"p{i}"), "--quiet"]
    procs = [subprocess.Popen(cmd(i), env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in (0, 1)]
    # process 0 writes after each chunk
    outs = interrupt_when_written(procs, tmp_path / "p0" / "runs" / "00" / "history.csv")
    assert [p.returncode for p in procs] == [130, 130], [o[1][-2000:] for o in outs]
    rows = list(csv.DictReader(open(tmp_path / "p0" / "study.csv")))
    assert len(rows) == 4 and {r["status"] for r in rows} == {"interrupted"}
    ends = [float(json.loads((tmp_path / "p0" / "runs" / f"{i:02d}" / "summary.json").read_text())["physical_end_time_s"])
            for i in range(4)]
    assert max(ends) < 1.6e-3  # stopped before the end


CALIBRATION_JOB = """
name = "plate_two_conditions"
scene = "plate.toml"
[gradient]
mode = "forward"
[optimizer]
method = "levenberg_marquardt"
max_iter = 2
[[parameter]]
name = "material.A"
start = 266.5e6
lower = 1.0e8
upper = 5.0e8
unit = "Pa"
[[parameter]]
name = "tool.COF"
start = 0.14
lower = 0.05
upper = 0.6
unit = "-"
[[target]]
name = "press"
file = "press.csv"
abscissa = "travel_mm"
range = [4.0e-5, 1.55e-4]
points = 40
curves = { thrust = "thrust_N", torque = "torque_N_mm" }
[[target]]
name = "slow"
file = "slow.csv"
abscissa = "travel_mm"
range = [4.0e-5, 1.55e-4]
points = 40
curves = { thrust = "thrust_N", torque = "torque_N_mm" }
overrides = { "tool.rpm" = 2000.0 }
"""


def calibration_folder(tmp_path, job_text: str = CALIBRATION_JOB) -> Path:
    """The small plate's scene, two made-up target curves (thrust rising with travel, the second
    condition's 0.8 x the first's) and the job in tmp_path; returns the job file."""
    from test_calibration_forward import PLATE_TOML

    (tmp_path / "plate.toml").write_text(PLATE_TOML)
    travel = [0.02 * i for i in range(11)]  # mm
    for name, scale in (("press", 1.0), ("slow", 0.8)):
        rows = [f"{x:.4f},{scale * (50.0 + 4.0e3 * x):.6f},{scale * (1.0 + 20.0 * x):.6f}" for x in travel]
        (tmp_path / f"{name}.csv").write_text("travel_mm,thrust_N,torque_N_mm\n" + "\n".join(rows) + "\n")
    job = tmp_path / "job.toml"
    job.write_text(job_text)
    return job


CALIBRATION_ENV = {"JAX_PLATFORMS": "cpu", "SPG_JAX_CACHE_DIR": "off"}


def shared_calibration(tmp_path, job: Path, *options: str) -> list:
    """Start ``spg-jax calibrate JOB`` in two processes on this machine (one host device each),
    process I writing into tmp_path/pI; returns the two Popen objects."""
    env = {**os.environ, **CALIBRATION_ENV, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    port = free_port()
    cmd = lambda i: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", str(i), "calibrate", str(job), "--out", str(tmp_path / f"p{i}"), "--quiet",
                     *options]
    return [subprocess.Popen(cmd(i), env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in (0, 1)]


@pytest.mark.slow  # about 2 min: three launches, each setting up and compiling the batch's Jacobian
def test_a_calibration_shared_by_two_processes_gives_the_one_process_fit_and_resumes(tmp_path):
    """A job of two process conditions (the small plate at its rpm and at 2000 rpm: one batch)
    fitted by two processes on this machine (``spg-jax --coordinator ... calibrate``, one host
    device each: one condition per device), first for one Levenberg-Marquardt iteration, then
    resumed for the second: process 0 writes the log and fit.json, equal to those of one
    process on two devices to 1e-12 (the same program on each device), and process 1 writes
    nothing. The targets are made-up curves: the test is of the iterates, not of a recovery."""
    job = calibration_folder(tmp_path)

    def shared(max_iter: int):
        procs = shared_calibration(tmp_path, job, "--max-iter", str(max_iter))
        outs = [p.communicate(timeout=900) for p in procs]
        assert [p.returncode for p in procs] == [0, 0], [o[1][-3000:] for o in outs]
        return [o[0] for o in outs]

    shared(1)
    reports = shared(2)  # resumes after iteration 1 with process 0's saved trust region
    assert "spg-jax calibrate:" in reports[0] and "spg-jax" not in reports[1]  # process 0 reports (gloo talks too)
    assert not (tmp_path / "p1").exists()  # process 0 writes
    one = subprocess.run([sys.executable, "-m", "spg_jax", "calibrate", str(job), "--out", str(tmp_path / "one"),
                          "--quiet"], env={**os.environ, **CALIBRATION_ENV,
                                           "XLA_FLAGS": "--xla_force_host_platform_device_count=2"},
                         cwd=REPO, capture_output=True, text=True, timeout=900)
    assert one.returncode == 0, one.stderr[-3000:]
    logs = {d: [json.loads(line) for line in (tmp_path / d / "log.jsonl").read_text().splitlines()] for d in ("p0", "one")}
    assert [r["iteration"] for r in logs["p0"]] == [r["iteration"] for r in logs["one"]] == [0, 1, 2]
    for a, b in zip(logs["p0"], logs["one"]):
        assert a["accepted"] == b["accepted"]
        for x, y in zip([a["loss"], *a["scaled"]], [b["loss"], *b["scaled"]]):
            assert abs(x - y) <= 1e-12 * max(abs(x), abs(y)), (x, y)
    fits = {d: json.loads((tmp_path / d / "fit.json").read_text()) for d in ("p0", "one")}
    assert fits["p0"]["resumed_after"] == 1 and fits["one"]["resumed_after"] is None
    for n, v in fits["one"]["fitted"].items():
        assert fits["p0"]["fitted"][n] == pytest.approx(v, rel=1e-12)


@pytest.mark.slow  # about 45 s: two processes set up and compile the batch's Jacobian
def test_a_signal_to_one_process_of_a_shared_calibration_stops_them_all(tmp_path):
    """SIGINT to process 1 of a two-process calibration: both stop after the iteration under
    way (the interrupted code, 130), and process 0's log holds the iterations done so far, from
    which the same command resumes. (Were only process 1 to stop, process 0 would wait for it in
    its next collective.)"""
    import signal
    import time

    job = calibration_folder(tmp_path, CALIBRATION_JOB.replace("max_iter = 2", "max_iter = 20"))
    procs = shared_calibration(tmp_path, job)
    log = tmp_path / "p0" / "log.jsonl"
    try:
        deadline = time.monotonic() + 600
        while not (log.is_file() and log.read_text().strip()) and time.monotonic() < deadline \
                and procs[0].poll() is None:
            time.sleep(0.2)
        assert log.is_file() and log.read_text().strip(), "process 0 logged no iteration"
        procs[1].send_signal(signal.SIGINT)
        outs = [p.communicate(timeout=300) for p in procs]
    finally:  # a process left waiting is killed
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [130, 130], [o[1][-2000:] for o in outs]
    done = [json.loads(line)["iteration"] for line in log.read_text().splitlines()]
    assert done == list(range(len(done))) and 1 <= len(done) < 21
    assert not (tmp_path / "p0" / "fit.json").exists()  # stopped, not finished


@pytest.mark.slow  # about 10 s: two processes start JAX and join
def test_a_folder_process_0_refuses_stops_every_process_of_a_shared_calibration(tmp_path):
    """Process 0's output folder holds someone else's file: every process exits with the bad-input
    code (2) before the set-up, process 1 with process 0's reason (it would otherwise wait for
    process 0 in the fit's first collective)."""
    job = calibration_folder(tmp_path)
    (tmp_path / "p0").mkdir()
    (tmp_path / "p0" / "notes.txt").write_text("mine")
    procs = shared_calibration(tmp_path, job)
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [2, 2], [o[1][-2000:] for o in outs]
    assert all("is not empty" in o[1] and "notes.txt" in o[1] for o in outs)
    assert not (tmp_path / "p1").exists()
