"""Calibration jobs: the TOML spec, its validation (errors name the field and what is allowed)
and the target CSV files.

A job file::

    name = "aisi304_feed_2mm_s"
    scene = "friction_drilling"        # built-in scene name or .toml path (relative to this file)
    preset = "quick"                   # optional scene preset
    overrides = { "time.end_time" = 2.0e-3 }   # optional scene fields, as spg-jax run --set

    [gradient]
    mode = "auto"       # auto | forward | reverse (auto: forward for <= 4 parameters)
    segment = 0         # reverse mode: steps per checkpointed segment (0 = ceil(sqrt(n_steps)))

    [optimizer]
    method = "lbfgs"    # adam | lbfgs | levenberg_marquardt (mse loss, forward-mode Jacobian)
    max_iter = 50       # optimizer updates (levenberg_marquardt: trial evaluations, rejected ones included)
    learning_rate = 0.1    # adam: step size in the scaled parameter space
    schedule = "constant"  # adam: constant | cosine (decays to 1 % at max_iter)
    beta1 = 0.5         # adam: decay of the first moment (optax default 0.9)
    beta2 = 0.9         # adam: decay of the second moment (optax default 0.999)
    gtol = 1e-8         # stop when |gradient| in the scaled space falls below
    ftol = 1e-10        # stop when the relative loss change of one iteration falls below
    memory = 10         # lbfgs: number of stored update pairs
    linesearch_steps = 20  # lbfgs: zoom line-search evaluations per iteration
    xtol = 1e-6         # levenberg_marquardt: stop when the next step changes no parameter by more than this (relative)

    [loss]
    metric = "mse"      # mse | shape (soft-DTW divergence, tolerant to shifts along the abscissa)
    normalize = "rms"   # rms | range of each target curve
    shape_gamma = 1.0   # shape: soft-min temperature, in squared (normalized) sample spacings

    [uncertainty]
    forward_noise = false  # also run the forward at stations around the fit: the standard errors
                           # then use its response there (secant Jacobian) and add its roughness
                           # (ECnoise): P x (noise_points - 1) forward runs after the fit (P parameters)
    noise_step = 2.0e-3    # station spacing of that estimate, relative to each fitted value
    noise_points = 9       # stations along each parameter's line, centred on the fit (odd, 7-15)

    [[parameter]]
    name = "material.A" # a scene field path, or tool.COF (sets tool.FS = tool.FD; see calibration.forward)
    start = 2.8e8
    lower = 1.0e8       # bounds: start must lie strictly inside
    upper = 6.0e8
    unit = "Pa"         # optional: the scene schema's unit of the field (the default); another is refused

    [[target]]
    name = "test1"
    file = "test1.csv"            # relative to the job file
    abscissa = "travel_mm"        # CSV column of tool travel (a length) or time
    curves = { thrust = "thrust_kN", torque = "torque_N_m" }   # forward curve -> CSV column
                                  # (thrust: a force, torque: force x length; CURVE_UNITS)
    weights = { thrust = 1.0, torque = 1.0 }                    # default 1 each
    range = [1.0e-3, 8.0e-3]      # optional abscissa window, SI (here m)
    points = 200                  # common abscissa: uniform points over the window
    filter = { kind = "butterworth", cutoff = 2000.0 }   # none | moving_average (window) | butterworth (cutoff)
    overrides = { "tool.rpm" = 2000.0 }   # optional: this test's process condition, scene fields on
                                          # top of the job's overrides (its own simulator run)

Targets with ``overrides`` are tests under other process conditions, fitted jointly with the
others: each gets a run of its own, whose curves the forward names ``TARGET/CURVE`` (e.g.
``test2/thrust``); targets without share the job's run and its plain curve names.

CSV files: comma separated, lines starting with ``#`` skipped, one header line. Every header
names its unit, either as a suffix after ``_`` (``travel_mm``, ``thrust_kN``, ``torque_N_m``,
``time_ms``) or in brackets (``thrust [kN]``, ``torque (N m)``); values are converted to SI on
reading (``UNITS`` lists the known units). A job refers to columns by their full header text.
Filter windows and cutoffs are in SI abscissa units: window in m (or s), cutoff in 1/m (or Hz).

What ``load_job`` refuses before any run (JobError naming the field, file, column or row): a
cell that is empty, not a number or not finite (any column); a repeated or empty header; an
abscissa that does not strictly increase, or whose unit is no length or time (a ``travel``
column must be a length, a ``time`` column a time); a ``thrust`` or ``torque`` column in a unit
of another dimension (``thrust_mm``, ``torque_kN``; ``CURVE_UNITS``); a parameter of a scene
field (``schema_field``) whose ``unit`` is not the declared one or whose bounds leave the
declared range. Probe curves (named freely) and fields outside the scene schema are not checked.
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import numpy as np

__all__ = [
    "JobError", "Job", "ParameterSpec", "TargetSpec", "FilterSpec", "LossSpec", "OptimizerSpec", "GradientSpec",
    "UncertaintySpec",
    "load_job", "read_curve_csv", "parse_unit", "UNITS", "CURVE_UNITS",
]


class JobError(ValueError):
    """A calibration job that cannot run: the message names the field, the value and what is allowed."""


METHODS = ("adam", "lbfgs", "levenberg_marquardt")


# unit text -> (factor to SI, SI unit)
UNITS = {
    **{u: (f, "m") for u, f in {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}.items()},
    **{u: (f, "s") for u, f in {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "min": 60.0}.items()},
    **{u: (f, "N") for u, f in {"N": 1.0, "kN": 1e3, "mN": 1e-3}.items()},
    **{u: (1.0, "N m") for u in ("N_m", "Nm", "N.m", "N*m", "N m")},
    **{u: (1e3, "N m") for u in ("kN_m", "kNm", "kN m")},
    **{u: (1e-3, "N m") for u in ("N_mm", "Nmm", "N.mm", "N*mm", "N mm")},
    **{u: (f, "rad") for u, f in {"rad": 1.0, "deg": math.pi / 180.0, "rev": 2.0 * math.pi}.items()},
    **{u: (f, "Pa") for u, f in {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "GPa": 1e9}.items()},
    "K": (1.0, "K"), "-": (1.0, "-"), "1": (1.0, "-"),
}
# SI unit of the simulator's forward curves (calibration.forward: records thrust_N, torque_Nm)
CURVE_UNITS = {"thrust": "N", "torque": "N m"}
# abscissa quantity (the header before its unit) -> the SI unit it must have
ABSCISSA_UNITS = {"travel": "m", "time": "s"}
DIMENSIONS = {"m": "a length", "s": "a time", "N": "a force", "N m": "a torque, force x length", "rad": "an angle",
              "Pa": "a stress", "K": "a temperature", "-": "dimensionless"}
_SUFFIXES = sorted((u for u in UNITS if " " not in u and u not in ("-", "1")), key=len, reverse=True)


def parse_unit(header: str) -> tuple[str, str, float, str]:
    """'thrust_kN' | 'thrust [kN]' | 'thrust (kN)' -> (quantity, unit, factor to SI, SI unit).

    Raises JobError when the header names no known unit."""
    h = header.strip()
    m = re.fullmatch(r"(.*?)\s*[\[(]\s*([^\])]+?)\s*[\])]", h)
    if m:
        name, unit = m.group(1), m.group(2)
        if unit in UNITS:
            return (name, unit, *UNITS[unit])
    else:
        for unit in _SUFFIXES:
            if h.endswith("_" + unit) and len(h) > len(unit) + 1:
                return (h[: -len(unit) - 1], unit, *UNITS[unit])
    raise JobError(
        f"CSV column {header!r} names no known unit: write it as a suffix (thrust_kN, travel_mm) or in "
        f"brackets (thrust [kN]); known units: {sorted(UNITS)}"
    )


def read_curve_csv(path) -> dict[str, np.ndarray]:
    """Read a target CSV: header text -> column [T] converted to SI (see the module docstring).
    Raises JobError naming the file, column and data row (and file line) of an empty, non-numeric
    or non-finite cell, and a repeated or empty header."""
    path = Path(path)
    if not path.is_file():
        raise JobError(f"target file {str(path)!r} not found")
    lines = [(n + 1, ln) for n, ln in enumerate(path.read_text(encoding="utf-8").splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < 3:
        raise JobError(f"{path}: needs a header line and at least 2 data rows, found {len(lines)} lines")
    headers = [h.strip() for h in lines[0][1].split(",")]
    for j, h in enumerate(headers):
        if not h:
            raise JobError(f"{path}: column {j + 1} has an empty header (a trailing comma?)")
        if headers.index(h) != j:
            raise JobError(f"{path}: column {h!r} appears twice in the header (columns {headers.index(h) + 1} and {j + 1})")
    factors = [parse_unit(h)[2] for h in headers]
    rows = []
    for i, (line_no, ln) in enumerate(lines[1:]):
        cells = ln.split(",")
        where = f"{path}: data row {i + 1} (line {line_no})"
        if len(cells) != len(headers):
            raise JobError(f"{where} has {len(cells)} fields, the header has {len(headers)}")
        row = []
        for h, c in zip(headers, cells):
            try:
                v = float(c)
            except ValueError:
                what = "is empty" if not c.strip() else f"holds {c.strip()!r}, which is not a number"
                raise JobError(f"{where}, column {h!r} {what}") from None
            if not math.isfinite(v):
                raise JobError(f"{where}, column {h!r} holds {c.strip()!r}, which is not finite: "
                               f"remove the row or fill the gap")
            row.append(v)
        rows.append(row)
    table = np.asarray(rows, float)
    return {h: table[:, j] * f for j, (h, f) in enumerate(zip(headers, factors))}


# --------------------------------------------------------------------------- spec


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """One fitted scene field: name (dotted path, e.g. material.A), start, lower < start < upper (SI), unit."""

    name: str
    start: float
    lower: float
    upper: float
    unit: str


@dataclasses.dataclass(frozen=True)
class FilterSpec:
    """Filter applied to target and simulated curves on the common abscissa.

    kind: none | moving_average | butterworth; window: moving-average width (SI abscissa unit);
    cutoff: Butterworth -3 dB frequency (cycles per SI abscissa unit: 1/m, Hz)."""

    kind: str = "none"
    window: float = 0.0
    cutoff: float = 0.0


@dataclasses.dataclass(frozen=True)
class TargetSpec:
    """A measured test: abscissa x [T] (SI), curves {forward curve name: values [T] (SI)},
    weights, SI units {"abscissa" | curve: unit}, the abscissa window (lo, hi) and number of
    points of the common grid, the filter, the process-condition overrides and the CSV columns
    of the curves {curve: header}."""

    name: str
    file: str
    abscissa: str
    x: np.ndarray
    curves: dict
    weights: dict
    units: dict
    window: tuple
    points: int
    filter: FilterSpec
    overrides: dict = dataclasses.field(default_factory=dict)
    columns: dict = dataclasses.field(default_factory=dict)

    def forward_curve(self, curve: str) -> str:
        """The name of the forward's curve this target's ``curve`` is compared with: plain for a
        target under the job's process condition, ``TARGET/CURVE`` for one with overrides."""
        return f"{self.name}/{curve}" if self.overrides else curve


