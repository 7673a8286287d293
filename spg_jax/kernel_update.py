"""Kernel updates (KERNEL, SMSTEP) and bond failure (IDAM, FS, STRETCH) as a masked adjacency.

Everything here runs inside the jitted time loop with capacities fixed on the host; overflow of
any capacity sets a bit of the run's status word (``status``) that the host checks after a chunk,
and then reallocates (``runner.grow_capacity``) and repeats the chunk. Nothing is ever dropped
silently.

**Kernel schemes** (the operators are rebuilt every SMSTEP steps, at the end of each interval):

* ``TOTAL_LAGRANGIAN`` (-1, spg-jax's ``spg.total_lagrangian``): the initial kernel is kept; with
  bond failure the shape functions are re-evaluated at the initial positions with the new mask.
* ``UPDATED_LAGRANGIAN`` (KERNEL 0): reference X^ <- x, V^ <- V^ det F, F <- I; new neighbour
  search in X^ with the initial supports; operators rebuilt in X^.
* ``EULERIAN`` (KERNEL 1): as KERNEL 0, and the supports follow the nodal volume,
  a = a0 (V^/V0)^(1/3), so the neighbour count stays about constant under volume change.
* ``PSEUDO_LAGRANGIAN`` (KERNEL 2): X^ <- x, but the neighbour set stays the initial one
  (minus broken bonds); the functions are re-evaluated at the current positions. Neighbours that
  drifted out of the support get zero weight.

Between updates the kinematics is Lagrangian from X^ (``integrate``). Stress, history and the
mass stay with the particles: an update only changes operators. The stabilization force is
q = q_c + kappa (d - A d), d the displacement since the last update and kappa frozen over the
interval (the material's current incremental shear stiffness at the update); q_c is the force
carried over from earlier intervals, turned with the particle's incremental rotation like the
stress. At an update the whole q becomes the next q_c, rescaled by sqrt(kappa_new / kappa_old)
so that its stored energy |q|^2 / (2 kappa) carries over unchanged. Two alternatives failed:
resetting q to zero at each update shifts the equilibrium of the stiffest lattice modes abruptly
while they oscillate near omega dt = 2, and central difference amplifies them (a free elastic
block gained 14 times its energy in 200 steps at SMSTEP 5); carrying q unscaled lets a force
built with the elastic kappa push a particle that has since yielded (kappa ~ H / (3 G + H) of
the elastic one) over a path that long, and drilling at SMSTEP 5 blew up. Within an interval the
torque of q is -sum (d - A d) x q_c: angular momentum is exact while nothing is carried and
otherwise changes by that torque only (``tests/test_kernel_update.py``).

**Bond failure** (the paper's Eq. 14): a bond K-J (slot k of row K) breaks when the pair mean of
the failure quantity reaches FS and the relative stretch |x_K - x_J| / r_KJ exceeds STRETCH
(>= 1: tension only; strictly exceeds, so with STRETCH = 1 a bond of unchanged length stays). r_KJ is the pair's rest length: |X_K - X_J| for the initial pairs, the
distance at the update that created the pair for pairs found later (Eulerian flow brings
particles together that were never neighbours). Quantities (IDAM): 1 effective plastic strain,
3 maximum shear strain (eps_1 - eps_3) / 2 of the objectively integrated strain tensor.
The rule is checked at every kernel update (every SMSTEP steps), right before the rebuild, so a
bond dies at most SMSTEP steps after it qualifies.

**Graded failure** (``spg.failure_band`` = b > 0, spg-jax's option; LS-DYNA's rule is the sharp
one above): each bond carries a weight w in [0, 1] that multiplies its kernel window in P and D.
At a check, a stretched bond's weight becomes min(w, 1 - s(t)), s(t) = t^2 (3 - 2 t) (C1
smoothstep), t = (q - FS (1 - b/2)) / (FS b) clipped to [0, 1], q the pair mean: the bond fades
over the band FS (1 -/+ b/2) centred on FS and is broken (listed, never reconnected) when w
reaches 0. Weights never grow while the pair stays in the neighbour list (with a re-searching
kernel, a pair that left the support and comes back is a new pair, as in the sharp rule). The
response is then continuous in the material parameters, and the failure quantity is
differentiated (the sharp rule stops its gradient: a step has none).

Broken partners are kept per particle in a sorted list ``broken [N, B]`` (sentinel N) that every later search is filtered through, so no
search, update or contact can reconnect a broken pair. Masked slots are removed from the kernel
weights *before* the RK correction (in P and D, hence in A and G): the functions keep partition
of unity and linear reproduction with the remaining neighbours. A particle left with fewer than
four non-coplanar neighbours falls back to Shepard functions (``shape``): it keeps its mass and
momentum and can still touch a tool; one left alone has zero gradient (no stiffness).
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from .fields import in_range, non_negative, parameter
from .linalg3 import det3, sym3_eigvals
from .neighbors import cell_list_search, transpose, NeighborList
from .partition import like as halo_like
from .smoothing import SPGOperators, build_operators, smoothed_gradient
from .status import BROKEN_OVERFLOW, HALO_OVERFLOW, NEIGHBOR_OVERFLOW, SEARCH_OVERFLOW, TRANSPOSE_OVERFLOW

TOTAL_LAGRANGIAN, UPDATED_LAGRANGIAN, EULERIAN, PSEUDO_LAGRANGIAN = -1, 0, 1, 2
DEFAULT_SMSTEP = {UPDATED_LAGRANGIAN: 15, EULERIAN: 5, PSEUDO_LAGRANGIAN: 30, TOTAL_LAGRANGIAN: 15}
FAILURE_QUANTITIES = {1: "effective plastic strain", 3: "maximum shear strain"}
NO_FAILURE_FS = 1e10  # FS at or above this means no failure (LS-DYNA's default FS is 1e11)


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Static kernel-update settings (hashable: part of ``integrate.Model``).

    scheme: TOTAL_LAGRANGIAN | UPDATED_LAGRANGIAN | EULERIAN | PSEUDO_LAGRANGIAN;
    smstep: steps between updates (and bond checks); ispline: kernel function; shape: search
    support shape; idam: 0 = no bond failure, 1 or 3 (``FAILURE_QUANTITIES``);
    capacity K, transpose_capacity KT, broken_capacity B: array widths; cell_capacity and
    grid_dims: the search grid (origin and cell size are runtime values in ``KernelGeometry``);
    graded: graded failure (``spg.failure_band`` > 0), bonds fade with weights.
    """

    scheme: int
    smstep: int
    ispline: int
    shape: str
    idam: int
    capacity: int
    transpose_capacity: int
    broken_capacity: int
    cell_capacity: int
    grid_dims: tuple
    graded: bool = False

    @property
    def researches(self) -> bool:
        return self.scheme in (UPDATED_LAGRANGIAN, EULERIAN)

    @property
    def rebases(self) -> bool:
        return self.scheme != TOTAL_LAGRANGIAN

    @property
    def active(self) -> bool:
        """Whether anything happens at an update (a total-Lagrangian run without failure: no)."""
        return self.rebases or self.idam != 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FailureParams:
    """Bond-failure parameters (pytree, scene section ``spg``): fs: failure value (unit of the
    quantity, - for strains); fs_band: relative width of the graded-failure band (-, used when
    ``KernelConfig.graded``); stretch: critical relative stretch (-, >= 1); fs_thermal: the
    failure's temperature coefficient D5 (-, ``update``'s failure_scale)."""

    fs: jax.Array = parameter(1.0e11, "-", "critical value of the IDAM quantity for bond failure (pair mean); >= 1e10 = "
                              "no failure (LS-DYNA default 1e11)", non_negative, key="FS")
    fs_band: jax.Array = parameter(0.0, "-", "graded bond failure (spg-jax option): a stretched bond's weight in the "
                                   "kernel falls smoothly from 1 at FS (1 - b/2) to 0 at FS (1 + b/2), b this value, so "
                                   "forces are continuous in the parameters and gradients see failure (for "
                                   "calibration); 0 = LS-DYNA's sharp rule, a bond dies when the pair mean reaches FS",
                                   in_range(0.0, 2.0, hi_open=True), key="failure_band")
    stretch: jax.Array = parameter(1.0, "-", "critical relative stretch |x_K - x_J| / rest length of a bond, >= 1 "
                                   "(bonds fail only in tension)", in_range(1.0), key="STRETCH")
    fs_thermal: jax.Array = parameter(0.0, "-", "temperature term of bond failure (spg-jax option, the D5 of the "
                                      "Johnson-Cook fracture strain): with a temperature field a particle's failure "
                                      "quantity is its IDAM quantity / (1 + D5 T*), T* = (T - T_room) / (T_melt - "
                                      "T_room) clipped to [0, 1], so at a uniform temperature bonds fail at "
                                      "FS (1 + D5 T*); 0 = none (LS-DYNA's SPG failure)",
                                      in_range(-1.0, lo_open=True), key="failure_thermal")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KernelGeometry:
    """What the set-up fixes for the updates (pytree): grid_origin [3] (m), cell_size [3] (m,
    the cell edges along x, y, z) of the search grid; support0 [N, 3] initial half-widths (m); spacing0 [N, 3] (m); volume0 [N] (m^3);
    m_interior [3] (-, see ``smoothing.interior_second_moment``); bonds0 [N] initial number of
    bonds per particle (the self slot excluded), for the damage fraction."""

    grid_origin: jax.Array
    cell_size: jax.Array
    support0: jax.Array
    spacing0: jax.Array
    volume0: jax.Array
    m_interior: jax.Array
    bonds0: jax.Array


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["ops", "idx", "valid", "alive", "bond", "rest", "broken", "n_broken", "kappa", "scale", "step_factor",
                 "mode", "q_carried"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class KernelState:
    """Evolving kernel. ops: SPGOperators of the current kernel (in X^); idx [N, K] int32
    neighbour indices, ascending over the ``valid`` (search) slots; alive [N, K] valid and not
    broken; bond [N, K] bond weights (-, 1 intact, 0 on dead slots; below 1 only in graded
    failure); rest [N, K] rest lengths (m); broken [N, B] int32 sorted broken partners (sentinel N);
    n_broken [N] int32; kappa [N]: stabilization stiffness of the interval (N/m, frozen at the
    update); scale [N]: the material's latest stabilization scale (``integrate.material_update``);
    step_factor: time-step factor of the current kernel (<= 1, ``integrate.update_kernel``);
    mode [N, 3]: the latest estimate of the stiffest mode (power-iteration warm start);
    q_carried [N, 3]: the stabilization force carried over from earlier intervals (N), rotated
    with the particle (``integrate``)."""

    ops: SPGOperators
    idx: jax.Array
    valid: jax.Array
    alive: jax.Array
    bond: jax.Array
    rest: jax.Array
    broken: jax.Array
    n_broken: jax.Array
    kappa: jax.Array
    scale: jax.Array
    step_factor: jax.Array
    mode: jax.Array
    q_carried: jax.Array


def supports(cfg: KernelConfig, geometry: KernelGeometry, volume):
    """Support half-widths [N, 3] (m) and spacings [N, 3] (m) for nodal volumes [N] (m^3)."""
    if cfg.scheme == EULERIAN:
        s = (volume / geometry.volume0) ** (1.0 / 3.0)
        return geometry.support0 * s[:, None], geometry.spacing0 * s[:, None]
    return geometry.support0, geometry.spacing0


def rebuilt_operators(cfg, geometry, X, volume, idx, alive, bond, slot, slot_mask, n_broken):
    """SPG operators of a kernel rebuilt at reference positions X [N, 3] (m) with nodal volumes
    [N] (m^3), lists idx / alive / bond [N, K], transpose slot / slot_mask [N, KT] and the broken
    counts [N] (a particle that lost bonds is guarded as lopsided)."""
    a, spacing = supports(cfg, geometry, volume)
    lost = n_broken > 0
    if cfg.graded:  # a particle with a fading bond is as lopsided as one that lost it
        lost = lost | jnp.any(alive & (bond < 1), axis=1)
    return build_operators(X[:, None, :] - X[idx], a, volume, spacing, idx, alive, slot, slot_mask,
                           ispline=cfg.ispline, m_interior=geometry.m_interior, guard=lost if cfg.idam else None,
                           bond=bond if cfg.graded else None)


def _is_broken(broken, idx):
    """[N, K] bool: idx[n, k] is in the sorted row broken[n] (entries < N)."""
    pos = jax.vmap(jnp.searchsorted)(broken, idx)
    hit = jnp.take_along_axis(broken, jnp.minimum(pos, broken.shape[1] - 1), axis=1)
    return hit == idx


def initial_kernel(cfg: KernelConfig, ops: SPGOperators, X, idx, valid, shear_modulus) -> KernelState:
    """Kernel state of the initial build at positions X [N, 3] (m): ops and the [N, K] lists
    of ``problem.kernel_build`` (already at the capacities of ``cfg``); shear_modulus (Pa)."""
    n = idx.shape[0]
    return KernelState(
        ops=ops, idx=idx, valid=valid, alive=valid, bond=valid.astype(ops.volume.dtype),
        rest=_safe_norm(X[:, None, :] - X[idx]),
        broken=jnp.full((n, cfg.broken_capacity), n, jnp.int32), n_broken=jnp.zeros(n, jnp.int32),
        kappa=ops.kappa_geo * shear_modulus, scale=jnp.ones(n, ops.volume.dtype),
        step_factor=jnp.ones((), ops.volume.dtype), mode=_seed(n, ops.volume.dtype),
        q_carried=jnp.zeros((n, 3), ops.volume.dtype),
    )


def _seed(n, dtype):
    """A fixed pseudo-random start vector [N, 3] for the power iteration."""
    return jax.random.normal(jax.random.PRNGKey(0), (n, 3), dtype)


def failure_quantity(idam: int, history: dict):
    """Per-particle failure quantity [N] (IDAM 1: eps_p; 3: max shear strain (e1 - e3)/2)."""
    if idam == 1:
        return history["eps_p"]
    if idam == 3:
        lo, _, hi = sym3_eigvals(history["strain"])
        return 0.5 * (hi - lo)
    raise ValueError(f"IDAM = {idam} is not supported; allowed: {sorted(FAILURE_QUANTITIES)}")


def fading_weight(failure: FailureParams, pair_q):
    """Graded failure: the weight 1 - s(t) [...] a stretched bond may keep at pair mean pair_q
    (s the C1 smoothstep over the band FS (1 -/+ b/2), b = ``failure.fs_band``; FS = 0 breaks
    every stretched bond)."""
    width = failure.fs * failure.fs_band
    ok = width > 0
    t = jnp.clip((pair_q - (failure.fs - 0.5 * width)) / jnp.where(ok, width, 1.0), 0.0, 1.0)
    return jnp.where(ok, 1.0 - t * t * (3.0 - 2.0 * t), 0.0)


def break_bonds(cfg: KernelConfig, failure: FailureParams, ks: KernelState, x, quantity):
    """Apply the failure rule to every alive bond at positions x [N, 3] (m); latch the result
    (sharp rule, or the weights of graded failure). Returns (KernelState, status bits:
    ``status.BROKEN_OVERFLOW`` when a particle lost more bonds than the list holds)."""
    n, k = ks.idx.shape
    self_slot = ks.idx == jnp.arange(n, dtype=ks.idx.dtype)[:, None]
    pair_q = 0.5 * (quantity[:, None] + quantity[ks.idx])
    dx = x[:, None, :] - x[ks.idx]
    dist2 = jnp.sum(dx * dx, axis=-1)
    rest2 = ks.rest * ks.rest
    # stretch^2 > STRETCH^2 rest^2 beyond round-off (no division; strict, so with STRETCH = 1 a
    # pair that only moved rigidly, whose length changes by round-off alone, stays bonded)
    tol = 1.0 + 16.0 * jnp.finfo(dist2.dtype).eps
    stretched = dist2 > (failure.stretch * failure.stretch * tol) * rest2
    candidate = ks.alive & ~self_slot & stretched
    if cfg.graded:
        bond = jnp.where(candidate, jnp.minimum(ks.bond, fading_weight(failure, pair_q)), ks.bond)
        newly = candidate & (bond <= 0)
    else:
        newly = candidate & (pair_q >= failure.fs)
        bond = ks.bond
    bond = jnp.where(newly, 0.0, bond)
    new_ids = jnp.where(newly, ks.idx, n).astype(jnp.int32)
    merged = jnp.sort(jnp.concatenate([ks.broken, new_ids], axis=1), axis=1)
    n_broken = jnp.sum(merged < n, axis=1, dtype=jnp.int32)
    overflow = jnp.where(jnp.any(n_broken > cfg.broken_capacity), BROKEN_OVERFLOW, 0)
    return dataclasses.replace(
        ks, alive=ks.alive & ~newly, bond=bond, broken=merged[:, : cfg.broken_capacity],
        n_broken=jnp.minimum(n_broken, cfg.broken_capacity),
    ), overflow.astype(jnp.int32)


def update(cfg: KernelConfig, geometry: KernelGeometry, failure: FailureParams | None, ks: KernelState, x, x_ref, F,
           history, failure_scale=None):
    """One kernel update at the end of an interval: bond check, then rebase and rebuild.

    geometry: the set-up's search grid and supports; failure: the bond-failure parameters (used
    when ``cfg.idam``).
    x: [N, 3] current positions (m); x_ref: [N, 3] kernel reference X^ (m); F: [N, 3, 3]
    deformation gradient relative to X^; history: material history (failure quantity);
    failure_scale: [N] (-) what each particle's failure quantity is divided by, 1 + D5 T* with a
    temperature field (``FailureParams.fs_thermal``), None = 1.
    Returns (KernelState, new X^ [N, 3], new F [N, 3, 3], status bits of the capacities that
    overflowed: ``status.NEIGHBOR_OVERFLOW``, ``SEARCH_OVERFLOW``, ``TRANSPOSE_OVERFLOW``,
    ``BROKEN_OVERFLOW``, ``HALO_OVERFLOW``).
    """
    before = ks
    flags = jnp.zeros((), jnp.int32)
    if cfg.idam:
        quantity = failure_quantity(cfg.idam, history)
        if failure_scale is not None:  # >= 1 + min(D5, 0) > 0
            quantity = quantity / failure_scale
        ks, flags = break_bonds(cfg, failure, ks, x, quantity if cfg.graded else jax.lax.stop_gradient(quantity))
    ops = ks.ops
    if not cfg.rebases:  # total Lagrangian with failure: same X^ and lists, new mask, F = G x
        def rebuild(_):
            new_ops = rebuilt_operators(cfg, geometry, x_ref, ops.volume, ks.idx, ks.alive, ks.bond, ops.T.slot, ops.T.mask,
                                 ks.n_broken)
            # an inactive particle has a zero D row: keep F = I there (no force, finite F^-1)
            F_new = jnp.where(new_ops.weight[:, None, None] > 0, smoothed_gradient(new_ops, x), jnp.eye(3, dtype=F.dtype))
            return new_ops, F_new

        # the operators only change where a bond broke: unchanged lists keep them (and F) as they are
        broke = bonds_changed(cfg, before, ks)
        new_ops, F_new = jax.lax.cond(broke, rebuild, lambda _: (ops, F), None)
        return dataclasses.replace(ks, ops=new_ops), x_ref, F_new, flags
    # an inverted particle (det F <= 0) keeps its volume: V^ det F < 0 would give NaN supports
    # (V / V0)^(1/3) and a NaN stabilization factor V^(2/3) (0 x NaN at an inactive particle)
    J = det3(F)
    volume = ops.volume * jnp.where(J > 0, J, 1.0)
    X = x
    if cfg.researches:
        a, _ = supports(cfg, geometry, volume)
        nl = cell_list_search(jax.lax.stop_gradient(X), jax.lax.stop_gradient(X), jax.lax.stop_gradient(a),
                     geometry.grid_origin, geometry.cell_size, dims=cfg.grid_dims, capacity=cfg.capacity,
                     cell_capacity=cfg.cell_capacity, shape=cfg.shape)
        n = nl.idx.shape[0]
        # a split run's padding particle (zero support) is found by no search; its own row is emptied
        present = jnp.any(geometry.support0 > 0, axis=1)
        nl = dataclasses.replace(nl, mask=nl.mask & present[:, None])
        alive = nl.mask & ~_is_broken(ks.broken, nl.idx)
        # rest lengths: inherited from the old list (ascending over its valid slots), else now
        old_key = jnp.where(ks.valid, ks.idx, n)
        pos = jnp.minimum(jax.vmap(jnp.searchsorted)(old_key, nl.idx), old_key.shape[1] - 1)
        inherited = (jnp.take_along_axis(old_key, pos, axis=1) == nl.idx) & nl.mask
        rest = jnp.where(inherited, jnp.take_along_axis(ks.rest, pos, axis=1),
                         _safe_norm(X[:, None, :] - X[nl.idx]))
        bond = jnp.where(alive, jnp.where(inherited, jnp.take_along_axis(ks.bond, pos, axis=1), 1.0), 0.0)
        tr = transpose(NeighborList(nl.idx, alive, nl.count, nl.overflow), n, cfg.transpose_capacity)
        # a row longer than K is told apart from a grid that no longer fits, so that the host grows
        # only what overflowed (a grown K widens every row of every later step). With a full search
        # window the counts are lower bounds: a K overflow hidden behind it shows in the repeat.
        long_row = jnp.any(nl.count > cfg.capacity)
        flags = (flags | jnp.where(long_row, NEIGHBOR_OVERFLOW, 0) | jnp.where(nl.overflow & ~long_row, SEARCH_OVERFLOW, 0)
                 | jnp.where(tr.overflow, TRANSPOSE_OVERFLOW, 0))
        new_ops = rebuilt_operators(cfg, geometry, X, volume, nl.idx, alive, bond, tr.slot, tr.mask, ks.n_broken)
        new_ops, halo_overflow = halo_like(new_ops, ops)  # a split run: the halo planned for the new lists
        flags = flags | jnp.where(halo_overflow, HALO_OVERFLOW, 0)
        ks = dataclasses.replace(ks, ops=new_ops, idx=nl.idx, valid=nl.mask, alive=alive, bond=bond, rest=rest)
    else:  # pseudo-Lagrangian: the initial neighbour set, functions at the current positions
        new_ops = rebuilt_operators(cfg, geometry, X, volume, ks.idx, ks.alive, ks.bond, ops.T.slot, ops.T.mask, ks.n_broken)
        ks = dataclasses.replace(ks, ops=new_ops)
    return ks, X, jnp.broadcast_to(jnp.eye(3, dtype=F.dtype), F.shape), flags.astype(jnp.int32)


def bonds_changed(cfg: KernelConfig, before: KernelState, after: KernelState):
    """Whether a check changed any bond: a new break, or (graded failure) a weight."""
    changed = jnp.any(after.n_broken != before.n_broken)
    if cfg.graded:
        changed = changed | jnp.any(after.bond != before.bond)
    return changed


def _safe_norm(d):
    """|d| over the last axis with a finite gradient at d = 0 (double where)."""
    s = jnp.sum(d * d, axis=-1)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def damage(geometry: KernelGeometry, ks: KernelState):
    """Per-particle damage [N]: broken bonds, plus 1 - w of the fading ones (graded failure), over
    the initial bonds: 0..1 with a total-Lagrangian kernel; a rebuilt (Eulerian) kernel brings
    new neighbours whose bonds can break too, so there it can exceed 1 (1.3 seen in drilling)."""
    fading = jnp.sum(jnp.where(ks.alive, 1.0 - ks.bond, 0.0), axis=1)
    return (ks.n_broken + fading) / jnp.maximum(geometry.bonds0, 1)


def pad_kernel(ks: KernelState, old: KernelConfig, new: KernelConfig) -> KernelState:
    """Re-pad a kernel state built with the capacities of ``old`` to the larger ones of ``new``
    (host side, after an overflow). Padded slots are invalid; transposed slots are re-indexed."""
    n, k0 = ks.idx.shape
    dk, dkt, db = new.capacity - k0, new.transpose_capacity - old.transpose_capacity, new.broken_capacity - old.broken_capacity
    if min(dk, dkt, db) < 0:
        raise ValueError("pad_kernel only grows capacities")
    rows = jnp.arange(n, dtype=ks.idx.dtype)[:, None]
    pad2 = lambda a, v, w: jnp.concatenate([a, jnp.full((n, w) + a.shape[2:], v, a.dtype)], axis=1)
    idx = jnp.concatenate([ks.idx, jnp.broadcast_to(rows, (n, dk))], axis=1)
    slot = ks.ops.T.slot // k0 * new.capacity + ks.ops.T.slot % k0
    ops = ks.ops
    ops = dataclasses.replace(
        ops, P=dataclasses.replace(ops.P, cols=idx, vals=pad2(ops.P.vals, 0, dk)),
        D=dataclasses.replace(ops.D, cols=idx, vals=pad2(ops.D.vals, 0, dk)),
        T=dataclasses.replace(ops.T, slot=pad2(slot, 0, dkt), mask=pad2(ops.T.mask, False, dkt)),
    )
    return dataclasses.replace(
        ks, ops=ops, idx=idx, valid=pad2(ks.valid, False, dk), alive=pad2(ks.alive, False, dk), bond=pad2(ks.bond, 0, dk),
        rest=pad2(ks.rest, 0, dk), broken=pad2(ks.broken, n, db),
    )
