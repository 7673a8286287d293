"""From a scene to a ``Problem``: particles, the initial kernel, masses, the time step, boundary
conditions and probes (host side, validated), and the builders of a run's static arrays, its
parameters and its initial state (``make_static``, ``run_params``, ``initial_state``).
"""
from __future__ import annotations

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from . import hexahedron
from . import particles as particles_mod
from . import parts as parts_mod
from . import thermal
from .contact import ContactParams, FrictionDrill, ToolMotion, TriangleSurface, WallParams, swept_candidates
from .integrate import Model, State, Static, init_state
from .kernel_update import (DEFAULT_SMSTEP, NO_FAILURE_FS, TOTAL_LAGRANGIAN, FailureParams, KernelConfig,
                            KernelGeometry, initial_kernel)
from .hexahedron import HexParams
from .parameters import MotionParams, RunParams
from .fields import declared, declared_names
from .materials.johnson_cook import JohnsonCookOptions
from .materials.library import MATERIAL_CLASSES, make_params
from .neighbors import GridSpec, build_neighbors, build_transpose, row_cell_capacity
from .materials import assignment
from .scene import SceneError, load_scene, material_tables, part_materials
from .smoothing import SPGOperators, build_operators, empty_operators, interior_second_moment
from .timestep import critical_step, lanczos_steps, mass_scaling
from .window import support_shape

