"""From a validated scene to a run: ``setup`` (host side), ``simulate`` (pure, differentiable),
``run`` (chunked loop with host checks and outputs).

``simulate(problem, material_params, v0, n_steps)`` is the one entry point that gradients,
studies and calibration call: the time step, the kernel operators and the particle sets are
fixed by ``setup`` on the host (the step is not differentiated), everything downstream of the
material parameters and the initial velocity is.
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import particles as particles_mod
from .integrate import Model, State, StepContext, init_state, run_chunk, voigt_stress, ERROR_QUANTITY
from .kernel import (DEFAULT_SMSTEP, NO_FAILURE_FS, TOTAL_LAGRANGIAN, KernelConfig, KernelParams,
                     initial_kernel, damage as kernel_damage)
from .contact import ContactParams, FrictionDrill, ToolMotion, TriangleSurface
from .kernels import support_shape
from .materials.johnson_cook import JohnsonCookOptions
from .materials.library import make_params
from .neighbors import GridSpec, build_neighbors, build_transpose, row_cell_capacity
from .scene import SceneError, load_scene
from .smoothing import SPGOperators, build_operators, interior_second_moment
from .timestep import critical_dt, mass_scaling

DTYPES = {"f32": jnp.float32, "f64": jnp.float64}
AXES = {"x": 0, "y": 1, "z": 2}
VOIGT = {"xx": 0, "yy": 1, "zz": 2, "xy": 3, "yz": 4, "zx": 5}
MATERIAL_FIELDS = {
    "elastic": ("density", "E", "nu"),
    "johnson_cook": ("density", "E", "nu", "A", "B", "n", "C", "m", "T_melt", "T_room", "eps_dot0", "cp", "taylor_quinney"),
}


class SimulationError(RuntimeError):
    """A run stopped by a host check (non-finite values, energy growth, overflow)."""


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything ``setup`` fixes on the host for one scene.

    scene: validated scene dict; model: static Model; particles: ParticleSet (host arrays);
    ops: SPGOperators; base_mass: [N] kg (density x volume, unscaled);
    added_mass: [N] kg from mass scaling; dt: s (the initial step of an adaptive run);
    dt_critical: s (estimate without safety); end_time: s of model time; n_steps (fixed-step
    runs: n_steps x dt = end_time; adaptive runs: end_time / dt rounded up, the step count at
    the initial step), chunk_steps; dtype; ctx_arrays: BC and probe arrays; degenerate: count of particles
    on the Shepard fallback; neighbor_capacity: K; kernel_build: the initial kernel's lists
    (for kernel updates and bond failure).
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

    @property
    def n(self) -> int:
        return int(self.particles.X.shape[0])


def material_params(scene: dict, dtype):
    """Material parameter pytree (ElasticParams | JohnsonCookParams) of the scene, in dtype."""
    m = scene["material"]
    d = {k: m[k] for k in MATERIAL_FIELDS[m["model"]]}
    d["model"] = m["model"]
    try:
        return make_params(d, dtype)
    except ValueError as e:
        raise SceneError(f"material: {e}") from None


def jc_options(scene: dict):
    m = scene["material"]
    if m["model"] != "johnson_cook":
        return None
    return JohnsonCookOptions(return_mapping=m["return_mapping"], heating=m["heating"])


def build_particles(scene: dict):
    """ParticleSet of the scene geometry (host arrays)."""
    g = scene["geometry"]
    try:
        if g["shape"] == "box":
            pts, cells = particles_mod.box_mesh(g["lo"], g["hi"], g["spacing"])
        elif g["shape"] == "cylinder":
            pts, cells = particles_mod.cylinder_mesh(g["radius"], g["length"], g["spacing"], g["axis"], g["base"],
                                                     fine_radius=g["fine_radius"] or None, axis_node=g["axis_node"])
        else:
            pts, cells = particles_mod.read_mesh(g["path"])
            pts = pts * g["scale"]
        ps = particles_mod.particles_from_mesh(pts, cells)
        if g["shape"] == "cylinder" and g["curved_volume"]:
            vol = particles_mod.curved_rim_volumes(ps.X, ps.volume, g["radius"], g["axis"], g["base"])
            ps = dataclasses.replace(ps, volume=vol)
    except ValueError as e:
        raise SceneError(f"geometry: {e}") from None
    if g["jitter"] > 0:
        X = particles_mod.jitter(ps.X, ps.spacing, g["jitter"], seed=0, fixed="boundary")
        ps = dataclasses.replace(ps, X=X)
    return ps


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


def _round8(v: float) -> int:
    return max(8, int(math.ceil(v / 8.0)) * 8)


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
    feed = abs(t["feed"]) * ts
    what = f"tool.feed = {t['feed']:g} m/s x time.time_scale = {ts:g}"
    speed = feed
    if t["shape"] == "mesh":
        v = np.asarray(tool_ctx["tool_geometry"].vertices, float).reshape(-1, 3)
        r_max = float(np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2).max())
        rim = abs(t["rpm"]) * ts * 2.0 * math.pi / 60.0 * r_max
        speed = feed + rim
        what += (f" plus the rim speed of the mesh tool, tool.rpm = {t['rpm']:g} /min x time_scale at "
                 f"r = {r_max:.4g} m ({rim:.4g} m/s)")
    return speed * dt, what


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
    nl = build_neighbors(X, X, a, shape=shape, grid=grid)
    if grid is None or not grid.fits(X, a):
        grid = GridSpec.for_points(X, a)
    k_need = int(np.asarray(nl.count).max())
    k = k_need if headroom <= 1.0 else _round8(headroom * k_need)
    idx, mask = np.asarray(nl.idx)[:, :k_need], np.asarray(nl.mask)[:, :k_need]
    if k > k_need:  # pad: self index, invalid
        pad = np.repeat(np.arange(X.shape[0], dtype=idx.dtype)[:, None], k - k_need, axis=1)
        idx, mask = np.concatenate([idx, pad], 1), np.concatenate([mask, np.zeros_like(pad, bool)], 1)
    nl = dataclasses.replace(nl, idx=jnp.asarray(idx), mask=jnp.asarray(mask))
    tr = build_transpose(nl, X.shape[0])
    kt_need = int(np.asarray(tr.mask).sum(axis=1).max())
    kt = kt_need if headroom <= 1.0 else _round8(headroom * kt_need)
    tr = build_transpose(nl, X.shape[0], kt) if kt > tr.slot.shape[1] else tr
    tr = dataclasses.replace(tr, slot=tr.slot[:, :kt], mask=tr.mask[:, :kt])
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


def _bc_arrays(scene, X, n):
    """BC arrays of the model: velocities x time_scale, ramp/stop times / time_scale."""
    ts = scene["time"]["time_scale"]
    mask = np.zeros((n, 3), bool)
    vel = np.zeros((n, 3))
    ramp = np.zeros((n, 3))
    stop = np.full((n, 3), np.inf)
    members = {}
    for i, bc in enumerate(scene["bc"]):
        try:
            idx = particles_mod.select(X, bc["set"])
        except ValueError as e:
            raise SceneError(f"bc.{i} ({bc['name']}).set: {e}") from None
        members[bc["name"]] = idx
        comps = [(c, v) for c, v in enumerate(bc["velocity"]) if v != "free"]
        comps += [(AXES[c], 0.0) for c in bc["fixed"]]
        for c, v in comps:
            mask[idx, c] = True
            vel[idx, c] = v * ts
            ramp[idx, c] = bc["ramp"] / ts
            stop[idx, c] = bc["stop"] / ts
    return dict(bc_mask=mask, bc_velocity=vel, bc_ramp_s=ramp, bc_stop_s=stop), members


def _probe_arrays(scene, X, n):
    specs, weights = [], []
    for i, p in enumerate(scene["probe"]):
        if p["quantity"] == "reaction_force" and not p["set"]:
            raise SceneError(f"probe.{i}: reaction_force needs a set (e.g. the bc's set)")
        try:
            idx = particles_mod.select(X, p["set"])
        except ValueError as e:
            raise SceneError(f"probe.{i} ({p['name']}).set: {e}") from None
        w = np.zeros(n, bool)
        w[idx] = True
        comp = VOIGT[p["component"]] if p["quantity"] == "stress" else AXES[p["component"]]
        reduce = p["reduce"] or ("sum" if p["quantity"] == "reaction_force" else "mean")
        specs.append((p["name"], p["quantity"], comp, reduce))
        weights.append(w)
    return tuple(specs), weights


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

    ``check_dt=False`` lets verification tests run above the critical step on purpose.
    """
    scene = load_scene(scene, overrides, preset)  # validation is idempotent
    if precision is not None:
        if precision not in DTYPES:
            raise SceneError(f"precision = {precision!r}; allowed: {sorted(DTYPES)}")
        scene = {**scene, "output": {**scene["output"], "precision": precision}}
    dtype = DTYPES[scene["output"]["precision"]]
    ps = build_particles(scene)
    n = ps.X.shape[0]
    spg = scene["spg"]
    kernel_cfg = kernel_config(scene)
    tool_ctx = tool_fields(scene, dtype)  # validates the tool (raises SceneError)
    kb = kernel_build(ps.X, ps.spacing, ps.volume, spg, dtype,
                      headroom=spg["capacity_headroom"] if kernel_cfg is not None else 1.0)
    ops, K = kb.ops, kb.capacity
    check_linear_basis(ops, n, spg)
    if kernel_cfg is not None:
        kernel_cfg = dataclasses.replace(
            kernel_cfg, capacity=K, transpose_capacity=kb.transpose_capacity,
            broken_capacity=K if kernel_cfg.idam else 1, cell_capacity=kb.cell_capacity, grid_dims=kb.grid.dims,
        )
    params = material_params(scene, dtype)
    base_mass = ps.volume * scene["material"]["density"]
    bc, members = _bc_arrays(scene, ps.X, n)
    probes, probe_w = _probe_arrays(scene, ps.X, n)
    lam, mu = float(params.lame_lambda), float(params.shear_modulus)
    kappa = ops.kappa_geo * mu
    t = scene["time"]
    fixed = jnp.asarray(bc["bc_mask"])
    mass = base_mass
    if t["mass_scaling_dt"] > 0:
        mass, dt_crit = mass_scaling(ops, base_mass, lam, mu, kappa, t["mass_scaling_dt"], t["safety"], fixed)
    else:
        dt_crit = critical_dt(ops, jnp.asarray(mass, dtype), lam, mu, kappa, fixed, method=t["dt_method"])
    dt_auto = t["safety"] * dt_crit
    if t["dt"] > 0:
        if check_dt and t["dt"] > dt_crit:
            raise SceneError(
                f"time.dt = {t['dt']:.4g} s exceeds the critical time step {dt_crit:.4g} s "
                f"(estimate by {t['dt_method']}); allowed: 0 < dt <= {dt_crit:.4g} s, or 0 for {dt_auto:.4g} s"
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
    if scene["tool"]["enabled"]:
        check_tool_speed(scene, dt, float(ps.spacing.min()), tool_ctx)
    model = Model(
        material=scene["material"]["model"], jc_options=jc_options(scene),
        prescribed_motion=bool(bc["bc_mask"].any()), external_force=False, wall=scene["wall"]["method"] if scene["wall"]["enabled"] else "",
        adaptive_dt=adaptive,
        probes=probes, kernel=kernel_cfg, tool=scene["tool"]["enabled"],
        plastic_stabilization=scene["spg"]["plastic_stabilization"],
    )
    ctx_arrays = {**bc, "probe_sets": probe_w, "members": members}
    return Problem(
        scene=scene, model=model, particles=ps, ops=ops, base_mass=base_mass,
        added_mass=np.asarray(mass) - base_mass, dt=float(dt), dt_critical=float(dt_crit),
        end_time=float(model_end_time), n_steps=int(n_steps), chunk_steps=int(chunk), dtype=dtype, ctx_arrays=ctx_arrays,
        degenerate=int(np.asarray(ops.degenerate).sum()), neighbor_capacity=K, kernel_build=kb,
    )


def make_context(problem: Problem, params, dt=None) -> StepContext:
    """StepContext for material parameters ``params`` (traced; mass follows their density)."""
    d = problem.dtype
    a = problem.ctx_arrays
    wall = problem.scene["wall"]
    normal = np.asarray(wall["normal"], float) / np.linalg.norm(wall["normal"])
    vol = jnp.asarray(problem.particles.volume, d)
    mass = params.density * vol + jnp.asarray(problem.added_mass, d)
    return StepContext(
        ops=problem.ops, mass=mass, kappa=problem.ops.kappa_geo * params.shear_modulus, material=params,
        dt=jnp.asarray(problem.dt if dt is None else dt, d),
        bc_mask=jnp.asarray(a["bc_mask"]), bc_velocity=jnp.asarray(a["bc_velocity"], d),
        bc_ramp_s=jnp.asarray(a["bc_ramp_s"], d), bc_stop_s=jnp.asarray(a["bc_stop_s"], d),
        f_ext=jnp.zeros((problem.n, 3), d), probe_sets=tuple(jnp.asarray(w) for w in a["probe_sets"]),
        rate_scale=jnp.asarray(time_scale(problem.scene) if problem.scene["time"]["rate_physical"] else 1.0, d),
        wall_point=jnp.asarray(wall["point"], d),
        wall_normal=jnp.asarray(normal, d), wall_alpha=jnp.asarray(wall["alpha"], d),
        wall_damping=jnp.asarray(wall["damping"], d),
        end_time=jnp.asarray(problem.end_time, d),
        x_initial=jnp.asarray(problem.particles.X, d), kernel_params=kernel_params(problem, params),
        **tool_fields(problem.scene, d),
    )


def time_scale(scene: dict) -> float:
    """The scene's process speed-up factor (time.time_scale, >= 1)."""
    return float(scene["time"]["time_scale"])


def tool_fields(scene: dict, dtype) -> dict:
    """StepContext fields of the scene's tool (geometry, motion, contact parameters), or {}."""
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
        motion = ToolMotion.create(t["rpm"] * ts, t["feed"] * ts, origin=t["origin"], axis=t["axis"])
    except ValueError as e:
        raise SceneError(f"tool: {e}") from None
    cast = lambda v: jnp.asarray(v, dtype)
    params = ContactParams(alpha=cast(t["alpha"]), damping=cast(t["damping"]), fs=cast(t["FS"]), fd=cast(t["FD"]),
                           dc=cast(t["DC"]), v_eps=cast(t["v_eps"]))
    return {"tool_geometry": geom, "tool_motion": jax.tree_util.tree_map(cast, motion), "tool_params": params}


def kernel_params(problem: Problem, params):
    """KernelParams of the problem for material parameters ``params`` (None without kernel
    updates and failure)."""
    if problem.model.kernel is None:
        return None
    d, kb, spg, ps = problem.dtype, problem.kernel_build, problem.scene["spg"], problem.particles

    return KernelParams(
        fs=jnp.asarray(spg["FS"], d), fs_band=jnp.asarray(spg["failure_band"], d),
        stretch=jnp.asarray(spg["STRETCH"], d),
        grid_origin=jnp.asarray(kb.grid.origin, d), cell_size=jnp.asarray(kb.grid.cell_size, d),
        support0=jnp.asarray(kb.support, d), spacing0=jnp.asarray(ps.spacing, d),
        volume0=jnp.asarray(ps.volume, d), m_interior=jnp.asarray(kb.m_interior, d),
        bonds0=jnp.sum(kb.mask, axis=1, dtype=jnp.int32) - 1,
        safety=jnp.asarray(problem.scene["time"]["safety"], d),
    )


def initial_state(problem: Problem, params, v0) -> State:
    """State at t = 0 with velocity v0 [N, 3] (m/s): stress-free, the initial kernel."""
    X = jnp.asarray(problem.particles.X, problem.dtype)
    kernel = None
    if problem.model.kernel is not None:
        kb = problem.kernel_build
        kernel = initial_kernel(problem.model.kernel, problem.ops, X, kb.idx, kb.mask, params.shear_modulus)
    return init_state(problem.model, X, v0, params, problem.dtype, kernel=kernel)


def initial_velocity(problem: Problem):
    """[N, 3] initial velocity of the scene (m/s), prescribed components at their t=0 value."""
    v0 = np.broadcast_to(np.asarray(problem.scene["initial"]["velocity"], float) * time_scale(problem.scene), (problem.n, 3)).copy()
    return jnp.asarray(v0, problem.dtype)


def simulate(problem: Problem, params, v0, n_steps: int | None = None, dt=None):
    """Pure, differentiable run of ``n_steps`` steps (one scan): returns (final State, records).

    params: material parameter pytree; v0: [N, 3] initial velocity (m/s).
    """
    ctx = make_context(problem, params, dt)
    state = initial_state(problem, params, v0)
    return run_chunk(problem.model, ctx, state, problem.n_steps if n_steps is None else n_steps)


@dataclasses.dataclass
class RunResult:
    """Outputs of ``run``: summary dict, history columns, final state, output folder."""

    summary: dict
    history: dict
    state: State
    out_dir: Path | None


def frame_fields(problem: Problem, state: State) -> dict:
    """Per-particle fields for a ParaView frame (SI units)."""
    s = voigt_stress(state.sigma)
    sig = np.asarray(state.sigma, float)
    dev = sig - np.trace(sig, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
    fields = {
        "displacement_m": np.asarray(state.x, float) - problem.particles.X,
        "velocity_m_s": np.asarray(state.v, float),
        "stress_Pa": sig,
        "von_mises_Pa": np.sqrt(1.5 * np.sum(dev * dev, axis=(1, 2))),
        "pressure_Pa": -np.asarray(s[:, :3], float).mean(axis=1),
        "effective_plastic_strain": np.asarray(state.history.get("eps_p", jnp.zeros(problem.n)), float),
        "part": np.asarray(problem.particles.part),
        "shepard_fallback": np.asarray((problem.ops if state.kernel is None else state.kernel.ops).degenerate, np.uint8),
    }
    if problem.model.kernel is not None and problem.model.kernel.idam:
        kp = kernel_params(problem, material_params(problem.scene, problem.dtype))
        fields["damage"] = np.asarray(kernel_damage(kp, state.kernel), float)
    if "T" in state.history:
        fields["temperature_K"] = np.asarray(state.history["T"], float)
    return fields


# The energy balance of central difference has an O(1) error on the step of an impulsive start
# (a velocity jump does its work before the internal forces respond; the offset is the strain
# energy of one step and stays constant, so its relative size decays as 1/n). The host check and
# the reported maximum skip this many initial steps.
ENERGY_CHECK_START = 20


def energy_error(history: dict, initial_energy: float, scale_before: float = 0.0):
    """Relative energy-balance error per step: (E^n - W^n - E_0) / scale, with E^n - W^n the
    column ``energy_balance_J`` (leapfrog's conserved energy less the work done, at t^n:
    ``integrate.leapfrog_balance``).

    scale: the largest of |E_0|, the total energy and |W_ext| reached so far (J), including
    ``scale_before`` from earlier steps (so a run can be checked chunk by chunk).
    Returns (errors [T], scale reached at the last step).
    """
    bal = history["energy_balance_J"] - initial_energy
    scale = energy_scale(history, initial_energy, scale_before)
    return bal / np.where(scale > 0, scale, 1.0), float(scale[-1]) if scale.size else scale_before


def energy_scale(history: dict, initial_energy: float, scale_before: float = 0.0):
    """[T] energy scale of ``energy_error`` (J) after each step."""
    e = history["kinetic_energy_J"] + history["internal_energy_J"] + history["stabilization_energy_J"]
    return np.maximum.accumulate(np.maximum.reduce([
        np.abs(e), np.abs(history["external_work_J"]), np.full(e.shape, max(abs(initial_energy), scale_before)),
    ]))


def _raise_state_error(state: State, problem: Problem):
    code = int(state.error)
    if code:
        raise SimulationError(
            f"non-finite {ERROR_QUANTITY[code]} at step {int(state.error_step)} "
            f"(t = {int(state.error_step) * problem.dt:.4g} s), particle {int(state.error_particle)} "
            f"at X = {np.round(problem.particles.X[int(state.error_particle)], 6).tolist()} m: "
            f"the run is unstable (time step too large for the stiffness, or a material/contact blow-up)"
        )


def separated_particles(x, idx, mask, support):
    """Particles that have moved out of reach of every neighbour of their kernel: [M] indices.

    x: [N, 3] current positions (m); idx, mask: [N, K] the kernel's neighbour lists (the self
    slot included); support: [N, 3] reference support half-widths (m). A particle is separated
    when its nearest listed neighbour is farther than the widest reference half-width: in a
    total-Lagrangian kernel without bond failure the material around a particle cannot open
    that far (it would take a volume growth of DX^3 in every direction), so such a particle is a
    spurious fragment. Host side (numpy)."""
    n = x.shape[0]
    other = mask & (idx != np.arange(n)[:, None])
    d = np.linalg.norm(x[np.minimum(idx, n - 1)] - x[:, None, :], axis=-1)
    nearest = np.min(np.where(other, d, np.inf), axis=1)
    return np.flatnonzero(np.isfinite(nearest) & (nearest > support.max(axis=1)))


def _separation(problem: Problem, state: State, t_phys: float) -> dict | None:
    """The particles of a fixed total-Lagrangian run that have left every kernel neighbour
    (``separated_particles``) at this state: None, or {count, first particle, t (s), X, x (m),
    speed (m/s)}."""
    kb = problem.kernel_build
    x = np.asarray(state.x, float)
    far = separated_particles(x, np.asarray(kb.idx), np.asarray(kb.mask), np.asarray(kb.support, float))
    if not far.size:
        return None
    p = int(far[0])
    return {"count": int(far.size), "particle": p, "t": t_phys, "X": np.round(problem.particles.X[p], 6).tolist(),
            "x": np.round(x[p], 6).tolist(), "speed": float(np.linalg.norm(np.asarray(state.v[p], float)))}


def _separation_warning(sep: dict, most: int) -> str:
    return (f"particles separated from their total-Lagrangian kernel: up to {most} particle(s) out of reach of every kernel neighbour "
            f"(first by t = {sep['t']:.4g} s: particle {sep['particle']} from X = {sep['X']} m, then at {sep['x']} m, "
            f"|v| = {sep['speed']:.4g} m/s). The material cannot open that far without bond failure: the "
            f"particle has slid through its neighbours or flown off (a spurious mode), so local fields there "
            f"are wrong and extreme-position outputs may be too (check spg.DX, typically 1.4-1.8, and the "
            f"resolution)")


class RunMonitor:
    """Host side of one run: checks each chunk (non-finite values, energy balance), keeps its
    records, and builds the history and summary at the end (``finish``).

    e0: initial kinetic energy (J). The energy check covers the steps from ENERGY_CHECK_START
    steps after loading starts (t = 0, or the first contact of a run from rest).
    """

    def __init__(self, problem: Problem, ctx: StepContext, state: State):
        v = np.asarray(state.v, float)
        self.problem = problem
        self.e0 = 0.5 * float(np.sum(np.asarray(ctx.mass, float) * np.sum(v * v, axis=1)))
        self.tol = problem.scene["output"]["energy_tolerance"]
        self.records, self.checked, self.scale, self.loaded = [], 0, 0.0, 0
        self.separation, self.separated_max = None, 0  # first separation seen (``_separation``), most at once
        self.warnings = []  # (category, text) of the summary's warnings, set by ``finish``

    def check(self, rec, state: State, keep: bool = True):
        """Check one chunk's records (kept in the history when ``keep``); raises SimulationError."""
        problem = self.problem
        rec = jax.tree_util.tree_map(np.asarray, rec)
        if problem.model.adaptive_dt:  # drop the frozen steps past the end time
            moved = np.concatenate([[True], np.diff(rec["time_s"]) > 0])
            rec = {k: v[moved] for k, v in rec.items()}
        _raise_state_error(state, problem)
        if keep and problem.model.kernel is None and problem.kernel_build is not None:  # fixed TL kernel
            sep = _separation(problem, state, float(state.time) * time_scale(problem.scene))
            if sep is not None:
                self.separation = self.separation or sep
                self.separated_max = max(self.separated_max, sep["count"])
        # only this chunk's rows, carrying the energy scale (no quadratic re-check)
        err, new_scale = energy_error(rec, self.e0, self.scale)
        loaded = self.loaded + np.cumsum(energy_scale(rec, self.e0, self.scale) > 0)
        err[loaded <= ENERGY_CHECK_START] = 0.0
        worst = int(np.argmax(np.abs(err))) if err.size else 0
        if err.size and abs(err[worst]) > self.tol:
            v = np.linalg.norm(np.asarray(state.v, float), axis=1)
            p = int(np.argmax(v))
            raise SimulationError(
                f"energy balance error {err[worst]:+.1%} at step {self.checked + worst} (t = {rec['time_s'][worst]:.4g} s) "
                f"exceeds output.energy_tolerance = {self.tol:g}; fastest particle {p} at |v| = {v[p]:.4g} m/s: "
                f"the run is unstable (reduce time.dt / time.safety) or energy is lost"
            )
        if keep:
            self.records.append(rec)
            self.checked += err.size
            self.scale = new_scale
            self.loaded = int(loaded[-1]) if loaded.size else self.loaded

    def finish(self, state: State, wall: float, compile_s: float, status: str, error_msg) -> tuple[dict, dict]:
        """(summary, history) of the run: history in physical time, tool work integrals and
        filtered thrust and torque."""
        problem, e0 = self.problem, self.e0
        hist = {k: np.concatenate([r[k] for r in self.records]) for k in self.records[0]} if self.records else {}
        checked_mask = None
        if hist:
            hist = {"step": np.arange(hist["time_s"].size, dtype=float), **hist}
            hist["energy_error"] = energy_error(hist, e0)[0]
            checked_mask = np.cumsum(energy_scale(hist, e0) > 0) > ENERGY_CHECK_START
            hist = physical_time(hist, time_scale(problem.scene))
            if "friction_power_W" in hist:  # work integrals of the tool (J), per step dt
                dts = np.diff(np.concatenate([[0.0], hist["time_s"]]))
                hist["tool_work_J"] = np.cumsum(hist["tool_power_W"] * dts)
                hist["friction_work_J"] = np.cumsum(hist["friction_power_W"] * dts)
            if "thrust_N" in hist and problem.scene["tool"]["filter_window"] > 0:
                hist.update(filtered_tool_reactions(hist, problem.scene["tool"]["filter_window"]))
        summary = summarize(problem, hist, int(state.step), wall, compile_s, status, error_msg, checked_mask, state)
        summary["separated_particles"] = self.separated_max
        self.warnings = [(ScalingWarning, w) for w in summary["warnings"]]
        if self.separation is not None:
            self.warnings.append((SeparationWarning, _separation_warning(self.separation, self.separated_max)))
        summary["warnings"] = [w for _, w in self.warnings]
        return summary, hist


def _write_outputs(out: Path | None, summary: dict, hist: dict) -> None:
    from . import io

    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    io.write_summary(out / "summary.json", summary)
    if hist:
        io.write_history_csv(out / "history.csv", hist)


def _max_chunks(problem: Problem) -> int:
    # adaptive runs: chunks until the end time; a step that collapses below 1/50 of the
    # initial one (extreme compression, inverted particles) stops the run
    return math.ceil(problem.n_steps / problem.chunk_steps) * (50 if problem.model.adaptive_dt else 1)


def _collapsed(problem: Problem, state: State) -> SimulationError:
    return SimulationError(
        f"time step collapsed: t = {float(state.time):.4g} s of {problem.end_time:.4g} s after "
        f"{int(state.step)} steps (the current configuration is compressed or inverted)"
    )


def _reached(problem: Problem, t: float) -> bool:
    """Whether the model clock t (s) has reached ``problem.end_time``, up to the rounding of
    the run's precision (a float32 clock lands within a few ulps of a float64 end time)."""
    tol = max(1e-9, 8 * float(np.finfo(problem.dtype).eps))
    return t >= problem.end_time * (1 - tol)


def run(problem: Problem, out_dir: str | Path | None = None, progress: bool = True, write_frames: bool = True) -> RunResult:
    """Chunked run with host checks between chunks; writes outputs when ``out_dir`` is given."""
    from . import io  # host-side I/O only

    params = material_params(problem.scene, problem.dtype)
    ctx = make_context(problem, params)
    state = initial_state(problem, params, initial_velocity(problem))
    monitor = RunMonitor(problem, ctx, state)
    out = Path(out_dir) if out_dir is not None else None
    frames = io.FrameWriter(out, "particles") if (out is not None and write_frames) else None
    ts = time_scale(problem.scene)
    if frames is not None:
        frames.write(0.0, np.asarray(state.x, float), frame_fields(problem, state))
    frame_interval = problem.end_time / max(1, problem.scene["output"]["frames"])  # model time (s)
    next_frame = frame_interval
    t0 = time.perf_counter()
    compiled = run_chunk.lower(problem.model, ctx, state, n_steps=problem.chunk_steps).compile()
    compile_s = time.perf_counter() - t0
    bar = io.Progress(problem.n_steps, problem.end_time, disable=not progress)
    status, error_msg = "completed", None
    t_run = time.perf_counter()
    try:
        for _ in range(_max_chunks(problem)):
            before = state
            state, rec = compiled(ctx, state)
            regrown = 0
            while state.kernel is not None and int(state.kernel.overflow):
                # an unstable run overflows the neighbour grid too: report the instability first
                monitor.check(rec, state, keep=False)
                if regrown == MAX_REGROW:
                    raise SimulationError(
                        f"kernel capacity still overflows after {MAX_REGROW} reallocations "
                        f"(flags {int(state.kernel.overflow)}, {_describe_kernel(problem)})")
                problem, before = _grow_kernel(problem, int(state.kernel.overflow), before, state)
                monitor.problem = problem
                ctx = make_context(problem, params)
                compiled = run_chunk.lower(problem.model, ctx, before, n_steps=problem.chunk_steps).compile()
                state, rec = compiled(ctx, before)
                regrown += 1
            monitor.check(rec, state)
            bar.update(min(int(state.step), problem.n_steps), float(state.time))
            t = float(state.time)
            if _reached(problem, t) or t >= next_frame * (1 - 1e-9):
                if frames is not None:
                    frames.write(t * ts, np.asarray(state.x, float), frame_fields(problem, state))
                next_frame = (math.floor(t / frame_interval * (1 + 1e-9)) + 1) * frame_interval
            if _reached(problem, t):
                break
        else:
            if problem.model.adaptive_dt:
                raise _collapsed(problem, state)
    except SimulationError as e:
        status, error_msg = "failed", str(e)
    finally:
        bar.close()
        if frames is not None:
            frames.close()
    summary, hist = monitor.finish(state, time.perf_counter() - t_run, compile_s, status, error_msg)
    for category, text in monitor.warnings:
        warnings.warn(text, category, stacklevel=2)
    _write_outputs(out, summary, hist)
    if status == "failed":
        raise SimulationError(error_msg)
    return RunResult(summary, hist, state, out)


class BatchUnavailable(ValueError):
    """Problems that cannot run as one vmapped batch (different shapes or static settings), or a
    batch member whose kernel capacity overflowed: run them one by one."""


def batchable(problems) -> str | None:
    """None if ``problems`` can run as one vmapped batch, else the reason they cannot."""
    p0 = problems[0]
    for p in problems[1:]:
        if p.model != p0.model:
            return "the static model differs (material model, kernel settings or capacities, tool, probes)"
        if p.n != p0.n or p.dtype != p0.dtype or p.chunk_steps != p0.chunk_steps:
            return "the particle count, precision or chunk length differs"
        if not p0.model.adaptive_dt and p.n_steps != p0.n_steps:
            return "the number of (fixed) steps differs"
        shapes = lambda q: [a.shape for a in jax.tree_util.tree_leaves(q.ops)]
        if shapes(p) != shapes(p0):
            return "the kernel arrays differ in shape"
    return None


def run_batch(problems, out_dirs=None) -> list:
    """Run problems that differ only in values (material, contact, failure parameters, BC and
    tool values) as one ``vmap``-ed batch: one compile, every chunk advances all members. Each
    member is checked as in ``run``; a member that fails is reported (its result is the
    SimulationError) while the others go on. Returns [RunResult | SimulationError].

    Raises BatchUnavailable when the problems cannot be batched (``batchable``) or when a
    member's kernel capacity overflows (the caller then runs them one by one with ``run``,
    which regrows capacities).
    """
    reason = batchable(problems)
    if reason:
        raise BatchUnavailable(reason)
    p0 = problems[0]
    params = [material_params(p.scene, p.dtype) for p in problems]
    ctxs = [make_context(p, prm) for p, prm in zip(problems, params)]
    states = [initial_state(p, prm, initial_velocity(p)) for p, prm in zip(problems, params)]
    monitors = [RunMonitor(p, c, s) for p, c, s in zip(problems, ctxs, states)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    ctx, state = stack(ctxs), stack(states)
    t0 = time.perf_counter()
    step = jax.jit(jax.vmap(lambda c, s: run_chunk(p0.model, c, s, n_steps=p0.chunk_steps)))
    compiled = step.lower(ctx, state).compile()
    compile_s = time.perf_counter() - t0
    t_run = time.perf_counter()
    failed = [None] * len(problems)
    done = [False] * len(problems)
    member = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
    for _ in range(max(_max_chunks(p) for p in problems)):
        state, rec = compiled(ctx, state)
        for i, p in enumerate(problems):
            if failed[i] is not None or done[i]:
                continue
            s_i = member(state, i)
            if s_i.kernel is not None and int(s_i.kernel.overflow):
                raise BatchUnavailable(f"member {i}: kernel capacity overflow (run it alone to regrow)")
            try:
                monitors[i].check(member(rec, i), s_i)
            except SimulationError as e:
                failed[i] = e
            done[i] = _reached(p, float(s_i.time))
        if all(d or f is not None for d, f in zip(done, failed)):
            break
    wall = time.perf_counter() - t_run
    results = []
    for i, p in enumerate(problems):
        s_i = member(state, i)
        if failed[i] is None and not done[i]:
            failed[i] = _collapsed(p, s_i)
        status, msg = ("failed", str(failed[i])) if failed[i] is not None else ("completed", None)
        # the batch's wall time is shared: each member is charged its share
        summary, hist = monitors[i].finish(s_i, wall / len(problems), compile_s, status, msg)
        summary["batch_size"] = len(problems)
        _write_outputs(Path(out_dirs[i]) if out_dirs else None, summary, hist)
        results.append(failed[i] if failed[i] is not None else RunResult(summary, hist, s_i, None))
    return results


MAX_REGROW = 4

# history columns that are rates (per second): divided by time_scale for physical time
RATE_COLUMNS = ("tool_power_W", "friction_power_W")


def physical_time(hist: dict, ts: float) -> dict:
    """History in physical time for a run sped up by ``ts`` (time.time_scale): ``time_s`` x ts
    (the model's own clock kept as ``model_time_s``), power columns / ts. Forces, torques,
    travel and energies are the same in both clocks."""
    if ts == 1.0:
        return hist
    out = {**hist, "model_time_s": hist["time_s"], "time_s": hist["time_s"] * ts}
    for k in RATE_COLUMNS:
        if k in out:
            out[k] = out[k] / ts
    return out


def filtered_tool_reactions(hist: dict, window: float) -> dict:
    """Thrust and torque averaged over a centred window of tool travel (m): columns
    ``thrust_filtered_N`` and ``torque_filtered_Nm`` (``signal.travel_average``)."""
    from .signal import travel_average

    x = hist["tool_travel_m"]
    return {"thrust_filtered_N": travel_average(x, hist["thrust_N"], window),
            "torque_filtered_Nm": travel_average(x, hist["torque_Nm"], window)}


def _describe_kernel(problem: Problem) -> str:
    c = problem.model.kernel
    return (f"K = {c.capacity}, KT = {c.transpose_capacity}, broken capacity = {c.broken_capacity}, "
            f"cell capacity = {c.cell_capacity}, grid {c.grid_dims}")


def _grow_kernel(problem: Problem, flags: int, before: State, after: State):
    """Larger capacities after an overflow in a chunk (host side): returns the problem with the
    new KernelConfig / search grid and the pre-chunk state re-padded to them."""
    from .kernel import BROKEN_OVERFLOW, NEIGHBOR_OVERFLOW, TRANSPOSE_OVERFLOW, pad_kernel

    cfg, kb = problem.model.kernel, problem.kernel_build
    new, grid = cfg, kb.grid
    if flags & NEIGHBOR_OVERFLOW:  # row too long, cell too full or a centre outside the grid
        x = np.concatenate([np.asarray(before.x, float), np.asarray(after.x, float)])
        a = kb.support * (1.25 if cfg.scheme == 1 else 1.0)
        x = x[np.all(np.isfinite(x), axis=1)]
        grid = GridSpec.for_points(x, a, margin=0.5, cell_slack=0.25)
        new = dataclasses.replace(new, capacity=_round8(1.5 * cfg.capacity), grid_dims=grid.dims,
                                  cell_capacity=int(math.ceil(1.5 * cfg.cell_capacity)) + 1)
    if flags & TRANSPOSE_OVERFLOW:
        new = dataclasses.replace(new, transpose_capacity=_round8(1.5 * cfg.transpose_capacity))
    if flags & BROKEN_OVERFLOW:
        new = dataclasses.replace(new, broken_capacity=_round8(2 * cfg.broken_capacity))
    problem = dataclasses.replace(
        problem, model=dataclasses.replace(problem.model, kernel=new),
        kernel_build=dataclasses.replace(kb, grid=grid, cell_capacity=new.cell_capacity),
    )
    return problem, dataclasses.replace(before, kernel=pad_kernel(before.kernel, cfg, new))


def _smallest_step(hist: dict, dt: float) -> float:
    """Smallest step of a run (s), not counting the final one cut to land on the end time."""
    if not hist or hist["time_s"].size < 2:
        return dt
    t = hist.get("model_time_s", hist["time_s"])  # the model's clock (time scaling)
    return float(np.diff(np.concatenate([[0.0], t]))[:-1].min())


def summarize(problem: Problem, hist: dict, steps_done: int, wall: float, compile_s: float, status: str, error_msg,
              checked_mask=None, state: State | None = None) -> dict:
    """summary.json of a run; checked_mask [T] bool: the steps the energy check covers (the
    first ENERGY_CHECK_START steps after loading starts are not); state: the final state."""
    from .io import device_description

    parts = problem.particles.part
    added = {
        f"part_{int(p)}": float(problem.added_mass[parts == p].sum() / problem.base_mass[parts == p].sum())
        for p in np.unique(parts)
    }
    e_err = float(np.max(np.abs(hist["energy_error"][checked_mask]), initial=0.0)) if hist else float("nan")
    base, added_total = float(problem.base_mass.sum()), float(problem.added_mass.sum())
    return {
        "scene": problem.scene["name"],
        "status": status,
        "error": error_msg,
        "n_particles": problem.n,
        "n_steps": steps_done,
        "dt_s": problem.dt,  # the initial (maximal) step of an adaptive run
        "dt_min_s": _smallest_step(hist, problem.dt),
        "dt_critical_s": problem.dt_critical,
        "end_time_s": float(hist["time_s"][-1]) if hist else 0.0,
        "wall_s": wall,
        "compile_s": compile_s,
        "particle_steps_per_s": problem.n * steps_done / wall if wall > 0 else float("nan"),
        "precision": problem.scene["output"]["precision"],
        "device": device_description(),
        "energy_error": e_err,
        "mass_kg": base + added_total,
        # no particle is ever removed: the mass carried at the end is the mass at the start
        "mass_error": _mass_error(problem, state),
        "time_scale": time_scale(problem.scene),
        "rate_physical": bool(problem.scene["time"]["rate_physical"]),
        "mass_scale": (base + added_total) / base,
        "added_mass_fraction": added_total / base,
        "added_mass_fraction_by_part": added,
        **_scaling_check(problem, hist),
        "neighbor_capacity": problem.neighbor_capacity,
        "shepard_fallback_particles": problem.degenerate,
        "material": problem.scene["material"]["model"],
        **_kernel_summary(problem, hist),
    }


def _mass_error(problem: Problem, state: State | None) -> float:
    """Fraction of the model mass not carried by the final state: particles are never removed,
    so only a particle whose position is no longer finite could lose its mass (0 exactly when
    all N particles are there)."""
    if state is None:
        return 0.0
    mass = problem.base_mass + problem.added_mass
    carried = np.all(np.isfinite(np.asarray(state.x, float)), axis=1)
    return float(1.0 - mass[carried].sum() / mass.sum())


class RunWarning(UserWarning):
    """A run completed, but part of its result is unreliable (the summary's ``warnings``)."""


class ScalingWarning(RunWarning):
    """Time or mass scaling too aggressive for a quasi-static process."""


class SeparationWarning(RunWarning):
    """Particles of a total-Lagrangian run left every neighbour of their kernel (a spurious mode)."""


# the kinetic-to-internal energy ratio is taken where the internal energy has reached this
# fraction of its maximum (before, both are round-off and their ratio means nothing)
KINETIC_CHECK_FROM = 0.05


def _scaling_check(problem: Problem, hist: dict) -> dict:
    """kinetic_to_internal_max (max E_kin / E_int once E_int > 5 % of its maximum) and the
    warnings of a scaled run whose kinetic energy exceeds output.kinetic_warning of E_int."""
    out = {"kinetic_to_internal_max": float("nan"), "warnings": []}
    if not hist:
        return out
    e_int = hist["internal_energy_J"]
    big = e_int >= KINETIC_CHECK_FROM * np.max(e_int, initial=0.0)
    if np.max(e_int, initial=0.0) > 0 and big.any():
        out["kinetic_to_internal_max"] = float(np.max(hist["kinetic_energy_J"][big] / e_int[big]))
    limit = problem.scene["output"]["kinetic_warning"]
    scaled = time_scale(problem.scene) > 1.0 or float(problem.added_mass.sum()) > 0.0
    if scaled and out["kinetic_to_internal_max"] > limit:
        out["warnings"].append(
            f"kinetic energy reached {out['kinetic_to_internal_max']:.3g} of the internal energy "
            f"(output.kinetic_warning = {limit:g}) with time_scale = {time_scale(problem.scene):g} and "
            f"{float(problem.added_mass.sum() / problem.base_mass.sum()):.3g} added mass: the scaling is too "
            f"aggressive for a quasi-static process (lower time.time_scale or time.mass_scaling_dt)")
    return out


KERNEL_NAMES = {-1: "total Lagrangian", 0: "updated Lagrangian", 1: "Eulerian", 2: "pseudo-Lagrangian"}


def _kernel_summary(problem: Problem, hist: dict) -> dict:
    cfg = problem.model.kernel
    if cfg is None:
        return {"kernel": KERNEL_NAMES[-1], "kernel_updates": False, "bond_failure": False}
    out = {"kernel": KERNEL_NAMES[cfg.scheme], "kernel_updates": cfg.rebases, "smstep": cfg.smstep,
           "neighbor_capacity": cfg.capacity, "transpose_capacity": cfg.transpose_capacity,
           "bond_failure": bool(cfg.idam)}
    if cfg.idam and hist:
        out.update(idam=cfg.idam, broken_bonds=int(hist["broken_bonds"][-1]),
                   broken_fraction=float(hist["broken_fraction"][-1]))
    return out
