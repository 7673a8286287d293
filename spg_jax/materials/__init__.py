"""Constitutive models: objective rotation, hypoelasticity, Johnson–Cook plasticity, library."""
from spg_jax.materials.elastic import ElasticParams, deviator, elastic_update, trace
from spg_jax.materials.johnson_cook import (
    RATE_SMOOTHING_WIDTH,
    JohnsonCookOptions,
    JohnsonCookParams,
    equivalent_strain_rate,
    flow_stress,
    jc_update,
    pressure_update,
    rate_factor,
    smooth_rate_ratio,
    thermal_factor,
    von_mises,
)
from spg_jax.materials.library import list_materials, load_material, make_params
from spg_jax.materials.objective import hughes_winget, rotation_matrix

__all__ = [
    "ElasticParams",
    "JohnsonCookOptions",
    "JohnsonCookParams",
    "RATE_SMOOTHING_WIDTH",
    "deviator",
    "elastic_update",
    "equivalent_strain_rate",
    "flow_stress",
    "hughes_winget",
    "jc_update",
    "list_materials",
    "load_material",
    "make_params",
    "pressure_update",
    "rate_factor",
    "rotation_matrix",
    "smooth_rate_ratio",
    "thermal_factor",
    "trace",
    "von_mises",
]
