"""Batched runs across devices: particle-steps/s of one vmapped batch on 1, 2, ... devices.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/batch_devices.py

On a CPU the flag (set before JAX starts) splits the host into N devices; on a GPU machine the
visible GPUs are used. In one process, for each device count the same batch (the drilling quick
preset over the first 0.5 mm of travel at four spindle speeds, and the bar wave at eight piston
speeds: members that differ only in run parameters) runs through ``runner.run_batch`` with
``devices=n``; the time loop's particle-steps/s (all members) is reported against one device,
with the largest difference of any member's history from the one-device batch. Results:
docs/data/batch_devices.json; table in docs/benchmarks.md ("Batches across devices").
"""
from __future__ import annotations

import json
import platform
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

from spg_jax.output import device_description
from spg_jax.problem import setup
from spg_jax.runner import run_batch
from spg_jax.summary import RunWarning

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "batch_devices.json"
CASES = {
    "drilling quick, 4 spindle speeds, 0.5 mm": ("drilling", "quick", {"time.end_time": 0.5e-3 / (100e-3 / 60)},
                                                 "tool.rpm", [2000.0, 2500.0, 3000.0, 3500.0]),
    "bar wave, 8 piston speeds": ("bar_wave", None, {}, "bc.0.velocity",
                                  [[0.25 * (k + 1), "free", "free"] for k in range(8)]),
}


def measure(scene, preset, overrides, field, values, devices):
    problems = [setup(scene, {**overrides, field: v, "output.frames": 4}, preset) for v in values]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RunWarning)
        t0 = time.perf_counter()
        results = run_batch(problems, devices=devices)
        total = time.perf_counter() - t0
    summaries = [r.summary for r in results]
    steps = sum(int(s["n_steps"]) for s in summaries)
    loop = max(s["wall_s"] for s in summaries) * len(problems)  # the batch's wall time (each charged its share)
    return {"devices": devices, "members": len(problems), "particles": problems[0].n, "member_steps": steps,
            "time_loop_s": loop, "compile_s": summaries[0]["compile_s"], "whole_s": total,
            "particle_steps_per_s": problems[0].n * steps / loop}, [r.history for r in results]


def main() -> int:
    visible = len(jax.devices())
    counts = list(range(1, visible + 1))
    rows = []
    for name, case in CASES.items():
        base = None
        for n in counts:
            row, hists = measure(*case, n)
            if base is None:
                base, ref = row, hists
            diff = max(float(np.max(np.abs(h[k] - r[k]) / max(np.max(np.abs(r[k])), 1e-300)))
                       for h, r in zip(hists, ref) for k in ("kinetic_energy_J", "external_work_J"))
            row.update(case=name, speedup=row["particle_steps_per_s"] / base["particle_steps_per_s"],
                       max_relative_difference=diff)
            rows.append(row)
            print(f"{name:42s} {n} device(s): {row['particle_steps_per_s']:10.0f} particle-steps/s, x{row['speedup']:.2f}"
                  f", time loop {row['time_loop_s']:.1f} s, compile {row['compile_s']:.1f} s, largest difference "
                  f"from one device {diff:.1e}", flush=True)
    OUT.write_text(json.dumps({"machine": f"{platform.machine()}, {device_description()}, {visible} device(s) visible",
                               "precision": "f64", "command": " ".join(sys.argv), "rows": rows}, indent=1))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
