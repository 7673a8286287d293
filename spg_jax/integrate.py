"""Explicit central-difference time integration of SPG, assembled from the components a scene uses.

One step (LS-DYNA ordering, velocities at half steps):

    f^n      = f_ext - G^T(V^ P^n) - (q^n - A^T q^n)            internal + stabilization force
    v^{n+½}  = v^{n-½} + dt f^n / m ;  prescribed components overwritten (reaction recorded)
    x^{n+1}  = x^n + dt v^{n+½}
    dF       = G (dt v^{n+½}),  F_mid = F^n + dF/2,  dL = dF F_mid^-1
    sigma^{n+1} = material(hughes_winget(sigma^n, skew dL), sym dL)       (objective update)
    q^{n+1}  = R q_c + (q^n - q_c) + kappa (du - A du)      (rate form of q_c + kappa (d - A d), kernel_update.py)

P^ = det(F) sigma F^-T is the first Piola–Kirchhoff stress relative to the kernel reference X^,
so the force equals sum_N V_N sigma_N grad_x Psi_J(x_N) and conserves linear and angular
momentum exactly (sum_J grad Psi_J = 0; sum_J x_J (x) grad Psi_J = F).

Energies (J), recorded after each step at t^{n+½}: kinetic 1/2 m |v^{n+½}|^2 (half-step
velocity, as LS-DYNA's GLSTAT; it changes by exactly the work of all forces with the
node-centred velocity); internal from the midpoint rule V_mid (sigma^n + sigma^{n+1})/2 : d_eps,
stabilization (q^n + q^{n+1})/2 . dr (= 1/2 kappa |r|^2 exactly), both averaged between t^n and
t^{n+1}; external work of applied forces and of the reactions of prescribed motion up to step n,
sum_k f^k . (v^{k-½} + v^{k+½})/2 dt. The energy check balances instead the energy central
difference conserves, at t^n (``leapfrog_balance``: kinetic 1/2 v^{n-½} . M v^{n+½}). Errors inside the loop become codes in the state (first step, particle, quantity) that
the host raises after the chunk.
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from .contact.tool import ToolMotion, tool_contact
from .contact.wall import wall_force, wall_projection
from .kernel_update import KernelConfig, KernelGeometry, KernelState, bonds_changed, update as kernel_update
from .parameters import RunParams
from .timestep import gerschgorin_rows, lanczos_max
from .linalg3 import adjugate3, det3, inv3, sym3_eigvals
from .materials.elastic import elastic_update
from .materials.johnson_cook import (JohnsonCookOptions, equivalent_strain_rate, flow_stress, homologous_temperature,
                                     jc_update, thermal_factor)
from .materials.objective import hughes_winget, rotation_matrix
from .smoothing import SPGOperators, resisting_force
from .status import (CONTACT_OVERFLOW, CONTACT_UNRESOLVED, ELEMENT_INVERTED, NONFINITE, NONFINITE_STRESS,
                     NONFINITE_TEMPERATURE, NONFINITE_VELOCITY)
from . import hexahedron, thermal
from .materials import assignment


PROBE_QUANTITIES = ("velocity", "displacement", "position", "radial", "stress", "pressure", "reaction_force",
                    "temperature")


@dataclasses.dataclass(frozen=True)
class Model:
    """Static description of what the step computes (hashable; changing it recompiles).

    material: "elastic" | "johnson_cook"; jc_options: JohnsonCookOptions for JC;
    prescribed_motion: whether any particle has prescribed velocity components;
    external_force: whether a constant external force field is applied;
    wall: "" (none), "penalty" or "kinematic": the rigid planar wall's method (frictionless,
    ``contact.wall``);
    adaptive_dt: shrink the step with the compression of the current configuration
    (``adaptive_step``) and stop exactly at ``Static.end_time``;
    probes: tuple of (name, quantity, component, reduce) recorded every step; component an int
    in 0..2 (stress: 0..5 in Voigt order xx, yy, zz, xy, yz, zx; radial: the axis; pressure:
    unused); reduce "mean" | "max" | "min" | "sum" over the probe's set;
    kernel: ``kernel_update.KernelConfig`` when the kernel is updated or bonds can fail (None: the
    initial kernel for the whole run, ``Static.ops``);
    tool: whether a rigid moving tool (``contact.tool``: penalty + Coulomb friction) is present;
    contact_capacity: the tool contact's candidate slots M (``contact.tool.tool_contact``'s broad
    phase; 0: every particle is evaluated); friction_limit: the tool's friction is limited to
    ``ContactParams.vc`` x the particle's area V^(2/3), x the Johnson–Cook thermal factor of its
    temperature when one is carried (``friction_limit``);
    plastic_stabilization: how the stabilization behaves in Johnson–Cook plastic flow
    (``material_update``): "tangent" (stiffness scaled by H / (3G + H)) or "shared_yield"
    (elastic stiffness, its shear stress shares the particle's yield surface);
    thermal_substeps, thermal_interval: 0 without heat conduction; else conduction runs every
    thermal_interval steps in thermal_substeps sub-steps (``thermal.conduction_plan``): the
    temperature field with conduction, friction heating and thermal boundary conditions
    (``Static.thermal``, ``State.heat``);
    fem: hexahedron elements in the scene (``hexahedron``: ``Static.fem``, ``State.fem``,
    ``RunParams.fem``); erosion: their elements can be deleted (fem.EFFEPS > 0);
    hourglass_plastic: how the hexahedra's hourglass force behaves in plastic flow
    (``hexahedron``): "shared_yield" (it shares the element's yield surface) or "elastic";
    hourglass_viscous: the hexahedra's hourglass control is the viscous form (fem.IHQ 1-3), not
    the stiffness form (IHQ 4; ``hourglass_plastic`` then does not apply).
    """

    material: str = "elastic"
    jc_options: JohnsonCookOptions | None = None
    prescribed_motion: bool = False
    external_force: bool = False
    wall: str = ""
    adaptive_dt: bool = False
    probes: tuple = ()
    kernel: KernelConfig | None = None
    tool: bool = False
    contact_capacity: int = 0
    friction_limit: bool = False
    plastic_stabilization: str = "tangent"
    thermal_substeps: int = 0
    thermal_interval: int = 0
    fem: bool = False
    erosion: bool = False
    hourglass_plastic: str = "shared_yield"
    hourglass_viscous: bool = False


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "ops", "volume", "added_mass", "dt", "bc_mask", "bc_entry", "bc_ramp_s", "bc_stop_s", "bc_curves", "f_ext",
        "probe_sets",
        "time_scale", "rate_scale", "wall_point", "wall_normal", "end_time", "x_initial", "safety", "kernel_geometry",
        "tool_geometry", "tool_origin", "tool_rotation", "tool_curves", "thermal", "fem", "spg_share", "materials",
        "present",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Static:
    """What the set-up fixes for a run (pytree of arrays), apart from the parameters a user may
    vary or fit (``parameters.RunParams``) and from the state.

    ops: SPGOperators of the initial kernel; volume: [N] nodal volumes (m^3); added_mass: [N]
    (kg, mass scaling); dt: the base step (s); bc_mask: [N, 3] bool prescribed components;
    bc_entry: [N, 3] int32, the bc entry whose velocity (``MotionParams.bc_velocity``) a
    prescribed component follows (-1: held at zero); bc_ramp_s: [N, 3] linear ramp time (s of
    model time, 0 = step); bc_stop_s: [N, 3] model time after which the prescribed velocity is
    zero (s, inf = never); bc_curves: (times [B, K] s of model time, factors [B, K]) each bc
    entry's velocity history (``problem.bc_curves``); f_ext: [N, 3] N; probe_sets: tuple of [N] bool set membership per
    probe; time_scale: the process speed-up (-): prescribed and initial velocities and the
    spindle speed are multiplied by it; rate_scale: time speed-up factor seen by rate-dependent
    materials (1 = physical time); wall_point: [3] m, wall_normal: [3] unit; end_time: s of
    model time, where adaptive runs stop; x_initial: [N, 3] initial positions (m, for
    displacements); safety: the time-step safety factor (-); kernel_geometry:
    ``kernel_update.KernelGeometry`` (None without kernel updates and failure); tool_geometry
    (``contact.FrictionDrill`` | ``contact.TriangleSurface``), tool_origin [3] (m, the tip at
    t = 0), tool_rotation [3, 3] (tool to world at t = 0), tool_curves (rpm times [K] s, rpm
    factors [K], feed times [L] s, feed factors [L]; model time, ``problem.tool_curves``): the
    tool, None without one;
    thermal: ``thermal.ThermalSetup`` (boundary conditions, initial temperatures), None without
    heat conduction; fem: ``hexahedron.HexMesh`` of the fem parts (None without); spg_share:
    (volume [n] m^3, added mass [n] kg) the SPG particles' own shares, with fem parts (None
    without: the nodes' are theirs); materials: ``assignment.MaterialMap`` with parts of their
    own material (``RunParams.material`` then has [M] leaves; None with one material); present: [N]
    bool, a run split over devices (``partition``): False at its inert padding, which no contact
    touches (None: every row is a particle of the problem). With fem parts
    the node arrays [N] hold every node: the n SPG particles first (a node on an SPG/FEM interface
    is one of them), then the nodes only elements use; ``ops`` (and a kernel state) cover the n
    particles alone (``spg_rows``).
    """

    ops: SPGOperators
    volume: jax.Array
    added_mass: jax.Array
    dt: jax.Array
    bc_mask: jax.Array
    bc_entry: jax.Array
    bc_ramp_s: jax.Array
    bc_stop_s: jax.Array
    bc_curves: tuple
    f_ext: jax.Array
    probe_sets: tuple
    time_scale: jax.Array
    rate_scale: jax.Array
    wall_point: jax.Array
    wall_normal: jax.Array
    end_time: jax.Array
    x_initial: jax.Array
    safety: jax.Array
    kernel_geometry: KernelGeometry | None = None
    tool_geometry: object = None
    tool_origin: jax.Array | None = None
    tool_rotation: jax.Array | None = None
    tool_curves: tuple | None = None
    thermal: thermal.ThermalSetup | None = None
    fem: hexahedron.HexMesh | None = None
    spg_share: tuple | None = None
    materials: assignment.MaterialMap | None = None
    present: jax.Array | None = None


def masses(static: Static, params: RunParams):
    """Particle masses [N] (kg): density x volume (of each material's share), plus the
    mass-scaling mass."""
    volume = static.volume if static.materials is None else static.materials.volume
    return assignment.share_sum(volume, params.material.density) + static.added_mass


def spg_masses(static: Static, params: RunParams, ops: SPGOperators):
    """The SPG particles' own masses [n] (kg; n the rows of ops): their SPG nodal volume x
    density plus their share of the mass-scaling mass, the mass of the SPG part's stable-step
    bound (at an interface node the node's mass also holds the elements' shares, which the SPG
    stiffness alone must not see)."""
    if static.spg_share is None:
        return spg_rows(masses(static, params), ops)
    volume, added = static.spg_share
    if static.materials is not None:
        volume = static.materials.spg_volume
    return assignment.share_sum(volume, params.material.density) + added


def point_material(static: Static, params: RunParams, ops: SPGOperators):
    """The material parameters at the SPG particles (leaves [n] with several materials, else
    ``params.material``); ops: the operators in use (n their rows)."""
    if static.materials is None:
        return params.material
    return assignment.at(params.material, spg_rows(static.materials.node, ops))


def node_material(static: Static, params: RunParams):
    """The material parameters at the nodes (leaves [N] with several materials)."""
    return params.material if static.materials is None else assignment.at(params.material, static.materials.node)


def element_material(static: Static, params: RunParams):
    """The material parameters at the hexahedra (leaves [E] with several materials)."""
    return params.material if static.materials is None else assignment.at(params.material, static.materials.element)


def tool_motion(static: Static, params: RunParams) -> ToolMotion:
    """The tool's motion in model time: the spin and feed (``MotionParams``) x time_scale x their
    histories' factors (``Static.tool_curves``)."""
    d = static.dt.dtype
    m = params.motion
    rpm_time, rpm_factor, feed_time, feed_factor = static.tool_curves
    return ToolMotion(static.tool_origin, static.tool_rotation, rpm_time, (m.tool_rpm * static.time_scale * rpm_factor).astype(d),
                      feed_time, (m.tool_feed * static.time_scale * feed_factor).astype(d))


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "x", "x_ref", "v", "F", "sigma", "q", "history", "time", "dt_prev", "step", "e_int",
        "e_stab", "w_ext", "status", "error_step", "error_particle", "kernel", "heat", "fem",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class State:
    """Evolving state.

    x: [N, 3] positions (m); x_ref: [N, 3] kernel reference X^ (m); v: [N, 3] velocity at
    n - 1/2 (m/s); F: [N, 3, 3] deformation gradient relative to X^ (= G x); sigma: [N, 3, 3]
    Cauchy stress (Pa); q: [N, 3] stabilization force kappa (d - A d) (N); history: dict of
    material history ([N] arrays: "eps_p", "T" when carried); F, sigma, q and the history are the
    SPG particles' (the first rows, ``spg_rows``): at a node only elements use they stay I, 0;
    time (s); dt_prev: the last step dt^{n-1/2} (s, negative before the first step); step (int);
    e_int, e_stab, w_ext: internal, stabilization energy and external work (J);
    status: int32 bits of ``status`` (0 = ok; set bits stay set); error_step, error_particle:
    the step and particle of the first non-finite value (0 while there is none);
    kernel: ``kernel_update.KernelState`` (current operators, bonds) or None (the set-up's kernel, ``Static.ops``);
    heat: ``thermal.HeatState`` (the heat added up, J; time since the last conduction) with heat
    conduction, else None; fem: ``hexahedron.HexState`` of the fem parts' elements, else None
    (their internal energy is part of e_int).
    """

    x: jax.Array
    x_ref: jax.Array
    v: jax.Array
    F: jax.Array
    sigma: jax.Array
    q: jax.Array
    history: dict
    time: jax.Array
    dt_prev: jax.Array
    step: jax.Array
    e_int: jax.Array
    e_stab: jax.Array
    w_ext: jax.Array
    status: jax.Array
    error_step: jax.Array
    error_particle: jax.Array
    kernel: KernelState | None = None
    heat: thermal.HeatState | None = None
    fem: hexahedron.HexState | None = None


def init_state(model: Model, x0, v0, material_params=None, dtype=jnp.float64, kernel=None, temperature=None,
               n_elements: int = 0, materials: assignment.MaterialMap | None = None) -> State:
    """Initial state at rest stress-free: x0 [N, 3] (m), v0 [N, 3] (m/s, taken as v^{-1/2});
    kernel: the initial ``KernelState`` when ``model.kernel`` is set; temperature: [N] K where
    a temperature is carried (default the material's T_room); n_elements: the hexahedra of the
    fem parts (``model.fem``); materials: ``Static.materials`` (where each material is)."""
    n = x0.shape[0]
    x0 = jnp.asarray(x0, dtype)
    history = {}
    at_nodes = assignment.at(material_params, None if materials is None else materials.node)
    at_elements = assignment.at(material_params, None if materials is None else materials.element)
    if model.material == "johnson_cook":
        history["eps_p"] = jnp.zeros(n, dtype)
        if model.jc_options.heating:
            t0 = at_nodes.T_room if temperature is None else temperature
            history["T"] = jnp.broadcast_to(jnp.asarray(t0, dtype), (n,))
    if model.kernel is not None and model.kernel.idam == 3:
        history["strain"] = jnp.zeros((n, 3, 3), dtype)
    e64 = jnp.zeros((), jnp.float64)
    i0 = jnp.zeros((), jnp.int32)
    return State(
        x=x0, x_ref=x0, v=jnp.asarray(v0, dtype), F=jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n, 3, 3)),
        sigma=jnp.zeros((n, 3, 3), dtype), q=jnp.zeros((n, 3), dtype), history=history,
        time=jnp.zeros((), dtype), dt_prev=-jnp.ones((), dtype), step=i0, e_int=e64, e_stab=e64, w_ext=e64,
        status=i0, error_step=i0, error_particle=i0, kernel=kernel,
        heat=thermal.HeatState.zero() if model.thermal_substeps else None,
        # with heat conduction an element's temperature is its corners' mean (``hex_update``)
        fem=hexahedron.init_hex_state(n_elements, model.material, dtype,
                                      at_elements.T_room if "T" in history and not model.thermal_substeps
                                      else None) if model.fem else None,
    )


def min_singular_value(F):
    """Smallest singular value over all particles of F [N, 3, 3] (closed-form eigenvalues of F^T F)."""
    lo, _, _ = sym3_eigvals(jnp.einsum("nba,nbc->nac", F, F))
    return jnp.sqrt(jnp.maximum(jnp.min(lo), 0.0))


def adaptive_step(static: Static, s: State):
    """dt^{n+1/2} = static.dt * min(1, min_N sigma_min(F_N)), capped at the time left to end_time.

    In the total-Lagrangian kernel the current gradient is grad_X Psi F^-1, so the internal
    stiffness grows at most as ||F^-1||^2 = 1 / sigma_min^2 and the critical step shrinks at most
    by sigma_min. With a rebuilt kernel the step is also scaled by the kernel's
    ``step_factor`` (local stiffening after bond loss, ``kernel_update.stiffening_step_factor``).
    The step is not differentiated (stop_gradient): gradients flow at fixed steps.
    """
    return capped_step(static, s, stable_step(static, s))


def end_reached(t, end_time, dtype):
    """Whether the model clock t (s) has reached end_time (s), up to the rounding of the run's
    precision (a float32 clock lands within a few ulps of a float64 end time); host or traced."""
    tol = max(1e-9, 8 * float(jnp.finfo(dtype).eps))
    return t >= end_time * (1 - tol)


def capped_step(static: Static, s: State, dt_stable):
    """The step dt_stable (s) capped at the time left to the end time (never negative)."""
    return jax.lax.stop_gradient(jnp.clip(jnp.minimum(dt_stable, static.end_time - s.time), 0.0, None))


# The adaptive step takes values on a geometric ladder, static.dt x 2^(-k / STEP_LEVELS): the step
# sequence is then piecewise constant in the parameters (a small change of a material or
# contact value moves no step, except where a factor crosses a level), so the gradient along the
# non-differentiated schedule is the derivative of the loss a fit sees. With a continuous
# factor, the schedule followed the parameters and a finite difference of the short drilling
# loss differed from the gradient by 2.3e-3 (relative); on the ladder they agree to 1.2e-8. A
# step is at most one level (2.2 %) below its stable value: the quick drilling preset takes
# 3,480 steps instead of 3,336 (+4.3 %, at the same cost per step).
STEP_LEVELS = 32  # ladder levels per halving of the step


def step_ladder(factor):
    """The largest ladder level 2^(-k / STEP_LEVELS) (k = 0, 1, ...) at or below factor [] (-),
    up to 1e-9 of a level (round-off below 1 stays at 1); 0 for factor 0."""
    ok = factor > 0
    level = jnp.floor(jnp.log2(jnp.where(ok, factor, 1.0)) * STEP_LEVELS + 1e-9)
    return jnp.where(ok, jnp.exp2(jnp.minimum(level, 0.0) / STEP_LEVELS), 0.0)


def stable_step(static: Static, s: State):
    """The adaptive step before its cap at the end time (s): static.dt x min(1, sigma_min(F)) x
    the kernel's step factor (and at most the fall of the hexahedra's characteristic length),
    rounded down to the step ladder (``STEP_LEVELS``), never above static.dt (penalty contacts
    size their stiffness alpha m / static.dt^2 for it)."""
    factor = jnp.minimum(1.0, min_singular_value(s.F))
    if s.kernel is not None:
        factor = factor * s.kernel.step_factor
    if s.fem is not None:  # the elements' stable step follows their characteristic length
        factor = jnp.minimum(factor, hexahedron.length_factor(static.fem, s.x, s.fem.eroded))
    return jax.lax.stop_gradient(static.dt * step_ladder(factor))


def internal_force(ops: SPGOperators, F, sigma, q):
    """Internal + stabilization force on the particles, [N, 3] (N), i.e. -(f_int) - f_stab terms.

    Returns the force *resisting* deformation: G^T(V^ P^) + (q - A^T q).
    """
    piola = jnp.einsum("nab,ncb->nac", sigma, adjugate3(F))  # J sigma F^-T = sigma adj(F)^T
    return resisting_force(ops, piola, q)


def prescribed_velocity(static: Static, params: RunParams, t):
    """Prescribed velocity [N, 3] (m/s, model) at model time t (s): the bc entry's velocity x
    time_scale x its history's factor (``Static.bc_curves``) x clip(t / ramp, 0, 1), zero after
    the stop time and where a component is held."""
    table = params.motion.bc_velocity
    times, factors = static.bc_curves
    if times.shape[1] > 1:  # a history: its factor at t (a constant factor 1 is no work)
        table = table * jax.vmap(jnp.interp, (None, 0, 0))(t, times, factors)[: table.shape[0], None]
    if table.shape[0] == 0:  # no bc entry: every prescribed component is held
        table = jnp.zeros((1, 3), table.dtype)
    held = static.bc_entry < 0
    comp = jnp.broadcast_to(jnp.arange(3), static.bc_entry.shape)
    v = jnp.where(held, 0.0, table[jnp.where(held, 0, static.bc_entry), comp] * static.time_scale)
    ramp = jnp.where(static.bc_ramp_s > 0, jnp.clip(t / jnp.where(static.bc_ramp_s > 0, static.bc_ramp_s, 1.0), 0, 1), 1.0)
    return jnp.where(t < static.bc_stop_s, v * ramp, 0.0)


def material_update(model: Model, params, sigma, history, d_eps, d_omega, dt, rate_scale, stab_shear_sq=None):
    """Objective stress update: rotate by Hughes–Winget, then the constitutive law.

    stab_shear_sq: [N] (Pa^2), with ``plastic_stabilization = "shared_yield"``: the square of
    the trial stabilization shear stress (``stabilization_shear_sq``), which shares the yield
    surface (``jc_update``'s ``shared_shear_sq``).

    Returns (sigma_new [N, 3, 3], history, stabilization factor [N] or None). The factor
    depends on ``model.plastic_stabilization``:

    * "tangent": the stiffness scale, the ratio of the particle's incremental shear stiffness to
      the elastic G: 1 while elastic, H / (3 G + H) in plastic flow (the J2 tangent along the
      flow direction, H = d sigma_y / d eps_p). The stabilization matches the second-order term
      of the cell energy of the *incremental* response; with the elastic G and no yield limit
      it would stiffen plastic flow (the Taylor bar's face then spreads to 6.0 mm instead of
      ~7.2 mm). But it leaves almost nothing (7.7e-4 G for the Taylor copper) against a particle
      sliding past its neighbours in plastic flow.
    * "shared_yield": the return factor of the trial stabilization force (1 while elastic).
      The stabilization keeps the elastic G; its equivalent shear stress is a sixth deviatoric
      component of the particle's stress, orthogonal to s, and the radial return scales both.
      In steady plastic flow its share of the yield stress follows its share of the strain rate.
    """
    sigma_rot = hughes_winget(sigma, d_omega)
    if model.material == "elastic":
        return elastic_update(params, sigma_rot, d_eps), history, None
    if model.material == "johnson_cook":
        T = history.get("T", jnp.full(sigma.shape[:1], params.T_room, sigma.dtype))
        sigma_new, eps_p, T_new, d_eps_p, *factor = jc_update(
            params, model.jc_options, sigma_rot, history["eps_p"], T, d_eps, dt, rate_scale, stab_shear_sq
        )
        new = {"eps_p": eps_p}
        if "T" in history:
            new["T"] = T_new
        if model.plastic_stabilization == "shared_yield":
            return sigma_new, new, factor[0]
        rate = equivalent_strain_rate(d_eps, dt, rate_scale)
        _, H = jax.jvp(
            lambda e: flow_stress(params, e, rate, T, model.jc_options.eps_p_floor), (eps_p,), (jnp.ones_like(eps_p),)
        )
        G = params.shear_modulus
        return sigma_new, new, jnp.where(d_eps_p > 0, H / (3.0 * G + H), 1.0)
    raise ValueError(f"unknown material model {model.material!r}")


def stabilization_shear_sq(ops, q):
    """Square of the stabilization's equivalent shear stress tau^2 = |q|^2 / (V kappa_geo) [N] (Pa^2).

    From equal energies: 1/2 kappa |r|^2 = tau^2 V / (2 G) with kappa = G kappa_geo and
    q = kappa r. Zero where kappa_geo = 0 (no stabilization). ops: SPGOperators; q: [N, 3] (N).
    """
    c2 = ops.volume * ops.kappa_geo
    ok = c2 > 0
    return jnp.where(ok, jnp.sum(q * q, axis=-1) / jnp.where(ok, c2, 1.0), 0.0)


def voigt_stress(sigma):
    """Cauchy stress [N, 3, 3] -> Voigt [N, 6] (xx, yy, zz, xy, yz, zx)."""
    return jnp.stack(
        [sigma[:, 0, 0], sigma[:, 1, 1], sigma[:, 2, 2], sigma[:, 0, 1], sigma[:, 1, 2], sigma[:, 2, 0]], -1
    )


def leapfrog_balance(mass, s: State, v_new, applied_force, dt_v):
    """E^n - W^n (J) at t^n: the energy that central difference conserves, less the work done.

    E^n = 1/2 v^{n-1/2} . M v^{n+1/2} + e_int^n + e_stab^n (+ the hexahedra's hourglass energy);
    W^n = w_ext^{n-1} + 1/2 dt_v g^n . v^{n-1/2} (g: applied forces and reactions, [N, 3] N). For a linear system E^n - W^n
    is exact to rounding at any stable step (v^{n+1/2} - v^{n-1/2} = dt M^-1 f^n and the midpoint
    internal energy telescope); the half-step kinetic energy 1/2 |v^{n+1/2}|^2_M is instead
    weighted by 1 / (1 - (omega dt / 2)^2) per mode, which near the stability limit looks like a
    large energy error in a stable run. Nonlinear response and varying steps leave an O(dt^2) error.
    mass: [N] kg.
    """
    kinetic = 0.5 * jnp.sum(mass * jnp.sum(s.v * v_new, axis=-1))
    work = s.w_ext + (0.5 * dt_v * jnp.sum(applied_force * s.v)).astype(jnp.float64)
    stored = s.e_int + s.e_stab + (s.fem.e_hourglass if s.fem is not None else 0.0)
    return kinetic.astype(jnp.float64) + stored - work


def make_step(model: Model):
    """Build the pure step function ``step(static, params, state) -> (state, record)`` for this
    model (``Static``, ``parameters.RunParams``, ``State``)."""

    def step(static: Static, params: RunParams, s: State):
        mass = masses(static, params)
        if model.adaptive_dt:
            dt = capped_step(static, s, stable_step(static, s))
            # past the end time the step does nothing: it is computed at the base step and
            # discarded, so that its unused branch holds no 0/0 (dt = 0), whose NaN a reverse-mode
            # cotangent of zero would still carry back (0 x NaN)
            active = dt > 0
            dt = jnp.where(active, dt, static.dt)
        else:
            dt = static.dt
        # velocity interval (dt^{n-1/2} + dt^{n+1/2}) / 2; the first step uses dt (v0 = v^{-1/2})
        dt_v = jnp.where(s.dt_prev >= 0, 0.5 * (s.dt_prev + dt), dt) if model.adaptive_dt else dt
        ops = operators(static, s)
        rows = lambda a: spg_rows(a, ops)
        force = -to_nodes(internal_force(ops, rows(s.F), rows(s.sigma), rows(s.q)), s.x.shape[0])
        if model.fem:
            force = force - hexahedron.resisting_force(static.fem, s.fem, s.x)
        if model.external_force:
            force = force + static.f_ext
        if model.wall == "penalty":
            f_wall = wall_force(s.x, s.v, mass, static.dt, static.wall_point, static.wall_normal, params.wall)
            force = force + f_wall
        if model.tool:  # at t^n, with the velocity v^{n-1/2} for the damping and the slip
            motion = tool_motion(static, params)
            pose = motion.pose(s.time)
            # stiffness alpha m / static.dt^2 like the wall's: the base step is the largest the run
            # takes, so the penalty stays stable, and it is fixed in time, so a sudden fall of
            # the adaptive step (a rebuild after bond failures) does not scale the contact force
            # nodes removed by erosion have left the body: no contact
            in_body = hexahedron.live_nodes(static.fem, s.fem.eroded) if model.erosion else None
            if static.present is not None:  # a split run's padding takes no part
                in_body = static.present if in_body is None else in_body & static.present
            contact = tool_contact(s.x, s.v, mass, static.dt, static.tool_geometry, pose, params.contact,
                                   model.contact_capacity, friction_limit(model, static, params, s), in_body)
            force = force + contact.force
        v_free = s.v + dt_v * force / mass[:, None]
        if model.wall == "kinematic":  # before prescribed velocities, which override it
            v_free, f_wall = wall_projection(s.x, v_free, mass, dt, dt_v, static.wall_point, static.wall_normal)
        if model.prescribed_motion:
            v_new = jnp.where(static.bc_mask, prescribed_velocity(static, params, s.time + 0.5 * dt), v_free)
            reaction = mass[:, None] * (v_new - v_free) / dt_v
        else:
            v_new = v_free
            reaction = jnp.zeros_like(v_free)
        applied = reaction + static.f_ext if model.external_force else reaction
        if model.wall:
            applied = applied + f_wall
        if model.tool:
            applied = applied + contact.force
        new, _ = advance(model, static, params, s, v_new, applied, dt, dt_v)
        if model.thermal_substeps:
            # the workpiece's share of the friction work of step n, -f_t . v_t dt per particle
            friction = -jnp.sum(contact.friction_force * contact.slip_velocity, axis=-1) if model.tool else None
            new = heat_update(model, static, params, s, new, friction, dt)
        if model.tool:  # a particle beyond the mesh tool's margin, or past the last slot, got no force: flagged
            code = jnp.where(contact.overflow, CONTACT_UNRESOLVED, 0)
            if model.contact_capacity:
                code = code | jnp.where(contact.candidates > model.contact_capacity, CONTACT_OVERFLOW, 0)
            new = dataclasses.replace(new, status=new.status | code.astype(jnp.int32))
        if model.adaptive_dt:  # past the end time: the step does nothing
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, s)
            v_new = new.v
        record = {
            "time_s": new.time,
            "kinetic_energy_J": (0.5 * jnp.sum(mass * jnp.sum(v_new * v_new, axis=-1))).astype(jnp.float64),
            # at t^{n+1/2}, like the kinetic energy and the work up to step n (a record at t^{n+1}
            # would be half a step's work ahead: an O(dt) error of the balance under steady loading)
            "internal_energy_J": 0.5 * (s.e_int + new.e_int),
            "stabilization_energy_J": 0.5 * (s.e_stab + new.e_stab),
            "external_work_J": new.w_ext,
            # what the energy check balances: the energy central difference conserves, at t^n
            "energy_balance_J": leapfrog_balance(mass, s, v_new, applied, dt_v),
        }
        if model.wall:
            record["wall_force_N"] = jnp.sum(f_wall @ static.wall_normal).astype(jnp.float64)
        if model.tool:
            record["tool_travel_m"] = jnp.dot(motion.origin - pose.origin, pose.axis).astype(jnp.float64)
            record["thrust_N"] = contact.thrust.astype(jnp.float64)
            record["torque_Nm"] = contact.torque.astype(jnp.float64)
            record["tool_power_W"] = contact.tool_power.astype(jnp.float64)
            record["friction_power_W"] = contact.friction_dissipation.astype(jnp.float64)
            # the penalty's elastic energy 1/2 k g^2 (k = alpha m / static.dt^2), at t^n
            pen = jnp.where(contact.in_contact, -contact.gap, 0.0)
            record["contact_energy_J"] = (0.5 * params.contact.alpha / static.dt**2 * jnp.sum(mass * pen * pen)
                                          ).astype(jnp.float64)
            record["contact_particles"] = jnp.sum(contact.in_contact).astype(jnp.float64)
        if "eps_p" in new.history:
            eps = jnp.max(new.history["eps_p"])
            if model.fem:  # of the live elements
                eps = jnp.maximum(eps, jnp.max(jnp.where(new.fem.eroded, 0.0, new.fem.history["eps_p"])))
            record["max_eps_p"] = eps.astype(jnp.float64)
        if model.fem:
            record.update(hex_records(static, new))
        if "T" in new.history:  # of the particles, and of the live elements with their own temperature
            hottest = jnp.max(new.history["T"])
            if model.fem and "T" in new.fem.history:
                hottest = jnp.maximum(hottest, jnp.max(jnp.where(new.fem.eroded, -jnp.inf, new.fem.history["T"])))
            record["max_temperature_K"] = hottest.astype(jnp.float64)
        if model.thermal_substeps:
            record.update(heat_records(static, params, new))
        if model.kernel is not None and model.kernel.idam:
            n_broken = jnp.sum(new.kernel.n_broken)
            record["broken_bonds"] = n_broken.astype(jnp.float64)
            record["broken_fraction"] = (n_broken / jnp.maximum(jnp.sum(static.kernel_geometry.bonds0), 1)).astype(jnp.float64)
        if any(q in ("stress", "pressure") for _, q, _, _ in model.probes):
            sigma_nodes = node_stress(static, new)
        for (name, quantity, comp, reduce), members in zip(model.probes, static.probe_sets):
            record[name] = _probe(quantity, comp, reduce, members, new, reaction, static.x_initial,
                                  sigma_nodes if quantity in ("stress", "pressure") else None,
                                  node_temperature(static, new) if quantity == "temperature" else None)
        return new, record

    return step