@dataclasses.dataclass(frozen=True)
class LossSpec:
    """metric: mse | shape; normalize: rms | range; shape_gamma: soft-DTW temperature in squared
    normalized sample spacings."""

    metric: str = "mse"
    normalize: str = "rms"
    shape_gamma: float = 1.0


@dataclasses.dataclass(frozen=True)
class OptimizerSpec:
    """Optimizer settings (see the module docstring for each field; ``levenberg_marquardt``: the
    module of that name). The Adam defaults (constant
    step 0.1 in the scaled space, beta1 0.5, beta2 0.9) suit deterministic few-parameter fits:
    there is no minibatch noise for long moment averages to smooth, and heavy momentum only
    overshoots (measured on the toy model of the tests: 0.1 % vs 2.5 % error after 30 steps)."""

    method: str = "lbfgs"
    max_iter: int = 50
    learning_rate: float = 0.1
    schedule: str = "constant"
    beta1: float = 0.5
    beta2: float = 0.9
    gtol: float = 1e-8
    ftol: float = 1e-10
    memory: int = 10
    linesearch_steps: int = 20
    xtol: float = 1e-6


@dataclasses.dataclass(frozen=True)
class GradientSpec:
    """mode: auto | forward | reverse; segment: steps per checkpointed segment (0 = sqrt rule)."""

    mode: str = "auto"
    segment: int = 0


