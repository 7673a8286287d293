"""How smooth is the drilling forward in a fitted parameter? Mean thrust and torque of the
calibration data set's forward against material.A near the generating value, with the AD slope.

    python benchmarks/calibration_landscape.py [--set spg.FS=100.0] [--ratios 1 1.005 1.01 1.02 1.04]

The forward is the one of ``calibration/drilling_quick`` (quick drilling preset, the whole
plunge, adaptive steps), tool.COF fixed at its generating 0.2. For each A = 205 MPa x ratio
it prints the means of thrust (N) and torque (N m) over the job's fitted travel window,
then the forward-mode derivative at ratio 1 and 1.02, and the secant slopes from ratio 1, all per
1 % of A. Where secants over 0.5–4 % scatter around the AD slope by more than the signal of the
tolerance a fit is asked for, the forward (not the optimizer) limits the recovery.
The data set's job uses graded bond failure (``spg.failure_band = 0.5``); ``--set
spg.failure_band=0.0`` gives LS-DYNA's sharp rule and ``--set spg.FS=100.0`` no failure, for
comparison.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from spg_jax.calibration import load_job  # noqa: E402
from spg_jax.calibration.forward import make_scene_forward  # noqa: E402
from spg_jax.output import device_description  # noqa: E402

DATASET = Path(__file__).resolve().parents[1] / "calibration" / "drilling_quick"
A_TRUE, COF_TRUE = 205.0e6, 0.2        # Pa, - (the data set's generating values)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="scene override")
    ap.add_argument("--ratios", type=float, nargs="+", default=[1.0, 1.005, 1.01, 1.02, 1.04])
    args = ap.parse_args()
    job = load_job(DATASET / "job.toml")
    overrides = dict(job.overrides)
    for item in args.set:
        key, value = item.split("=", 1)
        overrides[key] = eval(value, {})  # numbers and literals
    fwd = make_scene_forward(job.scene, job.parameters, ["thrust", "torque"], "travel", job.preset, overrides)
    window = job.targets[0].range  # m of tool travel
    print(f"device: {device_description()}, float64; {fwd}; overrides {args.set or 'none'}")

    def means(A):
        curves = fwd({"material.A": A, "tool.COF": jnp.asarray(COF_TRUE)})
        travel, thrust = curves["thrust"]
        torque = curves["torque"][1]
        w = (travel > window[0]) & (travel < window[1])
        return jnp.stack([jnp.sum(jnp.where(w, thrust, 0.0)), jnp.sum(jnp.where(w, torque, 0.0))]) / jnp.sum(w)

    value = jax.jit(means)
    tangent = jax.jit(lambda A: jax.jvp(means, (A,), (jnp.ones_like(A),))[1])
    print("\n| A / A_true | mean thrust N | mean torque N m | wall s |\n|---|---|---|---|")
    vals = {}
    for r in args.ratios:
        t0 = time.perf_counter()
        vals[r] = np.asarray(value(jnp.asarray(A_TRUE * r)))
        print(f"| {r:g} | {vals[r][0]:.2f} | {vals[r][1]:.5f} | {time.perf_counter() - t0:.1f} |", flush=True)
    print("\n| slope per 1 % of A | thrust N | torque N m |\n|---|---|---|")
    for r in (1.0, 1.02):
        d = np.asarray(tangent(jnp.asarray(A_TRUE * r))) * A_TRUE * 0.01
        print(f"| AD at {r:g} | {d[0]:.2f} | {d[1]:.5f} |")
    base = vals[args.ratios[0]]
    for r in args.ratios[1:]:
        d = (vals[r] - base) / ((r / args.ratios[0] - 1) * 100)
        print(f"| secant {args.ratios[0]:g} -> {r:g} | {d[0]:.2f} | {d[1]:.5f} |")


if __name__ == "__main__":
    main()