def advance(model: Model, static: Static, params: RunParams, s: State, v_new, applied_force, dt=None, dt_v=None):
    """Move with the half-step velocity v_new [N, 3] and update stress, stabilization, energies.

    applied_force: [N, 3] external + reaction forces at step n (N), for the external work;
    dt: this step dt^{n+1/2} (s, default static.dt); dt_v: the velocity interval of step n
    (s, default dt). Returns (new State, external work increment of this step in J).
    """
    dt = static.dt if dt is None else dt
    dt_v = dt if dt_v is None else dt_v
    ops = operators(static, s)
    rows = lambda a: spg_rows(a, ops)
    du = dt * v_new
    # kinematics through the smoothed gradient, one shared P pass (the SPG particles' rows)
    p = ops.P.apply(du)
    dF = ops.D.apply(p)
    r_inc = rows(du) - ops.P.apply(p)
    F_mid = rows(s.F) + 0.5 * dF
    dL = jnp.einsum("nab,nbc->nac", dF, inv3(F_mid))
    d_eps = 0.5 * (dL + jnp.swapaxes(dL, -1, -2))
    d_omega = 0.5 * (dL - jnp.swapaxes(dL, -1, -2))
    kernel = s.kernel
    rebased = kernel is not None and model.kernel.rebases
    shared = model.material == "johnson_cook" and model.plastic_stabilization == "shared_yield"
    if rebased:
        # q = q_c + kappa (d - A d), kappa frozen over the interval (kernel_update.py). The carried part
        # turns with the particle (Hughes–Winget, as the stress); the interval's own part is
        # accumulated unrotated, so it stays parallel to d - A d
        q_c = jnp.einsum("nab,nb->na", rotation_matrix(d_omega), kernel.q_carried)
        q_trial = q_c + (rows(s.q) - kernel.q_carried) + kernel.kappa[:, None] * r_inc
    else:
        kappa = ops.kappa_geo * point_material(static, params, ops).shear_modulus
        q_trial = rows(s.q) + kappa[:, None] * r_inc  # the elastic predictor; "tangent" scales it below
    tau_sq = stabilization_shear_sq(ops, q_trial) if shared else None
    sigma_new, history, stab_factor = material_update(
        model, point_material(static, params, ops), rows(s.sigma), {k: rows(v) for k, v in s.history.items()}, d_eps, d_omega, dt,
        static.rate_scale, tau_sq
    )
    if "strain" in s.history:  # objectively integrated total strain (bond failure IDAM 3)
        history = {**history, "strain": hughes_winget(rows(s.history["strain"]), d_omega) + d_eps}
    if shared:  # the return scales the whole force, the carried part with it
        q_new = stab_factor[:, None] * q_trial
        if rebased:
            kernel = dataclasses.replace(kernel, q_carried=stab_factor[:, None] * q_c)
    elif rebased:
        q_new = q_trial
        if stab_factor is not None:  # the tangent scale sets kappa at the next rebuild
            kernel = dataclasses.replace(kernel, scale=stab_factor)
        kernel = dataclasses.replace(kernel, q_carried=q_c)
    else:
        q_new = q_trial if stab_factor is None else rows(s.q) + (stab_factor * kappa)[:, None] * r_inc
    # energies (float64 accumulators)
    v_node = 0.5 * (s.v + v_new)
    vol_mid = ops.quadrature_volume * det3(F_mid)
    de_int = jnp.sum(vol_mid * jnp.sum(0.5 * (rows(s.sigma) + sigma_new) * d_eps, axis=(-1, -2)))
    de_stab = jnp.sum(0.5 * (rows(s.q) + q_new) * r_inc)
    dw_ext = (jnp.sum(applied_force * v_node) * dt_v).astype(jnp.float64)
    # first non-finite value -> error code (kept once set)
    bad_v = ~jnp.all(jnp.isfinite(v_new), axis=-1)
    bad_s = to_nodes(~jnp.all(jnp.isfinite(sigma_new), axis=(-1, -2)), s.x.shape[0])
    fem, code = s.fem, 0
    if model.fem:
        fem, de_elements, bad_e, inverted, heated = hex_update(model, static, params, s, du, dt)
        de_int = de_int + de_elements
        code = jnp.where(jnp.any(inverted), ELEMENT_INVERTED, 0)
        # a node of the first bad element stands for it
        bad_s = bad_s | jnp.zeros_like(bad_s).at[static.fem.elements[:, 0]].max(bad_e | inverted)
    code = code | jnp.where(jnp.any(bad_v), NONFINITE_VELOCITY, 0) | jnp.where(jnp.any(bad_s), NONFINITE_STRESS, 0)
    where_bad = jnp.argmax(jnp.where(jnp.any(bad_v), bad_v, bad_s))
    first = ((s.status & NONFINITE) == 0) & (code != 0)
    history = {k: into_rows(s.history[k], v) for k, v in history.items()}
    if model.fem and model.thermal_substeps:  # the nodal temperature: both parts' plastic heat
        history["T"] = nodal_plastic_heating(static, params, s.history["T"], history["T"], heated)
    new = State(
        x=s.x + du, x_ref=s.x_ref, v=v_new, F=into_rows(s.F, rows(s.F) + dF), sigma=into_rows(s.sigma, sigma_new),
        q=into_rows(s.q, q_new), history=history,
        time=s.time + dt, dt_prev=jnp.asarray(dt, s.time.dtype), step=s.step + 1,
        e_int=s.e_int + de_int.astype(jnp.float64), e_stab=s.e_stab + de_stab.astype(jnp.float64),
        w_ext=s.w_ext + dw_ext,
        status=(s.status | code).astype(jnp.int32),
        error_step=jnp.where(first, s.step, s.error_step).astype(jnp.int32),
        error_particle=jnp.where(first, where_bad, s.error_particle).astype(jnp.int32),
        kernel=kernel, heat=s.heat, fem=fem,
    )
    return new, dw_ext


