"""Scenes: the TOML schema, its defaults (LS-DYNA names and defaults where they exist), validation
with clear errors, presets and ``--set`` overrides.

A scene file has the sections below; ``describe()`` prints every field with unit and default.
Built-in scenes live in ``spg_jax/scenes/*.toml`` and are found by name. Keys never carry units;
the unit of every field is in the schema (SI throughout).
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from .contact.tool import ContactParams
from .contact.wall import WallParams
from .fields import Field, declared, in_range, one_of, positive, non_negative, time_curve, vector3
from .hexahedron import HOURGLASS_METHODS, HexParams
from .kernel_update import FailureParams
from .materials.johnson_cook import JohnsonCookParams
from .parameters import MotionParams


class SceneError(ValueError):
    """A scene that cannot be run: the message names the field, the value and what is allowed."""


_above_one = in_range(1.0, lo_open=True)


def _support_size(v):
    """spg.DX, DY, DZ: must exceed one nodal spacing. At 1.0 every window ends exactly at the
    nearest lattice neighbours, where it is zero: no particle has a neighbour and the moment
    matrix of the reproducing kernel is singular everywhere."""
    msg = _above_one(v)
    return msg and (msg + ": a support of one nodal spacing ends exactly at the nearest neighbours, where the "
                    "kernel is zero, so no particle has a neighbour and the reproducing-kernel moment matrix is "
                    "singular; use a value > 1.0 (LS-DYNA recommends 1.4-1.8)")


GEOMETRY = {
    "section": Field("spg", "-", "spg (SPG particles at the mesh nodes) | fem (8-node hexahedral finite elements, one-point integration with hourglass control, settings in [fem]; a box, a cylinder or a hexahedral mesh)", str, one_of("spg", "fem")),
    "fem_cells": Field({}, "-", "section spg: the cells whose centroid lies in this set (as for bc, e.g. {cylinder = {axis = \"z\", center = [0, 0], r_min = 3.5e-3}}) are hexahedral finite elements, a part named NAME_fem sharing the nodes with the SPG rest; {} = none", dict),
    "shape": Field("box", "-", "box | cylinder | mesh", str, one_of("box", "cylinder", "mesh")),
    "lo": Field([0.0, 0.0, 0.0], "m", "box: lower corner", list, vector3),
    "hi": Field([0.01, 0.01, 0.01], "m", "box: upper corner", list, vector3),
    "spacing": Field(1.0e-3, "m", "box/cylinder: nodal spacing of the hexahedral lattice", float, positive),
    "radius": Field(1.0e-3, "m", "cylinder: radius", float, positive),
    "length": Field(1.0e-2, "m", "cylinder: length along its axis", float, positive),
    "axis": Field("z", "-", "cylinder: axis direction", str, one_of("x", "y", "z")),
    "base": Field([0.0, 0.0, 0.0], "m", "cylinder: centre of its first end face", list, vector3),
    "axis_node": Field(False, "-", "cylinder: a line of particles on the axis (the O-grid's central block gets an even cell count), e.g. for a tool entering on the axis", bool),
    "curved_volume": Field(False, "-", "cylinder: give the rim particles the volume between the O-grid's inscribed polygon and the circle (particles.curved_rim_volumes), so they carry the cylinder's mass rho pi R^2 L; off: the polygon's, short by about (2 pi / n)^2 / 6 for n rim nodes (2.5 % at the Taylor bar's 1.07 mm, 0.34 % at 0.4 mm)", bool),
    "fine_radius": Field(0.0, "m", "cylinder: 0 = uniform section; else the section has the spacing inside this radius and rings whose in-plane spacing grows in proportion to r out to the radius (the axial spacing is kept)", float, non_negative),
    "path": Field("", "-", "mesh: a solid mesh meshio reads (hexahedra/tetrahedra); relative to the scene file", str),
    "scale": Field(1.0, "-", "mesh: factor applied to the mesh coordinates (e.g. 1e-3 for a mesh in mm)", float, positive),
    "jitter": Field(0.0, "-", "random perturbation of interior particles, fraction of the spacing", float, in_range(0.0, 0.45)),
}

MATERIAL = {
    "model": Field("elastic", "-", "elastic | johnson_cook", str, one_of("elastic", "johnson_cook")),
    "library": Field("", "-", "named parameter set of the material library (fields below override it)", str),
    **{k: f for k, (_, f) in declared(JohnsonCookParams).items()},  # the elastic ones first
    "heating": Field(False, "-", "adiabatic heating on/off (off: no temperature is carried)", bool),
    "return_mapping": Field("newton", "-", "newton (LS-DYNA IT=1) | linearized (IT=0)", str, one_of("newton", "linearized")),
}

# further bodies of the scene, each with every geometry field; parts that touch share the nodes
# on their interface (spg_jax.parts)
PART = {
    "name": Field("part", "-", "part name, unique; sets select its nodes with {part = \"NAME\"} (the first body, [geometry], is \"body\")", str),
    **GEOMETRY,
    "material": Field({}, "-", "the part's own material: material fields (as in [material], its model) that replace the scene's, e.g. {E = 7.0e10, density = 2700.0}; the fields it leaves out are the scene's, or with library = \"NAME\" that set's; {} = the scene's [material]. Run parameters part.I.material.FIELD (I the part's index); model, heating and return_mapping are the scene's", dict),
}

# material fields that hold for the whole scene (a part's own material cannot change them)
SCENE_WIDE_MATERIAL = ("heating", "return_mapping")

FEM = {
    "IHQ": Field(4, "-", "hourglass control of the hexahedra (LS-DYNA IHQ): 4 = Flanagan-Belytschko stiffness form (a force that accumulates with the hourglass displacement, rotated with the element); 1, 2, 3 = viscous form (a force a_h = QM rho c V^(2/3) / 4 times the hourglass rate; the three coincide here: Flanagan-Belytschko vectors of the exact uniform gradient)", int, one_of(*HOURGLASS_METHODS)),
    **{k: f for k, (_, f) in declared(HexParams).items()},
    "hourglass_plastic": Field("shared_yield", "-", "the hexahedra's hourglass force (stiffness form, IHQ 4) in plastic flow: shared_yield (its equivalent shear stress shares the element's yield surface, as spg.plastic_stabilization = shared_yield) | elastic (the elastic moduli throughout, LS-DYNA's IHQ 4; it stiffens plastic flow: the Taylor bar's face spreads to 4.9 mm instead of 7.0-7.35 at QM 0.1)", str, one_of("shared_yield", "elastic")),
    "merge_tolerance": Field(1.0e-3, "-", "nodes of different parts closer than this fraction of the smaller spacing are merged into one shared node", float, in_range(0.0, 0.5, True)),
}

SPG = {
    "DX": Field(1.6, "-", "normalized support size along x (support / nodal spacing), > 1.0; setup also refuses supports that leave most particles without a linear basis", float, _support_size),
    "DY": Field(1.6, "-", "normalized support size along y, > 1.0", float, _support_size),
    "DZ": Field(1.6, "-", "normalized support size along z, > 1.0", float, _support_size),
    "ISPLINE": Field(0, "-", "0 cubic spline cubical support, 1 quadratic spline cubical, 2 cubic spline spherical", int, one_of(0, 1, 2)),
    "KERNEL": Field(0, "-", "kernel update scheme: 0 updated Lagrangian (new search in the current positions, fixed supports), 1 Eulerian (as 0, supports follow the nodal volume), 2 pseudo-Lagrangian (initial neighbours, functions re-evaluated at the current positions)", int, one_of(0, 1, 2)),
    "SMSTEP": Field(0, "-", "steps between kernel updates and bond-failure checks; 0 = LS-DYNA default (15 for KERNEL 0, 5 for 1, 30 for 2)", int, in_range(0)),
    "total_lagrangian": Field(False, "-", "keep the initial kernel for the whole run (no kernel updates; bonds are still checked every SMSTEP steps)", bool),
    "IDAM": Field(1, "-", "bond-failure quantity: 1 effective plastic strain, 3 maximum shear strain (eps1 - eps3)/2", int, one_of(1, 3)),
    "FS": declared(FailureParams)["FS"][1],
    "failure_band": declared(FailureParams)["failure_band"][1],
    "STRETCH": declared(FailureParams)["STRETCH"][1],
    "failure_thermal": declared(FailureParams)["failure_thermal"][1],
    "plastic_stabilization": Field("tangent", "-", "the stabilization in Johnson-Cook plastic flow: tangent = stiffness scaled by the J2 tangent H / (3G + H) (soft: particles can slide past their neighbours in large plastic flow); shared_yield = elastic stiffness, its equivalent shear stress |q| / sqrt(V kappa_geo) shares the particle's yield surface and is returned with the stress (docs/benchmarks.md, Taylor bar)", str, one_of("tangent", "shared_yield")),
    "capacity_headroom": Field(1.5, "-", "neighbour-array capacity over the initial widest row when the kernel is rebuilt in the loop (overflow regrows it)", float, in_range(1.0)),
}

TIME = {
    "end_time": Field(1.0e-5, "s", "simulated duration", float, positive),
    "dt": Field(0.0, "s", "time step; 0 = safety x critical step; larger than the critical step is refused", float, non_negative),
    "safety": Field(0.9, "-", "time-step safety factor (LS-DYNA TSSFAC)", float, in_range(0.0, 1.0, True)),
    "dt_method": Field("lanczos", "-", "critical-step bound, never above the stable step: lanczos (converged Lanczos estimate with a 1 % margin on omega^2, 0.5 % on the step; fails with probability < 1e-6 over its random start) | gerschgorin (rigorous, 35-50 % of the stable step)", str, one_of("lanczos", "gerschgorin")),
    "adaptive": Field(False, "-", "shrink the step as the current configuration compresses (step x smallest stretch of F relative to the kernel reference) and stop exactly at end_time; always on when the kernel is rebuilt in the loop (kernel updates or bond failure), where the step also follows the stiffening of the rebuilt kernel", bool),
    "mass_scaling_dt": Field(0.0, "s", "target step for mass scaling (mass is added to the particles whose critical step is below it, as LS-DYNA DT2MS); 0 = off", float, non_negative),
    "time_scale": Field(1.0, "-", "process speed-up: prescribed velocities (tool rpm and feed, bc and initial velocities) are multiplied and prescribed times (end_time, bc ramp/stop) divided by this factor, so a process runs in 1/time_scale of its duration; feed per revolution is kept; end_time and the history's time_s stay in physical time", float, in_range(1.0)),
    "rate_physical": Field(True, "-", "with time_scale > 1: evaluate the Johnson-Cook rate term at the physical strain rate (model rate / time_scale) instead of the sped-up one", bool),
}

INITIAL = {
    "velocity": declared(MotionParams)["initial.velocity"][1],
}

BC = {
    "name": Field("bc", "-", "label used in messages and probes", str),
    "set": Field({}, "-", "particle set: {all=true} | {box=[[x0,y0,z0],[x1,y1,z1]]} | {plane={axis, value}} | {cylinder={axis, center, r_min, r_max}} | {indices=[...]} | {node_set=\"NAME\"} | {part=ID} (the last two: sets of a mesh file, point data node_set:NAME / part:ID, as spg-jax import writes them) | {part=\"NAME\"} (the nodes of a scene part: \"body\" or a [[part]] name)", dict),
    "velocity": declared(MotionParams)["bc.velocity"][1],
    "fixed": Field([], "-", 'components held at zero velocity, e.g. ["x", "z"]', list),
    "ramp": Field(0.0, "s", "linear ramp time of the prescribed velocity (0 = step)", float, non_negative),
    "stop": Field(math.inf, "s", "time after which the prescribed velocity is zero (prescribed displacement = velocity x stop)", float, in_range(0.0, lo_open=True, finite=False)),
    "curve": Field([], "-", "velocity history [[t, factor], ...] (t in s of physical time): the prescribed velocity at t is velocity x factor (x the ramp, until stop), linear between the points, constant beyond the ends (LS-DYNA's *DEFINE_CURVE with SF = velocity); [] = factor 1", list, time_curve),
}

PROBE = {
    "name": Field("probe", "-", "history column name (choose one that carries its unit, e.g. v_mid_m_s)", str),
    "set": Field({}, "-", "particle set (as for bc)", dict),
    "quantity": Field("velocity", "-", "velocity (m/s) | displacement (m) | position (m) | radial (m, distance from the coordinate axis given as component) | stress (Pa) | pressure (Pa, -trace(sigma)/3, positive in compression; component unused) | reaction_force (N) | temperature (K, component unused; needs thermal.enabled or material.heating)", str, one_of("velocity", "displacement", "position", "radial", "stress", "pressure", "reaction_force", "temperature")),
    "component": Field("x", "-", "x|y|z, or for stress xx|yy|zz|xy|yz|zx", str, one_of("x", "y", "z", "xx", "yy", "zz", "xy", "yz", "zx")),
    "reduce": Field("", "-", "mean | max | min | sum over the set ('' = sum for reaction_force, else mean)", str, one_of("", "mean", "max", "min", "sum")),
}

WALL = {
    "enabled": Field(False, "-", "rigid planar wall, frictionless (method: penalty or kinematic)", bool),
    "point": Field([0.0, 0.0, 0.0], "m", "a point on the wall", list, vector3),
    "normal": Field([0.0, 0.0, 1.0], "-", "wall normal, pointing into the half-space of the body (normalized on use)", list, vector3),
    "method": Field("penalty", "-", "penalty (spring k = alpha m / dt^2 with damping) | kinematic (velocity constraint, like LS-DYNA *RIGIDWALL_PLANAR: a particle is stopped on the wall, no penetration; alpha and damping unused)", str, one_of("penalty", "kinematic")),
    **{k: f for k, (_, f) in declared(WallParams).items()},
}

TOOL = {
    "enabled": Field(False, "-", "rigid moving tool with penalty contact and Coulomb friction (spg_jax.contact.tool)", bool),
    "shape": Field("drill", "-", "drill (parametric friction drill of revolution) | mesh (closed triangle surface meshio reads)", str, one_of("drill", "mesh")),
    "path": Field("", "-", "mesh: triangle surface file (STL, OBJ, ...) in the tool frame (axis +z, tip at the origin); relative to the scene file", str),
    "scale": Field(1.0, "-", "mesh: factor applied to the mesh coordinates", float, positive),
    "margin": Field(5.0e-4, "m", "mesh: contact is evaluated within this distance of the surface", float, positive),
    "tip_angle_deg": Field(90.0, "deg", "drill: included angle of the tip cone", float, in_range(0.0, 180.0, True, True)),
    "tip_diameter": Field(2.0e-3, "m", "drill: diameter where the tip cone meets the forming cone (assumption)", float, positive),
    "forming_length": Field(4.0e-3, "m", "drill: axial length of the forming cone (assumption)", float, positive),
    "cylinder_diameter": Field(5.3e-3, "m", "drill: diameter of the cylindrical region (M6 class)", float, positive),
    "cylinder_length": Field(6.0e-3, "m", "drill: axial length of the cylindrical region (assumption)", float, positive),
    "shoulder_diameter": Field(10.0e-3, "m", "drill: diameter of the shoulder collar (assumption)", float, positive),
    "shoulder_length": Field(4.0e-3, "m", "drill: axial height of the collar (assumption)", float, positive),
    "origin": Field([0.0, 0.0, 0.0], "m", "tool tip (tool-frame origin) at t = 0", list, vector3),
    "axis": Field([0.0, 0.0, 1.0], "-", "spindle axis from the tip into the tool body; the feed moves the tool along -axis", list, vector3),
    "rpm": declared(MotionParams)["tool.rpm"][1],
    "feed": declared(MotionParams)["tool.feed"][1],
    "rpm_curve": Field([], "-", "spindle-speed history [[t, factor], ...] (t in s of physical time): the speed at t is tool.rpm x factor, linear between the points, constant beyond the ends (LS-DYNA's *DEFINE_CURVE with SF = tool.rpm); [] = tool.rpm throughout", list, time_curve),
    "feed_curve": Field([], "-", "feed history [[t, factor], ...] (t in s of physical time): the feed at t is tool.feed x factor, as rpm_curve; the travel is its exact integral; [] = tool.feed throughout", list, time_curve),
    "alpha": declared(ContactParams)["alpha"][1],
    "damping": declared(ContactParams)["damping"][1],
    "FS": declared(ContactParams)["FS"][1],
    "FD": declared(ContactParams)["FD"][1],
    "DC": declared(ContactParams)["DC"][1],
    "v_eps": declared(ContactParams)["v_eps"][1],
    "heat_partition": declared(ContactParams)["heat_partition"][1],
    "VC": declared(ContactParams)["VC"][1],
    "filter_window": Field(1.0e-4, "m", "filtered thrust and torque: centred moving average over this much tool travel (0.1 mm = 3 revolutions at 0.033 mm/rev); 0 = no filtered columns", float, non_negative),
}

OUTPUT = {
    "frames": Field(10, "-", "number of ParaView frames after the initial one, at equal intervals of physical time, each written at the first chunk boundary at or past its time (0 = initial and final only; a chunk_steps longer than an interval writes fewer)", int, in_range(0)),
    "chunk_steps": Field(0, "-", "steps per jitted chunk between host checks (0 = automatic)", int, in_range(0)),
    "energy_tolerance": Field(0.05, "-", "stop when |energy balance error| exceeds this fraction of the energy scale", float, positive),
    "precision": Field("f64", "-", "f32 | f64", str, one_of("f32", "f64")),
    "checkpoint_chunks": Field(10, "-", "write a checkpoint of the state every this many chunks, so that `spg-jax run --resume DIR` can continue a run stopped hard (0 = only when interrupted by SIGINT / SIGTERM)", int, in_range(0)),
    "d3plot": Field(False, "-", "also write LS-PrePost's d3plot at the frame times (the particles' mesh as solid elements; coordinates, velocities, element-mean stress and effective plastic strain, SI units; spg_jax.d3plot); needs lasso-python: pip install \"spg-jax[lsdyna]\"", bool),
    "kinetic_warning": Field(0.1, "-", "with time or mass scaling: warn when the kinetic energy exceeds this fraction of the internal energy (the run is no longer quasi-static: the scaling is too aggressive)", float, positive),
}

THERMAL = {
    "enabled": Field(False, "-", "temperature field with heat conduction (conductivity material.conductivity, heat capacity material.density x material.cp), plastic heating (material.taylor_quinney), the workpiece's share tool.heat_partition of the friction work, and [[thermal_bc]] conditions (spg_jax.thermal; faces without one are insulated); needs material.model = johnson_cook, whose thermal softening sees the temperature. Off: no conduction (material.heating alone heats adiabatically)", bool),
    "initial_temperature": Field(0.0, "K", "temperature of every particle at t = 0; 0 = material.T_room", float, non_negative),
    "substeps": Field(0, "-", "conduction sub-steps per conduction, over its physical time; 0 = automatic: a mechanical step whose physical time time_scale x dt exceeds 0.5 of the conduction's stable step (set-up estimate) is split into the fewest sub-steps below it", int, in_range(0)),
    "interval": Field(0, "-", "mechanical steps per conduction (the heat sources enter every step); 0 = automatic: the most steps whose physical time stays below 0.5 of the conduction's stable step (1 when sub-steps are needed). A plan that leaves a conduction step above the stable step is refused", int, in_range(0)),
}

THERMAL_BC = {
    "name": Field("thermal_bc", "-", "label used in messages", str),
    "set": Field({}, "-", "particle set (as for bc)", dict),
    "kind": Field("temperature", "-", "temperature (the set's temperature is held at `temperature`) | convection (heat flow h A (temperature - T) out of the set's particles, A their share of the body's surface)", str, one_of("temperature", "convection")),
    "temperature": Field(0.0, "K", "held temperature, or the ambient temperature of convection; 0 = material.T_room", float, non_negative),
    "h": Field(0.0, "W/(m^2 K)", "convection: heat transfer coefficient (> 0)", float, non_negative),
}

SECTIONS = {
    "geometry": GEOMETRY, "material": MATERIAL, "spg": SPG, "time": TIME, "initial": INITIAL, "wall": WALL,
    "tool": TOOL, "thermal": THERMAL, "output": OUTPUT, "fem": FEM,
}
LISTS = {"bc": BC, "probe": PROBE, "thermal_bc": THERMAL_BC, "part": PART}
TOP = {
    "name": Field("scene", "-", "scene name", str),
    "description": Field("", "-", "what the scene shows", str),
    "analysis": Field("", "-", "built-in post-processing of the results: '' | bar_wave | taylor_bar | drilling | notched_tension | conduction", str, one_of("", "bar_wave", "taylor_bar", "drilling", "notched_tension", "conduction")),
}


def _check_value(where: str, f: Field, v):
    if f.kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if f.kind is float and isinstance(v, str) and v.lower() in ("inf", "+inf"):
        v = math.inf
    kinds = f.kind if isinstance(f.kind, tuple) else (f.kind,)
    if not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds):
        raise SceneError(f"{where} = {v!r} has the wrong type: expected {'/'.join(k.__name__ for k in kinds)} ({f.doc}; unit {f.unit})")
    if f.check is not None:
        msg = f.check(v)
        if msg:
            raise SceneError(f"{where} = {v!r} is {msg} ({f.doc}; unit {f.unit})")
    return v


def _fill(where: str, schema: dict, given: dict) -> dict:
    if not isinstance(given, dict):
        raise SceneError(f"{where} must be a table, got {given!r}")
    unknown = sorted(set(given) - set(schema))
    if unknown:
        raise SceneError(f"unknown key {where}.{unknown[0]}; allowed keys: {sorted(schema)}")
    out = {}
    for key, f in schema.items():
        v = given.get(key, copy.deepcopy(f.default))
        out[key] = _check_value(f"{where}.{key}", f, v)
    return out


def _with_library(given, where="material"):
    """material table with the fields of its named library set (material.library) filled in
    underneath the fields the scene gives."""
    if not isinstance(given, dict) or not given.get("library"):
        return given
    from .materials.library import list_materials, load_material

    name = given["library"]
    if not isinstance(name, str) or name not in list_materials():
        raise SceneError(f"{where}.library = {name!r} is not a named material set; available: {list_materials()}")
    base = {k: v for k, v in load_material(name).items() if k in MATERIAL}
    return {**base, **given}


# particles a generated lattice must have across each body dimension: one particle layer has no
# linear reproducing-kernel basis (its moment matrix is singular across the layer)
MIN_PARTICLES_ACROSS = 2


def _check_spacing_fits(g: dict) -> None:
    """SceneError when geometry.spacing exceeds a dimension of a box or cylinder: the lattice
    would round it up to one cell of the body's size instead of the spacing asked for."""
    h = g["spacing"]
    if g["shape"] == "box":
        dims = [(f"the box side along {'xyz'[c]} (hi - lo)", g["hi"][c] - g["lo"][c]) for c in range(3)]
    elif g["shape"] == "cylinder":
        dims = [("the cylinder length (geometry.length)", g["length"]),
                ("the cylinder diameter (2 x geometry.radius)", 2.0 * g["radius"])]
        if g["fine_radius"] > 0:
            dims.append(("the fine section's diameter (2 x geometry.fine_radius)", 2.0 * g["fine_radius"]))
    else:
        return
    what, size = min(dims, key=lambda d: d[1])
    if size < h * (1.0 - 1e-9):
        raise SceneError(
            f"geometry.spacing = {h:g} m is larger than {what} = {size:g} m: the lattice needs at least "
            f"{MIN_PARTICLES_ACROSS} particles across every dimension (a layer one particle thick has no "
            f"linear basis), so the spacing must not exceed the smallest body dimension; use "
            f"geometry.spacing <= {size:g} m (a few particles across is better) or a larger body")


