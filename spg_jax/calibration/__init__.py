"""Calibration of scene parameters against measured force curves, with gradients.

``calibrate(job, forward, out_dir) -> FitResult`` fits the parameters of a job (``load_job``:
TOML spec, see ``job``) so that the curves of ``forward`` match the targets:

* ``forward(params) -> curves``: a pure, jittable JAX function of the physical parameters
  {scene field path: SI scalar} returning {curve name: (abscissa [T], values [T])} in SI units
  (e.g. thrust in N and torque in N m against tool travel in m or time in s). For spg-jax
  scenes ``forward.make_forward(job) -> forward`` provides it (thrust, torque and probes against
  tool travel or physical time); for reverse-mode gradients a forward of your own should scan
  its steps with ``checkpointed_scan(step, carry, n_steps, job.gradient.segment or None)``.
* losses (``loss``), gradient modes and the checkpointed scan (``gradients``), the optimizer
  loop with its resumable log (``optimize``), the identifiability report (``identifiability``),
  the ``spg-jax calibrate`` subcommand (``cli``), the simulator's forward model (``forward``).
"""
from .cli import ForwardNotAvailable, default_make_forward
from .forward import make_forward, make_scene_forward
from .gradients import checkpointed_scan, choose_mode, jacobian, value_and_grad
from .job import Job, JobError, load_job, read_curve_csv
from .optimize import CalibrationError, FitResult, calibrate, make_objective, read_log

__all__ = [
    "calibrate", "FitResult", "CalibrationError", "load_job", "Job", "JobError", "read_curve_csv",
    "checkpointed_scan", "choose_mode", "value_and_grad", "jacobian", "make_objective", "read_log",
    "ForwardNotAvailable", "default_make_forward", "make_forward", "make_scene_forward",
]