def nodal_plastic_heating(static: Static, params: RunParams, T, T_spg, heated):
    """The nodal temperatures [N] (K) after the plastic heat of a step, with fem parts and heat
    conduction: from T [N] (K) at the step's start, the SPG particles' rows of T_spg [N] (K,
    their adiabatic update, each with its own material) and the elements' temperature rises
    heated [E] (K), each part's heat rho c_p V dT spread over the node's whole heat capacity
    (its SPG share plus its corner shares of each element, ``heat_capacities``; with one
    material rho c_p cancels: volumes, m^3 K over m^3)."""
    mesh = static.fem
    per_element, per_particle, capacity = 1.0, 1.0, static.volume
    if static.materials is not None:
        at_elements = element_material(static, params)
        per_element = at_elements.density * at_elements.cp
        capacity = heat_capacities(static, params)
    heat = mesh.node_slots.sum(mesh.corner_share * (per_element * mesh.volume0)[:, None] * heated[:, None])
    if static.spg_share is not None:  # SPG and elements: the particles' own volume share
        n = static.spg_share[0].shape[0]
        if static.materials is not None:
            at_points = assignment.at(params.material, static.materials.node[:n])
            per_particle = at_points.density * at_points.cp
        heat = heat.at[:n].add(per_particle * static.spg_share[0] * (T_spg[:n] - T[:n]))
    return T + heat / capacity