@dataclasses.dataclass(frozen=True)
class UncertaintySpec:
    """forward_noise: run the forward at stations around the fit (``identifiability.forward_noise``):
    the standard errors use its secant Jacobian there and add its roughness; noise_step: station spacing relative to each
    fitted value (-); noise_points: stations per parameter line, odd (centre: the fit)."""

    forward_noise: bool = False
    noise_step: float = 2.0e-3
    noise_points: int = 9


@dataclasses.dataclass(frozen=True)
class Job:
    """A validated calibration job (``load_job``). ``folder``: where relative paths are taken from."""

    name: str
    scene: str
    preset: str
    overrides: dict
    parameters: tuple
    targets: tuple
    loss: LossSpec
    optimizer: OptimizerSpec
    gradient: GradientSpec
    folder: Path | None
    uncertainty: UncertaintySpec = UncertaintySpec()

    def __post_init__(self):
        if self.optimizer.method == "levenberg_marquardt":
            if self.loss.metric != "mse":
                raise JobError(f"optimizer.method = 'levenberg_marquardt' fits a sum of squares: it needs loss.metric "
                               f"= 'mse', got {self.loss.metric!r} (use lbfgs or adam for the shape metric)")
            if self.gradient.mode == "reverse":
                raise JobError("optimizer.method = 'levenberg_marquardt' takes the Jacobian of the residuals in forward "
                               "mode (one tangent per parameter): gradient.mode must be 'auto' or 'forward', got 'reverse'")

    def replace(self, **sections) -> Job:
        """Copy with fields of the sections changed, e.g. ``job.replace(optimizer={"max_iter": 5})``."""
        changes = {}
        for sec, fields in sections.items():
            current = getattr(self, sec)
            if dataclasses.is_dataclass(current) and isinstance(fields, dict):
                raw = {**dataclasses.asdict(current), **fields}
                changes[sec] = _SECTION_PARSERS[sec](raw, sec)
            else:
                changes[sec] = fields
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- validation