DTYPES = {"f32": jnp.float32, "f64": jnp.float64}
AXES = {"x": 0, "y": 1, "z": 2}
VOIGT = {"xx": 0, "yy": 1, "zz": 2, "xy": 3, "yz": 4, "zx": 5}
# the scene's material numbers of each model: the declared fields of its parameter pytree
MATERIAL_FIELDS = {model: declared_names(cls) for model, cls in MATERIAL_CLASSES.items()}


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything ``setup`` fixes on the host for one scene.

    scene: validated scene dict; model: static Model; particles: ParticleSet (host arrays);
    ops: SPGOperators; base_mass: [N] kg (density x volume, unscaled);
    added_mass: [N] kg from mass scaling; dt: s (the initial step of an adaptive run);
    dt_critical: s (lower bound of the stable step, without safety; ``timestep.critical_step``); end_time: s of model time; n_steps (fixed-step
    runs: n_steps x dt = end_time; adaptive runs: end_time / dt rounded up, the step count at
    the initial step), chunk_steps; dtype; ctx_arrays: BC and probe arrays; degenerate: count of particles
    on the Shepard fallback; neighbor_capacity: K; kernel_build: the initial kernel's lists
    (for kernel updates and bond failure); dt_thermal_critical: the conduction's stable step
    at the set-up (s of physical time, ``thermal.critical_step``; inf without heat conduction);
    assembly: the scene's parts (``parts.Assembly``: the SPG particles, the hexahedra of the fem
    parts); particles is its merged node set; spg_added_mass: [n_spg] kg, the SPG particles' own
    share of added_mass (with fem parts; at an interface node added_mass adds the elements').
    """

    scene: dict
    model: Model
    particles: object
    ops: SPGOperators
    base_mass: np.ndarray
    added_mass: np.ndarray
    dt: float
    dt_critical: float
    end_time: float
    n_steps: int
    chunk_steps: int
    dtype: object
    ctx_arrays: dict
    degenerate: int
    neighbor_capacity: int
    kernel_build: KernelBuild | None = None
    dt_thermal_critical: float = math.inf
    assembly: parts_mod.Assembly | None = None
    spg_added_mass: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.particles.X.shape[0])

    @property
    def n_elements(self) -> int:
        """The hexahedra of the fem parts."""
        return 0 if self.assembly is None else int(self.assembly.elements.shape[0])


def material_params(scene: dict, dtype):
    """Material parameter pytree (ElasticParams | JohnsonCookParams) of the scene, in dtype:
    scalar leaves with one material, [M] leaves with parts of their own
    (``scene.material_tables``, ``materials.assignment``)."""
    model = scene["material"]["model"]
    out = []
    for i, m in enumerate(material_tables(scene)):
        d = {k: m[k] for k in MATERIAL_FIELDS[model]}
        d["model"] = model
        try:
            out.append(make_params(d, dtype))
        except ValueError as e:
            where = "material" if i == 0 else f"part.{part_materials(scene).index(i)}.material"
            raise SceneError(f"{where}: {e}") from None
    return assignment.stack(out)


def jc_options(scene: dict):
    m = scene["material"]
    if m["model"] != "johnson_cook":
        return None
    return JohnsonCookOptions(return_mapping=m["return_mapping"], heating=m["heating"] or scene["thermal"]["enabled"])


def build_particles(scene: dict):
    """ParticleSet of the scene's first body, [geometry] (host arrays)."""
    return body_particles(scene["geometry"], "geometry")


def build_assembly(scene: dict) -> parts_mod.Assembly:
    """The scene's bodies, [geometry] ("body") and each [[part]], merged (``parts.merge``)."""
    bodies = [("body", scene["geometry"], "geometry")] + [(p["name"], p, f"part.{i}") for i, p in enumerate(scene["part"])]
    g0 = scene["geometry"]
    if len(bodies) == 1 and g0["section"] == "spg" and not g0["fem_cells"]:  # the common case: nothing to merge
        return parts_mod.Assembly.single(build_particles(scene))
    found = []
    materials = (0,) + part_materials(scene)
    for (name, g, where), material in zip(bodies, materials):
        if g["fem_cells"]:  # one mesh, two parts: its cells outside the region SPG, inside finite elements
            found.append(parts_mod.Part(name, "spg", body_particles(g, where, len(found), cells_of="spg"), material))
            found.append(parts_mod.Part(f"{name}_fem", "fem", body_particles(g, where, len(found), cells_of="fem"),
                                        material))
        else:
            found.append(parts_mod.Part(name, g["section"], body_particles(g, where, len(found)), material))
    try:
        return parts_mod.merge(found, scene["fem"]["merge_tolerance"])
    except ValueError as e:
        raise SceneError(f"part: {e}") from None


def body_particles(g: dict, where: str, part: int = 0, cells_of: str = ""):
    """ParticleSet of one geometry table g (``[geometry]`` or a ``[[part]]``, named ``where`` in
    messages), its particles given the part id; cells_of: "" every cell, "spg" or "fem" only the
    cells outside or inside the table's ``fem_cells`` region (the two parts of a body split there;
    ``cell_split``)."""
    point_sets = None  # named node sets: mesh files only
    try:
        if g["shape"] == "box":
            pts, cells = particles_mod.box_mesh(g["lo"], g["hi"], g["spacing"])
        elif g["shape"] == "cylinder":
            pts, cells = particles_mod.cylinder_mesh(g["radius"], g["length"], g["spacing"], g["axis"], g["base"],
                                                     fine_radius=g["fine_radius"] or None, axis_node=g["axis_node"])
        else:
            pts, cells, point_sets = particles_mod.read_mesh_sets(g["path"])
            pts = pts * g["scale"]
        if cells_of:
            inside = cell_split(pts, cells, g["fem_cells"], where)
            cells = {kind: conn[inside[kind] == (cells_of == "fem")] for kind, conn in cells.items()}
            cells = {kind: conn for kind, conn in cells.items() if conn.shape[0]}
        ps = particles_mod.particles_from_mesh(pts, cells, part=part, point_sets=point_sets)
        if g["shape"] == "cylinder" and g["curved_volume"]:
            vol = particles_mod.curved_rim_volumes(ps.X, ps.volume, g["radius"], g["axis"], g["base"])
            ps = dataclasses.replace(ps, volume=vol)
    except ValueError as e:
        raise SceneError(f"{where}: {e}") from None
    if g["jitter"] > 0:
        X = particles_mod.jitter(ps.X, ps.spacing, g["jitter"], seed=0, fixed="boundary")
        ps = dataclasses.replace(ps, X=X)
    return ps


def cell_split(points, cells: dict, region: dict, where: str) -> dict:
    """{cell kind: [E] bool} the cells whose centroid lies in ``region`` (a set as for bc:
    box, cylinder, plane, ...; ``particles.select`` on the centroids). SceneError when the region
    holds every cell or none."""
    kinds = list(cells)
    centroids = np.concatenate([np.asarray(points)[cells[k]].mean(axis=1) for k in kinds])
    try:
        chosen = particles_mod.select(centroids, region)
    except ValueError as e:
        raise SceneError(f"{where}.fem_cells: {e} (among the cell centroids)") from None
    inside = np.zeros(centroids.shape[0], bool)
    inside[chosen] = True
    if inside.all():
        raise SceneError(f"{where}.fem_cells holds every cell: use {where}.section = 'fem' for a body of finite elements")
    out, start = {}, 0
    for k in kinds:
        out[k] = inside[start:start + cells[k].shape[0]]
        start += cells[k].shape[0]
    return out


_build_operators_jit = jax.jit(build_operators, static_argnames=("ispline",))


@dataclasses.dataclass(frozen=True)
class KernelBuild:
    """The initial kernel of a scene: operators and the lists they were built on.

    ops: SPGOperators; idx, mask: [N, K] neighbour lists (K = capacity, ascending over the valid
    slots); grid: the search's GridSpec; cell_capacity: its per-cell capacity;
    transpose_capacity: KT; support: [N, 3] half-widths (m); m_interior: [3] (-).
    """

    ops: SPGOperators
    idx: jax.Array
    mask: jax.Array
    grid: object
    cell_capacity: int
    transpose_capacity: int
    support: np.ndarray
    m_interior: tuple

    @property
    def capacity(self) -> int:
        return int(self.idx.shape[1])


def round_capacity(v: float) -> int:
    """A capacity of at least v, rounded up to a multiple of 8 (at least 8)."""
    return max(8, int(math.ceil(v / 8.0)) * 8)


# Slots of the tool contact's broad phase over the most particles the bounding cylinders hold
# on the undeformed particles during the planned motion (``contact.tool.swept_candidates``):
# the material the tool pushes aside, piles up or compresses may crowd them more (an overflow
# regrows the slots and repeats the chunk).
CONTACT_HEADROOM = 1.5


def contact_capacity(n: int, candidates: float) -> int:
    """The broad phase's slots M for ``candidates`` particles in the tool's bounding cylinders:
    CONTACT_HEADROOM times as many, rounded up to 8; 0 (every particle is evaluated) when that
    is not fewer than the n particles."""
    m = round_capacity(CONTACT_HEADROOM * candidates)
    return 0 if m >= n else m


# The Shepard fallback is meant for isolated particles (free corners, particles that lost their
# bonds); an initial kernel that leaves most particles without a linear basis has no consistent
# strain anywhere (a block at DX = 1.05 carried 2.5 % of the stress of DX = 1.6 under the same
# push) and is refused.
SHEPARD_MAJORITY = 0.5


def check_linear_basis(problem_ops, n: int, spg: dict) -> None:
    """SceneError when more than half of the n particles start on the Shepard fallback."""
    bad = int(np.asarray(problem_ops.degenerate).sum())
    if bad > SHEPARD_MAJORITY * n:
        raise SceneError(
            f"spg.DX, DY, DZ = {spg['DX']:g}, {spg['DY']:g}, {spg['DZ']:g}: {bad} of {n} particles have no "
            f"linear basis in the initial kernel (too few neighbours with weight inside the support; they "
            f"fall back to Shepard functions, which reproduce no strain): the support is too small for this "
            f"particle spacing; raise spg.DX, DY, DZ (LS-DYNA recommends 1.4-1.8)")


def tool_sweep_per_step(scene: dict, dt: float, tool_ctx: dict) -> tuple[float, str]:
    """(distance in m, description) the tool surface moves in one step of dt (s, model time).

    The feed moves every tool along its axis at feed x time_scale. The spin moves the surface of
    a parametric drill not at all (a surface of revolution turning about its own axis stays in
    place: the rim speed is a sliding speed, for the friction), but a triangle surface (``mesh``,
    of any shape) sweeps up to omega r_max, r_max the largest distance of a vertex from the axis.
    """
    t = scene["tool"]
    ts = time_scale(scene)
    curves = tool_curves(scene)
    peak_feed, peak_rpm = float(np.abs(curves["feed"][1]).max()), float(np.abs(curves["rpm"][1]).max())
    feed = abs(t["feed"]) * ts * peak_feed
    what = f"tool.feed = {t['feed']:g} m/s x time.time_scale = {ts:g}"
    if t["feed_curve"]:
        what += f" x the largest |factor| of tool.feed_curve, {peak_feed:g}"
    speed = feed
    if t["shape"] == "mesh":
        v = np.asarray(tool_ctx["tool_geometry"].vertices, float).reshape(-1, 3)
        r_max = float(np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2).max())
        rim = abs(t["rpm"]) * peak_rpm * ts * 2.0 * math.pi / 60.0 * r_max
        speed = feed + rim
        what += (f" plus the rim speed of the mesh tool, tool.rpm = {t['rpm']:g} /min"
                 + (f" x the largest |factor| of tool.rpm_curve, {peak_rpm:g}," if t["rpm_curve"] else "")
                 + f" x time_scale at r = {r_max:.4g} m ({rim:.4g} m/s)")
    return speed * dt, what


def history_table(curve: list, scene: dict) -> tuple[np.ndarray, np.ndarray]:
    """(times [K] s of model time, factors [K]) of a scene history [[t, factor], ...] (t in s of
    physical time; ``fields.time_curve``); a constant factor 1 from t = 0 for [] (none)."""
    table = np.asarray(curve or [[0.0, 1.0]], float).reshape(-1, 2)
    return table[:, 0] / time_scale(scene), table[:, 1]


def tool_curves(scene: dict) -> dict:
    """{"rpm": (times [K] s, factors [K]), "feed": (times [L] s, factors [L])}: the tool's
    spindle-speed and feed histories (``tool.rpm_curve``, ``tool.feed_curve``) in model time
    (``history_table``)."""
    return {name: history_table(scene["tool"][f"{name}_curve"], scene) for name in ("rpm", "feed")}


