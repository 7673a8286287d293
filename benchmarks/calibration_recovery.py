"""Recovery fits of the shipped drilling job, with their wall time: noise-free, 5 % noise, joint.

    python benchmarks/calibration_recovery.py FIT [--runs DIR] [--out FILE.json]

FIT is one of ``noise_free`` (``job.toml`` on ``target.csv``), ``noise5`` (the same job on
``target_noise5.csv``) and ``joint`` (``job_joint.toml``: two process conditions). Each fit runs
``calibrate`` with its output folder ``DIR/FIT`` (default ``/tmp/calibration_recovery``), so an
interrupted fit resumes where its log ends when the command is run again. The targets must be
current (``calibration/drilling_quick/fingerprint.json`` equal to the scene and the source now;
regenerate with ``calibration/drilling_quick/generate.py``): stale ones are refused.

Writes, into the JSON file (default ``docs/data/calibration_recovery.json``, one entry per FIT,
the others kept): status, iterations (trial evaluations), accepted steps, the fitted values and
their relative errors against the true values the targets were made at, standard errors (SE)
and |fitted - true| / SE (with the job's ``[uncertainty] forward_noise``: SE comes from the
secant Jacobian over the stations and includes the forward's roughness; its two parts, the SE
of the derivative's Jacobian, the two Jacobians' agreement and the report's flags are recorded
beside it), the wall time of the whole fit and of each iteration (each is one
residual Jacobian: a forward run with one tangent per parameter), with the machine, device,
precision and load.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time
import tomllib
from pathlib import Path

import spg_jax  # noqa: F401  (float64)
from spg_jax.calibration import calibrate, load_job, make_forward
from spg_jax.output import device_description

REPO = Path(__file__).resolve().parents[1]
DATASET = REPO / "calibration" / "drilling_quick"
FITS = {"noise_free": ("job.toml", "target.csv"), "noise5": ("job.toml", "target_noise5.csv"),
        "joint": ("job_joint.toml", None)}


def _generator():
    spec = importlib.util.spec_from_file_location("drilling_quick_generate", DATASET / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("fit", choices=sorted(FITS))
    ap.add_argument("--runs", default="/tmp/calibration_recovery", help="folder of the fits' output folders")
    ap.add_argument("--out", default=str(REPO / "docs" / "data" / "calibration_recovery.json"))
    args = ap.parse_args(argv)
    gen = _generator()
    saved = json.loads((DATASET / "fingerprint.json").read_text())
    if saved != gen.fingerprint(gen.OVERRIDES):
        raise SystemExit(f"the targets in {DATASET} are stale (the scene or the source changed since they were "
                         f"written): run {DATASET / 'generate.py'} first")
    job_name, target = FITS[args.fit]
    raw = tomllib.loads((DATASET / job_name).read_text())
    if target is not None:
        raw["target"][0]["file"] = target
    job = load_job(raw, folder=DATASET)
    t0 = time.perf_counter()
    fwd = make_forward(job)
    setup_s = time.perf_counter() - t0
    res = calibrate(job, fwd, Path(args.runs) / args.fit, progress=True, report_identifiability=True)
    se = res.identifiability.get("standard_error", {})
    walls = [r["wall_s"] for r in res.history]
    entry = {
        "job": job_name, "target": target, "status": res.status, "reason": res.reason,
        "iterations": res.iterations, "accepted_steps": sum(bool(r.get("accepted", True)) for r in res.history[1:]),
        "true": gen.TRUE, "start": res.start, "fitted": res.params,
        "relative_error": {n: res.params[n] / v - 1 for n, v in gen.TRUE.items()},
        "standard_error": se,
        "error_over_standard_error": {n: abs(res.params[n] - v) / se[n] for n, v in gen.TRUE.items() if se.get(n)},
        "error_over_standard_error_derivative": {
            n: abs(res.params[n] - v) / res.identifiability["standard_error_derivative"][n] for n, v in gen.TRUE.items()
            if res.identifiability.get("standard_error_derivative", {}).get(n)},
        # with [uncertainty] forward_noise: the residuals' part and the forward roughness's part of se
        # (from the secant Jacobian), the data's se from the derivative, the two Jacobians' agreement
        **{k: res.identifiability[k] for k in ("standard_error_data", "standard_error_forward_noise",
                                               "standard_error_derivative", "forward_noise", "flags")
           if k in res.identifiability},
        "loss": res.loss, "initial_loss": res.initial_loss,
        "setup_and_check_s": setup_s, "fit_wall_s": res.wall_s,
        "iteration_wall_s": [b - a for a, b in zip(walls, walls[1:])], "start_evaluation_s": walls[0],
        "forward": repr(fwd), "device": device_description(), "precision": "f64", "cpu_count": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)), "load_average_at_end": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d"),
    }
    path = Path(args.out)
    table = json.loads(path.read_text()) if path.is_file() else {}
    table[args.fit] = entry
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(table, indent=2) + "\n")
    print(json.dumps({k: entry[k] for k in ("status", "iterations", "relative_error", "error_over_standard_error",
                                            "fit_wall_s")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
