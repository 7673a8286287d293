"""Several materials in one scene: which material each node, SPG particle and element has.

A scene with one material keeps scalar parameter leaves (``ElasticParams`` |
``JohnsonCookParams``). With M > 1 (parts with their own material) every leaf is an [M] array,
material 0 the scene's [material]; ``at`` gathers the leaves per point, so the constitutive laws,
which broadcast over their leading axes, see per-point values.

Masses and heat capacities add over a node's shares: a node on an interface between parts of
different materials carries rho_m V_m of each material m it touches (``share_sum``).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MaterialMap:
    """Where the M materials are (pytree of arrays).

    node: [N] int32 the material of each node (of its first part, an SPG part where one is; the
    SPG particles, nodes [0, n), take their stress at this material); element: [E] int32 the
    material of each hexahedron; volume: [N, M] m^3 each node's volume per material (its shares:
    SPG nodal volume, 1/8 of each hexahedron, 1/4 of each tetrahedron); spg_volume: [n, M] m^3
    the SPG particles' own shares per material.
    """

    node: jax.Array
    element: jax.Array
    volume: jax.Array
    spg_volume: jax.Array


def stack(materials: list):
    """One parameter pytree with [M] leaves from M pytrees of the same class with scalar leaves
    (material m at index m); a list of one gives that one unchanged (scalar leaves)."""
    if len(materials) == 1:
        return materials[0]
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *materials)


def at(params, index):
    """The parameter pytree params at the points of index [...] (int, material per point): leaves
    [...] gathered from [M] leaves; params unchanged where index is None (one material)."""
    if index is None:
        return params
    return jax.tree_util.tree_map(lambda leaf: leaf[index], params)


def share_sum(volume, per_volume):
    """Sum over a point's shares of volume x a per-volume quantity (e.g. density: mass in kg):
    volume [n] with a scalar per_volume (one material), or volume [n, M] with per_volume [M]."""
    if jnp.ndim(volume) == 1:
        return per_volume * volume
    return volume @ per_volume


def count(params) -> int:
    """M, the number of materials of a parameter pytree (1 for scalar leaves)."""
    leaf = jax.tree_util.tree_leaves(params)[0]
    return 1 if jnp.ndim(leaf) == 0 else int(leaf.shape[0])


__all__ = ["MaterialMap", "stack", "at", "share_sum", "count"]