def _check_geometry(where: str, g: dict) -> None:
    """SceneError for a geometry table (``[geometry]`` or a ``[[part]]``) that cannot be built."""
    if g["shape"] == "box" and any(h <= l for l, h in zip(g["lo"], g["hi"])):
        raise SceneError(f"{where}.hi = {g['hi']} must exceed {where}.lo = {g['lo']} in every component")
    if g["shape"] == "cylinder" and g["fine_radius"] >= g["radius"]:
        raise SceneError(f"{where}.fine_radius = {g['fine_radius']} m must be below {where}.radius = {g['radius']} m "
                         "(0 = a uniform section)")
    try:
        _check_spacing_fits(g)
    except SceneError as e:
        raise SceneError(str(e).replace("geometry.", f"{where}.")) from None
    if g["shape"] == "mesh" and not g["path"]:
        raise SceneError(f"{where}.path is empty: shape = 'mesh' needs a mesh file")
    if g["fem_cells"] and g["section"] != "spg":
        raise SceneError(f"{where}.fem_cells splits an SPG body; {where}.section = {g['section']!r} is all "
                         "finite elements already")
    if g["section"] == "fem" and (g["jitter"] > 0 or g["curved_volume"]):
        what = "jitter" if g["jitter"] > 0 else "curved_volume"
        raise SceneError(f"{where}.{what} is for SPG particles; a fem part's nodes are its elements' corners "
                         f"(section = 'fem'): leave {where}.{what} at its default")