def check_tool_speed(scene: dict, dt: float, spacing: float, tool_ctx: dict) -> None:
    """SceneError when the tool surface moves more than one particle spacing (m) per step dt (s).

    The penalty contact only sees particles that are inside the tool at the start of a step; a
    tool that advances more than a spacing per step passes whole particle layers between two
    contact evaluations, so it would go through the material undetected. The step of ``setup``
    is the largest one of the run (adaptive steps only shrink it), so the check is done once.
    """
    sweep, what = tool_sweep_per_step(scene, dt, tool_ctx)
    if sweep > spacing:
        raise SceneError(
            f"{what} moves the tool {sweep:.4g} m per time step (dt = {dt:.4g} s), more than one particle "
            f"spacing ({spacing:.4g} m): the tool would pass through particles between two contact checks "
            f"undetected; lower tool.feed, tool.rpm or time.time_scale, or the step (time.dt, time.safety, "
            f"time.mass_scaling_dt)")


# capacity factor of the set-up's neighbour search over its support-volume estimate
SETUP_SEARCH_SAFETY = 2.0


def kernel_build(X, spacing, volume, spg: dict, dtype, headroom: float = 1.0, grid=None) -> KernelBuild:
    """Neighbour search and SPG operators at reference positions X [N, 3] (m), host side.

    headroom: capacity factor over the widest row (K) and in-degree (KT), rounded up to 8, for
    runs whose kernel is rebuilt in the loop (1 = the exact width). grid: a GridSpec to search
    on (default: one around X with room for motion when headroom > 1).
    """
    dil = np.array([spg["DX"], spg["DY"], spg["DZ"]])
    a = spacing * dil[None, :]
    shape = support_shape(spg["ISPLINE"])
    if grid is None and headroom > 1.0:
        grid = GridSpec.for_points(X, a, margin=0.25, cell_slack=0.1)
    # a generous first capacity: the lists are trimmed to their widest row below, and a search
    # that overflows is compiled again (the support-volume estimate runs short on a graded disk,
    # 32 slots for 33, which cost the quick preset a second 1-1.6 s compile)
    nl = build_neighbors(X, X, a, shape=shape, grid=grid, safety=SETUP_SEARCH_SAFETY)
    if grid is None or not grid.fits(X, a):
        grid = GridSpec.for_points(X, a)
    k_need = int(np.asarray(nl.count).max())
    k = k_need if headroom <= 1.0 else round_capacity(headroom * k_need)
    idx, mask = np.asarray(nl.idx)[:, :k_need], np.asarray(nl.mask)[:, :k_need]
    if k > k_need:  # pad: self index, invalid
        pad = np.repeat(np.arange(X.shape[0], dtype=idx.dtype)[:, None], k - k_need, axis=1)
        idx, mask = np.concatenate([idx, pad], 1), np.concatenate([mask, np.zeros_like(pad, bool)], 1)
    nl = dataclasses.replace(nl, idx=jnp.asarray(idx), mask=jnp.asarray(mask))
    kt_need = int(np.bincount(idx[mask], minlength=X.shape[0]).max())  # the largest in-degree
    kt = kt_need if headroom <= 1.0 else round_capacity(headroom * kt_need)
    tr = build_transpose(nl, X.shape[0], kt)  # one transpose (one compile) at its final width
    m_int = interior_second_moment(tuple(float(d) for d in dil), spg["ISPLINE"])
    cast = lambda v: jnp.asarray(v, dtype)
    Xc = cast(X)
    ops = _build_operators_jit(
        Xc[:, None, :] - Xc[nl.idx], cast(a), cast(volume), cast(spacing), nl.idx, nl.mask, tr.slot, tr.mask,
        ispline=spg["ISPLINE"], m_interior=cast(m_int),
    )
    cells = row_cell_capacity(grid, np.asarray(X, float))
    cells = cells if headroom <= 1.0 else int(math.ceil(headroom * cells)) + 1
    return KernelBuild(ops, nl.idx, nl.mask, grid, cells, int(kt), a, m_int)


def kernel_operators(X, spacing, volume, spg: dict, dtype):
    """Neighbour search and SPG operators at reference positions X [N, 3] (host entry point).

    Returns (SPGOperators, K) with lists trimmed to their exact width.
    """
    kb = kernel_build(X, spacing, volume, spg, dtype)
    return kb.ops, kb.capacity


def _bc_arrays(scene, X, n, sets=None):
    """BC arrays of the model: mask, the entry each prescribed component follows (-1: held at
    zero; a later entry overrides an earlier one), ramp/stop times / time_scale (model time)."""
    ts = scene["time"]["time_scale"]
    mask = np.zeros((n, 3), bool)
    entry = np.full((n, 3), -1, np.int32)
    ramp = np.zeros((n, 3))
    stop = np.full((n, 3), np.inf)
    members = {}
    for i, bc in enumerate(scene["bc"]):
        try:
            idx = particles_mod.select(X, bc["set"], sets=sets)
        except ValueError as e:
            raise SceneError(f"bc.{i} ({bc['name']}).set: {e}") from None
        members[bc["name"]] = idx
        comps = [(c, i) for c, v in enumerate(bc["velocity"]) if v != "free"]
        comps += [(AXES[c], -1) for c in bc["fixed"]]
        for c, e in comps:
            mask[idx, c] = True
            entry[idx, c] = e
            ramp[idx, c] = bc["ramp"] / ts
            stop[idx, c] = bc["stop"] / ts
    return dict(bc_mask=mask, bc_entry=entry, bc_ramp_s=ramp, bc_stop_s=stop), members


def bc_curves(scene: dict) -> tuple[np.ndarray, np.ndarray]:
    """(times [B, K] s of model time, factors [B, K]): each bc entry's velocity history
    (``bc.curve``; factor 1 from t = 0 where it has none), padded to the longest by its last
    factor at later times (the tables stay strictly increasing). B is at least 1."""
    tables = [history_table(bc["curve"], scene) for bc in scene["bc"]] or [history_table([], scene)]
    k = max(t.size for t, _ in tables)
    times, factors = np.zeros((len(tables), k)), np.zeros((len(tables), k))
    for b, (t, f) in enumerate(tables):
        pad = k - t.size
        times[b] = np.concatenate([t, t[-1] + np.arange(1, pad + 1)])
        factors[b] = np.concatenate([f, np.full(pad, f[-1])])
    return times, factors


