"""Johnson–Cook J2 plasticity (LS-DYNA ``*MAT_015`` with VP = 0) by radial return.

All functions broadcast over any leading particle axes: tensors are ``[..., 3, 3]``, scalars
per point (``eps_p``, ``T``, rates) are ``[...]``; parameter leaves are scalars or arrays
broadcastable to ``[...]``. Callers may equally vmap them over single points. Everything is
jit-able and differentiable (forward and reverse) in float32 and float64; the dtype follows the
inputs (build the parameters with the same dtype, e.g. via ``library.make_params``).

Flow stress (SI units: Pa, 1/s, K)::

    sigma_y = (A + B eps_p^n) (1 + C ln r*) (1 - T*^m)
    r*  = smooth max(eps_rate / eps_dot0, 1)       (see ``smooth_rate_ratio``)
    T*  = clip((T - T_room) / (T_melt - T_room), 0, 1)
"""
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax import lax

from spg_jax.fields import declared_names, in_range, non_negative, parameter, positive
from spg_jax.materials.elastic import ElasticParams, deviator, elastic_update, trace

RATE_SMOOTHING_WIDTH = 1.0e-2
"""Width w (in units of the rate ratio eps_rate/eps_dot0) of the softplus that replaces max(., 1).

``r* = 1 + w softplus((r - 1)/w)`` satisfies ``0 <= ln r* - ln max(r, 1) <= w exp(-|r - 1|/w)``:
at most 4.6e-7 for ``|r - 1| >= 0.1``, 2.1e-11 for ``|r - 1| >= 0.2`` and ln(1 + w ln 2) =
6.9e-3 at the kink r = 1 itself. At r = 0 (no deformation) r* = 1 to machine precision."""


@dataclass(frozen=True)
class JohnsonCookParams(ElasticParams):
    """Johnson–Cook parameters (the elastic ones first); a JAX pytree whose leaves are all the
    fields below.

    Attributes:
      density: mass density rho, kg/m^3.
      E: Young's modulus, Pa.
      nu: Poisson's ratio, dimensionless.
      A: initial yield stress, Pa.
      B: hardening coefficient, Pa.
      n: hardening exponent, dimensionless.
      C: strain-rate coefficient, dimensionless.
      m: thermal-softening exponent, dimensionless.
      T_melt: melting temperature, K.
      T_room: reference (room) temperature, K.
      eps_dot0: reference strain rate (LS-DYNA EPSO), 1/s.
      cp: specific heat capacity, J/(kg K).
      taylor_quinney: fraction of plastic work turned into heat, dimensionless (default 0.9).
      conductivity: thermal conductivity k, W/(m K) (default 50, a carbon steel); used by heat
        conduction (``spg_jax.thermal``), not by the stress update.
    """

    A: jax.Array | float = parameter(3.0e8, "Pa", "JC: initial yield stress", positive)
    B: jax.Array | float = parameter(0.0, "Pa", "JC: hardening modulus", non_negative)
    n: jax.Array | float = parameter(1.0, "-", "JC: hardening exponent", positive)
    C: jax.Array | float = parameter(0.0, "-", "JC: strain-rate coefficient", non_negative)
    m: jax.Array | float = parameter(1.0, "-", "JC: thermal-softening exponent", positive)
    T_melt: jax.Array | float = parameter(1800.0, "K", "JC: melting temperature", positive)
    T_room: jax.Array | float = parameter(293.15, "K", "JC: room (reference) temperature", positive)
    eps_dot0: jax.Array | float = parameter(1.0, "1/s", "JC: reference strain rate EPSO", positive)
    cp: jax.Array | float = parameter(500.0, "J/(kg K)", "JC: specific heat", positive)
    taylor_quinney: jax.Array | float = parameter(0.9, "-", "fraction of plastic work turned into heat",
                                                  in_range(0.0, 1.0), default=0.9)
    conductivity: jax.Array | float = parameter(50.0, "W/(m K)", "thermal conductivity (heat conduction, "
                                                "thermal.enabled)", non_negative, default=50.0)


JC_FIELDS = declared_names(JohnsonCookParams)

jax.tree_util.register_dataclass(JohnsonCookParams, data_fields=list(JC_FIELDS), meta_fields=[])


@dataclass(frozen=True)
class JohnsonCookOptions:
    """Static (hashable, not traced) algorithm options of ``jc_update``.

    Attributes:
      return_mapping: "newton" (fixed-count Newton solve of the consistency condition, LS-DYNA
        IT = 1) or "linearized" (one linearized step from the trial state, LS-DYNA IT = 0).
      newton_iterations: Newton iterations for "newton" (>= 1). Iterating from d_gamma = 0 on
        the convex residual, 6 iterations reach round-off (< 1e-13 relative) in float64 for
        every set in materials.toml, eps_p from 0 to 2, plastic increments 1e-10 to 1 and
        T up to 900 K; 10 do so for eps_p_floor down to 1e-12. Default 10
        (tests/test_materials.py checks < 1e-10).
      heating: if True, adiabatic heating ``dT = taylor_quinney * q * d_eps_p / (rho cp)``;
        if False T is passed through unchanged.
      eps_p_floor: plastic strain below which eps_p^n is replaced by its chord
        ``eps_p * eps_p_floor^(n-1)`` (keeps value 0 and finite slopes at eps_p = 0), > 0.
    """

    return_mapping: str = "newton"
    newton_iterations: int = 10
    heating: bool = False
    eps_p_floor: float = 1.0e-6

    def __post_init__(self):
        if self.return_mapping not in ("newton", "linearized"):
            raise ValueError(
                f"return_mapping={self.return_mapping!r}; allowed: 'newton', 'linearized'")
        if not isinstance(self.newton_iterations, int) or self.newton_iterations < 1:
            raise ValueError(f"newton_iterations={self.newton_iterations!r}; must be an int >= 1")
        if not self.eps_p_floor > 0.0:
            raise ValueError(f"eps_p_floor={self.eps_p_floor!r}; must be > 0")