def _table(where: str, v) -> dict:
    if not isinstance(v, dict):
        raise JobError(f"{where} must be a table, got {v!r}")
    return v


def _keys(where: str, given: dict, allowed) -> None:
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise JobError(f"unknown key {where + '.' if where else ''}{unknown[0]}; allowed keys: {sorted(allowed)}")


def _number(where: str, v, lo=None, hi=None, lo_open=False, integer=False):
    ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(v)):
        raise JobError(f"{where} = {v!r} must be a finite {'integer' if integer else 'number'}")
    if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
        left = "(" if lo_open else "["
        raise JobError(f"{where} = {v!r} is outside the allowed range {left}{lo}, {'inf' if hi is None else hi}]")
    return int(v) if integer else float(v)


def _choice(where: str, v, options):
    if v not in options:
        raise JobError(f"{where} = {v!r} is not one of the allowed values {list(options)}")
    return v


def _string(where: str, v) -> str:
    if not isinstance(v, str):
        raise JobError(f"{where} = {v!r} must be a string")
    return v


def _parse_gradient(raw: dict, where: str) -> GradientSpec:
    raw = _table(where, raw)
    _keys(where, raw, ("mode", "segment"))
    d = GradientSpec()
    return GradientSpec(
        mode=_choice(f"{where}.mode", raw.get("mode", d.mode), ("auto", "forward", "reverse")),
        segment=_number(f"{where}.segment", raw.get("segment", d.segment), lo=0, integer=True),
    )