def part_material(scene: dict, i: int) -> dict:
    """The whole material table of [[part]] i's own material (validated): [material] with the
    part's fields in place (or, with its own library set, that set under its fields); model,
    heating and return_mapping are the scene's. SceneError for a field it cannot set."""
    where = f"part.{i}.material"
    given = scene["part"][i]["material"]
    unknown = sorted(set(given) - set(MATERIAL))
    if unknown:
        raise SceneError(f"unknown key {where}.{unknown[0]}; allowed keys: "
                         f"{sorted(k for k in MATERIAL if k not in SCENE_WIDE_MATERIAL)}")
    model = scene["material"]["model"]
    if given.get("model", model) != model:
        raise SceneError(f"{where}.model = {given['model']!r}: every part has the scene's material model "
                         f"(material.model = {model!r}); give the part its own values of that model's fields")
    for key in SCENE_WIDE_MATERIAL:
        if key in given:
            raise SceneError(f"{where}.{key} is a setting of the whole scene: set material.{key} instead")
    options = {k: scene["material"][k] for k in ("model", *SCENE_WIDE_MATERIAL)}
    base = _with_library({**options, **given}, where) if given.get("library") else {**scene["material"], **given}
    return _fill(where, MATERIAL, {**base, **options})


def material_tables(scene: dict) -> list[dict]:
    """The scene's materials in order: [material] (material 0), then the own material of each
    [[part]] that gives one, in part order (``part_material``)."""
    return [scene["material"]] + [part_material(scene, i) for i, p in enumerate(scene["part"]) if p["material"]]