def hex_update(model: Model, static: Static, params: RunParams, s: State, du, dt):
    """The hexahedra over one step (``hexahedron``): strain and spin on the mid-step
    configuration, the material update (the SPG particles' constitutive law), the hourglass
    force, erosion. du: [N, 3] the displacement increments dt v^{n+1/2} (m). With heat
    conduction an element's temperature is the mean of its nodes' (``State.history["T"]``, weighted
    by ``HexMesh.corner_share``).
    Returns (new ``HexState``, internal energy increment (J), [E] bool non-finite stress, [E]
    bool inverted, [E] the elements' adiabatic temperature rise (K) with heat conduction, else
    None)."""
    mesh, hs, mat = static.fem, s.fem, element_material(static, params)
    hs_history = hs.history
    T_elements = None
    if model.thermal_substeps:
        T_elements = jnp.sum(mesh.corner_share * s.history["T"][mesh.elements], axis=1)
        hs = dataclasses.replace(hs, history={**hs.history, "T": T_elements})
    d_eps, d_omega, vol, gamma, b = hexahedron.kinematics(mesh, s.x + 0.5 * du, du)
    dg = hexahedron.hourglass_displacement(mesh, du, gamma)
    plastic = model.hourglass_plastic if model.material == "johnson_cook" else "elastic"
    if not model.hourglass_viscous:  # the stiffness form: a force that accumulates, rotated with the element
        q_rot, k = hexahedron.hourglass_increment(hs, params.fem, mat.lame_lambda, mat.shear_modulus, d_omega, vol, b)
    if model.hourglass_viscous:  # the damping of this step's hourglass rate, no memory
        elastic = dataclasses.replace(model, plastic_stabilization="tangent")  # its factor is unused
        sigma, history, _ = material_update(elastic, mat, hs.sigma, hs.history, d_eps, d_omega, dt,
                                            static.rate_scale)
        a_h = hexahedron.hourglass_viscosity(params.fem.qm, mat.lame_lambda, mat.shear_modulus, mat.density,
                                             mesh.volume0, vol)
        q_new = a_h[:, None, None] * dg / dt
    elif plastic == "shared_yield":
        q_trial = q_rot + k[:, None, None] * dg
        tau_sq = hexahedron.hourglass_shear_sq(q_trial, k, vol, mat.shear_modulus)
        shared = dataclasses.replace(model, plastic_stabilization="shared_yield")
        sigma, history, factor = material_update(shared, mat, hs.sigma, hs.history, d_eps, d_omega, dt,
                                                 static.rate_scale, tau_sq)
        q_new = factor[:, None, None] * q_trial
    else:
        elastic = dataclasses.replace(model, plastic_stabilization="tangent")  # its factor is unused
        sigma, history, _ = material_update(elastic, mat, hs.sigma, hs.history, d_eps, d_omega, dt,
                                            static.rate_scale)
        q_new = q_rot + k[:, None, None] * dg
    eroded, eroded_mass, eroded_momentum = hs.eroded, hs.eroded_mass, hs.eroded_momentum
    if model.erosion:  # a deleted element's history stays as it was at its deletion
        history = {k: jnp.where(hs.eroded, hs.history[k], v) for k, v in history.items()}
        eroded = eroded | (history["eps_p"] >= params.fem.erosion_strain)
        gone = hexahedron.live_nodes(mesh, hs.eroded) & ~hexahedron.live_nodes(mesh, eroded)
        mass = masses(static, params)
        eroded_mass = eroded_mass + jnp.sum(jnp.where(gone, mass, 0.0)).astype(jnp.float64)
        v = du / dt
        eroded_momentum = eroded_momentum + jnp.sum(jnp.where(gone[:, None], mass[:, None] * v, 0.0), 0
                                                    ).astype(jnp.float64)
    sigma = jnp.where(eroded[:, None, None], 0.0, sigma)
    q_new = jnp.where(eroded[:, None, None], 0.0, q_new)
    # energies of the elements live at step n, with the stress the next step's force sees (zero
    # for an element deleted now): the second half of the trapezoid is the work of that force
    live = ~hs.eroded
    de_int = jnp.sum(jnp.where(live, vol * jnp.sum(0.5 * (hs.sigma + sigma) * d_eps, axis=(-1, -2)), 0.0))
    de_hg = jnp.sum(jnp.where(live[:, None, None], 0.5 * (hs.hourglass + q_new) * dg, 0.0))
    heated = None
    if T_elements is not None:  # the temperature lives at the nodes: the elements keep none
        heated = history["T"] - T_elements
        history = {k: history[k] for k in hs_history}
    new = hexahedron.HexState(sigma=sigma, history=history, hourglass=q_new, eroded=eroded,
                              e_hourglass=hs.e_hourglass + de_hg.astype(jnp.float64), eroded_mass=eroded_mass,
                              eroded_momentum=eroded_momentum)
    bad = ~jnp.all(jnp.isfinite(sigma), axis=(-1, -2))
    return new, de_int, bad, live & ~(vol > 0), heated


