"""What the persistent compilation cache saves: the quick drilling command run with the cache off,
with an empty cache (it compiles and keeps its programs) and with the cache filled, interleaved
(off, cold, warm, off, warm) so that a drifting machine slows them alike. Each is the whole
``spg-jax run drilling --preset quick_uniform --no-frames`` in a subprocess; its summary gives the
time loop and the time-loop compile. Results go to ``docs/data/compilation_cache.json``.

    python benchmarks/compilation_cache.py [--preset quick_uniform] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

from spg_jax.compilation_cache import CACHE_ENV, usage
from spg_jax.output import device_description

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "compilation_cache.json"
ORDER = ("off", "cold", "warm", "off", "warm")


def command(preset: str, run_dir: Path, cache: str) -> dict:
    """One whole command: wall time (s) and the summary's time loop and compile time (s)."""
    env = {**os.environ, CACHE_ENV: cache}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "spg_jax", "run", "drilling", "--preset", preset, "--out", str(run_dir),
           "--overwrite", "--no-frames", "--quiet"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    s = json.loads((run_dir / "summary.json").read_text())
    return {"command_s": wall, "loop_s": s["wall_s"], "compile_s": s["compile_s"],
            "rest_s": wall - s["wall_s"] - s["compile_s"], "peak_thrust_filtered_N": s["peak_thrust_filtered_N"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="quick_uniform")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    machine = {"device": device_description(), "jax": jax.__version__, "load_before": os.getloadavg()[0],
               "date": time.strftime("%Y-%m-%d")}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        for i, kind in enumerate(ORDER):
            r = {"kind": kind, **command(args.preset, Path(tmp) / f"run{i}", "off" if kind == "off" else str(cache))}
            if kind != "off":
                r["cached_programs"], r["cache_bytes"] = usage(cache)
            rows.append(r)
            print(f"{kind:5s} command {r['command_s']:.1f} s: time loop {r['loop_s']:.1f} s, loop compile "
                  f"{r['compile_s']:.1f} s, the rest (import, set-up, writing) {r['rest_s']:.1f} s", flush=True)
    machine["load_after"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine, "preset": args.preset, "runs": rows}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
