"""The persistent compilation cache of the ``spg-jax`` command (``spg_jax.compilation_cache``).

A command with the cache on keeps its compiled programs; the same command again loads every one
of them (no compile) and writes the same results. Run in subprocesses: the cache is chosen
before JAX's first compile, and the suite itself runs with it off (``conftest``)."""
import json
import os
import subprocess
import sys
import textwrap

from spg_jax import compilation_cache
from spg_jax.cli import main

# one run of the bar wave with JAX's cache events counted: prints {"hits": H, "misses": M}
RUN = textwrap.dedent("""
    import json, sys
    import jax.monitoring
    counts = {"hits": 0, "misses": 0}
    def count(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            counts["hits"] += 1
        elif event == "/jax/compilation_cache/cache_misses":
            counts["misses"] += 1
    jax.monitoring.register_event_listener(count)
    from spg_jax.cli import main
    code = main(["run", "bar_wave", "--out", sys.argv[1], "--no-frames", "--quiet", "--set", "time.end_time=2e-6"])
    print(json.dumps(counts))
    sys.exit(code)
""")


def _run(cache, out):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", compilation_cache.CACHE_ENV: str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-c", RUN, str(out)], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_second_command_loads_every_program_and_gives_the_same_results(tmp_path):
    cache = tmp_path / "cache"
    first = _run(cache, tmp_path / "first")
    programs, size = compilation_cache.usage(cache)
    assert first["misses"] > 0 and programs >= first["misses"] and size > 0
    second = _run(cache, tmp_path / "second")
    # every program the second command needs was kept by the first: none is compiled again
    assert second["misses"] == 0 and second["hits"] == first["misses"]
    history = lambda name: (tmp_path / name / "history.csv").read_text()
    assert history("first") == history("second")  # to the digit


def test_off_keeps_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(compilation_cache.CACHE_ENV, "OFF")
    assert compilation_cache.directory() is None
    assert compilation_cache.enable() is None


def test_cache_command_reports_and_clears_only_the_cache_files(tmp_path, monkeypatch, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "jit_step-0123-cache").write_bytes(b"x" * 1000)
    (cache / "jit_step-0123-atime").write_bytes(b"t" * 8)
    (cache / "notes.txt").write_text("mine")
    monkeypatch.setenv(compilation_cache.CACHE_ENV, str(cache))
    assert main(["cache"]) == 0
    assert f"{cache}: 1 compiled programs" in capsys.readouterr().out
    assert main(["cache", "--clear"]) == 0
    assert "cleared" in capsys.readouterr().out
    assert sorted(p.name for p in cache.iterdir()) == ["notes.txt"]  # a file of the user's stays
    (cache / "notes.txt").unlink()
    (cache / "jit_x-1-cache").write_bytes(b"x")
    compilation_cache.clear(cache)
    assert not cache.exists()  # an emptied cache directory goes too


def test_default_directory_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compilation_cache.default_directory() == tmp_path / "spg-jax" / "xla"
    monkeypatch.setenv(compilation_cache.CACHE_ENV, "")
    assert compilation_cache.directory() == tmp_path / "spg-jax" / "xla"