def _parse_optimizer(raw: dict, where: str) -> OptimizerSpec:
    raw = _table(where, raw)
    fields = [f.name for f in dataclasses.fields(OptimizerSpec)]
    _keys(where, raw, fields)
    d = OptimizerSpec()
    g = lambda k: raw.get(k, getattr(d, k))
    return OptimizerSpec(
        method=_choice(f"{where}.method", g("method"), METHODS),
        max_iter=_number(f"{where}.max_iter", g("max_iter"), lo=0, integer=True),
        learning_rate=_number(f"{where}.learning_rate", g("learning_rate"), lo=0, lo_open=True),
        schedule=_choice(f"{where}.schedule", g("schedule"), ("constant", "cosine")),
        beta1=_number(f"{where}.beta1", g("beta1"), lo=0, hi=1 - 1e-12),
        beta2=_number(f"{where}.beta2", g("beta2"), lo=0, hi=1 - 1e-12),
        gtol=_number(f"{where}.gtol", g("gtol"), lo=0),
        ftol=_number(f"{where}.ftol", g("ftol"), lo=0),
        memory=_number(f"{where}.memory", g("memory"), lo=1, integer=True),
        linesearch_steps=_number(f"{where}.linesearch_steps", g("linesearch_steps"), lo=1, integer=True),
        xtol=_number(f"{where}.xtol", g("xtol"), lo=0),
    )


def _parse_loss(raw: dict, where: str) -> LossSpec:
    raw = _table(where, raw)
    _keys(where, raw, ("metric", "normalize", "shape_gamma"))
    d = LossSpec()
    return LossSpec(
        metric=_choice(f"{where}.metric", raw.get("metric", d.metric), ("mse", "shape")),
        normalize=_choice(f"{where}.normalize", raw.get("normalize", d.normalize), ("rms", "range")),
        shape_gamma=_number(f"{where}.shape_gamma", raw.get("shape_gamma", d.shape_gamma), lo=0, lo_open=True),
    )


def _parse_uncertainty(raw: dict, where: str) -> UncertaintySpec:
    raw = _table(where, raw)
    _keys(where, raw, ("forward_noise", "noise_step", "noise_points"))
    d = UncertaintySpec()
    flag = raw.get("forward_noise", d.forward_noise)
    if not isinstance(flag, bool):
        raise JobError(f"{where}.forward_noise must be true or false, got {flag!r}")
    points = _number(f"{where}.noise_points", raw.get("noise_points", d.noise_points), lo=7, hi=15, integer=True)
    if points % 2 == 0:
        raise JobError(f"{where}.noise_points = {points}: give an odd number (the fit is the centre station), 7-15")
    return UncertaintySpec(
        forward_noise=flag,
        noise_step=_number(f"{where}.noise_step", raw.get("noise_step", d.noise_step), lo=0, hi=0.1, lo_open=True),
        noise_points=points,
    )


_SECTION_PARSERS = {"gradient": _parse_gradient, "optimizer": _parse_optimizer, "loss": _parse_loss,
                    "uncertainty": _parse_uncertainty}


# parameter names that are no scene field but a shorthand the forward model expands -> the scene
# field whose declaration (unit, range) it shares (tool.COF: one Coulomb friction coefficient,
# sets tool.FS = tool.FD; calibration.forward)
PARAMETER_ALIASES = {"tool.COF": "tool.FS"}