def thermal_arrays(scene: dict, ps, T_room) -> dict:
    """The scene's ``thermal.ThermalSetup`` fields as host arrays: the initial temperatures and
    the [[thermal_bc]] conditions (a later entry overrides an earlier one on shared particles),
    and the tool's entry face (particles within half a spacing of the body's extreme along the
    tool axis). T_room: material.T_room (K; a float, or [N] each node's material's), what a
    temperature of 0 stands for."""
    n = ps.X.shape[0]
    T_room = np.broadcast_to(np.asarray(T_room, float), (n,))
    t0 = scene["thermal"]["initial_temperature"] or T_room
    fixed = np.zeros(n, bool)
    fixed_t = np.broadcast_to(np.asarray(t0, float), (n,)).copy()
    convection = np.zeros(n)
    ambient = T_room.copy()
    area = None
    for i, tb in enumerate(scene["thermal_bc"]):
        try:
            idx = particles_mod.select(ps.X, tb["set"], sets=ps.sets)
        except ValueError as e:
            raise SceneError(f"thermal_bc.{i} ({tb['name']}).set: {e}") from None
        temperature = tb["temperature"] or T_room[idx]
        if tb["kind"] == "temperature":
            fixed[idx], fixed_t[idx], convection[idx] = True, temperature, 0.0
            continue
        area = particles_mod.surface_areas(ps) if area is None else area
        if not area[idx].sum() > 0:
            raise SceneError(f"thermal_bc.{i} ({tb['name']}).set holds no particle of the body's surface: "
                             f"convection acts through the surface")
        fixed[idx], convection[idx], ambient[idx] = False, tb["h"] * area[idx], temperature
    surface = np.zeros(n, bool)
    if scene["tool"]["enabled"]:
        e = np.asarray(scene["tool"]["axis"], float)
        height = ps.X @ (e / np.linalg.norm(e))
        surface = height >= height.max() - 0.5 * float(ps.spacing.min())
    return dict(initial=np.where(fixed, fixed_t, t0), fixed=fixed, fixed_temperature=fixed_t, convection=convection,
                ambient=ambient, surface=surface)


def thermal_plan(scene: dict, ops, arrays: dict, params, assembly: parts_mod.Assembly, dt: float) -> tuple[int, int, float]:
    """(conduction sub-steps, interval in steps, the conduction's critical step in s of physical
    time; ``thermal.conduction_plan``) for the base step dt (s, model time) of the assembly's
    nodes (SPG particles, and hexahedra conducting with them); SceneError when
    thermal.substeps or thermal.interval leave a conduction step above the critical step."""
    d = ops.volume.dtype
    host = host_material(params)
    capacity = thermal.heat_capacity(shares(assembly)[0], host.density, host.cp)
    mesh = x = None
    if assembly.elements.shape[0]:
        mesh, x = hex_mesh(assembly, d), jnp.asarray(assembly.particles.X, d)
    conductivity = host.conductivity
    if assembly.n_materials > 1:  # at the SPG particles and at the hexahedra (``thermal.body_conduction``)
        conductivity = (host_material(params, point_material_index(assembly), d).conductivity,
                        host_material(params, element_material_index(assembly), d).conductivity if mesh is not None else None)
    dt_crit = thermal.critical_step(ops, capacity, conductivity, arrays["convection"], arrays["fixed"], mesh=mesh, x=x)
    dt_physical = time_scale(scene) * dt
    auto_substeps, auto_interval = thermal.conduction_plan(dt_physical, dt_crit)
    th = scene["thermal"]
    substeps, interval = th["substeps"] or auto_substeps, th["interval"] or auto_interval
    if th["substeps"] and not th["interval"]:
        interval = 1
    if interval * dt_physical / substeps > dt_crit:
        raise SceneError(
            f"thermal.substeps = {substeps}, thermal.interval = {interval}: a conduction step of "
            f"{interval * dt_physical / substeps:.4g} s (interval x time_scale x dt / substeps, physical time) "
            f"exceeds the conduction's stable step {dt_crit:.4g} s; automatic (0 and 0): {auto_substeps} sub-steps "
            f"every {auto_interval} steps")
    return substeps, interval, dt_crit


def _probe_arrays(scene, X, n, sets=None):
    specs, weights = [], []
    for i, p in enumerate(scene["probe"]):
        if p["quantity"] == "reaction_force" and not p["set"]:
            raise SceneError(f"probe.{i}: reaction_force needs a set (e.g. the bc's set)")
        try:
            idx = particles_mod.select(X, p["set"], sets=sets)
        except ValueError as e:
            raise SceneError(f"probe.{i} ({p['name']}).set: {e}") from None
        w = np.zeros(n, bool)
        w[idx] = True
        comp = VOIGT[p["component"]] if p["quantity"] == "stress" else AXES[p["component"]]
        reduce = p["reduce"] or ("sum" if p["quantity"] == "reaction_force" else "mean")
        specs.append((p["name"], p["quantity"], comp, reduce))
        weights.append(w)
    return tuple(specs), weights


# ----------------------------------------------------------------------------- memory guard
#
# ``setup`` refuses a scene whose arrays would not fit before it builds them. The estimate is
# N particles (counted from the geometry without building them) times K neighbours per row (the
# lattice points inside one support, DX x spacing, of the window's shape, times the kernel
# updates' capacity headroom), times the bytes of the [N, K] arrays, plus per-particle arrays:
#
# * search: the cell search gathers 9 windows of ~3 cell capacities per row, ~3.4 K candidate
#   slots, with their f64 centres, half-widths and offsets (measured: the set-up's peak grows by
#   ~270 B per slot at DX 1.6, f64; 170 B at DX 2.5);
# * kernel (held for the run, in the precision, p bytes): idx, mask, P and D columns, transpose
#   slots (int32 / bool, 18 B), P and D values (4p), the offsets and shape-function
#   intermediates of a build (11p), the step's [N, K, 3, 3] and [N, K, 3] gathers (12p).
#
# Available memory: device memory on an accelerator, else /proc/meminfo MemAvailable (or the
# cgroup limit when lower); SPG_JAX_MEMORY_LIMIT_GB (GiB) overrides it.

MEMORY_LIMIT_ENV = "SPG_JAX_MEMORY_LIMIT_GB"
SEARCH_BYTES_PER_SLOT = 160
KERNEL_INT_BYTES_PER_SLOT = 18
KERNEL_FLOATS_PER_SLOT = 27
PARTICLE_BYTES = 4096  # positions, volumes, state fields, lattice builder temporaries (f64 host)
CYLINDER_NEIGHBOR_FACTOR = 2.0  # O-grid rows hold up to 1.9 x the lattice count (drilling quick: 51 vs 27)
GIB = 2.0**30


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Estimated peak memory of a scene's set-up and run: n particles, k neighbour slots per row
    (capacity), k_support the neighbours of one support (before headroom), bytes (B) =
    n (k slot_bytes + particle_bytes), headroom: k / k_support."""

    n: int
    k: int
    k_support: int
    slot_bytes: float
    particle_bytes: float
    headroom: float

    @property
    def bytes(self) -> float:
        return float(self.n) * (self.k * self.slot_bytes + self.particle_bytes)

    @property
    def gib(self) -> float:
        return self.bytes / GIB


def lattice_neighbors(dil, shape: str) -> int:
    """Lattice points inside one support of half-widths dil [3] (in spacings): strict
    inequalities, as the search's. Cubical: prod(2 ceil(D) - 1); spherical: counted (D <= 30)
    or the ellipsoid's volume."""
    dil = np.asarray(dil, float)
    if shape == "cubical":
        return int(np.prod(2.0 * np.ceil(dil) - 1.0))
    if dil.max() > 30.0:
        return int(math.ceil(4.0 / 3.0 * math.pi * float(np.prod(dil))))
    axes = [np.arange(-math.ceil(d), math.ceil(d) + 1) / d for d in dil]
    z = np.meshgrid(*axes, indexing="ij")
    return int(np.sum(z[0] ** 2 + z[1] ** 2 + z[2] ** 2 < 1.0))


