"""Memory and time of one loss gradient through a scanned toy model, by gradient mode.

The toy is a 1-D explicit nonlinear wave (a chain of DOFS masses, springs k (1 + b δ²) with the
stiffness scaled per zone by the P parameters, light damping), driven at one end at constant
speed and fixed at the other; its "thrust" is the reaction force at the fixed end, the loss the
MSE against the curve at the true parameters. One gradient of that loss is measured for
increasing step counts in

* forward mode (``gradients.value_and_grad(loss, "forward")``: P tangents one after the other,
  no stored history),
* reverse mode through a plain ``lax.scan`` (every step's residuals stored),
* reverse mode through ``checkpointed_scan`` (segments of ceil(sqrt(n)) steps).

Peak memory is XLA's compiled memory analysis of the jitted gradient
(``jax.jit(f).lower(...).compile().memory_analysis()``): ``temp_size_in_bytes``, the scratch
buffers live at the peak, which is where stored histories go (arguments and outputs are a few
KB here). The process's peak RSS (``resource.getrusage``) is printed at the end for reference;
it is process-wide and never decreases, so it is not split by case. Times: median of 3 calls
after compilation. A second table times forward mode against P at a fixed step count, next to
reverse-checkpointed (independent of P), which is what the auto rule (forward for P <= 4) rests
on.

    python benchmarks/calibration_memory.py [--dofs 2000] [--steps 250 1000 4000 16000]
"""
from __future__ import annotations

import argparse
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import spg_jax  # noqa: F401  (enables float64)
from spg_jax.calibration.gradients import checkpointed_scan, default_segment, value_and_grad
from spg_jax.output import device_description

DT, SPEED, DAMPING, NONLINEAR = 0.5, 0.05, 0.01, 0.5  # chain units: m = k = 1, stable below dt = 1


def make_loss(dofs: int, n_steps: int, n_params: int, scan_kind: str):
    """loss(p [P]) of the chain over n_steps, scanned plainly or checkpointed."""
    zone = np.minimum(np.arange(dofs + 1) * n_params // (dofs + 1), n_params - 1)

    def thrust_history(p):
        k = p[zone]  # [dofs + 1] spring stiffness, one zone per parameter

        def step(c):
            u, v, t = c
            t = t + DT
            full = jnp.concatenate([SPEED * t[None], u, jnp.zeros(1)])  # driven end, masses, fixed end
            d = full[1:] - full[:-1]
            f = k * d * (1.0 + NONLINEAR * d * d)  # [dofs + 1] spring forces
            a = f[1:] - f[:-1] - DAMPING * v
            v = v + DT * a
            return (u + DT * v, v, t), -f[-1]  # reaction at the fixed end

        c0 = (jnp.zeros(dofs), jnp.zeros(dofs), jnp.zeros(()))
        if scan_kind == "plain":
            return jax.lax.scan(lambda c, _: step(c), c0, None, length=n_steps)[1]
        return checkpointed_scan(step, c0, n_steps)[1]

    target = jax.jit(thrust_history)(jnp.ones(n_params))
    scale = jnp.sqrt(jnp.mean(target ** 2))
    return lambda p: jnp.mean(((thrust_history(p) - target) / scale) ** 2)


def gradient_fn(loss, mode: str):
    """The loss gradient as ``spg-jax calibrate`` computes it (``gradients.value_and_grad``)."""
    return value_and_grad(loss, mode)


def measure(dofs: int, n_steps: int, n_params: int, mode: str):
    """(temp bytes, seconds per gradient) of one gradient evaluation."""
    scan_kind = "plain" if mode in ("forward", "reverse-plain") else "checkpointed"
    loss = make_loss(dofs, n_steps, n_params, scan_kind)
    f = jax.jit(gradient_fn(loss, "forward" if mode == "forward" else "reverse"))
    p = jnp.full(n_params, 1.1)
    compiled = f.lower(p).compile()
    temp = compiled.memory_analysis().temp_size_in_bytes
    jax.block_until_ready(compiled(p))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(p))
        times.append(time.perf_counter() - t0)
    return temp, statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dofs", type=int, default=2000)
    ap.add_argument("--steps", type=int, nargs="+", default=[250, 1000, 4000, 16000])
    ap.add_argument("--params", type=int, default=3, help="parameters in the memory table")
    ap.add_argument("--sweep-steps", type=int, default=2000, help="step count of the time-vs-P table")
    ap.add_argument("--sweep-params", type=int, nargs="+", default=[1, 2, 4, 8])
    args = ap.parse_args()
    state_mb = 2 * args.dofs * 8 / 2**20
    print(f"calibration gradient memory: {args.dofs}-dof nonlinear chain, P = {args.params}, float64, "
          f"{device_description()}, jax {jax.__version__}")
    print(f"one state (u, v) = {state_mb * 1024:.1f} KiB; peak = XLA compiled temp_size_in_bytes of the jitted gradient")
    print(f"{'steps':>7} {'segment':>7} | {'forward MiB':>11} {'s':>7} | {'reverse plain MiB':>17} {'s':>7} | "
          f"{'reverse ckpt MiB':>16} {'s':>7}")
    for n in args.steps:
        row = [measure(args.dofs, n, args.params, m) for m in ("forward", "reverse-plain", "reverse-checkpointed")]
        print(f"{n:7d} {default_segment(n):7d} | " + " | ".join(
            f"{t / 2**20:{w}.2f} {s:7.3f}" for (t, s), w in zip(row, (11, 17, 16))))
    print(f"\ntime per gradient vs number of parameters, {args.sweep_steps} steps:")
    print(f"{'P':>3} | {'forward s':>9} | {'reverse ckpt s':>14} | {'ratio fwd/rev':>13}")
    for p in args.sweep_params:
        (_, tf), (_, tr) = (measure(args.dofs, args.sweep_steps, p, m) for m in ("forward", "reverse-checkpointed"))
        print(f"{p:3d} | {tf:9.3f} | {tr:14.3f} | {tf / tr:13.2f}")
    print(f"\nprocess peak RSS (getrusage, all cases together): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