def _guarded_sqrt(x):
    """sqrt(x) for x >= 0 with value 0 and a zero (not NaN) gradient at x = 0 (double where)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def von_mises(sigma):
    """Von Mises equivalent stress ``q = sqrt(3/2 s:s)`` of ``sigma`` [..., 3, 3] -> [...]."""
    s = deviator(sigma)
    return _guarded_sqrt(1.5 * jnp.sum(s * s, axis=(-2, -1)))


def equivalent_strain_rate(d_eps, dt, rate_scale=1.0):
    """Total equivalent strain rate ``sqrt(2/3 e:e) / (dt * rate_scale)``, e = dev(d_eps), 1/s.

    Args:
      d_eps: strain increment [..., 3, 3]; dt: time step, s (scalar or [...]);
      rate_scale: factor by which the caller has sped up time (> 1 then); the result is the
        physical rate. Returns [...].
    """
    e = deviator(d_eps)
    return _guarded_sqrt(2.0 / 3.0 * jnp.sum(e * e, axis=(-2, -1))) / (dt * rate_scale)


def _hardening_power(eps_p, n, floor):
    """(eps_p^n, d/d eps_p) for eps_p >= floor; the chord eps_p * floor^(n-1) below it.

    Continuous, exactly 0 at eps_p = 0, with finite derivatives in eps_p and n everywhere
    (double where: the power only ever sees arguments >= floor). For n = 1 both branches are
    exactly eps_p with slope exactly 1, so linear hardening is reproduced exactly.
    """
    above = eps_p >= floor
    safe = jnp.where(above, eps_p, floor)
    chord = jnp.power(floor, n - 1.0)
    value = jnp.where(above, jnp.power(safe, n), eps_p * chord)
    slope = jnp.where(above, n * jnp.power(safe, n - 1.0), chord)
    return value, slope


def smooth_rate_ratio(eps_rate, eps_dot0):
    """Smooth ``max(eps_rate/eps_dot0, 1)`` = ``1 + w softplus((r - 1)/w)``, w =
    ``RATE_SMOOTHING_WIDTH``. ``eps_rate`` [...] in 1/s; returns [...] >= 1."""
    w = RATE_SMOOTHING_WIDTH
    return 1.0 + w * jax.nn.softplus((eps_rate / eps_dot0 - 1.0) / w)


def homologous_temperature(params, T):
    """``T* = clip((T - T_room)/(T_melt - T_room), 0, 1)`` [...] (-) of temperatures T [...] (K)."""
    return jnp.clip((T - params.T_room) / (params.T_melt - params.T_room), 0.0, 1.0)


def thermal_factor(params, T):
    """``1 - T*^m`` with T* the ``homologous_temperature``; T [...] in K.

    Exactly 1 (with finite gradients in m and T) for T <= T_room; 0 for T >= T_melt.
    """
    t = homologous_temperature(params, T)
    hot = t > 0
    return jnp.where(hot, 1.0 - jnp.power(jnp.where(hot, t, 1.0), params.m), 1.0)


def rate_factor(params, eps_rate):
    """``1 + C ln r*`` with r* = ``smooth_rate_ratio(eps_rate, eps_dot0)``; eps_rate [...] in 1/s."""
    return 1.0 + params.C * jnp.log(smooth_rate_ratio(eps_rate, params.eps_dot0))


def flow_stress(params, eps_p, eps_rate, T, eps_p_floor=1.0e-6):
    """Johnson–Cook flow stress sigma_y, Pa.

    Args:
      params: JohnsonCookParams.
      eps_p: equivalent plastic strain [...], dimensionless (>= 0).
      eps_rate: equivalent strain rate [...], 1/s (>= 0); the rate term uses
        ``smooth_rate_ratio`` instead of max(eps_rate/eps_dot0, 1).
      T: temperature [...], K.
      eps_p_floor: see ``JohnsonCookOptions.eps_p_floor``.

    Returns:
      sigma_y [...], Pa.
    """
    power = _hardening_power(eps_p, params.n, eps_p_floor)[0]
    return (params.A + params.B * power) * rate_factor(params, eps_rate) * thermal_factor(params, T)


def pressure_update(params, p, d_eps):
    """Elastic bulk response ``p_new = p - K tr(d_eps)`` (pressure, compression positive, Pa).

    Args: params with ``bulk_modulus``; p [...] in Pa; d_eps [..., 3, 3]. Returns [...].
    Kept separate so that an equation of state can replace it.
    """
    return p - params.bulk_modulus * trace(d_eps)


def _plastic_multiplier(params, options, q_tr, eps_p, factor):
    """Equivalent plastic strain increment d_gamma [...] solving
    ``g = q_tr - 3 G d_gamma - (A + B (eps_p + d_gamma)^n) factor = 0`` (meaningful where
    q_tr > sigma_y). ``factor`` = rate factor x thermal factor, fixed during the step (total
    strain rate, start-of-step T).
    """
    def newton_step(prm, q, ep, fac, dg):
        power, slope = _hardening_power(ep + dg, prm.n, options.eps_p_floor)
        g = q - 3.0 * prm.shear_modulus * dg - (prm.A + prm.B * power) * fac
        return dg + g / (3.0 * prm.shear_modulus + prm.B * slope * fac)

    dg0 = jnp.zeros_like(q_tr)
    if options.return_mapping == "linearized":
        return newton_step(params, q_tr, eps_p, factor, dg0)
    # Iterate on gradient-free copies, then take the last Newton step with gradients: at
    # convergence this gives the implicit-function derivative without a tape through the loop.
    frozen = lax.stop_gradient((params, q_tr, eps_p, factor))
    dg = lax.fori_loop(0, options.newton_iterations - 1,
                       lambda _, d: newton_step(*frozen, d), dg0)
    return newton_step(params, q_tr, eps_p, factor, dg)


def jc_update(params, options, sigma, eps_p, T, d_eps, dt, rate_scale=1.0, shared_shear_sq=None):
    """One Johnson–Cook radial-return stress update.

    Args:
      params: JohnsonCookParams.
      options: JohnsonCookOptions (static: mark it static when jitting, e.g.
        ``jax.jit(jc_update, static_argnums=1)``).
      sigma: Cauchy stress at the start of the step, already rotated (``hughes_winget``)
        [..., 3, 3], Pa.
      eps_p: equivalent plastic strain [...].
      T: temperature [...], K (the thermal softening uses this start-of-step value).
      d_eps: symmetric strain increment ``dt * D`` [..., 3, 3].
      dt: time step, s (scalar or [...]).
      rate_scale: time speed-up factor of the caller; the rate term sees
        ``equivalent_strain_rate(d_eps, dt, rate_scale)``.
      shared_shear_sq: None, or the square tau_tr^2 [...] (Pa^2) of the elastic trial value of a
        further shear stress that shares the yield surface with sigma (the stabilization's
        equivalent shear stress, ``integrate.advance``): it counts as a deviatoric component
        orthogonal to s, so the equivalent stress is sqrt(3/2 |s_tr|^2 + 3 tau_tr^2) and the
        radial return scales s and tau by the same factor.

    Returns:
      (sigma_new [..., 3, 3] Pa, eps_p_new [...], T_new [...] K, d_eps_p [...]) where d_eps_p
      is the equivalent plastic strain increment (0 for elastic points). With heating,
      ``T_new = T + taylor_quinney * q_new * d_eps_p / (density * cp)``, q_new the von Mises
      stress of sigma_new (= sigma_y(eps_p_new) at Newton convergence; the plastic work per
      volume is q_new * d_eps_p in both return mappings). With ``shared_shear_sq`` a fifth
      output, the return factor [...] (1 where elastic) that maps tau_tr to the returned tau,
      and q_new, d_eps_p and the heating include the shared shear.
    """
    g = params.shear_modulus
    s_tr = deviator(elastic_update(params, sigma, d_eps))
    q_tr_sq = 1.5 * jnp.sum(s_tr * s_tr, axis=(-2, -1))
    q_tr = _guarded_sqrt(q_tr_sq if shared_shear_sq is None else q_tr_sq + 3.0 * shared_shear_sq)
    factor = (rate_factor(params, equivalent_strain_rate(d_eps, dt, rate_scale))
              * thermal_factor(params, T))
    power = _hardening_power(eps_p, params.n, options.eps_p_floor)[0]
    plastic = q_tr > (params.A + params.B * power) * factor  # trial above sigma_y(eps_p)

    d_gamma = jnp.where(plastic, _plastic_multiplier(params, options, q_tr, eps_p, factor), 0.0)
    q_safe = jnp.where(plastic, q_tr, 1.0)
    scale = jnp.where(plastic, 1.0 - 3.0 * g * d_gamma / q_safe, 1.0)

    p_new = pressure_update(params, -trace(sigma) / 3.0, d_eps)
    eye = jnp.eye(3, dtype=s_tr.dtype)
    sigma_new = scale[..., None, None] * s_tr - p_new[..., None, None] * eye
    if options.heating:
        T_new = T + params.taylor_quinney * scale * q_tr * d_gamma / (params.density * params.cp)
    else:
        T_new = T
    if shared_shear_sq is not None:
        return sigma_new, eps_p + d_gamma, T_new, d_gamma, scale
    return sigma_new, eps_p + d_gamma, T_new, d_gamma