def particle_count(scene: dict) -> int | None:
    """Particles of a box or cylinder geometry, counted without building them (None: mesh)."""
    g = scene["geometry"]
    if g["shape"] == "box":
        return particles_mod.box_node_count(g["lo"], g["hi"], g["spacing"])
    if g["shape"] == "cylinder":
        return particles_mod.cylinder_node_count(g["radius"], g["length"], g["spacing"], g["fine_radius"] or None,
                                                 g["axis_node"])
    return None


def memory_estimate(scene: dict, n: int | None = None, particles=None) -> MemoryEstimate:
    """``MemoryEstimate`` of a validated scene; n and particles (a ParticleSet) where they are
    known (a mesh: K then follows from the particles' spacing and volume)."""
    spg = scene["spg"]
    dil = np.array([spg["DX"], spg["DY"], spg["DZ"]], float)
    shape = support_shape(spg["ISPLINE"])
    n = particle_count(scene) if n is None else n
    g = scene["geometry"]
    if g["shape"] == "box":
        cells = particles_mod.box_cells(g["lo"], g["hi"], g["spacing"])
        k = lattice_neighbors(dil, shape)
        k = min(k, int(np.prod(np.minimum(2.0 * np.ceil(dil) - 1.0, cells + 1.0))) if shape == "cubical" else k)
    elif g["shape"] == "cylinder":
        k = int(math.ceil(CYLINDER_NEIGHBOR_FACTOR * lattice_neighbors(dil, shape)))
    else:  # mesh: the support volume over the nodal volume, at the median particle
        ratio = float(np.median(np.prod(particles.spacing, axis=1) / particles.volume)) if particles is not None else 1.0
        k = int(math.ceil((8.0 if shape == "cubical" else 4.0 * math.pi / 3.0) * float(np.prod(dil)) * ratio))
    k_support = max(1, min(k, n))
    headroom = spg["capacity_headroom"] if kernel_config(scene) is not None else 1.0
    k = round_capacity(headroom * k_support) if headroom > 1.0 else k_support
    p = np.dtype(DTYPES[scene["output"]["precision"]]).itemsize
    per_slot = SEARCH_BYTES_PER_SLOT + KERNEL_INT_BYTES_PER_SLOT + KERNEL_FLOATS_PER_SLOT * p
    lanczos = lanczos_steps(3 * n) * 3 * p  # the critical step's Krylov basis, per particle
    return MemoryEstimate(int(n), int(k), int(k_support), float(per_slot), float(PARTICLE_BYTES + lanczos),
                          float(headroom))


def available_memory() -> tuple[float, str]:
    """(bytes, where from) of the memory a scene may use: SPG_JAX_MEMORY_LIMIT_GB (GiB) when set,
    else the free memory of the default accelerator, else MemAvailable (or the cgroup limit)."""
    text = os.environ.get(MEMORY_LIMIT_ENV, "").strip()
    if text:
        try:
            limit = float(text)
        except ValueError:
            raise SceneError(f"{MEMORY_LIMIT_ENV} = {text!r} is not a number of GiB") from None
        if not limit > 0:
            raise SceneError(f"{MEMORY_LIMIT_ENV} = {text!r} must be a positive number of GiB")
        return limit * GIB, f"{MEMORY_LIMIT_ENV}"
    try:
        dev = jax.local_devices()[0]
        if dev.platform != "cpu":
            stats = dev.memory_stats() or {}
            if "bytes_limit" in stats:
                return float(stats["bytes_limit"] - stats.get("bytes_in_use", 0)), f"free memory of {dev.device_kind}"
    except Exception:  # no usable device statistics: fall back to host memory
        pass
    avail, source = None, "host memory"
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail, source = float(line.split()[1]) * 1024.0, "MemAvailable of the host"
    except OSError:
        pass
    if avail is None:
        avail = float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            cap = f.read().strip()
        if cap != "max":
            with open("/sys/fs/cgroup/memory.current") as f:
                free = float(cap) - float(f.read().strip())
            if free < avail:
                avail, source = free, "cgroup memory limit"
    except (OSError, ValueError):
        pass
    return avail, source


def check_memory(scene: dict, n: int | None = None, particles=None) -> MemoryEstimate:
    """SceneError when the scene's estimated memory (``memory_estimate``) exceeds the available
    memory (``available_memory``), naming the fields that set it; else the estimate."""
    est = memory_estimate(scene, n, particles)
    avail, source = available_memory()
    if est.bytes <= avail:
        return est
    spg, g = scene["spg"], scene["geometry"]
    shape = support_shape(spg["ISPLINE"])
    k_default = lattice_neighbors([1.6] * 3, shape)
    causes = []
    if est.k_support > 4 * k_default:
        causes.append(
            f"spg.DX, DY, DZ = {spg['DX']:g}, {spg['DY']:g}, {spg['DZ']:g}: a support of DX x spacing holds ~{est.k_support} "
            f"neighbours per particle ({k_default} at DX = 1.6); LS-DYNA recommends 1.4-1.8")
    # the particle count is a cause when the scene would not fit at the usual support either
    k_usual = min(est.k, max(8, round_capacity(est.headroom * k_default)) if est.headroom > 1.0 else k_default)
    if not causes or est.n * (k_usual * est.slot_bytes + est.particle_bytes) > avail:
        if g["shape"] == "mesh":
            causes.append(f"geometry.path = {g['path']!r}: {est.n} particles")
        else:
            causes.append(f"geometry.spacing = {g['spacing']:g} m: {est.n:.4g} particles in the {g['shape']}")
    headroom = f" (x spg.capacity_headroom = {spg['capacity_headroom']:g})" if est.headroom > 1.0 else ""
    raise SceneError(
        f"the scene needs an estimated {est.gib:.3g} GiB but {avail / GIB:.3g} GiB is available ({source}): "
        f"{est.n:.4g} particles x {est.k} neighbour slots each{headroom}; the cause: {'; '.join(causes)}. "
        f"Raise geometry.spacing or lower spg.DX, DY, DZ (or set {MEMORY_LIMIT_ENV} to the GiB this run may use)")


def kernel_config(scene: dict):
    """KernelConfig of the scene (capacities filled in by ``setup``), or None when the initial
    kernel is kept and no bond can fail."""
    spg = scene["spg"]
    idam = spg["IDAM"] if spg["FS"] < NO_FAILURE_FS else 0
    if idam == 1 and scene["material"]["model"] != "johnson_cook":
        raise SceneError(
            f"spg.FS = {spg['FS']:g} with IDAM = 1 (effective plastic strain) needs a plastic material: "
            f"material.model = {scene['material']['model']!r} has none (use IDAM = 3, max shear strain)"
        )
    scheme = TOTAL_LAGRANGIAN if spg["total_lagrangian"] else spg["KERNEL"]
    if scheme == TOTAL_LAGRANGIAN and not idam:
        return None
    smstep = spg["SMSTEP"] or DEFAULT_SMSTEP[spg["KERNEL"]]
    return KernelConfig(scheme=scheme, smstep=smstep, ispline=spg["ISPLINE"], shape=support_shape(spg["ISPLINE"]),
                        idam=idam, graded=bool(idam) and spg["failure_band"] > 0, capacity=0, transpose_capacity=0,
                        broken_capacity=0, cell_capacity=0, grid_dims=())


