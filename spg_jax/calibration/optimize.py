"""The calibration loop: bounded parameter space, objective, optax optimizers, stopping rule,
progress lines, a resumable log, and the outputs ``fit.json`` / ``fit.png``.

**Scaled space.** The optimizer works on unbounded u [P], the model sees
θ = lower + (upper - lower) · sigmoid(u) (start: u0 = logit of the start's bound fraction).
Bounds can never be violated, every parameter is O(1) whatever its unit (Pa or a friction
coefficient), and L-BFGS and its line search see a smooth unconstrained problem (a projection
would break the curvature pairs). Cost: the map flattens near a bound, so a parameter pinned
there stalls (its gradient in u vanishes) — widen bounds the fit runs into.

**Stopping.** After iteration k (iteration 0 = the start), stop when |∇_u L| <= ``gtol``, when
|L_k - L_{k-1}| <= ``ftol`` · |L_{k-1}|, at ``max_iter`` updates, or on a non-finite loss. The
fitted parameters are those of the lowest logged loss (the last iterate for L-BFGS).

**Levenberg–Marquardt** (``levenberg_marquardt``, for the mse loss): each iteration evaluates the
residuals and their forward-mode Jacobian at one trial point (no line search); a trial that does
not lower the loss is logged with ``"accepted": false`` and shrinks the trust region. It stops
when |∇_u L| <= ``gtol`` at the accepted iterate, when an accepted step changes the loss by at
most ``ftol`` (relative), when the linearized residuals promise less than ``ftol`` (relative),
when the next step would change no parameter by more than ``xtol`` (relative), or at
``max_iter`` trials; a non-finite trial is rejected, not fatal. Its identifiability report uses
the Jacobian of the best iterate, evaluated already.

**Log and resume.** ``DIR/log.jsonl`` gets one JSON line per iteration (iteration, loss, grad
norm, physical and scaled parameters, cumulative wall time), flushed and fsynced as it is
written. ``DIR/state.npz`` holds the full optax state of the last logged iterate (Adam: step
count and both moments; L-BFGS: the stored update pairs and the line-search state with its value
and gradient) and the iterate's value and gradient. Calling again with the same ``DIR``
continues after the last logged iteration with the optimizer exactly as it was, so an
interrupted and resumed run follows the uninterrupted trajectory. If ``state.npz`` is missing
or belongs to another iteration (killed between the two writes), the optimizer restarts from the
last logged parameters with fresh state (Adam moments zero, L-BFGS memory empty). A changed
stopping rule (``max_iter``, ``gtol``, ``ftol``) or gradient mode applies on resume (Adam's
cosine schedule then decays over the new count); any other change of the job is refused,
naming the item that differs: ``DIR/job.json`` records the job's ``fingerprint`` (scene name and
content, preset, overrides, parameters with their start values, bounds and units, targets with
their files, columns, settings and a hash of their data, loss, optimizer update settings).

**Output folder** (``check_out_dir``, checked before any simulation): it must be new, empty,
or hold a fit of the same job, which is resumed; a file, a folder that is not writable, a log of
another job or without its job.json, and a folder of other files are refused. resume=False
(``--restart``) removes the fit's own files (``OUTPUT_NAMES``) and keeps any other.
"""
from __future__ import annotations

import base64
import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import sys
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..devices import any_process, share_bytes
from ..output import device_description, format_si, write_summary
from ..runner import StopRequest
from . import identifiability
from . import levenberg_marquardt as lm
from .gradients import choose_mode, jacobian, value_and_grad, with_mode
from .job import Job, JobError, load_job, parse_unit
from .loss import build_terms, make_loss, processed, residuals

__all__ = ["ParameterSpace", "Objective", "make_objective", "check_forward", "build_optimizer", "FitResult",
           "CalibrationError", "calibrate", "read_log", "check_out_dir", "on_process_0", "fingerprint", "LOG_NAME", "STATE_NAME",
           "JOB_NAME", "OUTPUT_NAMES"]

LOG_NAME = "log.jsonl"
STATE_NAME = "state.npz"
JOB_NAME = "job.json"
FIT_NAME = "fit.json"
PLOT_NAME = "fit.png"
# every file a fit writes in its folder, temporaries last: what a restart removes
OUTPUT_NAMES = (LOG_NAME, STATE_NAME, JOB_NAME, FIT_NAME, PLOT_NAME,
                STATE_NAME + ".tmp", JOB_NAME + ".tmp", f".{FIT_NAME}.tmp")


class CalibrationError(RuntimeError):
    """A calibration that cannot proceed (bad forward output, unusable log, non-finite start)."""


@dataclasses.dataclass(frozen=True)
class ParameterSpace:
    """Bounded parameters: names, lower, upper (SI, tuples), units; maps u <-> θ <-> z."""

    names: tuple
    lower: tuple
    upper: tuple
    units: tuple

    def physical(self, u):
        """u [P] (unbounded) -> θ [P] = lower + (upper - lower) sigmoid(u)."""
        lo, hi = jnp.asarray(self.lower, u.dtype), jnp.asarray(self.upper, u.dtype)
        return lo + (hi - lo) * jax.nn.sigmoid(u)

    def scaled(self, theta) -> np.ndarray:
        """θ [P] strictly inside the bounds -> u [P] (host)."""
        z = self.fraction(np.asarray(theta, float))
        return np.log(z) - np.log1p(-z)

    def fraction(self, theta):
        """θ [P] -> z = (θ - lower) / (upper - lower) [P] (host)."""
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        return (np.asarray(theta, float) - lo) / (hi - lo)

    def from_fraction(self, z):
        """z [P] -> θ [P]."""
        lo, hi = jnp.asarray(self.lower, z.dtype), jnp.asarray(self.upper, z.dtype)
        return lo + (hi - lo) * z

    def as_dict(self, theta) -> dict:
        return {n: float(v) for n, v in zip(self.names, np.asarray(theta, float))}

    def describe(self, theta) -> str:
        """'name = value unit' for each parameter, SI prefixes where the unit is known."""
        parts = []
        for n, v, u in zip(self.names, np.asarray(theta, float), self.units):
            parts.append(f"{n} = {format_si(v, u, 6) if u not in ('', '-') else f'{v:.6g}'}")
        return "  ".join(parts)


