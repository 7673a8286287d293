"""Peak memory of one calibration gradient through the real simulator, by gradient mode and run length.

The forward model is the one ``spg-jax calibrate`` uses (``calibration.forward.make_scene_forward``)
for the quick_uniform drilling preset at the base step of the former 2 mm data set (time.dt = 8e-7 s),
fitting material.A and tool.COF, with as many scan units as the base step needs (the set-up's
count, unchecked: an adaptive run may need more); the loss is the mean
square of the thrust and torque curves over their start-value RMS (the shape of the job's MSE).
For runs of increasing length (time.end_time, i.e. tool travel) it measures

* primal: the loss alone (``jax.jit(loss)``), the reference for forward mode;
* forward: the loss gradient in forward mode as ``spg-jax calibrate`` computes it
  (``gradients.value_and_grad(loss, "forward")``: one tangent at a time, no stored history),
  and with both tangents batched (``jax.jacfwd``);
* reverse: ``jax.grad(loss)`` through the forward model's checkpointed scan (segments by the
  sqrt rule over kernel intervals of SMSTEP = 30 steps).

Peak memory is XLA's compiled memory analysis of each jitted function,
``temp_size_in_bytes`` (the scratch buffers live at the peak: where stored histories go), plus
``argument_size_in_bytes`` and ``output_size_in_bytes``. Compiling needs no run, so long runs
cost only their compile. ``--run`` also executes each at the shortest length and prints the time.

    python benchmarks/calibration_memory_drilling.py [--end-times 0.3 1.2 4.8] [--run]
"""
from __future__ import annotations

import argparse
import resource
import time

import jax
import jax.numpy as jnp

import spg_jax  # noqa: F401  (float64)
from spg_jax.calibration.forward import make_scene_forward
from spg_jax.calibration.gradients import forward_value_and_grad, default_segment, value_and_grad
from spg_jax.calibration.job import ParameterSpec
from spg_jax.output import device_description

PARAMS = (ParameterSpec("material.A", 2.05e8, 1.0e8, 5.0e8, "Pa"), ParameterSpec("tool.COF", 0.2, 0.05, 0.6, "-"))


def loss_of(fwd):
    names = fwd.names

    def curves(p):
        out = fwd({n: p[i] for i, n in enumerate(names)})
        return out["thrust"][1], out["torque"][1]

    def loss(p):
        thrust, torque = curves(p)
        return jnp.mean((thrust / 1e3) ** 2) + jnp.mean(torque ** 2)

    return loss


def measure(f, p, run: bool):
    t0 = time.perf_counter()
    compiled = jax.jit(f).lower(p).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    out = {"temp": ma.temp_size_in_bytes, "args": ma.argument_size_in_bytes, "outs": ma.output_size_in_bytes,
           "compile_s": compile_s, "run_s": float("nan")}
    if run:
        jax.block_until_ready(compiled(p))
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(p))
        out["run_s"] = time.perf_counter() - t0
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--end-times", type=float, nargs="+", default=[0.3, 1.2, 4.8], help="physical s (1.2 s = 2 mm)")
    ap.add_argument("--run", action="store_true", help="also time each mode at the shortest length")
    args = ap.parse_args()
    print(f"calibration gradient memory, real simulator: drilling --preset quick_uniform, time.dt 8e-7 s, P = 2 "
          f"(material.A, tool.COF), float64, {device_description()}, jax {jax.__version__}")
    print("MiB = XLA compiled temp_size_in_bytes (+ arguments and outputs in the last column)\n")
    print("| end_time s | travel mm | steps | intervals | segment | state MiB | primal MiB | forward MiB | "
          "forward batched MiB | reverse MiB | fwd/primal | compile s (p/f/b/r) | run s (p/f/b/r) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for k, end in enumerate(args.end_times):
        fwd = make_scene_forward("drilling", PARAMS, ["thrust", "torque"], "travel", "quick_uniform",
                                 {"time.end_time": end, "time.dt": 8e-7}, check=False)
        p = jnp.asarray([s.start for s in PARAMS])
        loss = loss_of(fwd)
        run = args.run and k == 0
        rows = {m: measure(f, p, run) for m, f in
                (("primal", loss), ("forward", forward_value_and_grad(loss, "sequential")),
                 ("batched", forward_value_and_grad(loss, "batched")), ("reverse", value_and_grad(loss, "reverse")))}
        _, _, s0 = fwd.inputs({n: v for n, v in zip(fwd.names, p)})
        state_mib = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(s0)) / 2**20
        seg = fwd.segment or default_segment(fwd.n_units)
        mib = {m: r["temp"] / 2**20 for m, r in rows.items()}
        print(f"| {end} | {end * 1.6667e-3 * 1e3:.2f} | {fwd.n_steps} | {fwd.n_units} | {seg} | {state_mib:.1f} | "
              f"{mib['primal']:.1f} | {mib['forward']:.1f} | {mib['batched']:.1f} | {mib['reverse']:.1f} | "
              f"{mib['forward'] / mib['primal']:.2f} | "
              + "/".join(f"{rows[m]['compile_s']:.0f}" for m in rows) + " | "
              + "/".join(f"{rows[m]['run_s']:.1f}" for m in rows) + " |", flush=True)
    print(f"\nprocess peak RSS (getrusage, all cases together): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