def hex_records(static: Static, s: State) -> dict:
    """The hexahedra's columns of a step's record (float64): hourglass_energy_J (J),
    eroded_elements (count), eroded_mass_kg (kg) and eroded_momentum_x/y/z_Ns (N s) of the
    nodes erosion removed."""
    out = {"hourglass_energy_J": s.fem.e_hourglass}
    out["eroded_elements"] = jnp.sum(s.fem.eroded).astype(jnp.float64)
    out["eroded_mass_kg"] = s.fem.eroded_mass
    for c, axis in enumerate("xyz"):
        out[f"eroded_momentum_{axis}_Ns"] = s.fem.eroded_momentum[c]
    return out


def friction_limit(model: Model, static: Static, params: RunParams, s: State):
    """[N] the largest friction force on each particle (N), or None without a limit: VC x the
    particle's area V^(2/3) (its volume's face), and with a temperature field x the Johnson–Cook
    thermal factor 1 - T*^m of its temperature, so that an interface heated to the melting point
    carries no shear (the shear strength of the softened material bounds it)."""
    if not model.friction_limit:
        return None
    limit = params.contact.vc * static.volume ** (2.0 / 3.0)
    if "T" in s.history:
        limit = limit * thermal_factor(node_material(static, params), s.history["T"])
    return limit


