"""What heat costs in the drilling step: the ``quick_thermal`` step against the same step with
the heat left out (``Model.thermal_substeps = 0``), on the same state, in one process, and the
step with conduction at every step instead of every ``thermal_interval`` steps.

Set up ``drilling --preset quick_thermal``, advance ``--advance`` kernel intervals (the tool in
contact, the kernel rebuilt), then time SMSTEP steps of each variant and one whole interval
(SMSTEP steps and the rebuild), ``--repeat`` rounds interleaving the variants (the fastest of
each is reported, with the median). Prints the
particle-steps/s and the ratio; writes ``docs/data/thermal_cost.json``.

    python benchmarks/thermal_cost.py [--advance 4] [--repeat 7]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from spg_jax.integrate import make_step, run_chunk
from spg_jax.output import device_description
from spg_jax.problem import initial_state, make_static, run_params, setup

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "thermal_cost.json"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--advance", type=int, default=4, help="kernel intervals run before timing")
    ap.add_argument("--repeat", type=int, default=15, help="timed rounds (every variant once per round)")
    args = ap.parse_args(argv)
    problem = setup("drilling", preset="quick_thermal")
    model, m = problem.model, problem.model.kernel.smstep
    static, params = make_static(problem), run_params(problem)
    state = initial_state(problem, params)
    chunk = jax.jit(lambda s: run_chunk(model, static, params, s, m))
    for _ in range(args.advance):
        state, _ = chunk(state)
    variants = {"with_heat": model, "with_heat_every_step": dataclasses.replace(model, thermal_interval=1),
                "without_heat": dataclasses.replace(model, thermal_substeps=0, thermal_interval=0)}
    out = {"preset": "quick_thermal", "n_particles": problem.n, "smstep": m, "thermal_substeps": model.thermal_substeps,
           "thermal_interval": model.thermal_interval,
           "device": device_description(), "precision": problem.scene["output"]["precision"],
           "load_1min": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d")}
    timed = {}
    for name, variant in variants.items():
        step = make_step(variant)
        steps = jax.jit(lambda s, step=step: jax.lax.scan(lambda q, _: step(static, params, q), s, None, length=m)[0].x)
        interval = jax.jit(lambda s, variant=variant: run_chunk(variant, static, params, s, m)[0].x)
        jax.block_until_ready((steps(state), interval(state)))  # compile
        timed[name] = (steps, interval, [], [])
    for _ in range(args.repeat):  # interleaved, so that a change of load meets every variant
        for name, (steps, interval, step_t, interval_t) in timed.items():
            for f, into in ((steps, step_t), (interval, interval_t)):
                t0 = time.perf_counter()
                jax.block_until_ready(f(state))
                into.append(time.perf_counter() - t0)
    for name, (_, _, step_t, interval_t) in timed.items():
        step_s, interval_s = float(np.min(step_t)) / m, float(np.min(interval_t))
        out[name] = {"step_s": step_s, "interval_s": interval_s, "particle_steps_per_s": problem.n / step_s,
                     "step_median_s": float(np.median(step_t)) / m, "interval_median_s": float(np.median(interval_t))}
        print(f"{name:20s} step {step_s * 1e3:7.3f} ms (median {out[name]['step_median_s'] * 1e3:7.3f}; "
              f"{problem.n / step_s:,.0f} particle-steps/s), interval of {m} steps + rebuild {interval_s * 1e3:8.1f} ms "
              f"(median {out[name]['interval_median_s'] * 1e3:8.1f})")
    for name in ("with_heat", "with_heat_every_step"):
        out[f"{name}_step_ratio"] = out[name]["step_s"] / out["without_heat"]["step_s"]
        out[f"{name}_interval_ratio"] = out[name]["interval_s"] / out["without_heat"]["interval_s"]
        print(f"{name}: x{out[name + '_step_ratio']:.3f} per step, x{out[name + '_interval_ratio']:.3f} per "
              f"interval against no heat")
    print(f"({out['device']}, {out['precision']}, load {out['load_1min']:.2f}, conduction every "
          f"{model.thermal_interval} steps)")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
