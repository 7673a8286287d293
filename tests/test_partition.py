"""One run split over devices (``partition``): the halo plan, and split runs against one device.

A split run needs several devices, which the host is split into before JAX starts
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``): those tests run in a subprocess."""
import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from spg_jax.integrate import Model
from spg_jax.partition import plan, spatial_order, supported
from spg_jax.problem import setup
from spg_fixtures import free_port, interrupt_when_written

REPO = Path(__file__).resolve().parents[1]


def exchanged_gather(values, targets, halo, block, devices, unit):
    """What a device's gather reads through the plan (NumPy stand-in of the all_to_all): each
    device's own entries followed by the blocks every device sends it."""
    span = block * unit
    local = [values[d * span:(d + 1) * span] for d in range(devices)]
    width = halo.width
    out = np.empty(targets.shape, values.dtype)
    for d in range(devices):
        received = np.concatenate([local[s][halo.send[s, d * width:(d + 1) * width]] for s in range(devices)])
        extended = np.concatenate([local[d], received])
        out[d * block:(d + 1) * block] = extended[halo.remapped[d * block:(d + 1) * block]]
    return out


@settings(max_examples=60, deadline=None)
@given(devices=st.integers(1, 4), block=st.integers(1, 9), k=st.integers(1, 6), unit=st.sampled_from([1, 3]),
       seed=st.integers(0, 2**31 - 1))
def test_the_halo_plan_reads_every_entry_a_gather_names(devices, block, k, unit, seed):
    """Property: through the plan's send lists and remapped indices every device reads exactly
    the entries the global gather names, from any device (an exact integer comparison)."""
    rng = np.random.default_rng(seed)
    n_source = devices * block * unit
    targets = rng.integers(0, n_source, (devices * block, k))
    values = rng.permutation(n_source) + 1000
    halo = plan(targets, block, devices, unit)
    assert np.array_equal(exchanged_gather(values, targets, halo, block, devices, unit), values[targets])
    # a device receives only what it reads: no entry twice, none of its own
    span = block * unit
    needed = sum(len(set(targets[d * block:(d + 1) * block].ravel()) - set(range(d * span, (d + 1) * span)))
                 for d in range(devices))
    assert halo.entries == needed


def test_a_split_run_refuses_what_it_does_not_handle():
    with pytest.raises(ValueError, match="a tool.*heat conduction"):
        supported(Model(tool=True, thermal_substeps=2, thermal_interval=1))
    supported(setup("taylor_bar").model)


def run_split(code: str, tmp_path: Path, timeout: int = 600) -> dict:
    """Run ``code`` (which prints one JSON line last) with the host split into two devices."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "SPG_JAX_CACHE_DIR": "off"}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


COMPARE = """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from spg_jax.problem import setup
    from spg_jax.runner import run

    def compare(scene, overrides):
        one = run(setup(scene, overrides), progress=False)
        two = run(setup(scene, overrides), progress=False, devices=2)
        # energies against the largest energy (their balance is round-off), others their own
        energy = max(float(np.max(np.abs(v))) for k, v in one.history.items() if k.endswith("_J"))
        worst = {}
        for key, a in one.history.items():
            a, b = np.asarray(a, float), np.asarray(two.history[key], float)
            scale = energy if key.endswith("_J") else 1.0 if key == "energy_error" else np.max(np.abs(a))
            worst[key] = float(np.max(np.abs(a - b)) / max(scale, 1e-300))
        x1, x2 = np.asarray(one.state.x), np.asarray(two.state.x)
        x0 = np.asarray(setup(scene, overrides).particles.X)
        return {"history": worst, "x": float(np.max(np.abs(x1 - x2)) / np.max(np.abs(x1))),
                "steps": [len(one.history["time_s"]), len(two.history["time_s"])],
                "status": [one.summary["status"], two.summary["status"]],
                "x0": x0.tolist(), "x_end": x2.tolist()}