def heat_update(model: Model, static: Static, params: RunParams, s: State, new: State, friction_power, dt) -> State:
    """The heat of one step (``thermal`` module docstring) on the state ``new`` after the
    mechanics of the step from ``s``: the plastic heat already in its temperature is booked,
    the friction heat heat_partition x friction_power [N] (W, model time; None without a tool)
    x dt (s) added; conduction and convection act every ``model.thermal_interval`` steps (and at
    the end time) over the physical time since their last action (time_scale x the steps)."""
    capacity = heat_capacities(static, params)
    T = new.history["T"]
    plastic = jnp.sum(capacity * (T - s.history["T"]))
    friction = jnp.zeros((), T.dtype)
    if friction_power is not None:
        q = params.contact.heat_partition * friction_power * dt
        T = T + q / capacity
        friction = jnp.sum(q)
    pending = s.heat.pending + (static.time_scale * dt).astype(jnp.float64)

    def conduct(T):
        fem = dict(mesh=static.fem, x=new.x, eroded=new.fem.eroded if model.erosion else None) if model.fem else {}
        return thermal.heat_step(operators(static, new), static.thermal, new.F, T, capacity,
                                 body_conductivity(static, params, operators(static, new)),
                                 pending.astype(T.dtype), model.thermal_substeps, **fem)

    if model.thermal_interval == 1:
        T, left = conduct(T)
        pending = jnp.zeros_like(pending)
    else:
        due = ((s.step + 1) % model.thermal_interval == 0) | end_reached(new.time, static.end_time, T.dtype)
        T, left = jax.lax.cond(due, conduct, lambda T: (T, jnp.zeros((), jnp.float64)), T)
        pending = jnp.where(due, 0.0, pending)
    bad = ~jnp.isfinite(T)
    first = ((new.status & NONFINITE) == 0) & jnp.any(bad)
    ledger = thermal.HeatState(plastic=s.heat.plastic + plastic.astype(jnp.float64),
                               friction=s.heat.friction + friction.astype(jnp.float64),
                               boundary=s.heat.boundary + left, pending=pending)
    return dataclasses.replace(
        new, history={**new.history, "T": T}, heat=ledger,
        status=(new.status | jnp.where(jnp.any(bad), NONFINITE_TEMPERATURE, 0)).astype(jnp.int32),
        error_step=jnp.where(first, s.step, new.error_step).astype(jnp.int32),
        error_particle=jnp.where(first, jnp.argmax(bad), new.error_particle).astype(jnp.int32))


