"""A run's output folder: nothing lost (history and summary as the run goes, interruption at a
chunk boundary, resume to the uninterrupted result), nothing mixed (a used folder is refused,
--overwrite clears only an earlier run), traceable (resolved scene, provenance)."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from spg_jax import runner
from spg_jax.cli import main
from spg_jax.output import read_history_csv
from spg_jax.problem import setup
from spg_jax.run_folder import CHECKPOINT_NAME, RunFolderError, claim
from spg_jax.runner import run
from spg_fixtures import signal_at_chunk

# a short notched-tension run: bond failure (kernel state), adaptive steps, 10 chunks
NOTCHED = ["time.end_time=10e-6", "output.chunk_steps=15", "output.checkpoint_chunks=2", "output.frames=4"]


def notched():
    return setup("notched_tension", overrides=NOTCHED)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "run"
    return run(notched(), out, progress=False), out


def _same_history(a: dict, b: dict, rtol=1e-12):
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=rtol, atol=0.0, err_msg=k)


def test_an_interrupted_run_leaves_a_consistent_folder_and_resumes_to_the_same_history(uninterrupted, tmp_path, monkeypatch):
    whole, _ = uninterrupted
    out = tmp_path / "run"
    signal_at_chunk(monkeypatch, 3, signal.SIGTERM)
    res = run(notched(), out, progress=False)
    assert res.summary["status"] == "interrupted" and "SIGTERM" in res.summary["error"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    assert (out / CHECKPOINT_NAME).is_file()
    hist = read_history_csv(out / "history.csv")
    n = hist["time_s"].size
    assert 0 < n < whole.history["time_s"].size and n == summary["n_steps"]
    _same_history({k: whole.history[k][:n] for k in hist}, hist)  # the part run so far, exact
    monkeypatch.undo()
    resumed = run(setup(out / "scene.toml"), out, progress=False, mode="resume")
    assert resumed.summary["status"] == "completed"
    _same_history(whole.history, resumed.history)
    _same_history(whole.history, read_history_csv(out / "history.csv"))
    assert not (out / CHECKPOINT_NAME).exists()
    prov = json.loads((out / "run.json").read_text())
    assert prov["status"] == "completed" and len(prov["resumed_at"]) == 1
    pvd = (out / "particles.pvd").read_text()
    assert pvd.count("<DataSet") == len(list((out / "frames").glob("*.vtu"))) == 5  # t = 0 and 4 frames


def test_a_run_killed_between_checkpoints_resumes_from_the_last_one(uninterrupted, tmp_path, monkeypatch):
    whole, _ = uninterrupted
    out = tmp_path / "run"
    original = runner.running_summary

    def crash(problem, state, rows, chunks):
        if chunks == 5:  # after the checkpoint of chunk 4, with chunk 5's rows already written
            raise SystemExit("killed")
        return original(problem, state, rows, chunks)

    monkeypatch.setattr(runner, "running_summary", crash)
    with pytest.raises(SystemExit):
        run(notched(), out, progress=False)
    monkeypatch.undo()
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    resumed = run(setup(out / "scene.toml"), out, progress=False, mode="resume")
    _same_history(whole.history, resumed.history)


def test_the_resolved_scene_reproduces_the_summary(uninterrupted, tmp_path):
    whole, out = uninterrupted
    run(setup(out / "scene.toml"), tmp_path / "again", progress=False)
    timing = {"wall_s", "compile_s", "particle_steps_per_s"}
    first = json.loads((out / "summary.json").read_text())
    second = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert set(first) == set(second)
    assert {k: v for k, v in first.items() if k not in timing} == {k: v for k, v in second.items() if k not in timing}
    prov = json.loads((out / "run.json").read_text())
    assert {"command", "versions", "device", "started", "finished", "status"} <= set(prov)
    assert {"spg_jax", "jax", "jaxlib"} <= set(prov["versions"])


def test_a_used_folder_is_refused_and_overwrite_clears_only_an_earlier_run(tmp_path):
    used = tmp_path / "used"
    used.mkdir()
    (used / "notes.txt").write_text("mine")
    with pytest.raises(RunFolderError, match="not empty"):
        claim(used)
    with pytest.raises(RunFolderError, match="not an spg-jax run folder"):
        claim(used, "overwrite")
    assert (used / "notes.txt").read_text() == "mine"
    (used / "run.json").write_text("{}")
    claim(used, "overwrite")
    assert list(used.iterdir()) == []
    with pytest.raises(RunFolderError, match="no checkpoint.npz"):
        claim(used, "resume")
    (tmp_path / "file").write_text("")
    with pytest.raises(RunFolderError, match="not a folder"):
        claim(tmp_path / "file")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="permission bits do not bind root")
def test_a_read_only_folder_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        monkeypatch.setattr("spg_jax.problem.setup", lambda *a, **k: pytest.fail("set up before the folder check"))
        assert main(["run", "bar_wave", "--out", str(locked), "--no-frames"]) == 2
        assert "not writable" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_the_cli_refuses_a_used_or_file_out_before_setting_up(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("spg_jax.problem.setup", lambda *a, **k: pytest.fail("set up before the folder check"))
    (tmp_path / "file").write_text("")
    assert main(["run", "bar_wave", "--out", str(tmp_path / "file"), "--no-frames"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["run", "--resume", str(tmp_path)]) == 2
    assert "cannot resume" in capsys.readouterr().err
    assert main(["run", "bar_wave", "--resume", str(tmp_path)]) == 2
    assert "give no scene" in capsys.readouterr().err


def test_sigint_stops_the_command_with_a_report_and_no_traceback(tmp_path):
    """The installed command, stderr to a file: Ctrl-C stops it at a chunk boundary (exit 130),
    prints the report, and --resume completes it."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "spg_jax", "run", "bar_wave", "--out", str(out), "--no-frames",
           "--set", "time.end_time=4e-3", "--set", "output.chunk_steps=50"]
    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        deadline = time.time() + 120
        while time.time() < deadline:
            s = out / "summary.json"
            if s.is_file() and json.loads(s.read_text()).get("chunks", 0) >= 2:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=120)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "--resume" in stderr
    assert "bar_wave interrupted" in stdout and "energy error" in stdout
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["physical_end_time_s"] == pytest.approx(4e-3, rel=1e-12)


def test_an_abort_ends_the_command_with_a_message_not_a_traceback(monkeypatch, capsys):
    """A KeyboardInterrupt (the second Ctrl-C) ends any subcommand with exit 130 and one line."""
    import spg_jax.cli as cli

    def abort(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_scenes", abort)
    assert cli.main(["scenes"]) == 130
    assert "aborted" in capsys.readouterr().err
