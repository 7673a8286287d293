"""Run parameters: the values of a scene a user may vary or fit, one pytree apart from the
set-up's static arrays (``integrate.Static``) and the state (as brax keeps its ``System`` apart
from its ``State``).

``RunParams`` groups the declared parameter pytrees (``GROUPS``): material (``ElasticParams`` |
``JohnsonCookParams``), motion (``MotionParams``: initial and prescribed velocities, the tool's
spin and feed), wall (``WallParams``), contact (``ContactParams``, None without a tool) and
failure (``FailureParams``, None without kernel updates or bond failure) and fem
(``HexParams``: hourglass and erosion of the hexahedra, None without fem parts). Each field is declared
once (``fields.parameter``: scene default, unit, range, meaning); the scene schema, its
``--set`` validation, the calibration's fittable names and the study fields derive from those
declarations (``scene_fields``, ``locate``). Values are physical: velocities and the spindle
speed before ``time.time_scale`` (the step applies it).

Scalar names address one number: a declared scalar by its scene key (``material.A``,
``tool.FS``, ``tool.feed``), a component of a vector by the key and an axis
(``initial.velocity.z``), a prescribed bc velocity by entry and axis (``bc.0.velocity.z``), a
field of the own material of [[part]] I by ``part.I.material.A`` (the material pytree's leaves
are then [M] arrays, ``materials.assignment``; ``material.A`` is material 0, the scene's).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .contact.tool import ContactParams
from .contact.wall import WallParams
from .fields import Field, declared, finite_number, parameter, vector3, vector3_or_free
from .hexahedron import HexParams
from .kernel_update import FailureParams
from .materials.library import MATERIAL_CLASSES

AXES = ("x", "y", "z")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MotionParams:
    """Initial and prescribed velocities (pytree; physical values, before time.time_scale).

    initial_velocity: [3] m/s of every particle at t = 0; bc_velocity: [B, 3] m/s, the
    prescribed velocity of each bc entry (a "free" component is 0 and unused); tool_rpm: []
    rev/min; tool_feed: [] m/s along -axis."""

    initial_velocity: jax.Array = parameter([0.0, 0.0, 0.0], "m/s", "initial velocity of every particle", vector3,
                                            key="initial.velocity", kind=list)
    bc_velocity: jax.Array = parameter(["free", "free", "free"], "m/s", 'prescribed velocity per component, "free" = '
                                       'unconstrained', vector3_or_free, key="bc.velocity", kind=list)
    tool_rpm: jax.Array = parameter(3000.0, "1/min", "spindle speed, right-handed about the axis", key="tool.rpm")
    tool_feed: jax.Array = parameter(100.0e-3 / 60.0, "m/s", "plunge speed along -axis (100 mm/min = 1.667e-3 m/s)",
                                     key="tool.feed")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RunParams:
    """The declared parameters of a run (pytree): material, motion, wall, contact (None without a
    tool), failure (None without kernel updates or bond failure), fem (``hexahedron.HexParams``,
    None without fem parts)."""

    material: object
    motion: MotionParams
    wall: WallParams
    contact: ContactParams | None = None
    failure: FailureParams | None = None
    fem: HexParams | None = None


# group of RunParams -> (its class, the scene section of its keys; None: the keys are dotted)
GROUPS = {"motion": (MotionParams, None), "wall": (WallParams, "wall"), "contact": (ContactParams, "tool"),
          "failure": (FailureParams, "spg"), "fem": (HexParams, "fem")}


def scene_fields(material_model: str) -> dict[str, tuple[str, str, Field]]:
    """{scene key "section.field": (RunParams group, pytree field name, Field)} of every declared
    run parameter of a scene whose material model is ``material_model``."""
    out = {f"material.{key}": ("material", name, f) for key, (name, f) in declared(MATERIAL_CLASSES[material_model]).items()}
    for group, (cls, section) in GROUPS.items():
        for key, (name, f) in declared(cls).items():
            out[key if section is None else f"{section}.{key}"] = (group, name, f)
    return out


def scalar_names(scene: dict) -> list[str]:
    """The scalar names of a validated scene's run parameters (module docstring): scalars, the
    three axes of a vector, and the prescribed (not free) components of each bc entry; those of
    the fem parts, the wall and the tool (its contact, spin and feed) only where the scene has
    them."""
    out = []
    has_fem = any(g["section"] == "fem" or g.get("fem_cells") for g in [scene["geometry"], *scene.get("part", [])])
    absent = {"fem": not has_fem, "wall": not scene["wall"]["enabled"], "contact": not scene["tool"]["enabled"]}
    for name, (group, _, f) in scene_fields(scene["material"]["model"]).items():
        if absent.get(group) or (name.startswith("tool.") and not scene["tool"]["enabled"]):
            continue
        if name == "bc.velocity":
            out += [f"bc.{i}.velocity.{a}" for i, bc in enumerate(scene["bc"]) for a, v in zip(AXES, bc["velocity"])
                    if v != "free"]
        elif f.kind is list:
            out += [f"{name}.{a}" for a in AXES]
        else:
            out.append(name)
    materials = [n for n in out if n.startswith("material.")]
    for i, p in enumerate(scene.get("part", [])):
        if p.get("material"):
            out += [f"part.{i}.{n}" for n in materials]
    return out


def material_part(name: str) -> int | None:
    """The part index I of a name part.I.material.FIELD, else None."""
    bits = name.split(".")
    if len(bits) == 4 and bits[0] == "part" and bits[1].isdigit() and bits[2] == "material":
        return int(bits[1])
    return None


def locate(name: str, material_model: str):
    """(group, pytree field, index, Field of the scalar) of a scalar name; index () for a scalar,
    (axis,) for a vector component, (entry, axis) for a bc velocity. KeyError when the name is
    no run parameter."""
    if material_part(name) is not None:  # part.I.material.FIELD: that part's material (``with_values``)
        return locate(name.split(".", 2)[2], material_model)
    fields = scene_fields(material_model)
    parts = name.split(".")
    if len(parts) == 4 and parts[0] == "bc" and parts[1].isdigit() and parts[3] in AXES:
        group, field, f = fields[f"bc.{parts[2]}"]
        return group, field, (int(parts[1]), AXES.index(parts[3])), _component(f, name)
    if name in fields and fields[name][2].kind is not list:
        group, field, f = fields[name]
        return group, field, (), f
    head, _, axis = name.rpartition(".")
    if head in fields and fields[head][2].kind is list and head != "bc.velocity" and axis in AXES:
        group, field, f = fields[head]
        return group, field, (AXES.index(axis),), _component(f, name)
    raise KeyError(name)


def _component(f: Field, name: str) -> Field:
    """The Field of one component of a vector field f."""
    def check(v):
        return None if finite_number(v) else "not a finite number"

    return Field(0.0, f.unit, f"{name.rpartition('.')[2]} component: {f.doc}", float, check)


def with_values(params: RunParams, values: dict, material_model: str, part_materials: tuple = ()) -> RunParams:
    """``params`` with the scalars ``values`` {scalar name: value (traced)} set (``locate``);
    part_materials: the material index of each [[part]] (``scene.part_materials``), for the
    names part.I.material.FIELD."""
    groups = {}
    for name, v in values.items():
        group, field, index, _ = locate(name, material_model)
        tree = groups.get(group, getattr(params, group))
        if tree is None:
            raise KeyError(f"{name}: the run has no {group} parameters")
        old = getattr(tree, field)
        part = material_part(name)
        if group == "material" and jnp.ndim(old) == 1:  # several materials: [M] leaves
            m = 0 if part is None else (part_materials[part] if part < len(part_materials) else 0)
            if part is not None and m == 0:
                raise KeyError(f"{name}: part {part} has no material of its own (part.{part}.material)")
            index = (m,) + index
        elif part is not None:
            raise KeyError(f"{name}: the run has one material; part {part} has none of its own")
        new = jnp.asarray(v, old.dtype) if not index else old.at[index].set(v)
        groups[group] = dataclasses.replace(tree, **{field: new})
    return dataclasses.replace(params, **groups)