def part_materials(scene: dict) -> tuple[int, ...]:
    """The material index (into ``material_tables``) of each [[part]]: 0 for a part with the
    scene's [material], else its own."""
    out, own = [], 0
    for p in scene["part"]:
        own += bool(p["material"])
        out.append(own if p["material"] else 0)
    return tuple(out)


def _check_fem(out: dict) -> None:
    """SceneError for what the fem parts do not support yet, or need."""
    bodies = [out["geometry"]] + out["part"]
    if not any(g["section"] == "fem" or g["fem_cells"] for g in bodies):
        return
    if out["fem"]["EFFEPS"] > 0 and out["material"]["model"] != "johnson_cook":
        raise SceneError(f"fem.EFFEPS = {out['fem']['EFFEPS']:g} erodes on the effective plastic strain: it needs "
                         f"material.model = 'johnson_cook', got {out['material']['model']!r}")


def validate(raw: dict) -> dict:
    """Fill defaults and check every field; returns a new plain dict. Raises SceneError."""
    allowed = set(SECTIONS) | set(LISTS) | set(TOP) | {"preset"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise SceneError(f"unknown key {unknown[0]!r}; allowed top-level keys: {sorted(allowed)}")
    out = {k: _check_value(k, f, raw.get(k, f.default)) for k, f in TOP.items()}
    for sec, schema in SECTIONS.items():
        given = raw.get(sec, {})
        if sec == "material":
            given = _with_library(given)
        out[sec] = _fill(sec, schema, given)
    for sec, schema in LISTS.items():
        items = raw.get(sec, [])
        if not isinstance(items, list):
            raise SceneError(f"{sec} must be an array of tables ([[{sec}]]), got {items!r}")
        out[sec] = [_fill(f"{sec}.{i}", schema, item) for i, item in enumerate(items)]
    for i, bc in enumerate(out["bc"]):
        bad = [c for c in bc["fixed"] if c not in ("x", "y", "z")]
        if bad:
            raise SceneError(f"bc.{i}.fixed = {bc['fixed']!r}: components must be among 'x', 'y', 'z'")
        if not bc["set"]:
            raise SceneError(f"bc.{i}.set is empty: give a particle set, e.g. {{plane = {{axis = 'x', value = 0.0}}}}")
        if bc["curve"] and all(v == "free" for v in bc["velocity"]):
            raise SceneError(f"bc.{i}.curve shapes a prescribed velocity, but bc.{i}.velocity prescribes none "
                             f"({bc['velocity']}); give the velocity it scales, or drop the curve")
    for i, p in enumerate(out["probe"]):
        if not p["set"] and p["quantity"] != "reaction_force":
            raise SceneError(f"probe.{i}.set is empty: give a particle set")
        if p["quantity"] == "temperature" and not (out["thermal"]["enabled"] or out["material"]["heating"]):
            raise SceneError(f"probe.{i} ({p['name']}): a temperature probe needs a temperature field "
                             "(thermal.enabled = true, or material.heating = true)")
        if p["quantity"] != "stress" and len(p["component"]) != 1:
            raise SceneError(f"probe.{i}.component = {p['component']!r}: use x, y or z for {p['quantity']}")
        if p["quantity"] == "stress" and len(p["component"]) != 2:
            raise SceneError(f"probe.{i}.component = {p['component']!r}: use xx, yy, zz, xy, yz or zx for stress")
    for i, tb in enumerate(out["thermal_bc"]):
        if not tb["set"]:
            raise SceneError(f"thermal_bc.{i}.set is empty: give a particle set, e.g. {{plane = {{axis = 'z', value = 0.0}}}}")
        if tb["kind"] == "convection" and not tb["h"] > 0:
            raise SceneError(f"thermal_bc.{i}.h = {tb['h']!r}: convection needs a heat transfer coefficient h > 0 "
                             "(W/(m^2 K))")
    if (out["thermal"]["enabled"] or out["thermal_bc"]) and out["material"]["model"] != "johnson_cook":
        what = "thermal.enabled = true" if out["thermal"]["enabled"] else "[[thermal_bc]]"
        raise SceneError(f"{what} needs material.model = 'johnson_cook' (its cp is the heat capacity and its "
                         f"thermal softening sees the temperature); got {out['material']['model']!r}")
    if out["thermal_bc"] and not out["thermal"]["enabled"]:
        raise SceneError("[[thermal_bc]] given but thermal.enabled = false: enable the thermal field")
    w = out["wall"]
    if w["enabled"]:
        if sum(c * c for c in w["normal"]) == 0.0:
            raise SceneError(f"wall.normal = {w['normal']} is the zero vector")
        if w["method"] == "penalty" and (2 * out["time"]["safety"]) ** 2 + w["alpha"] >= 4.0:
            raise SceneError(
                f"wall.alpha = {w['alpha']} with time.safety = {out['time']['safety']} is unstable: "
                f"need (2 safety)^2 + alpha < 4"
            )
    for where, g in [("geometry", out["geometry"])] + [(f"part.{i}", p) for i, p in enumerate(out["part"])]:
        _check_geometry(where, g)
    names = ["body"] + [p["name"] for p in out["part"]]
    if len(set(names)) != len(names):
        raise SceneError(f"part names must be unique and not 'body' (the [geometry] body): got {names[1:]}")
    _check_fem(out)
    material_tables(out)  # every part's own material is a valid table
    presets = raw.get("preset", {})
    if not isinstance(presets, dict) or not all(isinstance(v, dict) for v in presets.values()):
        raise SceneError(f"preset = {presets!r}: presets must be named tables, e.g. [preset.quick] with time.end_time = 1e-6")
    out["preset"] = presets
    return out


def parse_override(item: str) -> tuple[str, Any]:
    """'a.b=value' -> ('a.b', value) with value parsed as a TOML literal (else kept as a string)."""
    if "=" not in item:
        raise SceneError(f"--set {item!r}: expected key=value, e.g. material.E=2.0e11")
    key, text = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise SceneError(f"--set {item!r}: the key {key!r} is not a dotted field name, e.g. material.E=2.0e11")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
        try:  # numbers TOML spells differently: .5, 5., 1.e-3
            value = float(value) if value[:1] in "0123456789.+-" and value else value
        except ValueError:
            pass
    return key, value


def apply_override(raw: dict, key: str, value) -> None:
    """Set a dotted key in the raw scene dict (list items by index: bc.0.velocity)."""
    parts = key.split(".")
    node = raw

    def index(i: int) -> int:
        try:
            k = int(parts[i])
            if not 0 <= k < len(node):
                raise IndexError
            return k
        except (ValueError, IndexError):
            raise SceneError(
                f"--set {key}: {'.'.join(parts[:i + 1])} is not an existing list item "
                f"({'.'.join(parts[:i]) or 'the scene'} has {len(node)} items, indices 0..{len(node) - 1})"
            ) from None

    for i, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            node = node[index(i)]
            continue
        if not isinstance(node, dict):
            raise SceneError(f"--set {key}: {'.'.join(parts[:i])} = {node!r} is a value, not a table")
        if part not in node:
            if i == 0 and part in LISTS:
                raise SceneError(f"--set {key}: the scene has no {part} list (add a [[{part}]] table to the scene file)")
            node[part] = {}
        node = node[part]
    if isinstance(node, list):
        node[index(len(parts) - 1)] = value
    elif isinstance(node, dict):
        node[parts[-1]] = value
    else:
        raise SceneError(f"--set {key}: {'.'.join(parts[:-1])} = {node!r} is a value, not a table")


def builtin_scene_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("spg_jax.scenes").iterdir() if p.name.endswith(".toml"))