def schema_field(name: str):
    """The scene schema's ``Field`` of a parameter (an alias: of the field it stands for); None
    when the section is not in the schema. Raises JobError for an unknown key of a known section."""
    from ..parameters import locate
    from ..scene import SECTIONS

    try:  # a run parameter (a vector's component included); the material superset
        return locate(PARAMETER_ALIASES.get(name, name), "johnson_cook")[3]
    except KeyError:
        pass
    sec, _, key = PARAMETER_ALIASES.get(name, name).partition(".")
    if sec not in SECTIONS:
        return None
    if key not in SECTIONS[sec]:
        raise JobError(f"{name!r}: [{sec}] has no field {key!r}; allowed: {sorted(SECTIONS[sec])}")
    return SECTIONS[sec][key]


def _parse_parameter(raw, where: str) -> ParameterSpec:
    raw = _table(where, raw)
    _keys(where, raw, ("name", "start", "lower", "upper", "unit"))
    for k in ("name", "start", "lower", "upper"):
        if k not in raw:
            raise JobError(f"{where}.{k} is missing (a parameter needs name, start, lower and upper)")
    name = _string(f"{where}.name", raw["name"])
    if not re.fullmatch(r"[A-Za-z_][\w]*(\.[\w]+)+", name):
        raise JobError(f"{where}.name = {name!r} is not a dotted scene field path such as 'material.A' or 'contact.FS'")
    try:
        field = schema_field(name)
    except JobError as e:
        raise JobError(f"{where}.name = {e}") from None
    start = _number(f"{where}.start", raw["start"])
    lower = _number(f"{where}.lower", raw["lower"])
    upper = _number(f"{where}.upper", raw["upper"])
    if not lower < upper:
        raise JobError(f"{where}.lower = {lower!r} must be below {where}.upper = {upper!r}")
    if not lower < start < upper:
        raise JobError(f"{where}.start = {start!r} must lie strictly inside ({lower!r}, {upper!r}) = ({where}.lower, {where}.upper)")
    unit = _string(f"{where}.unit", raw.get("unit", field.unit if field is not None else ""))
    if field is not None:
        if not _same_unit(unit, field.unit):
            raise JobError(f"{where}.unit: parameter {name!r}: unit {unit!r}, but the scene declares it in "
                           f"{field.unit!r}: give start, lower and upper in {field.unit!r} (or leave unit out)")
        unit = field.unit  # one spelling: the declaration's
        for k, v in (("lower", lower), ("upper", upper)):
            error = field.check(v) if field.check and field.kind is float else None  # switches: the forward refuses them
            if error:
                raise JobError(f"{where}.{k}: parameter {name!r}: {k} = {v!r} is {error} (the scene's declaration, "
                               f"in {field.unit!r}); the fit would try values the scene refuses")
    return ParameterSpec(name, start, lower, upper, unit)


def _same_unit(a: str, b: str) -> bool:
    """Whether unit texts a and b are the same unit ('-' and '1', 'N m' and 'N_m')."""
    return a == b or (a in UNITS and b in UNITS and UNITS[a] == UNITS[b])


def _check_unit(where: str, column: str, file: str, si: str, expected: str, what: str) -> None:
    """JobError unless the SI unit ``si`` of ``column`` is ``expected`` (``what`` the column is)."""
    if si != expected:
        quantity, unit = parse_unit(column)[:2]
        raise JobError(f"{where} = {column!r}: column {column!r} of {file!r} is in {unit!r}, {DIMENSIONS.get(si, si)}, "
                       f"but {what} is {DIMENSIONS.get(expected, expected)} (SI unit {expected!r}): give the "
                       f"column in a unit of that dimension, e.g. {quantity}_{expected.replace(' ', '_')}")


def _parse_filter(raw, where: str) -> FilterSpec:
    raw = _table(where, raw)
    _keys(where, raw, ("kind", "window", "cutoff"))
    kind = _choice(f"{where}.kind", raw.get("kind", "none"), ("none", "moving_average", "butterworth"))
    need = {"moving_average": "window", "butterworth": "cutoff"}.get(kind)
    extra = sorted(set(raw) - {"kind", need})
    if extra:
        raise JobError(f"{where}.{extra[0]} does not apply to kind = {kind!r}"
                       + (f" (it takes {need})" if need else ""))
    if need and need not in raw:
        raise JobError(f"{where}.{need} is missing: kind = {kind!r} needs it "
                       f"({'width in SI abscissa units' if need == 'window' else 'cycles per SI abscissa unit'})")
    val = _number(f"{where}.{need}", raw[need], lo=0, lo_open=True) if need else 0.0
    return FilterSpec(kind, val if need == "window" else 0.0, val if need == "cutoff" else 0.0)


