"""``spg-jax calibrate JOB.toml --out DIR``: argument parsing and the hook to the simulator.

Wire into ``spg_jax/cli.py`` with ``calibration.cli.add_parser(sub)``; the subcommand calls
``main(args)``. The forward model is ``spg_jax.calibration.forward.make_forward(job)`` (any
spg-jax scene: built-in name or .toml file), with a clear message when the job's scene is none.

``--out DIR`` must be new, empty, or hold a fit of the same job (the whole job: scene, preset,
overrides, parameters with their starts, targets with their data, loss, optimizer; not the
stopping rule or the gradient mode), which is resumed. ``--restart`` removes the fit's own files
there (log.jsonl, state.npz, job.json, fit.json, fit.png) and keeps any other file. Both are
checked before the forward model is set up (``optimize.check_out_dir``).

Exit codes: 0 fitted (converged or max_iter), 2 bad job, unusable --out (a file, not writable,
another job's log, other files) or no forward model, 3 the fit failed (non-finite loss,
unusable forward output or log).
"""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["ForwardNotAvailable", "default_make_forward", "add_parser", "main"]


class ForwardNotAvailable(NotImplementedError):
    """The job's scene has no calibration forward model (yet)."""


def default_make_forward(job, devices: int | None = None):
    """The forward model of ``job``: ``calibration.forward.make_forward(job, devices=devices)``.
    ForwardNotAvailable when the job's scene is no spg-jax scene (neither a built-in scene name
    nor a scene file); JobError for a job the forward cannot run."""
    from ..scene import SceneError, load_raw

    try:
        if not isinstance(job.scene, dict):  # a scene dict is an spg-jax scene already
            load_raw(job.scene)
    except SceneError as e:
        raise ForwardNotAvailable(
            f"scene {job.scene!r} has no calibration forward model yet: {e}. "
            f"spg_jax.calibration.forward.make_forward(job) runs spg-jax scenes; for another model call "
            f"spg_jax.calibration.calibrate(job, forward, out_dir) from Python with a forward of your own: "
            f"forward({{parameter: value}}) -> {{curve: (abscissa [T], values [T])}}, a pure JAX function in SI units."
        ) from None
    from .forward import make_forward

    return make_forward(job, devices=devices)


def add_parser(subparsers):
    """Add the ``calibrate`` subcommand to an argparse ``subparsers``; returns its parser."""
    p = subparsers.add_parser("calibrate", help="fit scene parameters to measured thrust/torque curves")
    p.add_argument("job", help="calibration job (.toml)")
    p.add_argument("--out", help="output folder (default runs/calibrate/JOB_NAME): new, empty, or holding a "
                                  "fit of the same job, which is resumed; anything else is refused")
    p.add_argument("--restart", action="store_true",
                   help="remove the fit's files in --out (log.jsonl, state.npz, job.json, fit.json, fit.png; "
                        "other files are kept) and start over")
    p.add_argument("--max-iter", type=int, help="override optimizer.max_iter")
    p.add_argument("--gradient", choices=["auto", "forward", "reverse"], help="override gradient.mode")
    p.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    p.add_argument("--devices", type=int, metavar="N",
                   help="split the batches of process conditions over N of the visible devices (default: all)")
    p.set_defaults(func=main)
    return p


def main(args, make_forward=None) -> int:
    """Run the ``calibrate`` subcommand; ``make_forward(job) -> forward`` (default:
    ``default_make_forward``; called with ``devices=N`` when --devices is given). Returns the
    exit code."""
    from .job import JobError, load_job
    from .optimize import CalibrationError, calibrate, check_out_dir, on_process_0

    import jax

    first = jax.process_index() == 0  # with several processes (--coordinator) process 0 reports and writes
    try:
        job = load_job(args.job)
        changes = {}
        if args.max_iter is not None:
            changes["optimizer"] = {"max_iter": args.max_iter}
        if args.gradient is not None:
            changes["gradient"] = {"mode": args.gradient}
        job = job.replace(**changes)
        out = Path(args.out or Path("runs") / "calibrate" / job.name)
        # before the forward's set-up, which can take minutes; with several processes process 0's
        # folder decides for all (the others write nothing)
        on_process_0(lambda: check_out_dir(out, job, resume=not args.restart))
        split = {} if args.devices is None else {"devices": args.devices}
        forward = (make_forward or default_make_forward)(job, **split)
    except (JobError, ForwardNotAvailable, CalibrationError) as e:
        print(f"spg-jax calibrate: error: {e}", file=sys.stderr)
        return 2
    try:
        res = calibrate(job, forward, out, progress=not args.quiet, resume=not args.restart)
    except CalibrationError as e:
        print(f"spg-jax calibrate: stopped: {e}", file=sys.stderr)
        return 3
    if not first:
        return 3 if res.status == "failed" else 0
    print(f"spg-jax calibrate: {res.status} after {res.iterations} iterations ({res.reason}); "
          f"loss {res.initial_loss:.4g} -> {res.loss:.4g}")
    for name, value in res.params.items():
        se = res.identifiability["standard_error"][name]
        print(f"  {name:24s} {value:.6g}  (start {res.start[name]:.6g}, standard error {se:.3g})")
    for flag, items in res.identifiability["flags"].items():
        if items:
            print(f"  identifiability: {flag}: {items}")
    print(f"spg-jax calibrate: wrote {out}/fit.json, fit.png, log.jsonl")
    return 3 if res.status == "failed" else 0