def setup(scene: dict | str, overrides=None, preset=None, precision: str | None = None,
          check_dt: bool = True) -> Problem:
    """Host-side set-up: particles, kernels, masses, time step (validated), BCs, probes.

    Scenes whose estimated memory exceeds the available memory are refused before any array is
    built (``check_memory``; the environment variable SPG_JAX_MEMORY_LIMIT_GB, in GiB, sets the
    limit). The time step is checked against a lower bound of the stable step
    (``timestep.critical_step``).

    ``check_dt=False`` lets verification tests run above the critical step on purpose.
    """
    scene = load_scene(scene, overrides, preset)  # validation is idempotent
    if precision is not None:
        if precision not in DTYPES:
            raise SceneError(f"precision = {precision!r}; allowed: {sorted(DTYPES)}")
        scene = {**scene, "output": {**scene["output"], "precision": precision}}
    dtype = DTYPES[scene["output"]["precision"]]
    kernel_cfg = kernel_config(scene)
    if scene["geometry"]["shape"] != "mesh":
        check_memory(scene)  # before any array is built
    if scene["output"]["d3plot"]:
        from .d3plot import require_library

        try:
            require_library()
        except ImportError as e:
            raise SceneError(f"output.d3plot = true: {e}") from None
    assembly = build_assembly(scene)
    ps = assembly.particles
    n, n_spg = ps.X.shape[0], assembly.n_spg
    if scene["geometry"]["shape"] == "mesh":
        check_memory(scene, n, ps)
    spg = scene["spg"]
    tool_ctx = tool_fields(scene, dtype)  # validates the tool (raises SceneError)
    if n_spg == 0:  # finite elements only: no kernel
        kernel_cfg, kb, K = None, None, 0
        ops = empty_operators(dtype)
    else:  # the kernel of the SPG particles, the first n_spg nodes
        spg_ps = assembly.spg_particles()
        kb = kernel_build(spg_ps.X, spg_ps.spacing, spg_ps.volume, spg, dtype,
                          headroom=spg["capacity_headroom"] if kernel_cfg is not None else 1.0)
        ops, K = kb.ops, kb.capacity
        check_linear_basis(ops, n_spg, spg)
    if kernel_cfg is not None:
        kernel_cfg = dataclasses.replace(
            kernel_cfg, capacity=K, transpose_capacity=kb.transpose_capacity,
            broken_capacity=K if kernel_cfg.idam else 1, cell_capacity=kb.cell_capacity, grid_dims=kb.grid.dims,
        )
    params = material_params(scene, dtype)
    base_mass = np.asarray(assignment.share_sum(shares(assembly)[0], host_material(params).density))
    n_elements = assembly.elements.shape[0]
    bc, members = _bc_arrays(scene, ps.X, n, ps.sets)
    probes, probe_w = _probe_arrays(scene, ps.X, n, ps.sets)
    kappa = ops.kappa_geo * host_material(params, point_material_index(assembly), dtype).shear_modulus
    t = scene["time"]
    fixed = jnp.asarray(bc["bc_mask"])
    mass, spg_mass, dt_crit, what = _mass_and_critical_step(scene, assembly, ops, params, base_mass, kappa, fixed,
                                                            dtype)
    dt_auto = t["safety"] * dt_crit
    if t["dt"] > 0:
        if check_dt and t["dt"] > dt_crit:
            raise SceneError(
                f"time.dt = {t['dt']:.4g} s exceeds the critical time step {dt_crit:.4g} s "
                f"({what}); allowed: 0 < dt <= {dt_crit:.4g} s, "
                f"or 0 for {dt_auto:.4g} s"
            )
        dt = t["dt"]
    else:
        dt = dt_auto
    if t["mass_scaling_dt"] > 0 and t["dt"] == 0:
        dt = min(t["mass_scaling_dt"], dt_auto)
    model_end_time = t["end_time"] / t["time_scale"]
    n_steps = max(1, math.ceil(model_end_time / dt * (1 - 1e-12)))
    n_chunks = max(1, scene["output"]["frames"])
    chunk = scene["output"]["chunk_steps"] or math.ceil(n_steps / n_chunks)
    if kernel_cfg is not None and kernel_cfg.active:  # whole kernel intervals per chunk
        chunk = kernel_cfg.smstep * math.ceil(chunk / kernel_cfg.smstep)
    adaptive = t["adaptive"] or (kernel_cfg is not None and kernel_cfg.active)
    if not adaptive:
        # fixed steps: whole chunks of equal steps land on the end time (the output settings
        # shorten the step by less than chunk / n_steps). An adaptive run keeps its step, which
        # the output must not change: its last step is cut short at the end time instead.
        n_steps = math.ceil(n_steps / chunk) * chunk
        dt = model_end_time / n_steps
    slots = 0
    if scene["tool"]["enabled"]:
        check_tool_speed(scene, dt, float(ps.spacing.min()), tool_ctx)
        slots = contact_capacity(n, swept_candidates(ps.X, tool_ctx["tool_geometry"], tool_ctx["tool_motion"], 0.0,
                                                     model_end_time))
    substeps, interval, dt_thermal = 0, 0, math.inf
    if scene["thermal"]["enabled"]:
        thermal_ctx = thermal_arrays(scene, ps, host_material(params, None if assembly.n_materials == 1
                                                              else assembly.node_material()).T_room)
        substeps, interval, dt_thermal = thermal_plan(scene, ops, thermal_ctx, params, assembly, dt)
        bc["thermal"] = thermal_ctx
    model = Model(
        material=scene["material"]["model"], jc_options=jc_options(scene),
        prescribed_motion=bool(bc["bc_mask"].any()), external_force=False, wall=scene["wall"]["method"] if scene["wall"]["enabled"] else "",
        adaptive_dt=adaptive,
        probes=probes, kernel=kernel_cfg, tool=scene["tool"]["enabled"], contact_capacity=slots,
        friction_limit=scene["tool"]["enabled"] and scene["tool"]["VC"] > 0,
        plastic_stabilization=scene["spg"]["plastic_stabilization"], thermal_substeps=substeps,
        thermal_interval=interval, fem=n_elements > 0, erosion=n_elements > 0 and scene["fem"]["EFFEPS"] > 0,
        hourglass_plastic=scene["fem"]["hourglass_plastic"],
        hourglass_viscous=n_elements > 0 and scene["fem"]["IHQ"] in hexahedron.VISCOUS_METHODS,
    )
    ctx_arrays = {**bc, "probe_sets": probe_w, "members": members}
    return Problem(
        scene=scene, model=model, particles=ps, ops=ops, base_mass=base_mass,
        added_mass=np.asarray(mass) - base_mass, dt=float(dt), dt_critical=float(dt_crit),
        end_time=float(model_end_time), n_steps=int(n_steps), chunk_steps=int(chunk), dtype=dtype, ctx_arrays=ctx_arrays,
        degenerate=int(np.asarray(ops.degenerate).sum()), neighbor_capacity=K, kernel_build=kb,
        dt_thermal_critical=float(dt_thermal), assembly=assembly,
        spg_added_mass=(spg_mass - assignment.share_sum(shares(assembly)[1], host_material(params).density)
                        if n_elements and n_spg else None),
    )


