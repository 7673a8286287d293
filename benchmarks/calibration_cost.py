"""Wall time of a calibration's parts on the shipped job: set-up, one forward run, one gradient.

    python benchmarks/calibration_cost.py [--job calibration/drilling_quick/job.toml] [--out FILE.json]

For the job's forward model (``calibration.forward.make_forward``: the run ``spg-jax run`` makes,
adaptive steps included) it times the host set-up with its start check, one loss evaluation and
one loss gradient in the job's gradient mode, each twice (the first call includes compilation),
and writes the figures with the machine, precision and device to a JSON file (default
``docs/data/calibration_cost.json``); also the residuals' forward-mode Jacobian, which one
Levenberg–Marquardt iteration evaluates. A whole L-BFGS fit costs about (iterations +
line-search evaluations) x the gradient's time, a Levenberg–Marquardt fit its evaluations x the
Jacobian's.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import spg_jax  # noqa: F401  (float64)
from spg_jax.calibration import load_job, make_forward, make_objective
from spg_jax.calibration.gradients import choose_mode, jacobian, value_and_grad
from spg_jax.output import device_description

REPO = Path(__file__).resolve().parents[1]


def timed(f, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return out, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--job", default=str(REPO / "calibration" / "drilling_quick" / "job.toml"))
    ap.add_argument("--out", default=str(REPO / "docs" / "data" / "calibration_cost.json"))
    args = ap.parse_args(argv)
    job = load_job(args.job)
    t0 = time.perf_counter()
    fwd = make_forward(job)
    setup_s = time.perf_counter() - t0
    obj, data = make_objective(job, fwd)
    u = jnp.asarray(obj.space.scaled([p.start for p in job.parameters]))
    mode = choose_mode(job.gradient.mode, len(job.parameters))
    loss = jax.jit(lambda v: obj.loss(v, data))
    grad = jax.jit(lambda v: value_and_grad(lambda w: obj.loss(w, data), mode)(v))
    # what a Levenberg-Marquardt iteration evaluates: the residuals and their Jacobian, P tangents at once
    jac = jax.jit(lambda v: jacobian(lambda w: (lambda r: (r, r))(obj.residuals(w, data)), "forward", has_aux=True)(v))
    out = {"job": str(Path(args.job).resolve().relative_to(REPO)), "forward": repr(fwd), "particles": fwd.problem.n,
           "scan_steps": fwd.n_steps, "gradient_mode": mode, "setup_and_check_s": setup_s,
           "device": device_description(), "precision": "f64", "cpu_count": os.cpu_count(),
           "load_average": os.getloadavg()}
    for name, f in (("loss", loss), ("gradient", grad), ("residual_jacobian", jac)):
        _, first = timed(f, u)
        _, second = timed(f, u)
        out[f"{name}_first_s"], out[f"{name}_s"] = first, second
    out["gradient_over_loss"] = out["gradient_s"] / out["loss_s"]
    out["residual_jacobian_over_loss"] = out["residual_jacobian_s"] / out["loss_s"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