@dataclasses.dataclass(frozen=True)
class Objective:
    """The job's loss as pure functions of the scaled parameters u [P] and the target data
    ({term: ``loss.TermData``}, traced). Hashable: the compiled functions of ``calibrate`` are
    cached on it, so fits that differ only in target values (noise, a resumed run) reuse them.

    forward: {name: θ scalar} -> {curve: (x [T], y [T])} in SI (must be hashable: a function or
    closure is); terms: static ``loss.CurveTerm``s; metric and shape_gamma as in ``LossSpec``
    (its normalization only enters the data)."""

    forward: object
    space: ParameterSpace
    terms: tuple
    metric: str
    shape_gamma: float

    def curves(self, u):
        theta = self.space.physical(u)
        return self.forward({n: theta[i] for i, n in enumerate(self.space.names)})

    def loss_terms(self, u, data):
        """(total loss, {term: loss})."""
        return make_loss(self.terms, self.metric, self.shape_gamma)(self.curves(u), data)

    def loss(self, u, data):
        return self.loss_terms(u, data)[0]

    def processed(self, u) -> dict:
        """{term: simulated curve [G] on the term's grid, filtered}."""
        return processed(self.terms, self.curves(u))

    def residuals(self, u, data):
        """Normalized residuals [M] (``loss.residuals``; Σ r² = the mse loss) at u [P]."""
        return residuals(self.terms, self.curves(u), data)

    def residuals_fraction(self, z, data):
        """Normalized residuals [M] (``loss.residuals``) at bound fractions z [P]."""
        theta = self.space.from_fraction(z)
        return residuals(self.terms, self.forward({n: theta[i] for i, n in enumerate(self.space.names)}), data)


def make_objective(job: Job, forward):
    """(Objective, data) of ``job`` for the simulator's ``forward``; data = {term: TermData}
    with the targets processed here, once."""
    try:
        hash(forward)
    except TypeError:
        raise CalibrationError(f"forward must be hashable (a function or closure is; got a {type(forward).__name__}): "
                               f"compiled gradients are cached on it") from None
    ps = job.parameters
    space = ParameterSpace(
        names=tuple(p.name for p in ps), lower=tuple(p.lower for p in ps),
        upper=tuple(p.upper for p in ps), units=tuple(p.unit for p in ps),
    )
    terms, data = build_terms(job)
    return Objective(forward, space, terms, job.loss.metric, job.loss.shape_gamma), data


@partial(jax.jit, static_argnums=0)
def _curves(obj: Objective, u):
    return obj.curves(u)


def check_forward(objective: Objective, u, where: str) -> str:
    """Check the forward model at u (parameters described by ``where``) against the terms: the
    structure by tracing alone (``jax.eval_shape``: every needed curve present as a pair of equal
    1-D shapes, T >= 2), then the values (finite, strictly increasing abscissa covering each
    term's window). Returns the precision ('f32' | 'f64'). Raises CalibrationError."""
    shapes = jax.eval_shape(objective.curves, u)
    if not isinstance(shapes, dict):
        raise CalibrationError(f"forward must return a dict {{curve: (abscissa, values)}}, got {type(shapes).__name__}")
    need = sorted({t.curve for t in objective.terms})
    missing = [c for c in need if c not in shapes]
    if missing:
        raise CalibrationError(f"forward returned the curves {sorted(shapes)}, the targets need {need} (missing {missing})")
    for c in need:
        pair = shapes[c]
        if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and all(hasattr(a, "shape") for a in pair)):
            raise CalibrationError(f"forward curve {c!r} must be a pair (abscissa [T], values [T])")
        (xs, ys) = pair
        if len(xs.shape) != 1 or ys.shape != xs.shape or xs.shape[0] < 2:
            raise CalibrationError(f"forward curve {c!r}: abscissa {xs.shape} and values {ys.shape} must be equal 1-D shapes, T >= 2")
    out = _curves(objective, u)
    for t in objective.terms:
        x, y = (np.asarray(a) for a in out[t.curve])
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise CalibrationError(f"forward curve {t.curve!r} holds non-finite values at {where}")
        d = np.diff(x)
        if np.any(d <= 0):
            raise CalibrationError(f"forward curve {t.curve!r}: its abscissa must be strictly increasing "
                                   f"(first violation at sample {int(np.argmax(d <= 0))})")
        tol = 1e-9 * (t.hi - t.lo)
        if x[0] > t.lo + tol or x[-1] < t.hi - tol:
            raise CalibrationError(
                f"forward curve {t.curve!r} spans [{x[0]:.6g}, {x[-1]:.6g}], which does not cover the window "
                f"[{t.lo:.6g}, {t.hi:.6g}] of target term {t.name!r}: run the simulation further or "
                f"narrow the target's range"
            )
    dtypes = {np.asarray(out[t.curve][1]).dtype for t in objective.terms}
    return "f32" if np.dtype(np.float32) in dtypes else "f64"


