"""Named material parameter sets (``spg_jax/data/materials.toml``) and validated params."""
import dataclasses
import functools
import importlib.resources
import tomllib

import jax.numpy as jnp

from spg_jax.fields import declared, declared_names
from spg_jax.materials.elastic import ElasticParams
from spg_jax.materials.johnson_cook import JC_FIELDS, JohnsonCookParams

# the parameter pytree of each material model; its declared fields are the model's numbers
MATERIAL_CLASSES = {"elastic": ElasticParams, "johnson_cook": JohnsonCookParams}
ELASTIC_FIELDS = declared_names(ElasticParams)
_TEXT_FIELDS = ("model", "source")


@functools.lru_cache(maxsize=1)
def _table():
    path = importlib.resources.files("spg_jax") / "data" / "materials.toml"
    with path.open("rb") as f:
        return tomllib.load(f)


def list_materials():
    """Names of the parameter sets in ``materials.toml`` -> list[str] (file order)."""
    return list(_table())


def load_material(name, overrides=None):
    """Named parameter set as a plain dict.

    Args:
      name: a name from ``list_materials()``.
      overrides: optional ``{field: value}`` replacing fields of the set one by one (numeric
        fields are converted to float; ``source`` may be replaced by a string).

    Returns:
      dict with ``model`` (str), ``source`` (str) and every parameter as a float (SI units).

    Raises:
      ValueError: unknown name (the message lists the available ones) or an override key that
        the set does not have (the message names it).
    """
    table = _table()
    if name not in table:
        raise ValueError(f"unknown material {name!r}; available: {', '.join(table)}")
    d = {k: (v if k in _TEXT_FIELDS else float(v)) for k, v in table[name].items()}
    for key, value in (overrides or {}).items():
        if key not in d or key == "model":
            fields = [k for k in d if k != "model"]
            raise ValueError(f"unknown override field {key!r} for material {name!r}; "
                             f"fields: {', '.join(fields)}")
        d[key] = str(value) if key == "source" else float(value)
    return d


def _check(cls, field, value):
    """The value as a float, or ValueError naming the field and its declared range and unit."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{field} = {value!r} is not a number") from None
    spec = declared(cls)[field][1]
    error = spec.check(v) if spec.check else None
    if error:
        allowed = error.removeprefix("outside the allowed range ")
        raise ValueError(f"{field} = {v!r} out of range; allowed: {allowed} ({spec.unit})")
    return v


def make_params(d, dtype=jnp.float64):
    """Validated parameter pytree from a dict such as ``load_material`` returns.

    Args:
      d: dict with ``model`` in {"elastic", "johnson_cook"} and that model's fields (Python
        numbers). ``source`` and fields that belong to the other model are ignored, so a
        Johnson–Cook set may be used with ``model`` "elastic"; any other key is an error.
      dtype: dtype of the leaves (jnp.float32 or jnp.float64).

    Returns:
      ElasticParams or JohnsonCookParams with scalar leaves of ``dtype``.

    Raises:
      ValueError: unknown model, missing or unknown field, or a value out of range (the
        message names the field, the value and the allowed range).
    """
    model = d.get("model")
    if model not in MATERIAL_CLASSES:
        raise ValueError(f"model = {model!r}; allowed: {', '.join(MATERIAL_CLASSES)}")
    cls = MATERIAL_CLASSES[model]
    fields = declared_names(cls)
    optional = {f.name for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    known = set(_TEXT_FIELDS) | set(ELASTIC_FIELDS) | set(JC_FIELDS)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(unknown)}; allowed: {', '.join(fields)}")
    missing = [f for f in fields if f not in d and f not in optional]
    if missing:
        raise ValueError(f"missing field(s) for model {model!r}: {', '.join(missing)}")
    values = {f: _check(cls, f, d[f]) for f in fields if f in d}
    if model == "johnson_cook" and not values["T_melt"] > values["T_room"]:
        raise ValueError(f"T_melt = {values['T_melt']!r} out of range; allowed: "
                         f"> T_room = {values['T_room']!r} K")
    return cls(**{f: jnp.asarray(v, dtype=dtype) for f, v in values.items()})
