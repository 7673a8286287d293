"""Where the drilling step's time goes: step, contact, step-size estimate and kernel rebuild,
for the drilling presets, next to the bare dense-gather step of the same shape (same process).

For each preset: set up, advance the state by ``--advance`` kernel intervals (so the tool is in
contact and the kernel has been rebuilt), then time each piece, jitted alone, as the median of
``--repeat`` calls after a warm-up. Every piece returns its whole output (state and records),
so that XLA computes all of it: a piece returning part of its output lets the compiler drop the
rest (an interval returning the positions alone skips its records and the last rebuild's step
re-estimate).

* step: one drilling step (``integrate.make_step``) with its records, timed over SMSTEP steps
  (one interval);
* step without contact: the same model with the tool off (the contact share is the difference);
* contact: ``contact.tool.tool_contact`` alone on the state, with the step's broad-phase slots;
* step size: ``integrate.stable_step`` alone;
* rebuild: ``integrate.update_kernel`` (search, shape functions, operators, Lanczos re-estimate);
* kernel: ``kernel_update.update`` alone (search, shape functions, operators, bonds: the rebuild
  without the step re-estimate, and without the bonds' temperature factor);
* interval: ``run_chunk`` of SMSTEP steps (SMSTEP steps and one rebuild) with its records, the
  unit a run repeats; interval without records: its state alone (the records' share is the
  difference).

It prints particle-steps/s, ns per particle-cycle (LS-DYNA's "time per zone cycle": wall time
per particle per step, rebuilds included), the shares, and the whole run's estimated wall time
(the time loop at the initial step: its step count x the interval cost per step; adaptive steps take more). Results go to
``docs/data/drilling_cost.json``.

    python benchmarks/drilling_cost.py [--presets quick paper] [--advance 4] [--repeat 5] [--out FILE]

The preset name ``default`` is the scene without a preset (0.4 mm, 8,005 particles).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from spg_jax.contact.tool import tool_contact
from spg_jax.integrate import make_step, masses, run_chunk, stable_step, tool_motion, update_kernel
from spg_jax.kernel_update import update as kernel_update
from spg_jax.output import device_description
from spg_jax.problem import initial_state, make_static, run_params, setup

from step_throughput import bare_gather_step

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "drilling_cost.json"


def timed_together(pieces: dict, args: tuple, repeat: int) -> dict:
    """{name: median wall time (s)} of each piece ``fn(*args)`` of pieces {name: fn}, after one
    warm-up call each, the pieces called in turn ``repeat`` times: a machine whose speed drifts
    (other load, clock changes) then slows every piece alike instead of the ones timed last."""
    for fn in pieces.values():
        jax.block_until_ready(fn(*args))
    times = {name: [] for name in pieces}
    for _ in range(repeat):
        for name, fn in pieces.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


def measure(preset: str, advance: int, repeat: int, overrides: dict | None = None) -> dict:
    """The pieces' costs for one preset of the drilling scene (with scene ``overrides``)."""
    t0 = time.perf_counter()
    problem = setup("drilling", overrides, preset=None if preset == "default" else preset)
    setup_s = time.perf_counter() - t0
    model, m = problem.model, problem.model.kernel.smstep
    static, params = make_static(problem), run_params(problem)
    ctx = (static, params)  # the chunk function's static arrays and parameters
    state = initial_state(problem, params)
    chunk = jax.jit(lambda c, s: run_chunk(model, *c, s, m))
    t0 = time.perf_counter()
    state, _ = chunk(ctx, state)  # compiles, then advances into contact
    compile_s = time.perf_counter() - t0
    for _ in range(advance - 1):
        state, _ = chunk(ctx, state)
    step = make_step(model)
    bare = make_step(dataclasses.replace(model, tool=False))
    steps = jax.jit(lambda c, s: jax.lax.scan(lambda q, _: step(*c, q), s, None, length=m))
    steps_bare = jax.jit(lambda c, s: jax.lax.scan(lambda q, _: bare(*c, q), s, None, length=m))
    pose = lambda c, s: tool_motion(*c).pose(s.time)
    slots = model.contact_capacity
    contact = jax.jit(lambda c, s: tool_contact(s.x, s.v, masses(*c), c[0].dt, c[0].tool_geometry, pose(c, s),
                                                c[1].contact, slots).force)
    step_size = jax.jit(lambda c, s: stable_step(c[0], s))
    rebuild = jax.jit(lambda c, s: update_kernel(model, *c, s))

    def kernel_alone(c, s):
        static_, params_ = c
        n = s.kernel.ops.volume.shape[0]  # the SPG particles, the first nodes
        return kernel_update(model.kernel, static_.kernel_geometry, params_.failure, s.kernel, s.x[:n], s.x_ref[:n],
                             s.F[:n], {k: v[:n] for k, v in s.history.items()}, None)

    interval = jax.jit(lambda c, s: run_chunk(model, *c, s, m))
    interval_state = jax.jit(lambda c, s: run_chunk(model, *c, s, m)[0])
    t = timed_together({"step_s": steps, "step_without_contact_s": steps_bare, "contact_s": contact,
                        "step_size_s": step_size, "rebuild_s": rebuild, "kernel_s": jax.jit(kernel_alone),
                        "interval_s": interval, "interval_without_records_s": interval_state}, (ctx, state), repeat)
    t["step_s"] /= m
    t["step_without_contact_s"] /= m
    n, k = problem.n, problem.model.kernel.capacity
    per_step = t["interval_s"] / m
    bare_rate = bare_gather_step(n, k, problem.dtype, 50)
    return {
        "preset": preset, "n_particles": n, "K": k, "contact_capacity": slots, "smstep": m,
        "precision": problem.scene["output"]["precision"],
        "setup_s": setup_s, "compile_s": compile_s, **t,
        "contacts": int(jnp.sum(tool_contact(state.x, state.v, masses(*ctx), static.dt, static.tool_geometry,
                                             pose(ctx, state), params.contact).in_contact)),
        "particle_steps_per_s": n / per_step,
        "ns_per_particle_cycle": 1e9 * per_step / n,
        "bare_gather_particle_steps_per_s": bare_rate,
        "step_vs_bare_gather": (n / t["step_s"]) / bare_rate,
        "share_step": m * t["step_s"] / t["interval_s"],
        "share_rebuild": t["rebuild_s"] / t["interval_s"],
        "share_step_reestimate": (t["rebuild_s"] - t["kernel_s"]) / t["interval_s"],
        "share_records": (t["interval_s"] - t["interval_without_records_s"]) / t["interval_s"],
        "share_contact": m * t["contact_s"] / t["interval_s"],
        "share_step_size": m * t["step_size_s"] / t["interval_s"],
        "planned_steps": problem.n_steps,
        "time_loop_at_initial_step_s": problem.n_steps * per_step,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["quick_uniform", "paper"])
    ap.add_argument("--advance", type=int, default=4, help="kernel intervals run before timing")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=OUT, help="where the JSON goes")
    args = ap.parse_args()
    machine = {"device": device_description(), "jax": jax.__version__, "load_before": os.getloadavg()[0],
               "date": time.strftime("%Y-%m-%d")}
    print(f"device: {machine['device']}, jax {jax.__version__}, load {machine['load_before']:.2f}", flush=True)
    rows = []
    for preset in args.presets:
        r = measure(preset, args.advance, args.repeat)
        rows.append(r)
        print(f"{preset}: N {r['n_particles']}, K {r['K']}, SMSTEP {r['smstep']}, {r['contacts']} in contact; "
              f"step {1e3 * r['step_s']:.2f} ms (without contact {1e3 * r['step_without_contact_s']:.2f}, contact "
              f"{1e3 * r['contact_s']:.2f}, step size {1e3 * r['step_size_s']:.2f}), rebuild {1e3 * r['rebuild_s']:.0f} ms "
              f"(kernel alone {1e3 * r['kernel_s']:.0f} ms, the rest the step re-estimate); "
              f"{r['particle_steps_per_s'] / 1e3:.0f} k particle-steps/s, {r['ns_per_particle_cycle']:.0f} ns per "
              f"particle-cycle; step alone {r['step_vs_bare_gather']:.2f}x the bare gather "
              f"({r['bare_gather_particle_steps_per_s'] / 1e6:.2f} M/s); shares: steps {r['share_step']:.0%}, "
              f"rebuild {r['share_rebuild']:.0%} (its step re-estimate {r['share_step_reestimate']:.0%}), records "
              f"{r['share_records']:.0%} (contact {r['share_contact']:.0%}, step size {r['share_step_size']:.0%} "
              f"of the interval); time loop {r['time_loop_at_initial_step_s']:.0f} s for the {r['planned_steps']} steps at the initial step (adaptive steps take more)",
              flush=True)
    machine["load_after"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine, "presets": rows}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