"""


def test_a_bar_wave_split_over_two_devices_gives_the_one_device_history(tmp_path):
    """The elastic bar wave (360 particles, slabs along the bar): every history column equals
    the one-device run to 1e-10 of its largest value (float64; the sums over particles add in
    another order, round-off 1e-16 per step), and so do the final positions."""
    got = run_split(COMPARE + """
    print(json.dumps(compare("bar_wave", [])))
    """, tmp_path)
    assert got["status"] == ["completed", "completed"] and got["steps"][0] == got["steps"][1]
    assert max(got["history"].values()) < 1e-10, got["history"]
    assert got["x"] < 1e-10


def test_a_taylor_bar_split_over_two_devices_gives_the_one_device_history(tmp_path):
    """The Taylor bar's first 20 us (Johnson-Cook plasticity, the kinematic wall, the roller,
    the adaptive step): the one-device history to 1e-10, as the bar wave. In that time the bar
    moves 4.5 mm (5.6 spacings) towards the wall: particles of the upper device end below the
    lowest initial position of its slab, in the lower device's, and still read and are read
    through the halo of their neighbour lists (a fixed kernel: the lists do not move)."""
    got = run_split(COMPARE + """
    print(json.dumps(compare("taylor_bar", ["time.end_time=2e-5"])))
    """, tmp_path)
    assert got["status"] == ["completed", "completed"] and got["steps"][0] == got["steps"][1]
    assert max(got["history"].values()) < 1e-10, got["history"]
    assert got["x"] < 1e-10
    x0, x_end = np.asarray(got["x0"]), np.asarray(got["x_end"])
    order = spatial_order(x0)
    upper = order[-(-len(order) // 2):]
    boundary = x0[upper, 2].min()
    crossed = np.sum(x_end[upper, 2] < boundary)
    assert crossed > 0.1 * len(upper), crossed


def test_the_command_refuses_more_devices_than_it_sees_or_a_scene_it_cannot_split(tmp_path, capsys):
    from spg_jax.cli import main

    assert main(["run", "bar_wave", "--devices", "3", "--out", str(tmp_path / "a"), "--quiet"]) == 2
    assert "--devices 3: devices = 3: this process sees 1" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def history_columns(path: Path) -> dict:
    rows = list(csv.DictReader(open(path)))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def same_history(got: dict, reference: dict) -> None:
    """Every column to 1e-10 of the reference's largest value (energies: of the largest energy;
    the energy error, itself round-off, to 1e-10)."""
    energy = max(np.abs(v).max() for k, v in reference.items() if k.endswith("_J"))
    for key, a in reference.items():
        scale = energy if key.endswith("_J") else 1.0 if key == "energy_error" else max(np.abs(a).max(), 1e-300)
        assert np.abs(got[key] - a).max() <= 1e-10 * scale, key


@pytest.mark.slow  # about 40 s: two processes start JAX, set up and compile, and one run to compare
def test_a_run_shared_by_two_processes_gives_the_one_process_history(tmp_path):
    """Two processes on this machine (``spg-jax --coordinator ... run``, localhost, one host
    device each: one slab per process) run the bar wave; process 0 alone writes the folder, whose
    history equals a one-process run's to 1e-10 (energies against the largest energy)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu",
           "SPG_JAX_CACHE_DIR": "off"}
    port = free_port()
    cmd = lambda i: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", str(i), "run", "bar_wave", "--out", str(tmp_path / "shared"), "--quiet",
                     "--no-frames"]
    procs = [subprocess.Popen(cmd(i), env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    one = subprocess.run([sys.executable, "-m", "spg_jax", "run", "bar_wave", "--out", str(tmp_path / "one"), "--quiet",
                          "--no-frames"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    shared, single = (history_columns(tmp_path / d / "history.csv") for d in ("shared", "one"))
    assert shared.keys() == single.keys() and len(shared["time_s"]) == len(single["time_s"])
    same_history(shared, single)
    summary = json.loads((tmp_path / "shared" / "summary.json").read_text())
    assert summary["status"] == "completed"


@pytest.mark.slow  # about 1 min: two processes start, are stopped, the run resumes, and one run to compare
def test_a_signal_to_one_process_of_a_shared_run_stops_both_and_one_process_resumes_it(tmp_path):
    """SIGINT to process 1 of a two-process run stops both at the same chunk (exit 130, process 0
    writes the checkpoint); ``spg-jax run --resume`` in one process continues it to the history
    of an uninterrupted one-process run (1e-10: the chunks before the stop were split)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu",
           "SPG_JAX_CACHE_DIR": "off"}
    port = free_port()
    long_run = ["--set", "time.end_time=1.6e-3", "--quiet", "--no-frames"]
    cmd = lambda i: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", str(i), "run", "bar_wave", "--out", str(tmp_path / "shared"), *long_run]
    procs = [subprocess.Popen(cmd(i), env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in (0, 1)]
    outs = interrupt_when_written(procs, tmp_path / "shared" / "history.csv")  # process 0 writes it per chunk
    assert [p.returncode for p in procs] == [130, 130], [o[1][-2000:] for o in outs]
    stopped = json.loads((tmp_path / "shared" / "summary.json").read_text())
    assert stopped["status"] == "interrupted" and "another process" in stopped["error"]
    resumed = subprocess.run([sys.executable, "-m", "spg_jax", "run", "--resume", str(tmp_path / "shared"), "--quiet",
                              "--no-frames"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    one = subprocess.run([sys.executable, "-m", "spg_jax", "run", "bar_wave", "--out", str(tmp_path / "one"), *long_run],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    shared, single = (history_columns(tmp_path / d / "history.csv") for d in ("shared", "one"))
    assert len(shared["time_s"]) == len(single["time_s"])
    same_history(shared, single)
