"""What the neighbour arrays' headroom (``spg.capacity_headroom``) costs the drilling presets.

The drilling scene's Eulerian kernel keeps its rows about as wide as at the start, so the
capacity over the widest initial row buys little but wider gathers. Side by side in one
process, for each headroom:

* the quick_uniform preset's whole time loop (``runner.run``, no output folder), alternating the
  headrooms ``--repeat`` times: wall time, the capacities K / KT, the widest row and transposed
  column the run reached (``neighbor_row_max``, ``transpose_row_max``) and the filtered peaks
  (the same to round-off: padded slots hold zeros);
* with ``--presets``: the pieces of one kernel interval (``drilling_cost.measure``) for those
  presets, e.g. ``paper`` (a whole paper run takes about 10 min).

Results go to ``docs/data/capacity_headroom.json``.

    python benchmarks/capacity_headroom.py [--headrooms 1.25 1.05] [--repeat 2] [--presets paper]
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax

from spg_jax.output import device_description
from spg_jax.problem import setup
from spg_jax.runner import run

from drilling_cost import measure

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "capacity_headroom.json"
KEYS = ("peak_thrust_filtered_N", "mean_thrust_filtered_N", "peak_torque_filtered_Nm", "mean_torque_filtered_Nm")


def quick_runs(headrooms, repeat: int) -> list:
    """The quick_uniform preset's time loop at each headroom, alternating, ``repeat`` times."""
    problems = {h: setup("drilling", {"spg.capacity_headroom": h}, preset="quick_uniform") for h in headrooms}
    rows = []
    for rep in range(repeat):
        for h, problem in problems.items():
            s = run(problem, None, progress=False).summary
            row = {"headroom": h, "repeat": rep, "K": s["neighbor_capacity"], "KT": s["transpose_capacity"],
                   "neighbor_row_max": s["neighbor_row_max"], "transpose_row_max": s["transpose_row_max"],
                   "n_steps": s["n_steps"], "wall_s": s["wall_s"], "compile_s": s["compile_s"],
                   "particle_steps_per_s": s["particle_steps_per_s"], **{k: s[k] for k in KEYS}}
            rows.append(row)
            print(f"quick, headroom {h}: K {row['K']}, KT {row['KT']} (widest row {row['neighbor_row_max']}, column "
                  f"{row['transpose_row_max']}); time loop {row['wall_s']:.1f} s (+ {row['compile_s']:.1f} s compile), "
                  f"{row['particle_steps_per_s'] / 1e3:.0f} k particle-steps/s; peak thrust "
                  f"{row['peak_thrust_filtered_N']:.6f} N, peak torque {row['peak_torque_filtered_Nm']:.8f} N m",
                  flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--headrooms", nargs="+", type=float, default=[1.25, 1.05])
    ap.add_argument("--repeat", type=int, default=2, help="whole quick runs per headroom (alternating)")
    ap.add_argument("--presets", nargs="*", default=[], help="also time one kernel interval of these presets")
    args = ap.parse_args()
    machine = {"device": device_description(), "jax": jax.__version__, "load_before": os.getloadavg()[0],
               "date": time.strftime("%Y-%m-%d"), "precision": "f64"}
    print(f"device: {machine['device']}, jax {jax.__version__}, load {machine['load_before']:.2f}", flush=True)
    result = {"machine": machine, "quick_runs": quick_runs(args.headrooms, args.repeat), "intervals": []}
    for preset in args.presets:
        for h in args.headrooms:
            r = measure(preset, 4, 5, {"spg.capacity_headroom": h})
            result["intervals"].append({"headroom": h, **r})
            print(f"{preset}, headroom {h}: N {r['n_particles']}, K {r['K']}; step {1e3 * r['step_s']:.2f} ms, rebuild "
                  f"{1e3 * r['rebuild_s']:.0f} ms, interval {1e3 * r['interval_s']:.0f} ms "
                  f"({r['particle_steps_per_s'] / 1e3:.0f} k particle-steps/s)", flush=True)
    machine["load_after"] = os.getloadavg()[0]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
