"""Field declarations: the default, unit, allowed range and meaning of a value, declared once.

A scene section is a dict {key: Field}. Parameter pytrees (material, tool contact, bond failure)
declare their traced fields with ``parameter``; the scene schema, its validation, the material
library's checks and the calibration's fittable names are derived from them (``declared``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable


@dataclasses.dataclass(frozen=True)
class Field:
    """default; unit (SI, "-" when dimensionless); doc: meaning; kind: Python type(s) accepted;
    check(value) -> error text or None."""

    default: Any
    unit: str
    doc: str
    kind: type | tuple = float
    check: Callable[[Any], str | None] | None = None


def in_range(lo=None, hi=None, lo_open=False, hi_open=False, finite=True):
    """Interval check; ``finite=False`` admits +inf when there is no upper bound (e.g. bc.stop)."""

    def check(v):
        if isinstance(v, bool):
            return None
        bad = (lo is not None and (v <= lo if lo_open else v < lo)) or (
            hi is not None and (v >= hi if hi_open else v > hi)
        )
        if isinstance(v, float) and (math.isnan(v) or (finite and math.isinf(v))):
            bad = True
        if bad:
            left = "(" if lo_open or lo is None else "["
            right = ")" if hi_open or (hi is None and finite) else "]"
            return f"outside the allowed range {left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"
        return None

    return check


def one_of(*options):
    """Check that a value is one of ``options``."""

    def check(v):
        return None if v in options else f"not one of the allowed values {list(options)}"

    return check


positive = in_range(0.0, lo_open=True)
non_negative = in_range(0.0)


def finite_number(c) -> bool:
    """Whether c is an int or float (not a bool) and finite."""
    return isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)


def vector3(v):
    """Check: a list of three finite numbers."""
    if not (isinstance(v, list) and len(v) == 3 and all(finite_number(c) for c in v)):
        return "not a list of three finite numbers"
    return None


def vector3_or_free(v):
    """Check: a list of three entries, each a finite number or "free"."""
    ok = isinstance(v, list) and len(v) == 3 and all(finite_number(c) or c == "free" for c in v)
    return None if ok else 'not a list of three entries, each a finite number or "free"'


def time_curve(v):
    """Check: a piecewise-linear history [[t, factor], ...] (t in s, strictly increasing from
    t >= 0; factors finite), or [] for none."""
    if not isinstance(v, list):
        return "not a list of [time, factor] pairs"
    if not all(isinstance(p, list) and len(p) == 2 and all(finite_number(c) for c in p) for p in v):
        return "not a list of [time, factor] pairs of finite numbers"
    times = [p[0] for p in v]
    if times and (times[0] < 0.0 or any(b <= a for a, b in zip(times, times[1:]))):
        return "not a history whose times start at t >= 0 and increase strictly"
    return None


def parameter(scene_default, unit: str, doc: str, check=None, key: str | None = None, kind=float, **dataclass_field):
    """A dataclass field that is a traced parameter: its scene default, unit, range and meaning.
    key: the scene's name of the field where it differs (LS-DYNA's ``FS`` for ``fs``; a dotted
    ``section.field`` for a pytree whose fields come from several sections); kind: the scene
    value's Python type (float, or list for a vector); dataclass_field: passed on to
    ``dataclasses.field`` (e.g. the dataclass's own default)."""
    spec = Field(scene_default, unit, doc, kind, check)
    return dataclasses.field(metadata={"declared": (key, spec)}, **dataclass_field)


def declared_names(cls) -> tuple[str, ...]:
    """The dataclass field names of the ``parameter`` fields of cls, in order."""
    return tuple(name for name, _ in declared(cls).values())


def declared(cls) -> dict[str, tuple[str, Field]]:
    """{scene key: (dataclass field name, Field)} of the ``parameter`` fields of cls, in order."""
    out = {}
    for f in dataclasses.fields(cls):
        if "declared" in f.metadata:
            key, spec = f.metadata["declared"]
            out[key or f.name] = (f.name, spec)
    return out