def _parse_target(raw, where: str, folder: Path | None) -> TargetSpec:
    raw = _table(where, raw)
    _keys(where, raw, ("name", "file", "abscissa", "curves", "weights", "range", "points", "filter", "overrides"))
    for k in ("file", "abscissa", "curves"):
        if k not in raw:
            raise JobError(f"{where}.{k} is missing (a target needs file, abscissa and curves)")
    name = _string(f"{where}.name", raw.get("name", where.replace(".", "_")))
    file = _string(f"{where}.file", raw["file"])
    path = Path(file).expanduser()
    if folder is not None and not path.is_absolute():
        path = folder / path
    try:
        table = read_curve_csv(path)
    except JobError as e:
        raise JobError(f"{where}.file: {e}") from None
    columns = sorted(table)
    absc = _string(f"{where}.abscissa", raw["abscissa"])
    if absc not in table:
        raise JobError(f"{where}.abscissa = {absc!r} is not a column of {file!r}; columns: {columns}")
    x = table[absc]
    quantity, _, _, si = parse_unit(absc)
    units = {"abscissa": si}
    kind = next((k for k in ABSCISSA_UNITS if k in quantity.lower()), None)
    if kind is not None:
        _check_unit(f"{where}.abscissa", absc, file, si, ABSCISSA_UNITS[kind], f"a {kind} abscissa")
    elif si not in ("m", "s"):
        raise JobError(f"{where}.abscissa = {absc!r}: column {absc!r} of {file!r} is in {parse_unit(absc)[1]!r}, "
                       f"{DIMENSIONS.get(si, si)}, but the abscissa must be a length (tool travel, m) or a time (s)")
    d = np.diff(x)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise JobError(f"{where}: column {absc!r} of {file!r} must be strictly increasing, but data row {i + 2} "
                       f"({x[i + 1]:.6g} {si}) is not above data row {i + 1} ({x[i]:.6g} {si}) (values in SI)")
    curves_raw = _table(f"{where}.curves", raw["curves"])
    if not curves_raw:
        raise JobError(f"{where}.curves is empty: map a forward curve to a column, e.g. {{thrust = 'thrust_N'}}")
    curves = {}
    for c, col in curves_raw.items():
        col = _string(f"{where}.curves.{c}", col)
        if col not in table:
            raise JobError(f"{where}.curves.{c} = {col!r} is not a column of {file!r}; columns: {columns}")
        curves[c] = table[col]
        units[c] = parse_unit(col)[3]
        if c in CURVE_UNITS:
            _check_unit(f"{where}.curves.{c}", col, file, units[c], CURVE_UNITS[c], f"the forward curve {c!r}")
    weights_raw = _table(f"{where}.weights", raw.get("weights", {}))
    _keys(f"{where}.weights", weights_raw, curves)
    weights = {c: _number(f"{where}.weights.{c}", weights_raw.get(c, 1.0), lo=0) for c in curves}
    if sum(weights.values()) == 0:
        raise JobError(f"{where}.weights are all zero")
    rng = raw.get("range", [float(x[0]), float(x[-1])])
    if not (isinstance(rng, list) and len(rng) == 2):
        raise JobError(f"{where}.range = {rng!r} must be [lo, hi] in SI abscissa units")
    lo, hi = (_number(f"{where}.range[{i}]", v) for i, v in enumerate(rng))
    if not (x[0] <= lo < hi <= x[-1]):
        raise JobError(f"{where}.range = {rng!r} must satisfy {x[0]:.6g} <= lo < hi <= {x[-1]:.6g} "
                       f"(the data's abscissa in SI units)")
    points = _number(f"{where}.points", raw.get("points", max(16, min(int(x.size), 200))), lo=16, integer=True)
    filt = _parse_filter(raw.get("filter", {}), f"{where}.filter")
    spacing = (hi - lo) / (points - 1)
    if filt.kind == "butterworth" and not filt.cutoff < 0.5 / spacing:
        raise JobError(f"{where}.filter.cutoff = {filt.cutoff:.6g} must be below the Nyquist frequency "
                       f"{0.5 / spacing:.6g} of the grid ({points} points over [{lo:.6g}, {hi:.6g}])")
    if filt.kind == "moving_average" and not filt.window < hi - lo:
        raise JobError(f"{where}.filter.window = {filt.window:.6g} must be shorter than the range {hi - lo:.6g}")
    overrides = dict(_table(f"{where}.overrides", raw.get("overrides", {})))
    if "/" in name and overrides:
        raise JobError(f"{where}.name = {name!r}: a target with overrides names its forward curves "
                       f"'{name}/CURVE', so its name may not contain '/'")
    return TargetSpec(name, file, absc, x, curves, weights, units, (lo, hi), points, filt, overrides,
                      {c: curves_raw[c] for c in curves})