def _parse_toml(text: str, where: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{where} is not valid TOML: {e}") from None


def load_raw(scene: str | Path) -> tuple[dict, Path | None]:
    """Raw TOML dict of a built-in scene name or a file path, and the folder that relative paths
    in it (geometry.path) are taken from (None: the current directory)."""
    path = Path(scene)
    if path.suffix == ".toml" and path.is_file():
        raw = _parse_toml(path.read_text(), f"scene file {str(path)!r}")
        raw.setdefault("name", path.stem)
        return raw, path.parent
    names = builtin_scene_names()
    if str(scene) in names:
        pkg = resources.files("spg_jax.scenes")
        raw = _parse_toml(pkg.joinpath(f"{scene}.toml").read_text(), f"built-in scene {str(scene)!r}")
        return raw, pkg if isinstance(pkg, Path) else None
    if path.suffix == ".toml":
        raise SceneError(f"scene file {str(scene)!r} not found; built-in scenes: {names}")
    raise SceneError(f"scene {str(scene)!r} is neither a .toml file nor a built-in scene; built-in: {names}")


def load_scene(scene: str | Path | dict, overrides: list[str] | dict | None = None, preset: str | None = None) -> dict:
    """Load, apply a preset and overrides, validate. Returns the validated scene dict."""
    if isinstance(scene, dict):
        raw, folder = copy.deepcopy(scene), None
    else:
        raw, folder = load_raw(scene)
    if preset:
        presets = raw.get("preset", {})
        if not isinstance(presets, dict) or preset not in presets:
            available = sorted(presets) if isinstance(presets, dict) else []
            raise SceneError(f"preset {preset!r} not defined by this scene; available: {available}")
        for key, value in flatten_keys(presets[preset]):
            apply_override(raw, key, value)
    items = overrides.items() if isinstance(overrides, dict) else (parse_override(o) for o in (overrides or []))
    for key, value in items:
        apply_override(raw, key, value)
    if "geometry" not in raw:
        raise SceneError(_no_geometry_message(raw, scene))
    out = validate(raw)
    for where, g in [("geometry", out["geometry"])] + [(f"part.{i}", p) for i, p in enumerate(out["part"])]:
        if g["shape"] != "mesh":
            continue
        given = g["path"]
        p = Path(given).expanduser()
        if folder is not None and not p.is_absolute():
            p = folder / p
        if not p.is_file():
            rel = f" (relative to {str(folder)!r})" if folder is not None and not Path(given).is_absolute() else ""
            raise SceneError(f"{where}.path = {given!r}: no such mesh file{rel}")
        if p.stat().st_size == 0:
            raise SceneError(f"{where}.path = {given!r}: the mesh file {str(p)!r} is empty (0 bytes)")
        g["path"] = str(p)
    tool = out["tool"]
    if tool["enabled"] and tool["shape"] == "mesh":
        if not tool["path"]:
            raise SceneError("tool.path is empty: tool.shape = 'mesh' needs a triangle surface file")
        p = Path(tool["path"]).expanduser()
        if folder is not None and not p.is_absolute():
            p = folder / p
        if not p.is_file():
            raise SceneError(f"tool.path = {tool['path']!r}: no such surface file")
        tool["path"] = str(p)
    if tool["enabled"] and sum(c * c for c in tool["axis"]) == 0.0:
        raise SceneError(f"tool.axis = {tool['axis']} is the zero vector")
    return out


MINIMAL_SCENE = (
    'a minimal scene needs a [geometry] table, e.g. [geometry] shape = "box", lo = [0, 0, 0], '
    'hi = [0.01, 0.01, 0.01], spacing = 1e-3 (m; or a cylinder or a mesh file); [material] (default: '
    'elastic, E = 200 GPa), [time] end_time (default 1e-5 s) and [[bc]] tables are optional '
    '(`spg-jax scenes --fields` lists every field)')


def _no_geometry_message(raw: dict, scene) -> str:
    """The SceneError text for a scene without a [geometry] table (nothing to simulate)."""
    what = "the scene" if isinstance(scene, dict) else f"scene file {str(scene)!r}"
    given = sorted(k for k in raw if k not in TOP)
    if not given:
        return f"{what} defines nothing (no tables): {MINIMAL_SCENE}"
    return f"{what} defines no [geometry] table (it has {given}): {MINIMAL_SCENE}"


def scene_digest(scene: dict) -> str:
    """sha256 (hex) of a scene dict's content, independent of key order: what a resumed run or
    fit compares to know it continues the same scene."""
    return hashlib.sha256(json.dumps(scene, sort_keys=True, default=str).encode()).hexdigest()


def flatten_keys(d: dict, prefix: str = ""):
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key.split(".")[0] in SECTIONS:
            yield from flatten_keys(v, key + ".")
        else:
            yield key, v


def describe() -> str:
    """Every scene field with unit, default and meaning (for ``spg-jax scenes --fields``)."""
    lines = ["Units are SI (m, kg, s, Pa, K); [-] = dimensionless or text.", "(top level)"]
    for sec, schema in {"": TOP, **SECTIONS, **{f"[[{k}]]": v for k, v in LISTS.items()}}.items():
        if sec:
            lines.append(f"[{sec}]" if not sec.startswith("[[") else sec)
        for key, f in schema.items():
            default = f"{f.default:g}" if isinstance(f.default, float) else repr(f.default)
            lines.append(f"  {key:16s} default {default:24s} [{f.unit}]  {f.doc}")
    lines.append("[preset.NAME]     overrides applied by --preset NAME, with the dotted keys of --set (e.g. time.end_time = 1e-6)")
    lines.append("A scene needs a [geometry] table. Set-up refuses scenes whose estimated memory exceeds the available "
                 "memory (accelerator, else host); the environment variable SPG_JAX_MEMORY_LIMIT_GB (GiB) sets that limit.")
    return "\n".join(lines)
