"""Isotropic hypoelastic material.

``elastic_update`` broadcasts over any leading axes (tensors ``[..., 3, 3]``); the parameter
leaves are scalars or arrays broadcastable to the leading shape ``[...]``.
"""
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from spg_jax.fields import declared_names, in_range, parameter, positive


class ElasticModuli:
    """Mixin: derived isotropic moduli (Pa) from the fields ``E`` (Pa) and ``nu`` (-)."""

    @property
    def shear_modulus(self):
        """mu = G = E / (2 (1 + nu)), Pa."""
        return self.E / (2.0 * (1.0 + self.nu))

    @property
    def bulk_modulus(self):
        """K = E / (3 (1 - 2 nu)), Pa."""
        return self.E / (3.0 * (1.0 - 2.0 * self.nu))

    @property
    def lame_lambda(self):
        """lambda = E nu / ((1 + nu)(1 - 2 nu)), Pa."""
        return self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))

    @property
    def p_wave_modulus(self):
        """lambda + 2 mu (confined, dilatational modulus), Pa."""
        return self.lame_lambda + 2.0 * self.shear_modulus


@dataclass(frozen=True)
class ElasticParams(ElasticModuli):
    """Isotropic linear (hypo)elastic parameters; a JAX pytree with all three fields as leaves.

    Attributes:
      density: mass density rho, kg/m^3.
      E: Young's modulus, Pa.
      nu: Poisson's ratio, dimensionless, in (-1, 0.5).
    """

    density: jax.Array | float = parameter(7850.0, "kg/m^3", "mass density", positive)
    E: jax.Array | float = parameter(2.0e11, "Pa", "Young's modulus", positive)
    nu: jax.Array | float = parameter(0.3, "-", "Poisson's ratio", in_range(-1.0, 0.5, True, True))


jax.tree_util.register_dataclass(ElasticParams, data_fields=list(declared_names(ElasticParams)),
                                 meta_fields=[])


def trace(a):
    """Trace of ``a`` [..., 3, 3] -> [...]."""
    return jnp.trace(a, axis1=-2, axis2=-1)


def deviator(a):
    """Deviatoric part ``a - tr(a)/3 I`` of ``a`` [..., 3, 3]."""
    eye = jnp.eye(3, dtype=a.dtype)
    return a - (trace(a) / 3.0)[..., None, None] * eye


def elastic_update(params, sigma, d_eps):
    """Hypoelastic stress update ``sigma + lambda tr(d_eps) I + 2 mu d_eps``.

    Args:
      params: any object with ``lame_lambda`` and ``shear_modulus`` (ElasticParams,
        JohnsonCookParams).
      sigma: Cauchy stress [..., 3, 3], Pa (already rotated to the new configuration).
      d_eps: symmetric strain increment ``dt * D`` [..., 3, 3], dimensionless.

    Returns:
      The new stress [..., 3, 3], Pa.
    """
    lam = jnp.asarray(params.lame_lambda)[..., None, None]
    mu = jnp.asarray(params.shear_modulus)[..., None, None]
    eye = jnp.eye(3, dtype=d_eps.dtype)
    return sigma + lam * trace(d_eps)[..., None, None] * eye + 2.0 * mu * d_eps