def heat_capacities(static: Static, params: RunParams):
    """The nodes' heat capacities [N] (J/K): rho c_p of each material's share of the volume."""
    volume = static.volume if static.materials is None else static.materials.volume
    return thermal.heat_capacity(volume, params.material.density, params.material.cp)


def body_conductivity(static: Static, params: RunParams, ops: SPGOperators):
    """The conductivity of ``thermal.body_conduction`` (W/(m K)): the material's, or with several
    materials (at the SPG particles [n], at the hexahedra [E])."""
    if static.materials is None:
        return params.material.conductivity
    at_elements = element_material(static, params).conductivity if static.fem is not None else None
    return point_material(static, params, ops).conductivity, at_elements


def heat_records(static: Static, params: RunParams, s: State) -> dict:
    """The heat columns of a step's record (float64): heat_J, the heat content sum C (T - T0)
    (J); the ledger's plastic_heat_J, friction_heat_J, boundary_heat_J (J, since t = 0);
    heat_balance_J = heat_J - (plastic + friction - boundary), zero up to round-off (conduction
    conserves heat); surface_max_temperature_K on the tool's entry face (when it has one)."""
    capacity = heat_capacities(static, params)
    heat = jnp.sum(capacity * (s.history["T"] - static.thermal.initial)).astype(jnp.float64)
    out = {"heat_J": heat, "plastic_heat_J": s.heat.plastic, "friction_heat_J": s.heat.friction,
           "boundary_heat_J": s.heat.boundary,
           "heat_balance_J": heat - (s.heat.plastic + s.heat.friction - s.heat.boundary)}
    if static.tool_geometry is not None:
        out["surface_max_temperature_K"] = jnp.max(jnp.where(static.thermal.surface, s.history["T"], -jnp.inf)
                                                   ).astype(jnp.float64)
    return out


def operators(static: Static, s: State):
    """The SPG operators in use: the state's current kernel, else the set-up's fixed one."""
    return static.ops if s.kernel is None else s.kernel.ops


def spg_rows(a, ops: SPGOperators):
    """The SPG particles' rows of a node array a [N, ...]: the first n, n the operators' rows
    (all of a when every node is a particle)."""
    n = ops.volume.shape[0]
    return a if a.shape[0] == n else a[:n]


def to_nodes(a, n_nodes: int):
    """A particle array a [n, ...] as a node array [n_nodes, ...], zero at the nodes beyond."""
    extra = n_nodes - a.shape[0]
    return a if not extra else jnp.concatenate([a, jnp.zeros((extra,) + a.shape[1:], a.dtype)])


def into_rows(full, part):
    """The node array full [N, ...] with its first rows replaced by part [n, ...]."""
    return part if part.shape[0] == full.shape[0] else full.at[:part.shape[0]].set(part)


# Lanczos steps (warm-started) on the rebuilt kernel after new bond failures, and the margin on
# their omega^2 estimate (the largest Ritz value approaches omega_max^2 from below). Ten power
# iterations were not enough: in the quick preset a particle left with 11 of its 32 bonds carried
# a local mode at omega^2 = 7.69e12 1/s^2 that 10 power iterations from the warm start missed
# (4.17e12, 20 found it), so the step rose to 1.16 of its stable value and the particle
# oscillated for 30 steps; 8 Lanczos steps from the same start find it to 5 digits, from any start.
KERNEL_LANCZOS_STEPS, KERNEL_OMEGA_MARGIN = 10, 1.1
# largest rise of the step factor per re-estimate. The Ritz value is a lower bound of
# omega_max^2, so a stiffer estimate is certain and is followed at once, while a softer one may
# not yet have found the new stiffest mode (it moved with the rebuilt neighbours): it is
# believed by at most 5 % per rebuild, while the warm start goes on converging.
# Without the cap (and with power iteration) the step of the 0.2 mm drilling run jumped
# 0.213 -> 0.274 us at one rebuild and four particles at the bushing lip went unstable within
# 10 steps.
KERNEL_STEP_GROWTH = 1.05


