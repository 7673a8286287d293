"""One run split over devices: particle-steps/s against the number of devices, and the share of
the halo exchange.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/partition_scaling.py

On a CPU the flag (set before JAX starts) splits the host into N devices; on a GPU machine the
visible GPUs are used. In one process, each case runs through ``runner.run`` with ``devices=n``
for n = 1, 2, ... (interleaved: 1, 2, ..., then again, so that a drifting machine slows all
alike); the time loop's particle-steps/s is reported against one device, with the largest
difference of a history column from the one-device run (energies against the largest energy,
lengths against the largest length).

Communication: a step exchanges six halos (three row gathers of P and D, three transposed
gathers of 3 values per entry). Their cost alone is timed in the same process: the six
all_to_all exchanges of the run's halo plan over as many steps, without the step's arithmetic;
its share is that time over the split run's time loop (with kernel updates, at the set-up's
halo widths, and without the re-planning after each rebuild). Results: docs/data/partition_scaling.json;
table in docs/benchmarks.md ("One run across devices").
"""
from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from spg_jax import partition  # noqa: E402
from spg_jax.output import device_description  # noqa: E402
from spg_jax.problem import initial_state, make_static, run_params, setup  # noqa: E402
from spg_jax.runner import run  # noqa: E402
from spg_jax.summary import RunWarning  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "partition_scaling.json"
CASES = {
    # the Taylor bar's first 20 us at 0.6 mm (Johnson-Cook, kinematic wall, adaptive step)
    "taylor bar 0.6 mm, 20 us": ("taylor_bar", {"geometry.spacing": 0.6e-3, "time.end_time": 2e-5}),
    # the elastic bar wave at 0.5 mm: 157 x 9 x 9 particles
    "bar wave 0.5 mm": ("bar_wave", {"geometry.spacing": 0.5e-3}),
    # the Taylor bar's first 10 us at 0.6 mm with the Eulerian kernel (a search and rebuild every
    # 5 steps, the halo planned again in the loop, the slabs redrawn every chunk) and bond failure
    "taylor bar 0.6 mm, KERNEL 1, FS 0.05, 10 us": ("taylor_bar", {
        "geometry.spacing": 0.6e-3, "time.end_time": 1e-5, "spg.total_lagrangian": False, "spg.KERNEL": 1,
        "spg.IDAM": 1, "spg.FS": 0.05}),
    # the quick drilling preset's first 1.5 mm of travel: tool contact, the Eulerian kernel every
    # 30 steps, bond failure
    "drilling quick, first 1.5 mm": ("drilling", {"preset": "quick", "time.end_time": 0.9}),
}


def measure(scene, overrides, devices):
    overrides = dict(overrides)
    preset = overrides.pop("preset", None)
    problem = setup(scene, {**overrides, "output.frames": 1}, preset=preset)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RunWarning)
        r = run(problem, progress=False, write_frames=False, devices=devices)
    steps = len(r.history["time_s"])
    return problem, r, steps