def _update_key(spec):
    """The optimizer settings an update depends on (the others zeroed), so that changing the
    stopping rule or max_iter (without a cosine schedule) reuses the compiled update."""
    keep_iter = spec.method == "adam" and spec.schedule == "cosine"
    return dataclasses.replace(spec, gtol=0.0, ftol=0.0, max_iter=spec.max_iter if keep_iter else 0)


def build_optimizer(spec) -> optax.GradientTransformation:
    """optax optimizer of an ``OptimizerSpec``: adam (constant or cosine-decayed learning rate,
    decaying to 1 % at max_iter; moments beta1, beta2) or lbfgs with a zoom line search
    (levenberg_marquardt is no optax transformation: ``levenberg_marquardt``)."""
    if spec.method == "adam":
        lr = spec.learning_rate
        if spec.schedule == "cosine":
            lr = optax.cosine_decay_schedule(spec.learning_rate, decay_steps=max(spec.max_iter, 1), alpha=0.01)
        return optax.adam(lr, b1=spec.beta1, b2=spec.beta2)
    if spec.method == "lbfgs":
        return optax.lbfgs(memory_size=spec.memory, linesearch=optax.scale_by_zoom_linesearch(
            max_linesearch_steps=spec.linesearch_steps, initial_guess_strategy="one"))
    raise ValueError(f"optimizer.method {spec.method!r} has no optax optimizer (adam and lbfgs have)")


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of ``calibrate``: fitted and start parameters {name: SI value}, best and initial
    loss, iterations done, the best iteration, status (converged | max_iter | failed) with its
    reason, wall time (s, over all sessions), the gradient mode used, the identifiability
    report, the log records and the output folder."""

    params: dict
    start: dict
    loss: float
    initial_loss: float
    iterations: int
    best_iteration: int
    status: str
    reason: str
    wall_s: float
    gradient_mode: str
    identifiability: dict
    history: tuple
    out_dir: Path | None

    @property
    def converged(self) -> bool:
        return self.status == "converged"


# --------------------------------------------------------------------------- log


def read_log(path) -> list:
    """Records of a ``log.jsonl``; a torn last line (killed mid-write) is dropped from the file.
    Raises CalibrationError when the iterations are not consecutive from 0."""
    path = Path(path)
    if not path.is_file():
        return []
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    records = []
    for i, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i != len(lines) - 1:
                raise CalibrationError(f"{path}: line {i + 1} is not valid JSON; the log is damaged") from None
            path.write_text("".join(lines[:i]), encoding="utf-8")
    its = [r.get("iteration") for r in records]
    if its != list(range(len(records))):
        raise CalibrationError(f"{path}: iterations {its[:5]}... are not consecutive from 0; the log is damaged")
    return records


def _append(path: Path, record: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _save_state(path: Path, iteration: int, x, value, grad, state) -> None:
    leaves = {f"leaf_{i}": np.asarray(v) for i, v in enumerate(jax.tree_util.tree_leaves(state))}
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, iteration=iteration, x=np.asarray(x), value=np.asarray(value), grad=np.asarray(grad), **leaves)
    os.replace(tmp, path)


def _load_state(source, iteration: int, template):
    """(x, value, grad, state) saved for ``iteration``, or None when absent or not matching;
    source: the bytes of ``state.npz`` (``io.BytesIO``, ``_prepare_folder``) or None."""
    if source is None:
        return None
    with np.load(source) as d:
        if int(d["iteration"]) != iteration:
            return None
        leaves, treedef = jax.tree_util.tree_flatten(template)
        saved = [d[f"leaf_{i}"] for i in range(len(leaves)) if f"leaf_{i}" in d]
        if len(saved) != len(leaves) or any(s.shape != jnp.shape(t) for s, t in zip(saved, leaves)):
            return None
        state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(s, jnp.asarray(t).dtype) for s, t in zip(saved, leaves)])
        return jnp.asarray(d["x"]), jnp.asarray(d["value"]), jnp.asarray(d["grad"]), state


# optimizer settings a resumed run may change: the stopping rule (an update does not depend on it)
RESUMABLE_OPTIMIZER = ("max_iter", "gtol", "ftol")
FINGERPRINT_FORMAT = 2


def _sha256(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _scene_item(job: Job) -> dict:
    """The scene's name (a file's: its file name) and the sha256 of its raw TOML dict (None when
    it is no spg-jax scene, e.g. the scene of a forward of the caller's own)."""
    from ..scene import SceneError, load_raw, scene_digest

    if isinstance(job.scene, dict):
        raw, name = job.scene, str(job.scene.get("name", ""))
    else:
        name = Path(job.scene).name if str(job.scene).endswith(".toml") else str(job.scene)
        try:
            raw = load_raw(job.scene)[0]
        except SceneError:
            return {"name": name, "sha256": None}
    return {"name": name, "sha256": scene_digest(raw)}


def fingerprint(job: Job, data=None) -> dict:
    """What a resumed run must share with the logged one, {item: JSON value}: the scene (name and
    content), preset, overrides, each parameter (start, bounds, unit), each target (file,
    columns, weights, window, points, filter, overrides; the sha256 of its data as read, and of
    the resampled, filtered arrays fitted, rounded to float32 so that another device's last bits
    do not count), the loss and the optimizer's update settings. Not in it: the job's name, the
    stopping rule (``RESUMABLE_OPTIMIZER``) and the gradient mode. data: the job's
    {term: ``loss.TermData``} (default: ``loss.build_terms``)."""
    if data is None:
        data = build_terms(job)[1]
    fp = {"format": FINGERPRINT_FORMAT, "scene": _scene_item(job), "preset": job.preset, "overrides": job.overrides,
          "parameters": [p.name for p in job.parameters]}
    for p in job.parameters:
        fp[f"parameter {p.name!r}"] = {"start": p.start, "lower": p.lower, "upper": p.upper, "unit": p.unit}
    fp["targets"] = [t.name for t in job.targets]
    for t in job.targets:
        curves = sorted(t.curves)
        fp[f"target {t.name!r}"] = {
            "file": t.file, "abscissa": t.abscissa, "columns": t.columns, "weights": t.weights,
            "range": list(t.window), "points": t.points, "filter": dataclasses.asdict(t.filter), "overrides": t.overrides,
        }
        fp[f"target {t.name!r} data"] = {"sha256": _sha256([t.x] + [t.curves[c] for c in curves])}
        fp[f"target {t.name!r} fitted data"] = {"sha256": _sha256(
            [np.asarray(data[f"{t.name}:{c}"].target, np.float32) for c in curves])}
    fp["loss"] = dataclasses.asdict(job.loss)
    fp["optimizer"] = {k: v for k, v in dataclasses.asdict(job.optimizer).items() if k not in RESUMABLE_OPTIMIZER}
    return json.loads(json.dumps(fp, default=str))


def _brief(v) -> str:
    if isinstance(v, str) and len(v) == 64:  # a sha256
        return f"{v[:12]}..."
    text = json.dumps(v, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def _differences(logged: dict, now: dict) -> list:
    """'ITEM differs: logged OLD, now NEW' for each item of two fingerprints that differs."""
    out = []
    for key in list(now) + [k for k in logged if k not in now]:
        a, b = logged.get(key), now.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            sub = [k for k in list(b) + [k for k in a if k not in b] if a.get(k) != b.get(k)]
            out.append(f"{key} differs: " + ", ".join(f"{k} logged {_brief(a.get(k))}, now {_brief(b.get(k))}" for k in sub))
        else:
            out.append(f"{key} differs: logged {_brief(a)}, now {_brief(b)}")
    return out


def _writable(out: Path) -> str | None:
    """Why a fit cannot write into ``out`` (None: it can): not a folder, or no permission."""
    if out.exists():
        if not out.is_dir():
            return "exists and is not a folder"
        if not os.access(out, os.R_OK | os.W_OK | os.X_OK):
            return "is a folder this user may not read and write"
        return None
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"cannot be created: {parent} is not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot be created: this user may not write into {parent}"
    return None


def check_out_dir(out, job: Job, resume: bool = True, data=None) -> str:
    """What a fit of ``job`` will do in the output folder ``out``, checked without a simulation
    and without changing anything there: 'new' (``out`` absent or empty, or a folder of the
    same job with nothing logged yet), 'resume' (it holds a log of the same job: same
    ``fingerprint``; other files beside it are left alone) or 'restart' (resume=False: the
    calibration's own files, ``OUTPUT_NAMES``, are removed; any other file is kept). Raises
    CalibrationError, naming the cause and how to proceed, when ``out`` is a file or not
    writable, holds a log of another job (naming the item that differs, logged and now), a log
    without its job.json, or other files and no calibration of this job (resume=True).
    data: the job's {term: ``loss.TermData``} (default: built here)."""
    out = Path(out)
    why = _writable(out)
    if why is not None:
        raise CalibrationError(f"output folder {out} {why}; give another --out (out_dir)")
    if not resume:
        return "restart"
    if not out.exists():
        return "new"
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return "new"
    how = "to discard the calibration's files there and start over use --restart (resume=False), or give another --out"
    records = read_log(out / LOG_NAME)
    jf = out / JOB_NAME
    if jf.is_file():
        try:
            logged = json.loads(jf.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise CalibrationError(f"{jf} is damaged (not JSON); {how}") from None
        if not isinstance(logged, dict) or logged.get("format") != FINGERPRINT_FORMAT:
            raise CalibrationError(f"{jf} was written by an older spg-jax, which recorded less of the job, so "
                                   f"resuming {out / LOG_NAME} cannot be checked; {how}")
        diffs = _differences(logged, fingerprint(job, data))
        if diffs:
            more = f"; and {len(diffs) - 3} more" if len(diffs) > 3 else ""
            raise CalibrationError(f"{out / LOG_NAME} belongs to a different job ({'; '.join(diffs[:3])}{more}); {how}")
        return "resume" if records else "new"
    if records:
        raise CalibrationError(f"{out / LOG_NAME} has no {JOB_NAME} beside it, so it cannot be checked to be of this "
                               f"job; {how}")
    shown = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if len(entries) > 5 else "")
    raise CalibrationError(f"output folder {out} is not empty ({shown}) and holds no calibration of this job; "
                           f"give a new or empty --out, or use --restart (resume=False), which removes only the "
                           f"calibration's own files ({', '.join(OUTPUT_NAMES[:5])} and their temporaries) and keeps the others")


def _prepare_dir(out: Path, job: Job, resume: bool, data) -> list:
    """Check (``check_out_dir``) and set up ``out``; returns the log's records to resume from."""
    fp = fingerprint(job, data)
    action = check_out_dir(out, job, resume, data)
    out.mkdir(parents=True, exist_ok=True)
    if action == "restart":
        for name in OUTPUT_NAMES:
            (out / name).unlink(missing_ok=True)
    records = read_log(out / LOG_NAME) if action == "resume" else []
    if action == "new":
        for name in (LOG_NAME, STATE_NAME):
            (out / name).unlink(missing_ok=True)
    tmp = out / (JOB_NAME + ".tmp")
    tmp.write_text(json.dumps(fp, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out / JOB_NAME)
    return records


def on_process_0(fn):
    """``fn()`` run by process 0 alone, its JSON-able result returned in every process; a
    CalibrationError it raises is raised in every process (one process: just ``fn()``). A
    collective: with several processes every one calls it at the same point."""
    if jax.process_count() == 1:
        return fn()
    payload = b""
    if jax.process_index() == 0:
        try:
            payload = json.dumps({"result": fn()}).encode()
        except CalibrationError as e:
            payload = json.dumps({"error": str(e)}).encode()
    shared = json.loads(share_bytes(payload))
    if "error" in shared:
        raise CalibrationError(shared["error"])
    return shared["result"]


def _prepare_folder(out: Path, job: Job, resume: bool, data) -> tuple[list, io.BytesIO | None]:
    """``_prepare_dir`` by process 0 -> (the log's records, the saved optimizer state's bytes or
    None) in every process."""
    def prepare():
        records = _prepare_dir(out, job, resume, data)
        state = out / STATE_NAME
        return records, base64.b64encode(state.read_bytes()).decode() if records and state.is_file() else None

    records, state = on_process_0(prepare)
    return records, None if state is None else io.BytesIO(base64.b64decode(state))


# --------------------------------------------------------------------------- loop


def _stop_reason(spec, k: int, value: float, gnorm: float, losses: list):
    """(status, reason) after logging iteration k, or None to continue."""
    if not (math.isfinite(value) and math.isfinite(gnorm)):
        return "failed", f"non-finite loss or gradient at iteration {k}"
    if gnorm <= spec.gtol:
        return "converged", f"gradient norm {gnorm:.3g} <= optimizer.gtol = {spec.gtol:g}"
    if k >= 1:
        rel = abs(losses[-1] - losses[-2]) / max(abs(losses[-2]), np.finfo(float).tiny)
        if rel <= spec.ftol:
            return "converged", f"relative loss change {rel:.3g} <= optimizer.ftol = {spec.ftol:g}"
    if k >= spec.max_iter:
        return "max_iter", f"reached optimizer.max_iter = {spec.max_iter}"
    return None


def _lm_stop_reason(spec, k: int, accepted_losses: list, gnorm: float, just_accepted: bool, predicted: float,
                    change: float):
    """(status, reason) of a Levenberg–Marquardt fit after logging iteration k (accepted_losses:
    the loss of each accepted iterate, the start first; gnorm: |∇L| there; predicted: the relative
    decrease the next step promises; change: the largest relative change of a parameter it
    makes), or None to continue."""
    if gnorm <= spec.gtol:
        return "converged", f"gradient norm {gnorm:.3g} <= optimizer.gtol = {spec.gtol:g}"
    if just_accepted and len(accepted_losses) >= 2:
        rel = abs(accepted_losses[-1] - accepted_losses[-2]) / max(abs(accepted_losses[-2]), np.finfo(float).tiny)
        if rel <= spec.ftol:
            return "converged", f"relative loss change {rel:.3g} <= optimizer.ftol = {spec.ftol:g}"
    if not predicted > spec.ftol:
        return "converged", (f"the linearized residuals promise a relative loss decrease of {predicted:.3g} "
                             f"<= optimizer.ftol = {spec.ftol:g}")
    if change <= spec.xtol:
        return "converged", f"the next step changes no parameter by more than {change:.3g} <= optimizer.xtol = {spec.xtol:g}"
    if k >= spec.max_iter:
        return "max_iter", f"reached optimizer.max_iter = {spec.max_iter}"
    return None


# Compiled once per (objective, mode, optimizer settings); target data are traced arguments.

@partial(jax.jit, static_argnums=0)
def _evaluate_all(obj: Objective, data, u):
    """({term: loss}, {term: processed curve}) at u."""
    return obj.loss_terms(u, data)[1], obj.processed(u)


def _from_residuals(obj: Objective, data, res):
    """``_evaluate_all``'s ({term: loss}, {term: processed curve}) from the residuals [M] of
    ``loss.residuals`` (r = sqrt(w / G) (y - target) / s per term), without a forward run."""
    terms, curves, start = {}, {}, 0
    for t in obj.terms:
        r = res[start:start + t.points]
        start += t.points
        terms[t.name] = float(r @ r) / t.weight
        d = data[t.name]
        curves[t.name] = np.asarray(d.target) + r * float(d.scale) * math.sqrt(t.points / t.weight)
    return terms, curves


@partial(jax.jit, static_argnums=(0, 1))
def _value_and_grad(obj: Objective, mode: str, data, u):
    return value_and_grad(lambda v: obj.loss(v, data), mode)(u)


@partial(jax.jit, static_argnums=0)
def _residuals(obj: Objective, data, u):
    """r [M] at u (``Objective.residuals``), compiled."""
    return obj.residuals(u, data)


@partial(jax.jit, static_argnums=0)
def _residuals_and_jacobian(obj: Objective, data, u):
    """(r [M], dr/du [M, P]) at u, the Jacobian in forward mode (the P tangents at once)."""
    jac, res = jacobian(lambda v: (lambda r: (r, r))(obj.residuals(v, data)), "forward", has_aux=True)(u)
    return res, jac


@partial(jax.jit, static_argnums=(0, 1, 2))
def _update(obj: Objective, mode: str, spec, data, grad, state, x, value):
    """One optimizer update -> (new x, new state)."""
    opt = build_optimizer(spec)
    if spec.method == "lbfgs":
        loss_u = with_mode(lambda v: obj.loss(v, data), mode)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss_u)
    else:
        updates, state = opt.update(grad, state, x)
    return optax.apply_updates(x, updates), state


def _init(opt, x):
    """Optimizer state at x with strong dtypes (optax leaves some weakly typed, which would
    compile the update a second time once it returns them strongly typed)."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=a.dtype), opt.init(x))


def _lbfgs_value_and_grad(state):
    """Value and gradient at the new iterate, computed by L-BFGS's line search."""
    return optax.tree_utils.tree_get(state, "value"), optax.tree_utils.tree_get(state, "grad")


def calibrate(job, forward, out_dir=None, progress: bool = True, resume: bool = True,
              report_identifiability: bool = True) -> FitResult:
    """Fit the job's parameters so that ``forward``'s curves match the targets.

    job: ``Job`` or a job TOML path / dict (``load_job``); forward: pure JAX function
    {parameter name: SI scalar} -> {curve name: (abscissa [T], values [T])} in SI (jittable and
    hashable; for reverse mode it should scan its steps with ``gradients.checkpointed_scan``);
    out_dir: folder for log.jsonl, state.npz, job.json, fit.json and fit.png (None: nothing
    written, no resume); resume: continue a run of the same job logged in out_dir (False: remove
    the fit's files there and start over; see ``check_out_dir`` for what out_dir may hold);
    with several processes (``devices.initialize_processes``) every process runs the fit with
    the same arguments, process 0 alone reads and writes out_dir and shares its log and state
    for a resume, and SIGINT / SIGTERM to any of them stops all after the current iteration;
    report_identifiability: False skips the sensitivity analysis (P extra tangent runs, none
    for levenberg_marquardt, which has the Jacobian at its best iterate).
    """
    if not isinstance(job, Job):
        job = load_job(job)
    spec = job.optimizer
    obj, data = make_objective(job, forward)
    space = obj.space
    mode = choose_mode(job.gradient.mode, len(space.names))
    marquardt = spec.method == "levenberg_marquardt"
    if marquardt:
        mode = "forward"
    folder = Path(out_dir) if out_dir is not None else None
    shared = jax.process_count() > 1
    out = folder if jax.process_index() == 0 else None  # the process that writes the folder
    records, state_source = _prepare_folder(folder, job, resume, data) if folder is not None else ([], None)
    u_start = jnp.asarray(space.scaled([p.start for p in job.parameters]))
    precision = check_forward(obj, u_start, f"the start ({space.describe(space.physical(u_start))})")

    def say(text):
        if progress and jax.process_index() == 0:
            print(text, file=sys.stderr, flush=True)

    def recovering(fn, x):
        """fn(obj, x), evaluated again with grown capacities when the forward can regrow them and
        the first output holds a non-finite value."""
        nonlocal obj
        result = fn(obj, x)
        recover = getattr(obj.forward, "recover", None)  # a forward that can regrow its capacities
        if not bool(np.all(np.isfinite(np.asarray(result[0])))) and recover is not None:
            theta = space.physical(x)
            try:
                fitted = recover({n: theta[i] for i, n in enumerate(space.names)})
            except JobError as e:  # the run stops there (an instability): the loss stays NaN
                say(f"the run at {space.describe(theta)} is not usable: {e}")
                fitted = None
            if fitted is not None:
                say(f"the run at {space.describe(theta)} needed more capacity: {fitted}; evaluated again")
                obj = dataclasses.replace(obj, forward=fitted)
                result = fn(obj, x)
        return result

    t0 = time.perf_counter()
    wall_before = records[-1]["wall_s"] if records else 0.0
    history = list(records)
    stop = StopRequest()  # listens only with several processes (below)

    def log(k, x, value, grad, state, extra=None):
        theta = space.physical(x)
        rec = {
            "iteration": k, "loss": float(value), "grad_norm": float(jnp.linalg.norm(grad)),
            "params": space.as_dict(theta), "scaled": [float(v) for v in np.asarray(x)],
            "wall_s": wall_before + time.perf_counter() - t0, **(extra or {}),
        }
        history.append(rec)
        if out is not None:
            _append(out / LOG_NAME, rec)
            _save_state(out / STATE_NAME, k, x, value, grad, state)
        note = "" if rec.get("accepted", True) else "  (rejected)"
        say(f"iter {k:4d}  loss {rec['loss']:.6e}  |grad| {rec['grad_norm']:.3e}  {space.describe(theta)}{note}")
        # with several processes every one asks here, after each iteration: a signal to one stops all
        if shared and any_process(stop.signal_name is not None):
            raise KeyboardInterrupt(f"stopped after iteration {k} (logged; the same call resumes)")

    say(f"calibrate {job.name}: {len(space.names)} parameters, {len(obj.terms)} curve terms, "
        f"{spec.method}, {mode}-mode gradients, {precision}" + (f" -> {out}" if out is not None else ""))
    fit = _fit_marquardt if marquardt else _fit_optax
    with stop if shared else contextlib.nullcontext():
        k, stopped, resumed_from, evaluated = fit(obj, data, spec, mode, u_start, records, state_source, recovering,
                                                  log, say)
    status, reason = stopped
    say(f"stop: {reason}")
    best = min((r for r in history if math.isfinite(r["loss"])), key=lambda r: r["loss"])
    theta_best = np.array([best["params"][n] for n in space.names])
    ident = {}
    if report_identifiability:
        at_best = evaluated.get(best["iteration"]) if evaluated else None
        noise = job.uncertainty
        if noise.forward_noise:
            say(f"uncertainty: the forward's roughness from {len(space.names) * (noise.noise_points - 1)} runs "
                f"{noise.noise_step:g} x the fitted values apart (ECnoise)")

        def residuals_at(z):  # regrown and evaluated again where a run overflows
            u = jnp.asarray(space.scaled(space.from_fraction(jnp.asarray(z))))
            return recovering(lambda o, v: (_residuals(o, data, v),), u)[0]

        ident = identifiability.report(obj, data, theta_best, "forward", evaluated=at_best, uncertainty=noise,
                                       residuals_at=residuals_at)
    result = FitResult(
        params=dict(best["params"]), start=dict(history[0]["params"]), loss=best["loss"],
        initial_loss=history[0]["loss"], iterations=k, best_iteration=best["iteration"], status=status,
        reason=reason, wall_s=wall_before + time.perf_counter() - t0, gradient_mode=mode,
        identifiability=ident, history=tuple(history), out_dir=out,
    )
    if folder is not None:  # every process evaluates (a batch across processes is a collective), one writes
        def outcome(record):  # Levenberg–Marquardt has the residuals of its accepted iterates
            known = evaluated.get(record["iteration"]) if evaluated else None
            if known is not None:
                return _from_residuals(obj, data, np.asarray(known[1]))
            return _evaluate_all(obj, data, jnp.asarray(record["scaled"]))

        start, final = outcome(history[0]), outcome(best)
        if out is not None:
            _write_outputs(out, job, obj, data, result, start, final, precision, resumed_from)
    for flag, items in ident.get("flags", {}).items():
        if items:
            say(f"identifiability: {flag}: {items}")
    return result


def _fit_optax(obj, data, spec, mode, u_start, records, state_source, recovering, log, say):
    """The adam / lbfgs loop -> (iterations, (status, reason), resumed_from, {}); state_source:
    where the saved optimizer state of a resume is (``_load_state``)."""
    opt = build_optimizer(spec)
    update_key = _update_key(spec)
    space = obj.space

    def evaluate(x, state):
        if spec.method == "lbfgs" and math.isfinite(float(optax.tree_utils.tree_get(state, "value"))):
            return _lbfgs_value_and_grad(state)
        return recovering(lambda o, v: _value_and_grad(o, mode, data, v), x)

    losses = [r["loss"] for r in records]
    resumed_from = None
    if records:
        k = resumed_from = len(records) - 1
        x = jnp.asarray(records[-1]["scaled"])
        restored = _load_state(state_source, k, _init(opt, x))
        if restored is not None:
            x, value, grad, state = restored
            say(f"resuming after iteration {k} with the saved optimizer state")
        else:
            state = _init(opt, x)
            value, grad = evaluate(x, state)
            say(f"resuming after iteration {k}: no matching {STATE_NAME}, optimizer state restarted")
    else:
        k, x = 0, u_start
        state = _init(opt, x)
        value, grad = evaluate(x, state)
        if not math.isfinite(float(value)):
            raise CalibrationError(f"the loss is not finite at the start ({space.describe(space.physical(x))})")
        log(0, x, value, grad, state)
        losses.append(float(value))
    while True:
        stop = _stop_reason(spec, k, float(value), float(jnp.linalg.norm(grad)), losses)
        if stop is not None:
            return k, stop, resumed_from, {}
        x, state = _update(obj, mode, update_key, data, grad, state, x, value)
        k += 1
        value, grad = evaluate(x, state)
        log(k, x, value, grad, state)
        losses.append(float(value))


def _fit_marquardt(obj, data, spec, mode, u_start, records, state_source, recovering, log, say):
    """The Levenberg–Marquardt loop (``levenberg_marquardt``): one residual Jacobian per
    iteration, each trial logged with ``accepted``, ``gain_ratio`` and the trust ``radius`` ->
    (iterations, (status, reason), resumed_from, {iteration: (J w.r.t. z, r)} of the accepted
    iterates evaluated in this session)."""
    space = obj.space
    evaluated = {}

    def evaluate(k, x):
        res, jac = recovering(lambda o, v: _residuals_and_jacobian(o, data, v), jnp.asarray(x))
        res, jac = np.asarray(res, float), np.asarray(jac, float)
        z = np.asarray(jax.nn.sigmoid(jnp.asarray(x)), float)
        evaluated[k] = (jnp.asarray(jac / (z * (1.0 - z))), jnp.asarray(res))  # dr/dz = dr/du / z (1 - z)
        return res, jac

    def template():
        m = sum(t.points for t in obj.terms)
        p = len(space.names)
        return lm.LMState(np.zeros(p), np.zeros(m), np.zeros((m, p)), np.zeros(()), np.zeros(p))

    def change(x, step):
        """The largest relative change of a physical parameter the step makes."""
        before, after = (np.asarray(space.physical(jnp.asarray(v)), float) for v in (x, x + step))
        return float(np.max(np.abs(after - before) / np.maximum(np.abs(before), np.finfo(float).tiny)))

    accepted_losses = [r["loss"] for r in records if r.get("accepted", True)]
    resumed_from = None
    if records:
        k = resumed_from = len(records) - 1
        restored = _load_state(state_source, k, template())
        if restored is not None:
            state = lm.LMState(*(np.asarray(a, float) for a in restored[3]))
            say(f"resuming after iteration {k} with the saved trust region and Jacobian")
        else:
            best = min((r for r in records if r.get("accepted", True)), key=lambda r: r["loss"])
            res, jac = evaluate(best["iteration"], best["scaled"])
            state = lm.init(best["scaled"], res, jac)
            say(f"resuming after iteration {k}: no matching {STATE_NAME}, trust region restarted at iteration "
                f"{best['iteration']}'s parameters")
    else:
        k = 0
        res, jac = evaluate(0, u_start)
        if not np.all(np.isfinite(res)):
            raise CalibrationError(f"the loss is not finite at the start ({space.describe(space.physical(u_start))})")
        state = lm.init(u_start, res, jac)
        log(0, state.x, float(res @ res), lm.loss_gradient(res, jac), state,
            {"accepted": True, "radius": float(state.radius)})
        accepted_losses.append(float(res @ res))
    just_accepted = bool(records[-1].get("accepted", True)) if records else True
    while True:
        step = lm.propose(state)
        loss_now = float(state.residual @ state.residual)
        predicted = lm.predicted_decrease(state, step) / max(loss_now, np.finfo(float).tiny)
        gnorm = float(np.linalg.norm(lm.loss_gradient(state.residual, state.jacobian)))
        stop = _lm_stop_reason(spec, k, accepted_losses, gnorm, just_accepted, predicted, change(state.x, step))
        if stop is not None:
            return k, stop, resumed_from, evaluated
        k += 1
        x_trial = state.x + step
        res, jac = evaluate(k, x_trial)
        state, just_accepted, rho = lm.update(state, step, res, jac)
        value = float(res @ res) if np.all(np.isfinite(res)) else float("nan")
        grad = lm.loss_gradient(res, jac)
        log(k, x_trial, value, grad, state,
            {"accepted": just_accepted, "gain_ratio": float(rho), "radius": float(state.radius)})
        if just_accepted:
            accepted_losses.append(value)
        else:
            evaluated.pop(k, None)


def _write_outputs(out: Path, job: Job, obj: Objective, data, res: FitResult, start, final, precision, resumed_from):
    """fit.json and fit.png; start, final: ({term: loss}, {term: processed curve [G]})."""
    (terms0, curves0), (terms1, curves1) = start, final
    write_summary(out / FIT_NAME, {
        "job": job.name, "scene": job.scene, "preset": job.preset,
        "status": res.status, "stop_reason": res.reason,
        "fitted": res.params, "start": res.start,
        "bounds": {p.name: [p.lower, p.upper] for p in job.parameters},
        "units": {p.name: p.unit for p in job.parameters},
        "loss": res.loss, "initial_loss": res.initial_loss,
        "loss_terms": {k: float(v) for k, v in terms1.items()},
        "initial_loss_terms": {k: float(v) for k, v in terms0.items()},
        "iterations": res.iterations, "best_iteration": res.best_iteration, "resumed_after": resumed_from,
        "wall_s": res.wall_s, "gradient_mode": res.gradient_mode, "gradient_mode_requested": job.gradient.mode,
        "optimizer": dataclasses.asdict(job.optimizer), "loss_spec": dataclasses.asdict(job.loss),
        "identifiability": res.identifiability, "precision": precision, "device": device_description(),
    })
    _plot(out / PLOT_NAME, job, obj, data, res, curves0, curves1)


def _plot(path: Path, job: Job, obj: Objective, data, res: FitResult, curves0, curves1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    terms = obj.terms
    xlabel = {f"{t.name}:{c}": f"{parse_unit(t.abscissa)[0]} [{t.units['abscissa']}]" for t in job.targets for c in t.curves}
    fig = Figure(figsize=(7.5, 2.6 * (len(terms) + 1) + 0.6), dpi=110, layout="constrained")
    axes = fig.subplots(len(terms) + 1, 1, squeeze=False)[:, 0]
    for ax, t in zip(axes, terms):
        ax.plot(t.grid, np.asarray(data[t.name].target), "k-", lw=2.0, label="target")
        ax.plot(t.grid, np.asarray(curves0[t.name]), "--", color="tab:gray", label="initial")
        ax.plot(t.grid, np.asarray(curves1[t.name]), "-", color="tab:red", label="fitted")
        ax.set_xlabel(xlabel[t.name])
        ax.set_ylabel(f"{t.curve} [{t.unit}]")
        ax.set_title(t.name, fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[-1]
    its = [r["iteration"] for r in res.history]
    ax.semilogy(its, [max(r["loss"], 1e-300) for r in res.history], "o-", ms=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"loss ({job.loss.metric})")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"{job.name}: {res.status}, loss {res.initial_loss:.3g} -> {res.loss:.3g}")
    FigureCanvasAgg(fig)
    fig.savefig(path, format="png")