def update_kernel(model: Model, static: Static, params: RunParams, s: State) -> State:
    """Kernel update / bond check at the end of an interval (``kernel_update.update``).

    After every rebuild of a rebased kernel, and after new bond failures, the critical step is
    re-estimated by warm-started Lanczos steps on the new kernel: a kernel rebuilt in a
    compressed configuration is stiffer (the critical step fell to 0.72 of the initial one at
    35 % compression), and particles that lost neighbours get lopsided shape functions (0.5 of
    the initial step after 9 % of the bonds of a small block broke). The next steps use
    min(1, safety 2 / omega / dt) of the base step, but at most ``KERNEL_STEP_GROWTH`` times the
    previous factor: a fall of the step is followed at once, a rise slowly.
    """
    rows = lambda a: spg_rows(a, s.kernel.ops)  # the SPG particles (nodes beyond: finite elements')
    failure_scale = None
    if model.kernel.idam and "T" in s.history:  # the failure's temperature term, 1 + D5 T*
        failure_scale = 1.0 + params.failure.fs_thermal * homologous_temperature(
            point_material(static, params, s.kernel.ops), rows(s.history["T"]))
    ks, x_ref, F, overflow = kernel_update(model.kernel, static.kernel_geometry, params.failure, s.kernel, rows(s.x),
                                           rows(s.x_ref), rows(s.F), {k: rows(v) for k, v in s.history.items()},
                                           failure_scale)
    at_points = point_material(static, params, s.kernel.ops)
    mu, lam = at_points.shear_modulus, at_points.lame_lambda
    mass = spg_masses(static, params, s.kernel.ops)
    fixed = rows(static.bc_mask)
    q = jnp.where(ks.ops.weight[:, None] > 0, rows(s.q), 0.0)  # no stabilization at inactive particles
    if model.kernel.rebases:
        # the force is carried into the next interval with its stored energy |q|^2 / (2 kappa)
        kappa = ks.ops.kappa_geo * mu * ks.scale
        ok = (s.kernel.kappa > 0) & (kappa > 0)
        ratio = jnp.sqrt(jnp.where(ok, kappa, 1.0) / jnp.where(ok, s.kernel.kappa, 1.0))
        q = jnp.where(ok[:, None], ratio[:, None] * q, 0.0)
        ks = dataclasses.replace(ks, kappa=kappa, q_carried=q)
    if model.kernel.idam or model.kernel.rebases:
        def estimate(ks):
            # start: the previous mode plus a random vector weighted by the Gerschgorin row
            # bounds, which points at the particles that just stiffened
            kappa = ks.ops.kappa_geo * mu
            bound = jnp.where(fixed, 0.0, gerschgorin_rows(ks.ops, lam, mu, kappa) / mass[:, None])
            stiff = jnp.max(bound) > 0  # else nothing is bonded any more: any step is stable
            local = ks.mode * jnp.sqrt(bound / jnp.where(stiff, jnp.max(bound), 1.0))
            y0 = ks.mode / _norm(ks.mode) + local / _norm(local)
            w2, mode = lanczos_max(ks.ops, mass, lam, mu, kappa, fixed, jnp.where(stiff, y0, ks.mode),
                                   KERNEL_LANCZOS_STEPS)
            good = stiff & (w2 > 0) & jnp.isfinite(w2)
            dt_max = static.safety * 2.0 * jax.lax.rsqrt(KERNEL_OMEGA_MARGIN * jnp.where(good, w2, 1.0))
            # a failed estimate (NaN/inf from an inverted particle) keeps the previous factor:
            # only a kernel with no bonds left (not stiff) may go back to the full step
            capped = jnp.minimum(1.0, jnp.minimum(dt_max / static.dt, KERNEL_STEP_GROWTH * ks.step_factor))
            factor = jnp.where(good, capped, jnp.where(stiff, ks.step_factor, 1.0))
            return dataclasses.replace(ks, mode=jnp.where(good, mode, ks.mode), step_factor=factor)

        # a rebuilt kernel (new positions, neighbours) is always re-estimated; a total-
        # Lagrangian kernel only changes where bonds broke
        changed = bonds_changed(model.kernel, s.kernel, ks) | model.kernel.rebases
        ks = jax.lax.cond(changed, estimate, lambda k: k, ks)
        ks = dataclasses.replace(ks, step_factor=jax.lax.stop_gradient(ks.step_factor),
                                 mode=jax.lax.stop_gradient(ks.mode))
    return dataclasses.replace(s, kernel=ks, x_ref=into_rows(s.x_ref, x_ref), F=into_rows(s.F, F), q=into_rows(s.q, q),
                               status=s.status | overflow)


def _norm(y):
    """Euclidean norm of an array, 1 where it is zero (safe divisor)."""
    n = jnp.sqrt(jnp.sum(y * y))
    return jnp.where(n > 0, n, 1.0)


def _at_nodes(static: Static, s: State, own, element_values):
    """A node field [N, ...]: own [N, ...] (the particles'), replaced at the nodes only hexahedra
    use by the volume-weighted mean of their live elements' element_values [E, ...]
    (``hexahedron.nodal_average``)."""
    mean = hexahedron.nodal_average(static.fem, s.fem, element_values, s.x)
    spg = static.fem.spg_node.reshape(static.fem.spg_node.shape + (1,) * (own.ndim - 1))
    return jnp.where(spg, own, mean)


def node_stress(static: Static, s: State):
    """Cauchy stress at the nodes [N, 3, 3] (Pa): an SPG particle's own; at a node only
    hexahedra use, the volume-weighted mean of its live elements' (``hexahedron.nodal_average``)."""
    if s.fem is None:
        return s.sigma
    return _at_nodes(static, s, s.sigma, s.fem.sigma)


def node_plastic_strain(static: Static, s: State):
    """Effective plastic strain at the nodes [N] (-), as ``node_stress`` (0 without plasticity)."""
    eps = s.history.get("eps_p", jnp.zeros(s.x.shape[0], s.x.dtype))
    if s.fem is None or "eps_p" not in s.fem.history:
        return eps
    return _at_nodes(static, s, eps, s.fem.history["eps_p"])


def node_temperature(static: Static, s: State):
    """Temperature at the nodes [N] (K): the nodal field with heat conduction; with adiabatic
    heating alone (the elements carry their own) as ``node_stress`` at the nodes only
    elements use."""
    T = s.history["T"]
    if s.fem is None or "T" not in s.fem.history:
        return T
    return _at_nodes(static, s, T, s.fem.history["T"])


def _probe(quantity, comp, reduce, members, s: State, reaction, x_initial, sigma=None, temperature=None):
    """One component of a quantity reduced over a particle set (bool [N] members); sigma: the
    nodes' stress [N, 3, 3] (Pa, ``node_stress``) for stress and pressure; temperature: the
    nodes' [N] (K, ``node_temperature``) for temperature.

    Recorded after the step: positions and stress at t^{n+1}, velocity at t^{n+1/2}, reaction
    of step n.
    """
    if quantity == "velocity":
        field = s.v[:, comp]
    elif quantity == "displacement":
        field = s.x[:, comp] - x_initial[:, comp]
    elif quantity == "position":
        field = s.x[:, comp]
    elif quantity == "radial":
        other = [c for c in range(3) if c != comp]
        field = jnp.sqrt(s.x[:, other[0]] ** 2 + s.x[:, other[1]] ** 2)
    elif quantity == "stress":
        field = voigt_stress(sigma)[:, comp]
    elif quantity == "pressure":  # positive in compression
        field = -jnp.trace(sigma, axis1=-2, axis2=-1) / 3.0
    elif quantity == "reaction_force":
        field = reaction[:, comp]
    elif quantity == "temperature":
        field = temperature
    else:
        raise ValueError(f"unknown probe quantity {quantity!r}; allowed: {PROBE_QUANTITIES}")
    if reduce == "sum":
        return jnp.sum(jnp.where(members, field, 0.0))
    if reduce == "max":
        return jnp.max(jnp.where(members, field, -jnp.inf))
    if reduce == "min":
        return jnp.min(jnp.where(members, field, jnp.inf))
    return jnp.sum(jnp.where(members, field, 0.0)) / jnp.sum(members)


@partial(jax.jit, static_argnames=("model", "n_steps"))
def run_chunk(model: Model, static: Static, params: RunParams, state: State, n_steps: int):
    """Advance ``n_steps`` steps with ``lax.scan``; returns (state, records {name: [n_steps]}).

    The one chunk function: ``runner.run`` and ``run_batch``, ``study`` and the calibration
    forward all drive it. model: static settings (hashable); static: the set-up's arrays;
    params: the run's parameters (differentiable); state: the state at the chunk's start.

    With kernel updates (``model.kernel.active``) the scan runs intervals of SMSTEP steps, each
    followed by ``update_kernel``; n_steps must then be a multiple of SMSTEP.
    """
    step = make_step(model)
    if model.kernel is None or not model.kernel.active:
        return jax.lax.scan(lambda s, _: step(static, params, s), state, None, length=n_steps)
    m = model.kernel.smstep
    if n_steps % m:
        raise ValueError(f"n_steps = {n_steps} must be a multiple of SMSTEP = {m}")

    def interval(s, _):
        s, rec = jax.lax.scan(lambda c, _: step(static, params, c), s, None, length=m)
        return update_kernel(model, static, params, s), rec

    state, rec = jax.lax.scan(interval, state, None, length=n_steps // m)
    return state, jax.tree_util.tree_map(lambda r: r.reshape((n_steps,) + r.shape[2:]), rec)



__all__ = [
    "Model", "Static", "State", "masses", "spg_masses", "tool_motion", "advance", "init_state", "make_step", "run_chunk", "internal_force",
    "material_update", "prescribed_velocity", "voigt_stress", "node_stress", "node_plastic_strain",
    "node_temperature",
]
