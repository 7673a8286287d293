"""Parts of a scene merged into one node set: SPG bodies and hexahedral finite-element bodies that
share the nodes on their interfaces (as LS-DYNA's *SECTION_SOLID next to *SECTION_SOLID_SPG:
no coupling terms, the forces of both add at a shared node).

Nodes of different parts closer than ``tolerance`` x the smaller of their spacings are one node.
The merged nodes are ordered SPG first: every node of an SPG part (an interface node among them)
is an SPG particle, indices [0, n_spg); the nodes only elements use follow. The SPG kernel is built
over the SPG particles alone, so a particle whose support reaches across an interface sees the
interface nodes as neighbours and no node beyond (its support ends there as at a free surface).

A shared node's mass is the sum of its shares: the SPG nodal volume of its particle plus 1/8 of
each hexahedron (1/4 of each tetrahedron) at it, times the density; the SPG quadrature uses the
SPG share alone. A fem part's tetrahedra become collapsed hexahedra
(``hexahedron.tetrahedra_as_hexahedra``).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from .hexahedron import tetrahedra_as_hexahedra
from .particles import ParticleSet

SECTIONS = ("spg", "fem")


@dataclasses.dataclass(frozen=True)
class Part:
    """One body: name, section ("spg" | "fem"), its nodes as a ParticleSet (its cells in its own
    node indices), material: its material's index (``materials.assignment``; 0 the scene's)."""

    name: str
    section: str
    particles: ParticleSet
    material: int = 0


@dataclasses.dataclass(frozen=True)
class Assembly:
    """The merged parts.

    particles: ParticleSet of all N nodes (SPG particles first; volume: the node's whole nodal
    volume, m^3; part: the index of the first part at the node, an SPG part where one is; sets:
    every part's sets plus ``part:NAME`` for each part; cells: every part's cells);
    n_spg: the SPG particles, nodes [0, n_spg); spg_volume: [n_spg] their SPG nodal volumes (m^3);
    elements: [E, 8] int64 the hexahedra of the fem parts (VTK order); element_part: [E] their part
    indices; names: the part names in order; part_volume: [N, P] each node's volume per part
    (m^3; its row sums to the node's volume); part_material: [P] int each part's material index;
    part_spg: [P] bool the SPG parts.
    """

    particles: ParticleSet
    n_spg: int
    spg_volume: np.ndarray
    elements: np.ndarray
    element_part: np.ndarray
    names: tuple
    part_volume: np.ndarray
    part_material: np.ndarray
    part_spg: np.ndarray

    @classmethod
    def single(cls, ps: ParticleSet) -> Assembly:
        """The assembly of one SPG body ("body", material 0)."""
        return cls(ps, ps.n, ps.volume, np.zeros((0, 8), np.int64), np.zeros(0, np.int64), ("body",),
                   ps.volume[:, None], np.zeros(1, np.int64), np.ones(1, bool))

    @property
    def n_materials(self) -> int:
        return int(self.part_material.max()) + 1

    def material_volumes(self) -> tuple[np.ndarray, np.ndarray]:
        """([N, M], [n_spg, M]) m^3: each node's volume per material, and the SPG particles' own
        shares per material."""
        onehot = np.eye(self.n_materials)[self.part_material]  # [P, M]
        return self.part_volume @ onehot, (self.part_volume[:self.n_spg] * self.part_spg) @ onehot

    def node_material(self) -> np.ndarray:
        """[N] int the material of each node's first part (an SPG part where one is)."""
        return self.part_material[self.particles.part]

    def element_material(self) -> np.ndarray:
        """[E] int the material of each hexahedron."""
        return self.part_material[self.element_part]

    @property
    def n(self) -> int:
        return int(self.particles.X.shape[0])

    def spg_particles(self) -> ParticleSet:
        """The SPG particles alone, with their SPG volumes (what the kernel is built on)."""
        ps = self.particles
        k = self.n_spg
        return ParticleSet(X=ps.X[:k], volume=self.spg_volume, spacing=ps.spacing[:k], part=ps.part[:k])


def merge(parts: list[Part], tolerance: float) -> Assembly:
    """Merge the parts' nodes (module docstring). ValueError: a fem part with cells other than
    hexahedra, duplicate part names, or no part."""
    if not parts:
        raise ValueError("merge: no part")
    names = [p.name for p in parts]
    if len(set(names)) != len(names):
        raise ValueError(f"part names must be unique, got {names}")
    for p in parts:
        if p.section not in SECTIONS:
            raise ValueError(f"part {p.name!r}: section {p.section!r} is not one of {list(SECTIONS)}")
        if p.section == "fem" and (not p.particles.cells or not set(p.particles.cells) <= {"hexahedron", "tetra"}):
            raise ValueError(f"part {p.name!r} (section fem): the finite elements are 8-node hexahedra and 4-node "
                             f"tetrahedra; its mesh has {sorted(p.particles.cells)} cells")
    X = np.concatenate([p.particles.X for p in parts])
    spacing = np.concatenate([p.particles.spacing for p in parts])
    owner = np.concatenate([np.full(p.particles.X.shape[0], i) for i, p in enumerate(parts)])
    h = spacing.min(axis=1)
    # union of coincident nodes: each joins the smallest index within the tolerance
    pairs = cKDTree(X).query_pairs(tolerance * float(h.min()), output_type="ndarray")
    root = np.arange(X.shape[0])
    if pairs.size:
        close = np.linalg.norm(X[pairs[:, 0]] - X[pairs[:, 1]], axis=1) <= tolerance * np.minimum(
            h[pairs[:, 0]], h[pairs[:, 1]])
        for a, b in np.sort(pairs[close], axis=1):
            ra, rb = _find(root, a), _find(root, b)
            root[max(ra, rb)] = min(ra, rb)
        root = np.array([_find(root, i) for i in range(X.shape[0])])
    for i, p in enumerate(parts):
        r = root[owner == i]
        if np.unique(r).size != r.size:
            raise ValueError(f"part {p.name!r}: two of its own nodes lie within the merge tolerance "
                             f"(fem.merge_tolerance = {tolerance:g} of the spacing); lower it")
    spg_part = np.array([p.section == "spg" for p in parts])
    # a merged node is SPG when any of its copies is; SPG nodes first, each group in first-copy order
    unique, inverse = np.unique(root, return_inverse=True)
    is_spg = np.zeros(unique.size, bool)
    np.logical_or.at(is_spg, inverse, spg_part[owner])
    order = np.concatenate([np.flatnonzero(is_spg), np.flatnonzero(~is_spg)])
    new_index = np.empty(unique.size, np.int64)
    new_index[order] = np.arange(unique.size)
    node = new_index[inverse]  # copy -> merged node
    n, n_spg = unique.size, int(is_spg.sum())
    volume = np.bincount(node, np.concatenate([p.particles.volume for p in parts]), n)
    spg_volume = np.bincount(node, np.where(spg_part[owner], np.concatenate([p.particles.volume for p in parts]), 0.0),
                             n)[:n_spg]
    part_volume = np.zeros((n, len(parts)))
    np.add.at(part_volume, (node, owner), np.concatenate([p.particles.volume for p in parts]))
    # spacing and part of the first copy, an SPG one where the node has one
    by_node = np.lexsort((np.arange(node.size), ~spg_part[owner], node))
    first = by_node[np.unique(node[by_node], return_index=True)[1]]
    offsets = np.cumsum([0] + [p.particles.X.shape[0] for p in parts[:-1]])
    sets: dict = {}
    cells: dict = {}
    elements, element_part = [], []
    for i, (p, off) in enumerate(zip(parts, offsets)):
        mine = node[off:off + p.particles.X.shape[0]]
        for key, idx in p.particles.sets.items():
            sets.setdefault(key, []).append(mine[idx])
        sets.setdefault(f"part:{p.name}", []).append(mine)
        for kind, conn in p.particles.cells.items():
            cells.setdefault(kind, []).append(mine[conn])
        if p.section == "fem":  # tetrahedra as collapsed hexahedra (``hexahedron.tetrahedra_as_hexahedra``)
            for kind, conn in p.particles.cells.items():
                corners = conn if kind == "hexahedron" else tetrahedra_as_hexahedra(conn)
                elements.append(mine[corners])
                element_part.append(np.full(corners.shape[0], i))
    merged = ParticleSet(X=X[first], volume=volume, spacing=spacing[first], part=owner[first],
                         sets={k: np.concatenate(v) for k, v in sets.items()},
                         cells={k: np.concatenate(v) for k, v in cells.items()})
    el = np.concatenate(elements) if elements else np.zeros((0, 8), np.int64)
    ep = np.concatenate(element_part) if element_part else np.zeros(0, np.int64)
    return Assembly(merged, n_spg, spg_volume, el, ep, tuple(names), part_volume,
                    np.array([p.material for p in parts], np.int64), spg_part)


def _find(root: np.ndarray, i: int) -> int:
    while root[i] != i:
        root[i] = root[root[i]]
        i = root[i]
    return int(i)


__all__ = ["Part", "Assembly", "merge", "SECTIONS"]
