"""The forward's roughness at a fit of the shipped drilling job, re-estimated at another spacing.

    python benchmarks/calibration_roughness.py FIT STEP [--runs DIR] [--out FILE.json]

Takes the best iterate, its residuals and Jacobian from ``DIR/FIT/state.npz`` of a
``benchmarks/calibration_recovery.py FIT`` run (default DIR ``/tmp/calibration_recovery``) and
runs ``identifiability.report`` with ``[uncertainty]`` forward_noise at stations STEP x the
fitted values apart (9 per parameter line: 16 forward runs). Writes the standard errors (total,
data and roughness from the secant Jacobian; the data's from the derivative), the secant's
agreement with the derivative, the ECnoise lines, |fitted - true| / SE, for the noisy fit how far its
target's noise alone moves the linearized fit, and the wall time into the JSON file
(default ``docs/data/calibration_roughness.json``, one entry per FIT and STEP, the others kept).
"""
from __future__ import annotations

import argparse
import json
import os
import time
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import spg_jax  # noqa: F401  (float64)
from spg_jax.calibration import identifiability, load_job, make_forward
from spg_jax.calibration.job import UncertaintySpec
from spg_jax.calibration.optimize import make_objective
from spg_jax.output import device_description

REPO = Path(__file__).resolve().parents[1]
DATASET = REPO / "calibration" / "drilling_quick"
TARGETS = {"noise_free": "target.csv", "noise5": "target_noise5.csv"}
TRUE = {"material.A": 205e6, "tool.COF": 0.2}


def noise_effect(job, obj, data, u, jac, theta) -> list:
    """-(JᵀJ)⁻¹Jᵀ dr of the residual change dr the noise makes (the noisy minus the noise-free
    target, processed as the job processes it), mapped to the parameters, relative to theta."""
    from spg_jax.calibration.loss import build_terms

    clean_raw = tomllib.loads((DATASET / "job.toml").read_text())
    _, clean = build_terms(load_job(clean_raw, folder=DATASET))
    dr = np.concatenate([-np.sqrt(t.weight / t.points) * (np.asarray(data[t.name].target) - np.asarray(clean[t.name].target))
                         / float(data[t.name].scale) for t in obj.terms])
    du = -np.linalg.solve(jac.T @ jac, jac.T @ dr)
    sig = 1.0 / (1.0 + np.exp(-u))
    span = np.asarray(obj.space.upper) - np.asarray(obj.space.lower)
    return [float(x) for x in span * sig * (1.0 - sig) * du / theta]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("fit", choices=sorted(TARGETS))
    ap.add_argument("step", type=float, help="station spacing relative to the fitted values")
    ap.add_argument("--runs", default="/tmp/calibration_recovery")
    ap.add_argument("--out", default=str(REPO / "docs" / "data" / "calibration_roughness.json"))
    args = ap.parse_args(argv)
    raw = tomllib.loads((DATASET / "job.toml").read_text())
    raw["target"][0]["file"] = TARGETS[args.fit]
    job = load_job(raw, folder=DATASET)
    t0 = time.perf_counter()
    obj, data = make_objective(job, make_forward(job))
    state = np.load(Path(args.runs) / args.fit / "state.npz")
    # the Levenberg-Marquardt state: accepted point u, its residuals and dr/du
    u, res, jac = state["leaf_0"], state["leaf_1"], state["leaf_2"]
    z = 1.0 / (1.0 + np.exp(-u))
    theta = np.asarray(obj.space.from_fraction(jnp.asarray(z)))
    rep = identifiability.report(obj, data, theta, evaluated=(jac / (z * (1.0 - z)), res),
                                 uncertainty=UncertaintySpec(True, args.step, 9))
    names = obj.space.names
    entry = {k: rep[k] for k in ("standard_error", "standard_error_data", "standard_error_forward_noise",
                                 "standard_error_derivative", "forward_noise", "flags")}
    entry["error_over_standard_error"] = {n: abs(theta[i] - TRUE[n]) / rep["standard_error"][n]
                                          for i, n in enumerate(names)}
    entry["error_over_standard_error_derivative"] = {n: abs(theta[i] - TRUE[n]) / rep["standard_error_derivative"][n]
                                                     for i, n in enumerate(names)}
    entry["relative_error"] = {n: theta[i] / TRUE[n] - 1 for i, n in enumerate(names)}
    if args.fit == "noise5":  # what the target's noise alone moves the linearized fit by (relative)
        entry["linearized_noise_effect"] = dict(zip(names, noise_effect(job, obj, data, u, jac, theta)))
    entry.update(wall_s=time.perf_counter() - t0, device=device_description(), precision="f64",
                 affinity=sorted(os.sched_getaffinity(0)), load_average_at_end=os.getloadavg(),
                 date=time.strftime("%Y-%m-%d"))
    path = Path(args.out)
    table = json.loads(path.read_text()) if path.is_file() else {}
    table[f"{args.fit} step {args.step:g}"] = entry
    path.write_text(json.dumps(table, indent=2) + "\n")
    print(json.dumps({k: entry[k] for k in ("standard_error", "error_over_standard_error")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