def shares(assembly: parts_mod.Assembly) -> tuple[np.ndarray, np.ndarray]:
    """(nodes [N], SPG particles' own shares [n_spg]) volumes in m^3, or with several materials
    ([N, M], [n_spg, M]) each material's share (``parts.Assembly.material_volumes``):
    what ``assignment.share_sum`` turns into masses."""
    if assembly.n_materials == 1:
        return assembly.particles.volume, assembly.spg_volume
    return assembly.material_volumes()


def point_material_index(assembly: parts_mod.Assembly):
    """[n_spg] the SPG particles' material indices, None with one material."""
    return None if assembly.n_materials == 1 else assembly.node_material()[:assembly.n_spg]


def element_material_index(assembly: parts_mod.Assembly):
    """[E] the hexahedra's material indices, None with one material."""
    return None if assembly.n_materials == 1 else assembly.element_material()


def host_material(params, index=None, dtype=None):
    """The material pytree params on the host (``assignment.at`` index: per point; None: the
    leaves as they are): a scalar leaf as a Python float, an array leaf as a float64 numpy array,
    or with dtype as a JAX array of that precision (for the run's jitted estimates)."""
    def host(leaf):
        if np.ndim(leaf) == 0:
            return float(leaf)
        return np.asarray(leaf, np.float64) if dtype is None else jnp.asarray(leaf, dtype)

    return jax.tree_util.tree_map(host, assignment.at(params, index))


def material_map(problem: Problem, d) -> assignment.MaterialMap | None:
    """The ``assignment.MaterialMap`` of a scene with several materials (precision d), else None."""
    asm = problem.assembly
    if asm.n_materials == 1:
        return None
    volume, spg_volume = asm.material_volumes()
    return assignment.MaterialMap(node=jnp.asarray(asm.node_material(), jnp.int32),
                                  element=jnp.asarray(asm.element_material(), jnp.int32),
                                  volume=jnp.asarray(volume, d), spg_volume=jnp.asarray(spg_volume, d))


def _mass_and_critical_step(scene, assembly, ops, params, base_mass, kappa, fixed, dtype):
    """(mass [N] kg, SPG share [n_spg] kg, s, description): the nodal masses with the mass scaling of
    time.mass_scaling_dt (LS-DYNA DT2MS), and the lower bound of their stable step, the smaller
    of the SPG particles' (``timestep.critical_step`` on their own share of the mass) and the
    hexahedra's (each element's 2 / omega_e with its lumped share rho V / 8 per node, V / 4 of a tetrahedron, or with the
    viscous hourglass form the damping limit when smaller, ``hexahedron.stable_steps``). With both parts the Rayleigh quotient of
    K_spg + K_fem over M_spg + M_fem is at most the larger of the two parts' own, so the smaller
    step bounds the coupled system's. Mass scaling raises each part's share where its own step
    is short: the SPG particles' as ``timestep.mass_scaling``, an element's share uniformly to
    the share whose step is dt_target / safety (``hexahedron.share_for_step``)."""
    t = scene["time"]
    target = t["mass_scaling_dt"]
    n_spg, elements = assembly.n_spg, assembly.elements
    mass = np.zeros_like(base_mass)
    spg_mass = np.zeros(n_spg)
    dt_spg, what = math.inf, ""
    if n_spg:
        at_points = host_material(params, point_material_index(assembly), dtype)
        lam, mu = at_points.lame_lambda, at_points.shear_modulus
        spg_mass = np.asarray(assignment.share_sum(shares(assembly)[1], host_material(params).density))  # own share
        fixed_spg = jnp.asarray(fixed)[:n_spg]
        if target > 0:
            spg_mass, crit = mass_scaling(ops, spg_mass, lam, mu, kappa, target, t["safety"], fixed_spg,
                                          method=t["dt_method"])
        else:
            crit = critical_step(ops, jnp.asarray(spg_mass, dtype), lam, mu, kappa, fixed_spg, method=t["dt_method"])
        spg_mass = np.asarray(spg_mass, float)
        mass[:n_spg] = spg_mass
        dt_spg, what = crit.dt, f"time.dt_method = {t['dt_method']}: {crit.describe()}"
    if not elements.shape[0]:
        return mass, spg_mass, dt_spg, what
    X = assembly.particles.X[elements]
    at_elements = host_material(params, element_material_index(assembly))
    rho = at_elements.density
    lam_k, lam_c = hexahedron.element_rates(X, rho, at_elements.lame_lambda, at_elements.shear_modulus,
                                            scene["fem"]["QM"], scene["fem"]["IHQ"], elements)
    fraction = hexahedron.node_shares(elements)  # a node's share of its element: 1/8, a tetrahedron's 1/4
    share = rho * particles_mod.hex_volumes(X) * fraction
    if target > 0:
        share = np.maximum(share, hexahedron.share_for_step(target / t["safety"], lam_k, lam_c))
    corner = hexahedron.corner_shares(elements) / fraction[:, None]  # 1 at a hexahedron's corners
    mass += np.bincount(elements.reshape(-1), (share[:, None] * corner).reshape(-1), mass.size)
    if not target > 0:  # the same sum as the nodal volumes', exactly
        mass = base_mass.copy()
    steps = hexahedron.stable_steps(share, lam_k, lam_c)
    e = int(np.argmin(steps))
    if steps[e] < dt_spg:
        what = (f"the hexahedra's: the stable step of element {e} with its lumped mass"
                + (f"; the SPG particles': {dt_spg:.4g} s" if n_spg else ""))
        return mass, spg_mass, float(steps[e]), what
    return mass, spg_mass, dt_spg, what + f"; the hexahedra's: {float(steps[e]):.4g} s"


