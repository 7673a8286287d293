"""Rigid planar wall: frictionless penalty contact, stable for explicit integration by construction.

A particle at x with gap g = (x - p) . n < 0 (p a point on the wall, n its unit normal pointing
into the free half-space) receives f = k (-g) n with the mass-proportional stiffness

    k_N = alpha m_N / dt^2 ,    f = max(0, k (-g) - c v.n) n ,   c = 2 zeta sqrt(k m) .

The wall adds at most alpha/dt^2 to any particle's omega^2, so with the internal system at
omega_int dt <= 2 * safety, the coupled system stays stable when (2 safety)^2 + alpha < 4:
alpha = 0.1 with safety 0.9 gives 3.34 < 4. The penalty is conservative (no damping); its work on
the particles enters the energy balance as external work (the damping's share is dissipated). The damping term (zeta = ``damping``,
a fraction of critical, like LS-DYNA's VDC) stops a particle that hits the wall from bouncing off
its own contact spring; with zeta = 1 the explicit update of the damped spring stays stable
(c dt / m = 2 zeta sqrt(alpha) < 2). Penetration under a pressure p on a
particle of area ~h^2 is p dt^2 / (alpha rho h), a small fraction of the spacing in impacts.
"""
from __future__ import annotations

import jax.numpy as jnp

WALL_ALPHA_DEFAULT = 0.1


def wall_force(x, v, mass, dt, point, normal, alpha, damping):
    """Penalty force of a rigid wall on the particles, [N, 3] (N).

    x: [N, 3] positions (m); v: [N, 3] velocities (m/s); mass: [N] (kg); dt: time step (s);
    point: [3] (m); normal: [3] unit normal (into the half-space the particles occupy); alpha:
    dimensionless stiffness factor; damping: fraction of critical damping of the contact spring.
    The force never pulls a particle onto the wall (no adhesion).
    """
    gap = (x - point) @ normal
    inside = gap < 0.0
    k = alpha * mass / dt**2
    c = 2.0 * damping * jnp.sqrt(k * mass)
    f = jnp.where(inside, jnp.maximum(k * -gap - c * (v @ normal), 0.0), 0.0)
    return f[:, None] * normal