def exchange_time(problem, devices, steps: int) -> tuple[float, dict]:
    """Seconds of the six halo exchanges of ``steps`` steps alone, and the plan's sizes."""
    params = run_params(problem)
    state = initial_state(problem, params)
    layout, static = partition.build(make_static(problem), state, problem.model, devices)
    # the operators in use: the set-up's, or with kernel updates the state's kernel (its initial lists)
    ops = partition.split_state(layout, state).kernel.ops if layout.moves else static.ops
    P, T = ops.P, ops.T
    k = P.cols.shape[1]
    f = layout.place(jnp.ones((layout.n_rows, 3), P.vals.dtype))
    w = layout.place(jnp.ones((layout.n_rows, k, 3), P.vals.dtype))
    spec = partition.PartitionSpec(partition.PARTICLE_AXIS)

    def exchanges(f, w, p_send, t_send):
        def local(f, w, p_send, t_send):
            a = jax.lax.all_to_all(f[p_send[0]], partition.PARTICLE_AXIS, 0, 0, tiled=True)
            flat = w.reshape(-1, 3)
            b = jax.lax.all_to_all(flat[t_send[0]], partition.PARTICLE_AXIS, 0, 0, tiled=True)
            return f + jnp.sum(a) * 1e-300, w + jnp.sum(b) * 1e-300

        return jax.shard_map(local, mesh=layout.mesh, in_specs=(spec,) * 4, out_specs=(spec, spec))(f, w, p_send, t_send)

    @jax.jit
    def loop(f, w):
        def body(carry, _):
            f, w = carry
            for _ in range(3):  # three row gathers and three transposed gathers per step
                f, w = exchanges(f, w, P.send, T.send)
            return (f, w), None
        return jax.lax.scan(body, (f, w), None, length=steps)[0]

    jax.block_until_ready(loop(f, w))
    t0 = time.perf_counter()
    jax.block_until_ready(loop(f, w))
    sizes = {"rows_per_device": layout.n_local, "halo_entries_rows": layout.halo_entries[0],
             "halo_entries_slots": layout.halo_entries[1], "halo_width": list(layout.halo_width),
             "gathered_entries_rows": int(layout.n_rows * k)}
    return time.perf_counter() - t0, sizes


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES),
                    help="run these cases only (their rows replace those in the JSON, the others are kept)")
    args = ap.parse_args()
    counts = list(range(1, len(jax.devices()) + 1))
    machine = {"device": device_description(), "devices": len(jax.devices()), "jax": jax.__version__,
               "xla_flags": os.environ.get("XLA_FLAGS", ""), "precision": "float64",
               "load_before": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d")}
    rows = []
    if args.cases != list(CASES) and OUT.exists():
        kept = json.loads(OUT.read_text())
        rows = [r for r in kept["rows"] if r["case"] not in args.cases]
        machine["earlier_cases"] = {"cases": sorted({r["case"] for r in rows}), "machine": kept["machine"]}
    for name in args.cases:
        scene, overrides = CASES[name]
        runs = {}
        for repeat in range(2):
            for n in counts:
                problem, r, steps = measure(scene, overrides, n)
                runs.setdefault(n, []).append(r)
        base = runs[1][0]
        largest = lambda unit: max((float(np.max(np.abs(v))) for k, v in base.history.items() if k.endswith(unit)),
                                   default=1.0)
        energy, length = largest("_J"), largest("_m")  # a position near the wall is compared to the bar's length
        for n in counts:
            loop = min(r.summary["wall_s"] for r in runs[n])
            worst = 0.0
            for key, a in base.history.items():
                a, b = np.asarray(a, float), np.asarray(runs[n][0].history[key], float)
                scale = (energy if key.endswith("_J") else length if key.endswith("_m") else 1.0 if key == "energy_error"
                         else np.max(np.abs(a)))
                worst = max(worst, float(np.max(np.abs(a - b)) / max(scale, 1e-300)))
            row = {"case": name, "particles": problem.n, "steps": steps, "devices": n, "loop_s": loop,
                   "particle_steps_per_s": problem.n * steps / loop, "largest_difference": worst}
            if n > 1:
                t_ex, sizes = exchange_time(problem, jax.devices()[:n], steps)
                row.update(exchange_s=t_ex, exchange_share=t_ex / loop, final_halo_width=runs[n][0].summary["split"][
                    "halo_width"], **sizes)
            rows.append(row)
            print(json.dumps(row), flush=True)
        one = next(r for r in rows if r["case"] == name and r["devices"] == 1)
        for r in rows:
            if r["case"] == name:
                r["against_one_device"] = r["particle_steps_per_s"] / one["particle_steps_per_s"]
    machine["load_after"] = os.getloadavg()[0]
    OUT.write_text(json.dumps({"machine": machine, "rows": rows}, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