def make_static(problem: Problem, dt=None) -> Static:
    """The run's static arrays (``integrate.Static``); dt: the base step (s, default the
    problem's)."""
    d = problem.dtype
    a = problem.ctx_arrays
    wall = problem.scene["wall"]
    normal = np.asarray(wall["normal"], float) / np.linalg.norm(wall["normal"])
    tool = tool_fields(problem.scene, d)
    motion = tool.get("tool_motion")
    return Static(
        ops=problem.ops, volume=jnp.asarray(problem.particles.volume, d), added_mass=jnp.asarray(problem.added_mass, d),
        dt=jnp.asarray(problem.dt if dt is None else dt, d),
        bc_mask=jnp.asarray(a["bc_mask"]), bc_entry=jnp.asarray(a["bc_entry"]),
        bc_ramp_s=jnp.asarray(a["bc_ramp_s"], d), bc_stop_s=jnp.asarray(a["bc_stop_s"], d),
        bc_curves=tuple(jnp.asarray(v, d) for v in bc_curves(problem.scene)),
        f_ext=jnp.zeros((problem.n, 3), d), probe_sets=tuple(jnp.asarray(w) for w in a["probe_sets"]),
        time_scale=jnp.asarray(time_scale(problem.scene), d),
        rate_scale=jnp.asarray(time_scale(problem.scene) if problem.scene["time"]["rate_physical"] else 1.0, d),
        wall_point=jnp.asarray(wall["point"], d), wall_normal=jnp.asarray(normal, d),
        end_time=jnp.asarray(problem.end_time, d), x_initial=jnp.asarray(problem.particles.X, d),
        safety=jnp.asarray(problem.scene["time"]["safety"], d), kernel_geometry=kernel_geometry(problem),
        tool_geometry=tool.get("tool_geometry"),
        tool_origin=None if motion is None else motion.origin, tool_rotation=None if motion is None else motion.rotation,
        tool_curves=None if motion is None else tuple(jnp.asarray(v, d) for name in ("rpm", "feed")
                                                      for v in tool_curves(problem.scene)[name]),
        thermal=None if "thermal" not in a else thermal.ThermalSetup(
            **{k: jnp.asarray(v, d if v.dtype.kind == "f" else None) for k, v in a["thermal"].items()}),
        fem=hex_mesh(problem.assembly, d) if problem.model.fem else None,
        spg_share=None if problem.spg_added_mass is None else (
            jnp.asarray(problem.assembly.spg_volume, d), jnp.asarray(problem.spg_added_mass, d)),
        materials=material_map(problem, d),
    )


def hex_mesh(asm: parts_mod.Assembly, d) -> hexahedron.HexMesh:
    """The ``hexahedron.HexMesh`` of an assembly's fem parts, in precision d."""
    X = jnp.asarray(asm.particles.X, d)
    n = X.shape[0]
    elements = jnp.asarray(asm.elements, jnp.int32)
    return hexahedron.HexMesh(elements=elements, node_slots=hexahedron.node_slots(asm.elements, n),
                              length0=hexahedron.characteristic_length(X[elements]),
                              spg_node=jnp.arange(n) < asm.n_spg, volume0=hexahedron.volumes(X[elements]),
                              corner_share=jnp.asarray(hexahedron.corner_shares(asm.elements), d))


def run_params(problem: Problem, material=None) -> RunParams:
    """The run's parameters as the scene declares them (``parameters.RunParams``, in the
    problem's precision); material: a material pytree to use instead of the scene's."""
    sc, d = problem.scene, problem.dtype
    cast = lambda v: jnp.asarray(v, d)
    group = lambda cls, section: cls(**{name: cast(section[key]) for key, (name, _) in declared(cls).items()})
    free = lambda v: [0.0 if c == "free" else c for c in v]
    motion = MotionParams(
        initial_velocity=cast(sc["initial"]["velocity"]),
        bc_velocity=jnp.asarray([free(bc["velocity"]) for bc in sc["bc"]], d).reshape(len(sc["bc"]), 3),
        tool_rpm=cast(sc["tool"]["rpm"]), tool_feed=cast(sc["tool"]["feed"]),
    )
    return RunParams(
        material=material_params(sc, d) if material is None else material, motion=motion,
        wall=group(WallParams, sc["wall"]), contact=group(ContactParams, sc["tool"]) if sc["tool"]["enabled"] else None,
        failure=group(FailureParams, sc["spg"]) if problem.model.kernel is not None else None,
        fem=group(HexParams, sc["fem"]) if problem.model.fem else None,
    )


def time_scale(scene: dict) -> float:
    """The scene's process speed-up factor (time.time_scale, >= 1)."""
    return float(scene["time"]["time_scale"])


def tool_fields(scene: dict, dtype) -> dict:
    """The scene's tool on the host, {"tool_geometry", "tool_motion" (model time)}, or {}."""
    t = scene["tool"]
    if not t["enabled"]:
        return {}
    try:
        if t["shape"] == "drill":
            geom = FrictionDrill(
                tip_angle=math.radians(t["tip_angle_deg"]), tip_diameter=t["tip_diameter"],
                forming_length=t["forming_length"], cylinder_diameter=t["cylinder_diameter"],
                cylinder_length=t["cylinder_length"], shoulder_diameter=t["shoulder_diameter"],
                shoulder_length=t["shoulder_length"],
            ).validated()
            geom = jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), geom)
        else:
            geom = TriangleSurface.from_file(t["path"], margin=t["margin"], scale=t["scale"])
        ts = time_scale(scene)
        curves = tool_curves(scene)
        motion = ToolMotion.create(t["rpm"] * ts * curves["rpm"][1], t["feed"] * ts * curves["feed"][1],
                                   origin=t["origin"], axis=t["axis"], rpm_time=curves["rpm"][0],
                                   feed_time=curves["feed"][0])
    except ValueError as e:
        raise SceneError(f"tool: {e}") from None
    cast = lambda v: jnp.asarray(v, dtype)
    return {"tool_geometry": geom, "tool_motion": jax.tree_util.tree_map(cast, motion)}


def kernel_geometry(problem: Problem) -> KernelGeometry | None:
    """The set-up's ``KernelGeometry`` (None without kernel updates and failure)."""
    if problem.model.kernel is None:
        return None
    d, kb, ps = problem.dtype, problem.kernel_build, problem.particles
    n_spg = kb.idx.shape[0]  # the SPG particles, the first nodes
    return KernelGeometry(
        grid_origin=jnp.asarray(kb.grid.origin, d), cell_size=jnp.asarray(kb.grid.cell_size, d),
        support0=jnp.asarray(kb.support, d), spacing0=jnp.asarray(ps.spacing[:n_spg], d),
        volume0=jnp.asarray(problem.assembly.spg_volume, d), m_interior=jnp.asarray(kb.m_interior, d),
        bonds0=jnp.sum(kb.mask, axis=1, dtype=jnp.int32) - 1,
    )


def initial_state(problem: Problem, params: RunParams, v0=None) -> State:
    """State at t = 0, stress-free, with the initial kernel: every particle at the initial
    velocity of ``params`` x time_scale (m/s, model time), or at v0 [N, 3] (m/s, model time; a
    field the scene cannot express, e.g. a mode shape)."""
    X = jnp.asarray(problem.particles.X, problem.dtype)
    if v0 is None:
        v0 = jnp.broadcast_to(params.motion.initial_velocity * time_scale(problem.scene), (problem.n, 3))
    kernel = None
    materials = material_map(problem, problem.dtype)
    if problem.model.kernel is not None:
        kb = problem.kernel_build
        index = point_material_index(problem.assembly)
        kernel = initial_kernel(problem.model.kernel, problem.ops, X[:kb.idx.shape[0]], kb.idx, kb.mask,
                                assignment.at(params.material, None if index is None else jnp.asarray(index)
                                              ).shear_modulus)
    temperature = None
    if "thermal" in problem.ctx_arrays:
        temperature = jnp.asarray(problem.ctx_arrays["thermal"]["initial"], problem.dtype)
    return init_state(problem.model, X, v0, params.material, problem.dtype, kernel=kernel, temperature=temperature,
                      n_elements=problem.n_elements, materials=materials)
