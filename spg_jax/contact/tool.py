"""Rigid rotating tool: prescribed motion and penalty contact with Coulomb friction.

Frames. A tool geometry (``FrictionDrill``, ``TriangleSurface``) lives in the tool frame: spindle
axis = local +z through the local origin (the drill's tip), body at z > 0. At time t the tool
frame sits at ``origin`` with orientation ``rotation`` (tool-to-world, [3, 3], column 2 = the
world axis e); a world point x has local coordinates R^T (x - origin), a local normal n world
normal R n. Motion (``ToolMotion``): the tool spins about +e by the right-hand rule at rpm(t)
and feeds along -e (towards its tip, the plunge) at feed(t) m/s; both are piecewise-linear
tables in time (constant outside them) integrated exactly for the angle and the travel:

    angle(t) = 2 pi / 60 int_0^t rpm,   origin(t) = origin_0 - e int_0^t feed,
    R(t) = R_0 Rz(angle(t)),   omega = 2 pi rpm(t) / 60 (rad/s about e),   v_trans = -feed(t) e.

Contact (``tool_contact``, the penalty and friction of LS-DYNA's contacts). For a particle with gap g < 0 (signed
distance to the tool surface, outward normal n, contact point x_c = x - g n), stiffness
k = alpha m / dt^2 and approaching relative normal speed w = max(0, -(v_rel . n)):

    f_n = k (-g) + c w,   c = 2 damping sqrt(k m)              (never pulls: no adhesion)
    v_tool = v_trans + omega e x (x_c - origin),  v_rel = v - v_tool,  v_t = v_rel - (v_rel . n) n
    s = sqrt(|v_t|^2 + v_eps^2),  mu = FD + (FS - FD) exp(-DC s),  f_t = -mu f_n v_t / s

With a friction limit L (LS-DYNA's viscous friction limit VC: L = VC x the particle's contact
area; ``tool_contact``'s friction_limit) the friction is -min(mu f_n, L) v_t / s: the interface
carries no more shear than the softer body's shear strength (VC = sigma_y / sqrt(3)).

sqrt(k / m) dt = sqrt(alpha) < 2 keeps the normal penalty explicit-stable (alpha = 0.1 as the
planar wall). In the SPG step dt is the run's base step (``time.dt``, else safety x the critical
or the mass-scaling step; the adaptive step never exceeds it), so k is fixed in time: a
stiffness that followed the adaptive step jumped with it (a rebuild after bond failures that cut
the step by 20 % raised the thrust by 57 % in one step, until the penetration relaxed).
Friction equals mu f_n once |v_t| >> v_eps; below v_eps it acts as a viscous damper
of coefficient mu f_n / v_eps, whose explicit update on a lone particle is stable only while
mu f_n dt / (m v_eps) < 2. Beyond that, a particle that the tool drags up to its own speed (and
nothing else holds) chatters around stick within |v_t| <~ mu f_n dt / m; sliding contact
(|v_t| >> v_eps, the drilling case) is unaffected, since the friction force is then constant.

Reactions on the tool (particle forces f = f_n n + f_t, summed): tool_force = -sum f;
thrust = tool_force . e, positive when it pushes the tool back against its feed (the feed is
along -e); torque = sum ((x_c - origin) x f) . e, the torque the spindle must supply about +e,
positive when it resists a positive rpm (this is minus the moment on the tool, the opposite sign
of the usual moment-on-the-tool formula). Powers: tool_power = sum f . v_tool (= omega torque +
feed thrust, delivered by the spindle and the feed drive), friction_dissipation = -sum f_t . v_t
>= 0, damping_dissipation = sum c w^2 >= 0.

Broad phase (``tool_contact`` with a capacity M). Each geometry bounds its solid by a few coaxial
cylinders about the spindle axis (``bounding_cylinders``: rows of radius, z_min, z_max in the
tool frame). A particle is a candidate when it lies in one of them, grown by BOUND_SLACK of their
size: one shift, two dot products (z = (x - origin) . e, r^2 = |x - origin|^2 - z^2; the cylinders
are coaxial, so the spin drops out) and three compares per cylinder. The candidates are compacted
in ascending order into M slots (a cumsum and one scatter of N indices), the exact contact is
evaluated on the M slots alone, and its per-particle fields are scattered back into [N]
(particles outside the cylinders: no force, not in contact, gap +inf, normal and slip 0). The
sums (thrust, torque, powers) are those of the particles in contact, the same as over all N.
The test uses the positions and the pose of the step the contact is evaluated at, so no travel
margin is needed: a particle with gap < 0 is inside the tool's solid (the drill's exact sign; the
mesh's pseudo-normal sign, exact for a closed surface, including points deeper than tool.margin,
which are flagged ``overflow``), and the solid lies inside its cylinders. The slack only absorbs
the rounding between this test and the exact distance's own transform (1e-4 of the cylinders'
size: ~800 float32 ulps, 1.5 um on the default drill). The selection is not differentiated;
gradients flow through the gathered candidates exactly as without the broad phase. More
candidates than M are reported (``candidates`` > M) and the caller must enlarge M and repeat
the step (the runner's capacity regrowth): the particles past the last slot got no force.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..fields import in_range, non_negative, parameter, positive

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
BOUND_SLACK = 1e-4  # growth of the bounding cylinders, fraction of their largest dimension
SWEEP_INTERVALS = 64  # time intervals of the host's candidate count over a stretch of motion


def frame_from_axis(axis) -> np.ndarray:
    """Host rotation [3, 3] (tool-to-world) whose column 2 is the unit vector of axis [3]; the
    local x axis is the world x (or y when the axis is close to x) made orthogonal to it."""
    e = np.asarray(axis, np.float64)
    if e.shape != (3,) or not np.linalg.norm(e) > 0.0:
        raise ValueError(f"tool axis must be a non-zero 3-vector, got {axis}")
    e = e / np.linalg.norm(e)
    helper = np.array([0.0, 1.0, 0.0]) if abs(e[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = helper - (helper @ e) * e
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(e, e1), e])


def _table_value_and_integral(times, values, t):
    """Value at t and exact integral from 0 to t of the piecewise-linear table (times [K] s,
    strictly increasing; values [K]), constant beyond its ends."""
    def integral_from_first(s):
        h = times[1:] - times[:-1]
        tau = jnp.clip(s - times[:-1], 0.0, h)
        inner = jnp.sum(values[:-1] * tau + 0.5 * (values[1:] - values[:-1]) / h * tau**2)
        return (values[0] * jnp.minimum(s - times[0], 0.0) + inner
                + values[-1] * jnp.maximum(s - times[-1], 0.0))

    t = jnp.asarray(t, values.dtype)
    return jnp.interp(t, times, values), integral_from_first(t) - integral_from_first(0.0 * t)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ToolPose:
    """Tool frame at one instant (pytree).

    origin: [3] tool-frame origin (a point on the axis, the drill's tip) (m);
    rotation: [3, 3] tool-to-world rotation, column 2 = axis; angle: spin angle about the axis
    since t = 0 (rad); omega: angular velocity about +axis (rad/s); velocity: [3] translation
    velocity (m/s).
    """

    origin: jax.Array
    rotation: jax.Array
    angle: jax.Array
    omega: jax.Array
    velocity: jax.Array

    @property
    def axis(self):
        """[3] unit spindle axis in the world (from the tip towards the shank)."""
        return self.rotation[:, 2]

    def to_local(self, x):
        """Tool-frame coordinates [N, 3] (m) of world points x [N, 3] (m)."""
        return (x - self.origin) @ self.rotation

    def to_world(self, p):
        """World coordinates [N, 3] (m) of tool-frame points p [N, 3] (m)."""
        return p @ self.rotation.T + self.origin

    def surface_velocity(self, x):
        """Velocity [N, 3] (m/s) of the tool material at world points x [N, 3] (m)."""
        return self.velocity + self.omega * jnp.cross(self.axis, x - self.origin)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ToolMotion:
    """Prescribed tool motion (pytree): spin and plunge from piecewise-linear tables.

    origin: [3] tool-frame origin at t = 0 (m); rotation: [3, 3] tool-to-world rotation at t = 0
    (column 2 = axis); rpm_time: [K] s, rpm: [K] rev/min (right-handed about the axis);
    feed_time: [L] s, feed: [L] m/s along -axis (positive = plunge). Tables are constant beyond
    their ends; a single entry is a constant.
    """

    origin: jax.Array
    rotation: jax.Array
    rpm_time: jax.Array
    rpm: jax.Array
    feed_time: jax.Array
    feed: jax.Array

    @classmethod
    def create(cls, rpm, feed, origin=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), rpm_time=None,
               feed_time=None) -> ToolMotion:
        """Host constructor: rpm (rev/min) and feed (m/s) scalars (constant) or tables with
        rpm_time / feed_time (s, strictly increasing); origin [3] m and axis [3] at t = 0.
        Example (docs/drilling.md): ``ToolMotion.create(3000.0, 100e-3 / 60)``."""
        def table(name, values, times):
            values = np.atleast_1d(np.asarray(values, np.float64))
            times = np.zeros(1) if times is None else np.asarray(times, np.float64)
            if values.ndim != 1 or times.shape != values.shape:
                raise ValueError(f"{name}: {values.shape[0]} values need as many times, got "
                                 f"{times.shape}")
            if not (np.all(np.isfinite(values)) and np.all(np.isfinite(times))
                    and np.all(np.diff(times) > 0.0)):
                raise ValueError(f"{name}: values and times must be finite, times strictly "
                                 f"increasing, got times {times.tolist()}")
            return jnp.asarray(times), jnp.asarray(values)

        rt, rv = table("rpm", rpm, rpm_time)
        ft, fv = table("feed", feed, feed_time)
        return cls(jnp.asarray(origin, jnp.float64), jnp.asarray(frame_from_axis(axis)), rt, rv,
                   ft, fv)

    def pose(self, t) -> ToolPose:
        """Tool frame at time t (s)."""
        rpm, revs_min = _table_value_and_integral(self.rpm_time, self.rpm, t)
        feed, travel = _table_value_and_integral(self.feed_time, self.feed, t)
        angle = RPM_TO_RAD_S * revs_min
        c, s = jnp.cos(angle), jnp.sin(angle)
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        spin = jnp.array([[c, -s, zero], [s, c, zero], [zero, zero, one]])
        axis = self.rotation[:, 2]
        return ToolPose(self.origin - travel * axis, self.rotation @ spin, angle,
                        RPM_TO_RAD_S * rpm, -feed * axis)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ContactParams:
    """Tool contact parameters (pytree; LS-DYNA *CONTACT names in brackets).

    alpha: penalty factor, k = alpha m / dt^2 (default 0.1; < 4 for stability).
    damping: normal damping on approach, fraction of critical [VDC / 100] (default 0).
    fs, fd: static and dynamic friction coefficients [FS, FD] (default 0.2, the paper's COF).
    dc: exponential decay coefficient [DC] (s/m, default 0: constant mu).
    v_eps: friction regularization speed (m/s, > 0). Default 1e-3 m/s, about 1e-3 of the
        surface speed of the default drill's cylinder at the paper's 3000 rpm (0.83 m/s): scale
        it with the tool speed when rpm is scaled (about 1e-3 of the slowest sliding speed of
        interest).
    heat_partition: share of the friction work -f_t . v_t that heats the workpiece (default
        0.5; ``spg_jax.thermal``); the tool takes the rest and stays isothermal.
    vc: viscous friction limit [VC] (Pa, default 0 = none): the friction force on a particle is
        at most vc x its contact area (LS-DYNA suggests the shear yield stress sigma_y / sqrt(3)).
    """

    alpha: float = parameter(0.1, "-", "penalty stiffness k = alpha m / dt^2 with dt the run's base step (fixed in "
                             "time; explicit-stable while < 4)", in_range(0.0, 4.0, True, True), default=0.1)
    damping: float = parameter(0.0, "-", "normal contact damping on approach, fraction of critical (LS-DYNA VDC/100)",
                               in_range(0.0, 1.0), default=0.0)
    fs: float = parameter(0.2, "-", "static friction coefficient", non_negative, key="FS", default=0.2)
    fd: float = parameter(0.2, "-", "dynamic friction coefficient, mu = FD + (FS - FD) exp(-DC |v_t|)", non_negative,
                          key="FD", default=0.2)
    dc: float = parameter(0.0, "s/m", "exponential decay coefficient of the friction law", non_negative, key="DC",
                          default=0.0)
    v_eps: float = parameter(1.0e-3, "m/s", "friction regularization speed (about 1e-3 of the slowest sliding speed "
                             "of interest)", positive, default=1e-3)
    heat_partition: float = parameter(0.5, "-", "fraction of the friction work that heats the workpiece with "
                                      "thermal.enabled; the rest goes into the tool, held at its temperature (LS-DYNA's "
                                      "thermal contacts split it alike, FTOSA, default 0.5)", in_range(0.0, 1.0),
                                      default=0.5)
    vc: float = parameter(0.0, "Pa", "friction limit: the friction force on a particle is at most VC x its contact "
                          "area V^(2/3) (LS-DYNA's viscous friction coefficient VC; it suggests the shear yield stress "
                          "sigma_y / sqrt(3)); with a temperature field the limit falls with the Johnson-Cook thermal "
                          "factor (1 - T*^m) of the particle, to zero at the melting point; 0 = no limit", non_negative,
                          key="VC", default=0.0)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ContactResult:
    """Tool contact on N particles (pytree); signs and powers as in the module docstring.

    force: [N, 3] total contact force on the particles (N); normal_force: [N] f_n >= 0 (N);
    friction_force: [N, 3] tangential force f_t (N); gap: [N] signed distance (m; +inf outside the
    broad phase's cylinders); normal: [N, 3] outward tool normal (world; 0 outside the cylinders);
    slip_velocity: [N, 3] v_t (m/s; 0 outside the cylinders); tool_velocity: [N, 3] tool surface
    velocity at the contact points (m/s, 0 out of contact); in_contact: [N] bool (gap < 0);
    tool_force: [3] (N); thrust (N); torque (N m); friction_dissipation, damping_dissipation,
    tool_power (W); overflow: [] bool, some particle could not be evaluated (deeper than the
    triangle grid's margin inside the tool); candidates: [] int32, the particles inside the broad
    phase's cylinders (N without a broad phase); more than its capacity M left the rest out.
    """

    force: jax.Array
    normal_force: jax.Array
    friction_force: jax.Array
    gap: jax.Array
    normal: jax.Array
    slip_velocity: jax.Array
    tool_velocity: jax.Array
    in_contact: jax.Array
    tool_force: jax.Array
    thrust: jax.Array
    torque: jax.Array
    friction_dissipation: jax.Array
    damping_dissipation: jax.Array
    tool_power: jax.Array
    overflow: jax.Array
    candidates: jax.Array


def friction_coefficient(params: ContactParams, slip):
    """LS-DYNA friction law mu = FD + (FS - FD) exp(-DC slip) for slip speeds [..] (m/s)."""
    return params.fd + (params.fs - params.fd) * jnp.exp(-params.dc * slip)


def inside_cylinders(r2, z, cylinders, sweep=0.0, xp=jnp):
    """[N] bool: tool-frame points at squared radius r2 [N] (m^2) and at some height of
    [z, z + sweep] (z [N], sweep >= 0; m) inside one of the coaxial cylinders [B, 3] (radius,
    z_min, z_max; m), each grown by BOUND_SLACK of the largest entry of ``cylinders``.
    xp: jax.numpy (traceable) or numpy (host counts)."""
    slack = BOUND_SLACK * xp.max(xp.abs(cylinders))
    radius, lo, hi = cylinders[:, 0] + slack, cylinders[:, 1] - slack, cylinders[:, 2] + slack
    return xp.any((r2[:, None] <= radius**2) & (z[:, None] + sweep >= lo) & (z[:, None] <= hi), axis=1)


def _axial_coordinates(x, origin, axis, xp=jnp):
    """(r^2 [N] m^2, z [N] m) of world points x [N, 3] about the axis [3] through origin [3]."""
    d = x - origin
    z = xp.sum(d * axis, axis=1)
    return xp.sum(d * d, axis=1) - z * z, z


@jax.jit
def _origins(motion: ToolMotion, times):
    """[T, 3] (m) the tool tip's positions at times [T] (s): one compiled program (evaluated
    eagerly, each operation of ``ToolMotion.pose`` would compile on its own)."""
    return jax.vmap(motion.pose)(times).origin


def swept_candidates(x, geom, motion: ToolMotion, t0: float, t1: float, intervals: int = SWEEP_INTERVALS) -> int:
    """Host: the most of the points x [N, 3] (m, held in place) inside the tool's bounding
    cylinders during one of ``intervals`` equal parts of the time [t0, t1] (s), each counted
    against the cylinders swept through the part's travel (so at least the count at any instant
    of it, up to the curvature of the travel within a part of a feed table)."""
    x = np.asarray(x, np.float64)
    cylinders = np.asarray(geom.bounding_cylinders(), np.float64)
    origins = np.asarray(_origins(motion, jnp.linspace(t0, t1, intervals + 1)), np.float64)
    axis = np.asarray(motion.rotation[:, 2], np.float64)
    r2, z = _axial_coordinates(x[np.all(np.isfinite(x), axis=1)], origins[0], axis, np)
    travel = (origins[0] - origins) @ axis  # the feed moves the tool along -axis: z grows by it
    ever = inside_cylinders(r2, z + travel.min(), cylinders, np.ptp(travel), np)  # the rest is never in
    r2, z = r2[ever], z[ever]
    most = 0
    for a, b in zip(travel[:-1], travel[1:]):
        most = max(most, int(np.sum(inside_cylinders(r2, z + min(a, b), cylinders, abs(b - a), np))))
    return most


def tool_contact(x, v, mass, dt, geom, pose: ToolPose, params: ContactParams, capacity: int = 0,
                 friction_limit=None, active=None) -> ContactResult:
    """Penalty contact with friction between N particles and a rigid moving tool.

    x: [N, 3] positions (m); v: [N, 3] velocities (m/s); mass: [N] (kg); dt: the step the
    penalty stiffness alpha m / dt^2 is sized for (s; the SPG step passes its base step, the
    largest it takes, so that the stiffness does not jump with the adaptive step);
    geom: a tool geometry with ``signed_distance(p_local) -> (gap, normal, unresolved)`` and
    ``bounding_cylinders()`` (``FrictionDrill``, ``TriangleSurface``); pose: the tool frame at
    this time (``ToolMotion.pose``); params: ``ContactParams``; capacity: 0 evaluates every
    particle, M > 0 only the candidates of the broad phase in M slots (module docstring; static);
    friction_limit: None, or [N] the largest friction force on each particle (N); active: None,
    or [N] bool, the particles that take part (the others get no force).
    """
    n = x.shape[0]
    if not capacity:
        valid = jnp.ones(n, bool) if active is None else active
        return _penalty_contact(x, v, mass, dt, geom, pose, params, valid, jnp.asarray(n, jnp.int32),
                                friction_limit)
    r2, z = _axial_coordinates(lax.stop_gradient(x), pose.origin, pose.axis)
    near = inside_cylinders(r2, z, lax.stop_gradient(geom.bounding_cylinders()))
    if active is not None:
        near = near & active
    slot = jnp.where(near, jnp.cumsum(near, dtype=jnp.int32) - 1, capacity)  # past the last slot: dropped
    idx = jnp.full(capacity, n, jnp.int32).at[slot].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    take = lambda a: a.at[idx].get(mode="clip")  # empty slots (idx = n) evaluate a masked copy of the last particle
    res = _penalty_contact(take(x), take(v), take(mass), dt, geom, pose, params, idx < n,
                           jnp.sum(near, dtype=jnp.int32), None if friction_limit is None else take(friction_limit))
    put = lambda a, fill: jnp.full((n,) + a.shape[1:], fill, a.dtype).at[idx].set(a, mode="drop")
    return dataclasses.replace(
        res, force=put(res.force, 0.0), normal_force=put(res.normal_force, 0.0),
        friction_force=put(res.friction_force, 0.0), gap=put(res.gap, jnp.inf), normal=put(res.normal, 0.0),
        slip_velocity=put(res.slip_velocity, 0.0), tool_velocity=put(res.tool_velocity, 0.0),
        in_contact=put(res.in_contact, False))


def _penalty_contact(x, v, mass, dt, geom, pose: ToolPose, params: ContactParams, valid, candidates,
                     friction_limit=None) -> ContactResult:
    """``tool_contact`` of the particles x [M, 3], v [M, 3], mass [M] whose mask valid [M] is set
    (the others get no force and are left out of the sums); candidates: the result's count;
    friction_limit: None or [M] (N)."""
    gap, n_local, unresolved = geom.signed_distance(pose.to_local(x))
    normal = n_local @ pose.rotation.T
    in_contact = (gap < 0.0) & valid
    pen = jnp.where(in_contact, -gap, 0.0)
    x_c = x - gap[:, None] * normal
    v_tool = jnp.where(in_contact[:, None], pose.surface_velocity(x_c), 0.0)
    v_rel = v - v_tool
    vn = jnp.sum(v_rel * normal, axis=1)
    w = jnp.where(in_contact, jnp.maximum(-vn, 0.0), 0.0)
    c = 2.0 * params.damping * jnp.sqrt(params.alpha) * mass / dt  # = damping 2 sqrt(k m)
    f_n = params.alpha * mass / dt**2 * pen + c * w
    v_t = v_rel - vn[:, None] * normal
    s = jnp.sqrt(jnp.sum(v_t**2, axis=1) + params.v_eps**2)
    friction = friction_coefficient(params, s) * f_n
    if friction_limit is not None:
        friction = jnp.minimum(friction, friction_limit)
    f_t = -(friction / s)[:, None] * v_t
    force = f_n[:, None] * normal + f_t
    tool_force = -jnp.sum(force, axis=0)
    axis = pose.axis
    return ContactResult(
        force=force, normal_force=f_n, friction_force=f_t, gap=gap, normal=normal,
        slip_velocity=v_t, tool_velocity=v_tool, in_contact=in_contact, tool_force=tool_force,
        thrust=tool_force @ axis,
        torque=jnp.sum(jnp.cross(x_c - pose.origin, force) @ axis),
        friction_dissipation=-jnp.sum(f_t * v_t),
        damping_dissipation=jnp.sum(c * w**2),
        tool_power=jnp.sum(force * v_tool),
        overflow=jnp.any(unresolved & valid),
        candidates=candidates,
    )
