"""Heat: the temperature field, its conduction on the SPG discretization, the heat sources and the
thermal boundary conditions.

Temperature T [N] (K) is a particle field (``State.history["T"]``); particle I holds the heat
capacity C_I = rho c_p V_I (J/K, density x nodal volume: the mass that mass scaling adds carries
no heat). Conduction is the Galerkin form of rho c_p dT/dt = div(k grad T) + sources on the SPG
smoothed gradient, stabilized like the mechanics (``smoothing``):

    C dT/dt = -K T + Q_conv + sources,   Q_conv = h A (T_amb - T)
    K T = G^T (V^ k J C^-1 G T) + (I - A)^T kappa_th (I - A) T,    kappa_th = k kappa_geo

G T = D (P T) [N, 3] is the gradient relative to the kernel reference X^ and C = F^T F: the
current flux -k grad_x T = -k F^-T grad_X T pulled back to X^ (Q^ = J F^-1 q). kappa_th matches
the stabilization to the conductivity as kappa = G kappa_geo matches it to the shear modulus (the
energy 1/2 k |grad T|^2 of a scalar field has the form of the shear energy 1/2 G |grad u_x|^2 of
one displacement component). K is symmetric positive semi-definite and K 1 = 0 (a constant field
has no gradient and A reproduces it), so 1^T K T = 0: conduction conserves the heat of an
insulated body exactly (to round-off). Without conduction terms on a face the face is insulated.

With finite-element parts the temperature is a nodal field over every node (the SPG particles
first, ``integrate.Static``): K is the sum of the SPG particles' K above on their rows and the
hexahedra's conductance (``hexahedron.conduction``, full integration), which meet at the shared
interface nodes; a node's heat capacity is rho c_p times its whole nodal volume (its SPG share
plus its corner shares of each element's, 1/8 of a hexahedron). Both parts are symmetric with K 1 = 0, so the sum is too.

Time stepping, operator split after each mechanical step (``integrate.heat_update``):

1. sources, as energies of the step: the plastic work's Taylor–Quinney share (already in T from
   ``johnson_cook.jc_update``) and the tool's friction work, heat_partition x (-f_t . v_t)_I dt
   into particle I (the rest goes into the tool, which stays at its temperature);
2. conduction and convection (``heat_step``), forward Euler over the physical time since the
   last conduction (time_scale x the model steps), in equal sub-steps; particles of a
   fixed-temperature set are reset to their value after each sub-step, and the heat that
   takes out is counted as boundary heat. ``conduction_plan`` sets the pace: a mechanical step
   longer than the conduction's step is split into sub-steps, shorter ones are gathered, and
   conduction runs once every ``interval`` steps (and at the end of the run). The lag of the
   conduction behind the sources is then below SAFETY x the stable step, less than the time
   heat needs to cross one particle spacing.

Time scaling. A run at time_scale S advances the tool S times faster: per unit of tool travel
the friction and plastic work are those of the physical process (same forces, same distances),
so they enter as they are, while conduction and convection act over the physical time, S x the
model step. The temperature at a given travel is then independent of S, as far as the mechanics
is (tests/test_thermal.py).

Stability. Forward Euler on C dT/dt = -(K + H) T (H = diag(h A)) is stable for a sub-step below
2 / lambda_max(C^-1 (K + H)). ``critical_step`` bounds that from below by Lanczos (the
mechanics' ``timestep.krylov_top``, the same margin), and ``conduction_plan`` keeps every
conduction step at or below ``SAFETY`` of it.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import hexahedron
from .materials import assignment
from .linalg3 import det3, inv3
from .smoothing import SPGOperators, resisting_force
from .timestep import LANCZOS_MARGIN, krylov_top, lanczos_steps

# sub-steps run at this fraction of the conduction operator's stable step at the set-up: the
# operator stiffens as particles crowd (a compressed kernel, a rebuild), by 1 / (stretch)^2
# where the mechanical step only shrinks by the stretch, so the margin is wider than the
# mechanics' time.safety
SAFETY = 0.5


@partial(jax.tree_util.register_dataclass,
         data_fields=["initial", "fixed", "fixed_temperature", "convection", "ambient", "surface"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class ThermalSetup:
    """The set-up's thermal arrays (pytree): initial temperatures and boundary conditions.

    initial: [N] temperature at t = 0 (K); fixed: [N] bool, temperature held;
    fixed_temperature: [N] K (unused where not fixed); convection: [N] h A, convective
    conductance to the ambient (W/K, 0: insulated); ambient: [N] ambient temperature of the
    convection (K); surface: [N] bool, the particles of the face the tool enters (the
    history's surface temperature; all False without a tool).
    """

    initial: jax.Array
    fixed: jax.Array
    fixed_temperature: jax.Array
    convection: jax.Array
    ambient: jax.Array
    surface: jax.Array


@partial(jax.tree_util.register_dataclass, data_fields=["plastic", "friction", "boundary", "pending"],
         meta_fields=[])
@dataclasses.dataclass(frozen=True)
class HeatState:
    """The heat's part of the state (float64 scalars): the heat added up since t = 0 (J) by
    plastic work (Taylor–Quinney share), by friction (the workpiece's share), and the heat that
    left through fixed-temperature and convection conditions (boundary; negative when it came
    in); pending: the physical time since the last conduction (s, ``conduction_plan``)."""

    plastic: jax.Array
    friction: jax.Array
    boundary: jax.Array
    pending: jax.Array

    @classmethod
    def zero(cls) -> HeatState:
        z = jnp.zeros((), jnp.float64)
        return cls(z, z, z, z)


def heat_capacity(volume, density, cp):
    """C_I = rho c_p V_I [N] (J/K) of volumes [N] (m^3), density (kg/m^3), cp (J/(kg K)); with
    several materials volumes [N, M] (each material's share) and density, cp [M]: the sum over
    the shares (``assignment.share_sum``)."""
    return assignment.share_sum(volume, density * cp)


def conduction(ops: SPGOperators, F, T, conductivity):
    """K T [N] (W): the heat each particle loses by conduction, per K T as in the module
    docstring. ops: the kernel's operators (reference X^); F: [N, 3, 3] deformation gradient
    relative to X^ (None: F = I, the small-strain operator); T: [N] K; conductivity: W/(m K),
    a scalar or [N] per particle (its quadrature point's material)."""
    pt = ops.P.apply(T)
    g = ops.D.apply(pt)
    if F is not None:  # J C^-1 g = J F^-1 F^-T g
        f_inv = inv3(F)
        g = det3(F)[:, None] * jnp.einsum("nab,ncb,nc->na", f_inv, f_inv, g)
    r = conductivity * ops.kappa_geo * (T - ops.P.apply(pt))
    # the force's transpose passes on a one-component field: flux [N, 1, 3], stabilization [N, 1]
    flux = (conductivity[:, None] if jnp.ndim(conductivity) else conductivity) * g
    return resisting_force(ops, flux[:, None, :], r[:, None])[:, 0]


def body_conduction(ops: SPGOperators, F, T, conductivity, mesh: hexahedron.HexMesh | None = None, x=None,
                    eroded=None):
    """K T [N] (W) of the whole body: the SPG particles' ``conduction`` on the first n nodes (n
    the rows of ops; F [n or N, 3, 3] relative to X^, or None) plus, with a mesh, the
    hexahedra's (``hexahedron.conduction`` at positions x [N, 3] m, deleted elements eroded [E]
    bool conducting none). T: [N] K; conductivity: W/(m K), a scalar, or with several materials
    the pair (at the SPG particles [n], at the hexahedra [E]) (``body_conductivity``)."""
    k_points, k_elements = conductivity if isinstance(conductivity, tuple) else (conductivity, conductivity)
    if mesh is None:
        return conduction(ops, F, T, k_points)
    out = hexahedron.conduction(mesh, x, T, k_elements, eroded)
    n = ops.volume.shape[0]
    if not n:  # finite elements alone
        return out
    spg = conduction(ops, None if F is None else F[:n], T[:n], k_points)
    return out + jnp.concatenate([spg, jnp.zeros(out.shape[0] - n, out.dtype)])


def conduction_plan(dt_physical: float, dt_critical: float) -> tuple[int, int]:
    """(sub-steps, interval): how conduction follows mechanical steps of dt_physical (s,
    physical time) at a stable conduction step dt_critical (s; inf: nothing conducts). A step
    longer than SAFETY x dt_critical is split into the fewest sub-steps that keep each below it
    (interval 1); a shorter one lets conduction run once every ``interval`` steps, the most
    whose physical time stays below it, in one step over that time (sub-steps 1): the heat
    sources still enter at every step, conduction follows them at its own stable pace."""
    limit = SAFETY * dt_critical
    if dt_physical > limit:
        return max(1, math.ceil(dt_physical / limit * (1 - 1e-12))), 1
    return 1, max(1, math.floor(limit / dt_physical * (1 + 1e-12)))


def _normalized_operator(ops, capacity, conductivity, convection, fixed, mesh, x):
    """y -> C^-1/2 (K + H) C^-1/2 y on the free nodes (fixed [N] bool: zero in and out)."""
    inv_sqrt_c = jax.lax.rsqrt(capacity)

    def apply(y):
        z = inv_sqrt_c * jnp.where(fixed, 0.0, y)
        out = body_conduction(ops, None, z, conductivity, mesh, x) + convection * z
        return jnp.where(fixed, 0.0, inv_sqrt_c * out)

    return apply


@partial(jax.jit, static_argnames=("n_steps",))
def _top_eigenvalue(ops, capacity, conductivity, convection, fixed, mesh, x, y0, n_steps):
    return krylov_top(_normalized_operator(ops, capacity, conductivity, convection, fixed, mesh, x), y0, n_steps)[0]


def critical_step(ops: SPGOperators, capacity, conductivity, convection, fixed, seed: int = 0,
                  mesh: hexahedron.HexMesh | None = None, x=None) -> float:
    """Lower bound of the forward-Euler stability limit 2 / lambda_max(C^-1 (K + H)) (s, physical
    time) at the reference state: 2 (1 - LANCZOS_MARGIN) / theta, theta the top Ritz value of
    ``timestep.lanczos_steps`` Lanczos steps (at most the free particles: the Krylov space
    closes there) from a random start (the mechanics' margin and
    failure probability; a first-order system's limit is 2 / lambda, not 2 / sqrt(lambda)). capacity [N] (J/K),
    conductivity (W/(m K), as for ``body_conduction``), convection [N] h A (W/K), fixed [N] bool; mesh, x: the hexahedra
    and the nodes' positions [N, 3] (m) with finite-element parts (``body_conduction``); inf
    when nothing conducts."""
    fixed = jnp.asarray(fixed)
    n_free = int(np.asarray(~fixed).sum())
    if n_free == 0:
        return math.inf
    y0 = jnp.asarray(np.random.default_rng(seed).standard_normal(fixed.shape[0]), ops.volume.dtype)
    ritz = float(_top_eigenvalue(ops, jnp.asarray(capacity, ops.volume.dtype), conductivity,
                                 jnp.asarray(convection, ops.volume.dtype), fixed, mesh, x, y0,
                                 n_steps=min(lanczos_steps(n_free), n_free)))
    if not ritz > 0:
        return math.inf
    return 2.0 * (1.0 - LANCZOS_MARGIN) / ritz


def heat_step(ops: SPGOperators, boundary: ThermalSetup, F, T, capacity, conductivity, dt_physical,
              n_substeps: int, mesh: hexahedron.HexMesh | None = None, x=None, eroded=None):
    """Conduction and convection over dt_physical (s) in n_substeps forward-Euler sub-steps, the
    fixed temperatures reset after each. T [N] (K, after the step's sources); capacity [N] (J/K);
    mesh, x, eroded: the hexahedra with finite-element parts (``body_conduction``).
    Returns (T [N] K, heat that left through the boundary conditions, J)."""
    h = dt_physical / n_substeps

    def sub(_, carry):
        t, out = carry
        flow = boundary.convection * (boundary.ambient - t) - body_conduction(ops, F, t, conductivity, mesh, x, eroded)
        free = t + h * flow / capacity
        held = jnp.where(boundary.fixed, boundary.fixed_temperature, free)
        # heat out: convection's loss plus what resetting the fixed particles removed
        left = -jnp.sum(h * boundary.convection * (boundary.ambient - t)) + jnp.sum(capacity * (free - held))
        return held, out + left.astype(jnp.float64)

    return jax.lax.fori_loop(0, n_substeps, sub, (T, jnp.zeros((), jnp.float64)))


__all__ = ["SAFETY", "HeatState", "ThermalSetup", "body_conduction", "conduction", "conduction_plan", "critical_step", "heat_capacity",
           "heat_step"]