TOP_KEYS = ("name", "scene", "preset", "overrides", "gradient", "optimizer", "loss", "uncertainty", "parameter",
            "target")


def load_job(source, folder: str | Path | None = None) -> Job:
    """Validate a job from a TOML file path or a dict (``folder``: base of relative target files,
    default the file's folder or the current directory). Raises JobError naming the field."""
    if isinstance(source, dict):
        raw, base = source, Path(folder) if folder is not None else None
        where_file = "job"
    else:
        path = Path(source)
        if not path.is_file():
            raise JobError(f"job file {str(path)!r} not found")
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise JobError(f"job file {str(path)!r} is not valid TOML: {e}") from None
        raw.setdefault("name", path.stem)
        base = Path(folder) if folder is not None else path.parent
        where_file = str(path)
    _keys("", raw, TOP_KEYS)
    if "scene" not in raw:
        raise JobError(f"{where_file}: 'scene' is missing (a built-in scene name or a .toml path)")
    scene = _string("scene", raw["scene"])
    if scene.endswith(".toml") and base is not None and not Path(scene).is_absolute():
        scene = str(base / scene)
    params = raw.get("parameter", [])
    targets = raw.get("target", [])
    if not isinstance(params, list) or not params:
        raise JobError("parameter: give at least one [[parameter]] table (name, start, lower, upper)")
    if not isinstance(targets, list) or not targets:
        raise JobError("target: give at least one [[target]] table (file, abscissa, curves)")
    parameters = tuple(_parse_parameter(p, f"parameter.{i}") for i, p in enumerate(params))
    names = [p.name for p in parameters]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise JobError(f"parameter: {dup[0]!r} is given more than once")
    tspecs = tuple(_parse_target(t, f"target.{i}", base) for i, t in enumerate(targets))
    tnames = [t.name for t in tspecs]
    dup = sorted({n for n in tnames if tnames.count(n) > 1})
    if dup:
        raise JobError(f"target: name {dup[0]!r} is used twice; give each [[target]] its own name")
    overrides = _table("overrides", raw.get("overrides", {}))
    return Job(
        name=_string("name", raw.get("name", "calibration")),
        scene=scene,
        preset=_string("preset", raw.get("preset", "")),
        overrides=dict(overrides),
        parameters=parameters,
        targets=tspecs,
        loss=_parse_loss(raw.get("loss", {}), "loss"),
        optimizer=_parse_optimizer(raw.get("optimizer", {}), "optimizer"),
        gradient=_parse_gradient(raw.get("gradient", {}), "gradient"),
        folder=base,
        uncertainty=_parse_uncertainty(raw.get("uncertainty", {}), "uncertainty"),
    )
