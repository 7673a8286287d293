"""Particles from solid meshes: nodal volumes, nodal spacing, BC particle sets.

In SPG (as in LS-DYNA) the particles are the nodes of a solid finite-element
mesh. Everything here is host-side NumPy in float64 and SI units (m, m^3).

* Nodal volume: each element's exact volume shared out equally to its nodes
  (``V_e / 8`` for hexahedron, ``V_e / 4`` for tetra).
* Nodal spacing ``c_J`` (a 3-vector): for each axis ``c``, the largest
  ``|X_J,c - X_I,c|`` over the nodes ``I`` that share an element *edge* with
  ``J`` (hexahedron: 12 edges, tetra: 6; no face or body diagonals). The
  support of particle ``J`` is later ``DX * c_J``.

Meshes are ``(points [P, 3], cells)`` with ``cells`` a dict from meshio cell
type ("hexahedron", "tetra") to an int array ``[E, nodes_per_cell]`` in
VTK/meshio node ordering.
"""
from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping, Sequence

import meshio
import numpy as np

SUPPORTED_CELLS = ("hexahedron", "tetra")

# Element edges as local node pairs (VTK ordering).
_EDGES = {
    "hexahedron": np.array(
        [[0, 1], [1, 2], [2, 3], [3, 0],
         [4, 5], [5, 6], [6, 7], [7, 4],
         [0, 4], [1, 5], [2, 6], [3, 7]]
    ),
    "tetra": np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]),
}
_NODES_PER_CELL = {"hexahedron": 8, "tetra": 4}

# Reference coordinates of the VTK hexahedron nodes in [-1, 1]^3.
# natural coordinates of the hexahedron's nodes in VTK (= LS-DYNA) order [8, 3]
HEX_NODES = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
    dtype=np.float64,
)
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclasses.dataclass(frozen=True)
class ParticleSet:
    """SPG particles (the nodes of a solid mesh).

    Attributes:
        X: [N, 3] float64 reference positions (m).
        volume: [N] float64 nodal volumes (m^3).
        spacing: [N, 3] float64 nodal spacing c_J per axis x, y, z (m).
        part: [N] int32 part id of each particle.
        sets: named particle sets {name: sorted int64 indices}, from the mesh file's point
            data (``read_mesh_sets``): ``node_set:NAME`` and ``part:ID``; what the
            ``node_set`` and ``part`` selectors of ``select`` look up.
        cells: the mesh's solid cells {"hexahedron": [E, 8], "tetra": [E, 4]} in particle
            indices (VTK order), for outputs drawn as elements (d3plot); {} when unknown.
    """

    X: np.ndarray
    volume: np.ndarray
    spacing: np.ndarray
    part: np.ndarray
    sets: Mapping = dataclasses.field(default_factory=dict)
    cells: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        n = np.shape(self.X)[0] if np.ndim(self.X) else 0
        expected = {"X": (n, 3), "volume": (n,), "spacing": (n, 3), "part": (n,)}
        for name, shape in expected.items():
            dtype = np.int32 if name == "part" else np.float64
            value = np.asarray(getattr(self, name), dtype=dtype)
            if value.shape != shape:
                raise ValueError(
                    f"ParticleSet: {name} must have shape {list(shape)} (N = {n}), "
                    f"got {list(value.shape)}"
                )
            object.__setattr__(self, name, value)
        named = {}
        for key, idx in dict(self.sets).items():
            idx = np.unique(np.asarray(idx, dtype=np.int64))
            if idx.size and (idx[0] < 0 or idx[-1] >= n):
                raise ValueError(f"ParticleSet: set {key!r} holds indices outside [0, {n})")
            named[key] = idx
        object.__setattr__(self, "sets", named)
        cells = {}
        for kind, conn in dict(self.cells).items():
            conn = np.asarray(conn, dtype=np.int64)
            if conn.size and (conn.min() < 0 or conn.max() >= n):
                raise ValueError(f"ParticleSet: cells[{kind!r}] reference particles outside [0, {n})")
            cells[kind] = conn
        object.__setattr__(self, "cells", cells)

    @property
    def n(self) -> int:
        """Number of particles N."""
        return self.X.shape[0]

    def mass(self, density) -> np.ndarray:
        """Nodal masses [N] (kg) = density * volume.

        ``density`` is a scalar or an [N] array (kg/m^3), positive.
        """
        rho = np.asarray(density, dtype=np.float64)
        if rho.shape not in ((), (self.n,)):
            raise ValueError(
                f"mass: density must be a scalar or shape [{self.n}], got shape {list(rho.shape)}"
            )
        if not np.all(np.isfinite(rho) & (rho > 0)):
            raise ValueError(f"mass: density must be finite and positive, got {density!r}")
        return rho * self.volume


def concatenate(sets: list[ParticleSet]) -> ParticleSet:
    """Stack particle sets (e.g. several parts) in order; nodes are not merged."""
    if not sets:
        raise ValueError("concatenate: need at least one ParticleSet")
    offsets = np.cumsum([0] + [s.n for s in sets[:-1]])
    named: dict = {}
    cells: dict = {}
    for s, off in zip(sets, offsets):
        for key, idx in s.sets.items():
            named.setdefault(key, []).append(idx + off)
        for kind, conn in s.cells.items():
            cells.setdefault(kind, []).append(conn + off)
    return ParticleSet(
        X=np.concatenate([s.X for s in sets]),
        volume=np.concatenate([s.volume for s in sets]),
        spacing=np.concatenate([s.spacing for s in sets]),
        part=np.concatenate([s.part for s in sets]),
        sets={k: np.concatenate(v) for k, v in named.items()},
        cells={k: np.concatenate(v) for k, v in cells.items()},
    )


# --------------------------------------------------------------------------
# Generated meshes
# --------------------------------------------------------------------------

def _vec3(name: str, value, func: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{func}: {name} must be 3 finite numbers, got {value!r}")
    return v


def _positive(name: str, value, func: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (
        np.isfinite(value) and value > 0
    ):
        raise ValueError(f"{func}: {name} must be a positive number, got {value!r}")
    return float(value)


def _extrude(quads: np.ndarray, n_points: int, n_layers: int) -> np.ndarray:
    """Hexahedra [E, 8] from CCW quads [Q, 4] on n_layers + 1 copies of a section."""
    layer = np.arange(n_layers)[:, None, None] * n_points
    bottom = quads[None] + layer
    return np.concatenate([bottom, bottom + n_points], axis=2).reshape(-1, 8)


def box_mesh(lo, hi, spacing) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Hexahedral lattice of the box [lo, hi].

    Args:
        lo, hi: 3-vectors (m), hi > lo on every axis.
        spacing: scalar or 3-vector (m); n_c = max(1, round((hi_c - lo_c) / spacing_c))
            cells along axis c.

    Returns:
        points [P, 3] (m) and ``{"hexahedron": [E, 8]}`` (VTK ordering).
    """
    lo = _vec3("lo", lo, "box_mesh")
    hi = _vec3("hi", hi, "box_mesh")
    h = np.asarray(spacing, dtype=np.float64)
    if h.shape not in ((), (3,)) or not np.all(np.isfinite(h) & (h > 0)):
        raise ValueError(f"box_mesh: spacing must be a positive scalar or 3-vector, got {spacing!r}")
    if not np.all(hi > lo):
        raise ValueError(f"box_mesh: hi must exceed lo on every axis, got lo={lo.tolist()}, hi={hi.tolist()}")
    nx, ny, nz = box_cells(lo, hi, h)
    axes = [np.linspace(lo[c], hi[c], n + 1) for c, n in enumerate((nx, ny, nz))]
    # Node id = i + (nx+1) * (j + (ny+1) * k).
    Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    points = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    n0 = (i + (nx + 1) * j).ravel()
    quads = np.stack([n0, n0 + 1, n0 + nx + 2, n0 + nx + 1], axis=1)
    hexes = _extrude(quads, (nx + 1) * (ny + 1), nz)
    return points, {"hexahedron": hexes}


def box_cells(lo, hi, h) -> np.ndarray:
    """Cells [3] of ``box_mesh`` along each axis: max(1, round((hi - lo) / spacing))."""
    return np.maximum(1, np.rint((np.asarray(hi, float) - np.asarray(lo, float)) / h)).astype(int)


def box_node_count(lo, hi, spacing) -> int:
    """Number of particles ``box_mesh(lo, hi, spacing)`` makes (without building them)."""
    return int(np.prod(box_cells(lo, hi, np.asarray(spacing, float)).astype(float) + 1))


# O-grid disk: a rounded central block of m x m cells inside a ring of k
# cells whose outer nodes lie on the circle, 4m of them evenly spaced. The
# constants were tuned so that, for radius/spacing >= 1, the per-node largest
# in-section spacing component max(c_x, c_y) varies by less than a factor 1.5
# over the section and every cell has positive area.
_RIM_CELL_FACTOR = 0.9     # 4m ~ 0.9 * (2 pi R / h): rim edges ~ 1.1 h
_CORE_FRACTION = 0.78      # target half-width of the central block / R
_CORE_LIMITS = (0.7, 0.85)  # clamp of that half-width / R after rounding k
_CORE_ROUNDING = 0.85      # blend of the square (0) and the squircle disk map (1)


def _disk_cells(radius: float, spacing: float, axis_node: bool = False) -> tuple[int, int]:
    """(m, k) of the O-grid disk: m x m cells in the central block, k rings of 4m cells."""
    m_exact = _RIM_CELL_FACTOR * np.pi * radius / (2 * spacing)
    m = max(2, 2 * int(round(m_exact / 2))) if axis_node else max(1, int(round(m_exact)))
    rim_edge = np.pi * radius / (2 * m)
    k = max(1, int(round((1 - _CORE_FRACTION) * radius / rim_edge)))
    return m, k


def _ring_count(n_rim: int, fine_radius: float, radius: float) -> int:
    """Rings of ``_graded_rings`` between fine_radius and radius for n_rim rim nodes."""
    return max(1, int(np.ceil(np.log(radius / fine_radius) / np.log1p(2 * np.pi / n_rim))))


def cylinder_node_count(radius, length, spacing, fine_radius=None, axis_node: bool = False) -> int:
    """Number of particles ``cylinder_mesh`` makes for these arguments (without building them)."""
    m, k = _disk_cells(fine_radius or radius, spacing, axis_node)
    section = (m + 1) ** 2 + k * 4 * m
    if fine_radius:
        section += _ring_count(4 * m, fine_radius, radius) * 4 * m
    return int(section * (max(1, int(round(length / spacing))) + 1))


def _disk_section(radius: float, spacing: float, axis_node: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """O-grid of the disk of ``radius``: points [S, 2] (m), CCW quads [Q, 4]. ``axis_node``: round
    the block's m x m cells to an even m, so that a node lies on the centre."""
    m, k = _disk_cells(radius, spacing, axis_node)
    rim_edge = np.pi * radius / (2 * m)
    a = np.clip(radius - k * rim_edge, _CORE_LIMITS[0] * radius, _CORE_LIMITS[1] * radius)

    # Central block, node (i, j) -> i + (m + 1) * j.
    u = np.linspace(-1.0, 1.0, m + 1)
    V, U = np.meshgrid(u, u, indexing="ij")
    squircle = np.stack([U * np.sqrt(1 - V**2 / 2), V * np.sqrt(1 - U**2 / 2)], axis=-1)
    core = a * ((1 - _CORE_ROUNDING) * np.stack([U, V], axis=-1) + _CORE_ROUNDING * squircle)
    core = core.reshape(-1, 2)
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="xy")
    n0 = (i + (m + 1) * j).ravel()
    core_quads = np.stack([n0, n0 + 1, n0 + m + 2, n0 + m + 1], axis=1)

    # Boundary of the central block, CCW from the corner at angle -pi/4.
    r = np.arange(m)
    perimeter = np.concatenate([
        m + (m + 1) * r,              # right side, upwards
        (m - r) + (m + 1) * m,        # top side, leftwards
        (m + 1) * (m - r),            # left side, downwards
        r,                            # bottom side, rightwards
    ])
    theta = -np.pi / 4 + np.arange(4 * m) * (np.pi / (2 * m))
    rim = radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    s = (np.arange(1, k + 1) / k)[:, None, None]
    ring = ((1 - s) * core[perimeter] + s * rim).reshape(-1, 2)  # layer j at rows (j-1)*4m

    # Ring node ids: layer 0 is the block boundary, layer j >= 1 the ring rows.
    ids = np.concatenate([perimeter[None], (m + 1) ** 2 + np.arange(k * 4 * m).reshape(k, 4 * m)])
    nxt = np.roll(np.arange(4 * m), -1)
    ring_quads = np.stack(
        [ids[:-1], ids[1:], ids[1:][:, nxt], ids[:-1][:, nxt]], axis=-1
    ).reshape(-1, 4)
    return np.concatenate([core, ring]), np.concatenate([core_quads, ring_quads])


def _graded_rings(section, quads, fine_radius: float, radius: float):
    """Extend an O-grid section of ``fine_radius`` by rings out to ``radius``.

    The rings keep the 4m rim nodes of the fine section, so the circumferential
    edge grows in proportion to r; the ring radii grow geometrically with the
    same ratio (1 + pi/(2m)), rounded to a whole number of rings, so the cells
    stay about square. Returns the extended points [S', 2] (m) and quads.
    """
    r = np.hypot(section[:, 0], section[:, 1])
    rim = np.flatnonzero(r > fine_radius * (1 - 1e-12))
    rim = rim[np.argsort(np.arctan2(section[rim, 1], section[rim, 0]) % (2 * np.pi))]
    n_rim = rim.size
    n_rings = _ring_count(n_rim, fine_radius, radius)
    radii = fine_radius * (radius / fine_radius) ** (np.arange(1, n_rings + 1) / n_rings)
    unit = section[rim] / fine_radius
    rings = (radii[:, None, None] * unit[None]).reshape(-1, 2)
    ids = np.concatenate([rim[None], section.shape[0] + np.arange(n_rings * n_rim).reshape(n_rings, n_rim)])
    nxt = np.roll(np.arange(n_rim), -1)
    ring_quads = np.stack([ids[:-1], ids[1:], ids[1:][:, nxt], ids[:-1][:, nxt]], axis=-1).reshape(-1, 4)
    return np.concatenate([section, rings]), np.concatenate([quads, ring_quads])


def cylinder_mesh(radius, length, spacing, axis: str = "z", base=(0.0, 0.0, 0.0), fine_radius=None,
                  axis_node: bool = False):
    """Hexahedral O-grid mesh of a solid cylinder, optionally graded outwards.

    Args:
        radius, length, spacing: positive (m); max(1, round(length / spacing))
            cells along the axis, about ``spacing`` across the section.
        axis: "x", "y" or "z", the cylinder axis.
        base: 3-vector (m), centre of the bottom face; the top is at
            base + length * e_axis.
        fine_radius: None (uniform section) or a radius in (0, radius) (m):
            the section has about ``spacing`` inside it, and between it and
            ``radius`` rings of the same rim nodes whose in-plane spacing grows
            in proportion to r (by radius / fine_radius at the rim). The axial
            spacing stays ``length / n``.
        axis_node: put a line of nodes on the axis (the central block gets an even
            number of cells, the nearest to the uniform rule's; rim edges change by
            up to ~1/m). A tool entering the cylinder on its axis then touches a
            particle at once instead of slipping between the four nearest ones.

    Returns:
        points [P, 3] (m) and ``{"hexahedron": [E, 8]}`` (VTK ordering). The
        outer nodes lie on the circle, so the section is the inscribed regular
        polygon with 4m sides.
    """
    radius = _positive("radius", radius, "cylinder_mesh")
    length = _positive("length", length, "cylinder_mesh")
    spacing = _positive("spacing", spacing, "cylinder_mesh")
    base = _vec3("base", base, "cylinder_mesh")
    if axis not in _AXES:
        raise ValueError(f"cylinder_mesh: axis must be 'x', 'y' or 'z', got {axis!r}")
    if fine_radius is None:
        section, quads = _disk_section(radius, spacing, axis_node)
    else:
        fine_radius = _positive("fine_radius", fine_radius, "cylinder_mesh")
        if fine_radius >= radius:
            raise ValueError(f"cylinder_mesh: fine_radius = {fine_radius!r} must be below radius = {radius!r}")
        section, quads = _graded_rings(*_disk_section(fine_radius, spacing, axis_node), fine_radius, radius)
    nz = max(1, int(round(length / spacing)))
    w = np.linspace(0.0, length, nz + 1)
    # Right-handed frame (e1, e2, e_axis): section coordinates on e1, e2.
    c = _AXES[axis]
    e1, e2 = (c + 1) % 3, (c + 2) % 3
    points = np.empty((nz + 1, section.shape[0], 3))
    points[..., e1] = section[:, 0]
    points[..., e2] = section[:, 1]
    points[..., c] = w[:, None]
    points = points.reshape(-1, 3) + base
    return points, {"hexahedron": _extrude(quads, section.shape[0], nz)}


def curved_rim_volumes(X, volume, radius, axis: str = "z", base=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Nodal volumes [N] (m^3) of a ``cylinder_mesh`` with the curved surface's volume restored.

    The O-grid's outer nodes lie on the circle, so its cells fill the inscribed polygon and the
    particles miss the circular segments between the polygon and the circle (2.5 % of the
    volume with 16 rim nodes, 0.2 % with 60). Each segment, R^2 / 2 (dtheta - sin dtheta) for
    rim nodes dtheta apart, goes half to each of its two nodes, times the node's share of the
    axial length (half the neighbouring layer gaps), as the lumped mass of a cell with a curved
    outer face would. The total is then pi R^2 L (to round-off) for any spacing and grading.

    X: [N, 3] reference positions (m), volume: [N] the mesh's nodal volumes (m^3), radius (m),
    axis and base as given to ``cylinder_mesh``. Particles not on the rim keep their volume.
    """
    X = np.asarray(X, np.float64)
    radius = _positive("radius", radius, "curved_rim_volumes")
    if axis not in _AXES:
        raise ValueError(f"curved_rim_volumes: axis must be 'x', 'y' or 'z', got {axis!r}")
    c = _AXES[axis]
    e1, e2 = (c + 1) % 3, (c + 2) % 3
    rel = X - _vec3("base", base, "curved_rim_volumes")
    rim = np.hypot(rel[:, e1], rel[:, e2]) > radius * (1.0 - 1e-9)
    w = rel[:, c]
    layers = np.unique(w[rim])
    if layers.size < 2:
        raise ValueError(f"curved_rim_volumes: no rim of radius {radius!r} on two or more layers along {axis}")
    gaps = np.diff(layers)
    half_length = 0.5 * (np.concatenate([[0.0], gaps]) + np.concatenate([gaps, [0.0]]))
    out = np.array(volume, np.float64, copy=True)
    tol = 1e-9 * (layers[-1] - layers[0])
    for z, dz in zip(layers, half_length):
        ids = np.flatnonzero(rim & (np.abs(w - z) <= tol))
        theta = np.arctan2(rel[ids, e2], rel[ids, e1])
        order = np.argsort(theta)
        ids, theta = ids[order], theta[order]
        dtheta = np.diff(np.concatenate([theta, [theta[0] + 2 * np.pi]]))  # edge k: node k to k + 1
        segment = 0.5 * radius**2 * (dtheta - np.sin(dtheta))
        out[ids] += 0.5 * (segment + np.roll(segment, 1)) * dz
    return out


# --------------------------------------------------------------------------
# File meshes
# --------------------------------------------------------------------------

SET_PREFIXES = ("node_set:", "part:")


def read_mesh(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read the volume cells of a mesh file with meshio.

    Keeps "hexahedron" and "tetra" cells (blocks of one type are stacked) and
    ignores cells of lower dimension (surfaces, lines, vertices).

    Returns:
        points [P, 3] float64 (units of the file, expected m) and
        cells {type: int array [E, nodes_per_cell]}.
    """
    points, cells, _ = read_mesh_sets(path)
    return points, cells


def read_mesh_sets(path) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``read_mesh`` and the mesh's named node sets: (points [P, 3], cells, {name: bool [P]}).

    A set is a point-data array named ``node_set:NAME`` (an imported ``*SET_NODE``) or
    ``part:ID`` (the nodes of a part's elements), non-zero at its members; other point data
    are ignored. ``spg-jax import`` writes them; any mesh tool that writes point data can.
    """
    try:
        mesh = meshio.read(path)
    except (Exception, SystemExit) as e:  # meshio exits on some malformed XML files
        raise ValueError(f"read_mesh: {path} could not be read by meshio: {type(e).__name__}: {e}") from None
    blocks: dict[str, list[np.ndarray]] = {}
    for block in mesh.cells:
        if block.dim != 3:
            continue
        if block.type not in SUPPORTED_CELLS:
            raise ValueError(
                f"read_mesh: {path}: {block.type} is not supported; "
                f"supported: {', '.join(SUPPORTED_CELLS)}"
            )
        blocks.setdefault(block.type, []).append(np.asarray(block.data, dtype=np.int64))
    if not blocks:
        raise ValueError(
            f"read_mesh: {path} has no volume cells (supported: {', '.join(SUPPORTED_CELLS)})"
        )
    points = np.asarray(mesh.points, dtype=np.float64)
    named = {}
    for key, values in mesh.point_data.items():
        if key.startswith(SET_PREFIXES):
            values = np.asarray(values)
            if values.shape[0] != points.shape[0] or values.ndim != 1:
                raise ValueError(f"read_mesh: {path}: point data {key!r} must be one value per point "
                                 f"({points.shape[0]}), got shape {list(values.shape)}")
            named[key] = values != 0
    return points, {t: np.concatenate(b) for t, b in blocks.items()}, named


# --------------------------------------------------------------------------
# Particles from a mesh
# --------------------------------------------------------------------------

def _tet_volumes(x: np.ndarray) -> np.ndarray:
    """Volumes [E] of tetrahedra with node coordinates x [E, 4, 3]."""
    return np.linalg.det(x[:, 1:] - x[:, :1]) / 6.0


def _hex_shape_gradients() -> np.ndarray:
    """dN_a/dxi_k [8 Gauss points, 8 nodes, 3] at the 2x2x2 Gauss points (unit weights)."""
    g = 1.0 / np.sqrt(3.0)
    grads = []
    for xi in HEX_NODES * g:  # the Gauss points are the scaled reference nodes
        # N_a = prod_l (1 + ref_al xi_l) / 8
        f = 1.0 + HEX_NODES * xi
        grads.append(np.stack(
            [HEX_NODES[:, k] * np.prod(np.delete(f, k, axis=1), axis=1) / 8.0 for k in range(3)],
            axis=1,
        ))
    return np.array(grads)


HEX_GAUSS_GRADIENTS = _hex_shape_gradients()  # [8 Gauss points, 8 nodes, 3]


def hex_volumes(x: np.ndarray) -> np.ndarray:
    """Volumes [E] of trilinear hexahedra x [E, 8, 3]: 2x2x2 Gauss sum of det J.

    det J has degree <= 2 in each reference coordinate, so the rule is exact.
    """
    xt = np.swapaxes(x, 1, 2)  # [E, 3, 8]
    return sum(np.linalg.det(xt @ dN) for dN in HEX_GAUSS_GRADIENTS)


_VOLUME = {"hexahedron": hex_volumes, "tetra": _tet_volumes}


def particles_from_mesh(points, cells: Mapping[str, np.ndarray], part: int = 0,
                        point_sets: Mapping[str, np.ndarray] | None = None) -> ParticleSet:
    """Particles at the nodes of a solid mesh.

    Args:
        points: [P, 3] node positions (m).
        cells: {"hexahedron": [E, 8], "tetra": [E, 4]} (either or both), VTK ordering.
        part: part id given to every particle.
        point_sets: {name: bool [P]} named node sets (``read_mesh_sets``), kept as the
            particle set's ``sets`` (restricted to the particles).

    Returns:
        ParticleSet of the N <= P nodes used by some cell (unused nodes are
        dropped; the others keep their order). Nodal volume = sum of V_e / n_e
        over the cells at the node; spacing = largest per-axis edge extent.

    Raises:
        ValueError: empty mesh, unsupported or malformed cells, an element
        with non-positive volume (inverted, degenerate or flat), or a node
        with zero spacing along some axis.
    """
    if isinstance(part, bool) or not isinstance(part, numbers.Integral):
        raise ValueError(f"particles_from_mesh: part must be an integer, got {part!r}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"particles_from_mesh: points must have shape [P, 3], got {list(points.shape)}")
    n_points = points.shape[0]
    conn = {}
    for ctype, data in cells.items():
        if ctype not in SUPPORTED_CELLS:
            raise ValueError(
                f"particles_from_mesh: {ctype} is not supported; supported: {', '.join(SUPPORTED_CELLS)}"
            )
        data = np.asarray(data)
        npc = _NODES_PER_CELL[ctype]
        if data.ndim != 2 or data.shape[1] != npc or not np.issubdtype(data.dtype, np.integer):
            raise ValueError(
                f"particles_from_mesh: cells[{ctype!r}] must be an int array [E, {npc}], "
                f"got {data.dtype} {list(data.shape)}"
            )
        if data.size and (data.min() < 0 or data.max() >= n_points):
            raise ValueError(
                f"particles_from_mesh: cells[{ctype!r}] references nodes outside [0, {n_points})"
            )
        if data.shape[0]:
            conn[ctype] = data
    if n_points == 0 or not conn:
        raise ValueError(
            f"particles_from_mesh: empty mesh ({n_points} points, "
            f"{sum(c.shape[0] for c in conn.values())} volume cells)"
        )

    volume = np.zeros(n_points)
    spacing = np.zeros((n_points, 3))
    used = np.zeros(n_points, dtype=bool)
    for ctype, data in conn.items():
        x = points[data]
        vol_e = _VOLUME[ctype](x)
        # Relative threshold: a volume below 1e-12 of the element's bounding cube is zero.
        extent = np.max(np.ptp(x, axis=1), axis=1)
        bad = np.flatnonzero(~(vol_e > 1e-12 * extent**3))
        if bad.size:
            e = bad[0]
            raise ValueError(
                f"particles_from_mesh: {ctype} element {e} has volume {vol_e[e]:.6g} m^3: "
                f"inverted or zero-volume (degenerate) element ({bad.size} such elements)"
            )
        npc = data.shape[1]
        np.add.at(volume, data.ravel(), np.repeat(vol_e / npc, npc))
        used[data.ravel()] = True
        a, b = data[:, _EDGES[ctype][:, 0]].ravel(), data[:, _EDGES[ctype][:, 1]].ravel()
        d = np.abs(points[a] - points[b])
        np.maximum.at(spacing, a, d)
        np.maximum.at(spacing, b, d)

    keep = np.flatnonzero(used)
    zero = np.argwhere(spacing[keep] <= 0.0)
    if zero.size:
        node, axis = keep[zero[0, 0]], "xyz"[zero[0, 1]]
        raise ValueError(
            f"particles_from_mesh: node {node} has zero spacing along {axis} "
            f"(all its element edges are perpendicular to {axis})"
        )
    position = np.full(n_points, -1, dtype=np.int64)
    position[keep] = np.arange(keep.size)
    named = {}
    for key, members in (point_sets or {}).items():
        members = np.asarray(members, dtype=bool)
        if members.shape != (n_points,):
            raise ValueError(f"particles_from_mesh: point set {key!r} must be a bool array [{n_points}], "
                             f"got {list(members.shape)}")
        named[key] = position[members & used]
    return ParticleSet(
        X=points[keep],
        volume=volume[keep],
        spacing=spacing[keep],
        part=np.full(keep.size, part, dtype=np.int32),
        sets=named,
        cells={kind: position[data] for kind, data in conn.items()},
    )


# the faces of each cell type (VTK node order), oriented outwards
_FACES = {
    "hexahedron": np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]),
    "tetra": np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]),
}


def surface_areas(ps: ParticleSet) -> np.ndarray:
    """[N] each particle's share of the body's surface (m^2): the faces of the mesh's cells that
    belong to one cell only, each face's area split equally among its nodes (quadrilaterals by
    half the cross product of their diagonals, exact for planar ones)."""
    faces, areas = [], []
    for kind, cells in ps.cells.items():
        f = cells[:, _FACES[kind]].reshape(-1, _FACES[kind].shape[1])
        x = ps.X[f]
        if f.shape[1] == 4:
            a = 0.5 * np.linalg.norm(np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1]), axis=1)
        else:
            a = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
        padded = np.full((f.shape[0], 4), -1, np.int64)
        padded[:, :f.shape[1]] = f
        faces.append(padded)
        areas.append(a)
    faces, areas = np.concatenate(faces), np.concatenate(areas)
    _, first, count = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    outer = first[count == 1]
    out = np.zeros(ps.X.shape[0])
    nodes = faces[outer]
    share = areas[outer] / np.sum(nodes >= 0, axis=1)
    for c in range(4):
        ok = nodes[:, c] >= 0
        np.add.at(out, nodes[ok, c], share[ok])
    return out


# --------------------------------------------------------------------------
# Particle sets for boundary conditions
# --------------------------------------------------------------------------

_SELECTORS = ("all", "box", "plane", "cylinder", "indices", "node_set", "part")


def default_tol(X) -> float:
    """Default geometric tolerance (m): 1e-6 * bounding-box diagonal of X [N, 3]."""
    X = np.asarray(X, dtype=np.float64)
    return 1e-6 * float(np.linalg.norm(np.ptp(X, axis=0))) if X.size else 0.0


def _is_list(value) -> bool:
    return isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (str, bytes))


def _number(value, what: str, spec, finite: bool = True) -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and not np.isnan(value)
    if not ok or (finite and not np.isfinite(value)):
        kind = "a finite number" if finite else "a number"
        raise ValueError(f"select: {what} must be {kind}, got {value!r} in {spec!r}")
    return float(value)


def _numbers(value, count: int, what: str, spec, finite: bool = True) -> np.ndarray:
    if not _is_list(value) or len(value) != count:
        raise ValueError(f"select: {what} must be a list of {count} numbers, got {value!r} in {spec!r}")
    return np.array([_number(v, what, spec, finite) for v in value])


def _fields(value, required: set[str], optional: set[str], key: str, spec) -> None:
    if not isinstance(value, Mapping):
        raise ValueError(f"select: {key!r} must be a table, got {value!r} in {spec!r}")
    missing = required - set(value)
    unknown = set(value) - required - optional
    if missing or unknown:
        raise ValueError(
            f"select: {key!r} needs keys {sorted(required)} (optional {sorted(optional)}); "
            f"missing {sorted(missing)}, unknown {sorted(unknown)} in {spec!r}"
        )


def _axis(value, spec) -> int:
    if value not in _AXES:
        raise ValueError(f"select: axis must be 'x', 'y' or 'z', got {value!r} in {spec!r}")
    return _AXES[value]


def select(X, spec: Mapping, tol: float | None = None, sets: Mapping | None = None) -> np.ndarray:
    """Sorted indices of the particles X [N, 3] (m) matched by ``spec``.

    ``spec`` is a dict with exactly one key:

    * ``{"all": True}``
    * ``{"box": [[x0, y0, z0], [x1, y1, z1]]}``: inside the box, inclusive, +- tol.
    * ``{"plane": {"axis": "x"|"y"|"z", "value": v}}``: ``|X_axis - v| <= tol``.
    * ``{"cylinder": {"axis": "z", "center": [c1, c2], "r_min": r0, "r_max": r1}}``:
      ``r0 - tol <= r <= r1 + tol`` with r the distance from the line along
      ``axis`` through ``center``, given in the two other coordinates in
      x, y, z order (axis "y": center = [cx, cz]). ``r_min`` defaults to 0,
      ``r_max`` to infinity.
    * ``{"indices": [i0, i1, ...]}``: explicit indices in [0, N).
    * ``{"node_set": "NAME"}``, ``{"part": ID}``: a named set of the mesh file
      (``sets``, a ParticleSet's ``sets``: keys ``node_set:NAME``, ``part:ID``);
      ``{"part": "NAME"}``: the nodes of a scene part (``parts.merge``: ``part:NAME``).

    ``tol`` (m) defaults to 1e-6 * bounding-box diagonal of X.

    Raises:
        ValueError: unknown key, not exactly one key, malformed value, or a
        spec that selects no particle.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"select: X must have shape [N, 3], got {list(X.shape)}")
    if not isinstance(spec, Mapping) or len(spec) != 1:
        raise ValueError(f"select: spec must be a dict with exactly one of {list(_SELECTORS)}, got {spec!r}")
    (key, value), = spec.items()
    if key not in _SELECTORS:
        raise ValueError(f"select: unknown selector {key!r} in {spec!r}; use one of {list(_SELECTORS)}")
    if tol is None:
        tol = default_tol(X)
    elif isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not tol >= 0:
        raise ValueError(f"select: tol must be a non-negative number, got {tol!r}")

    if key == "all":
        if value is not True:
            raise ValueError(f"select: 'all' must be true, got {value!r} in {spec!r}")
        mask = np.ones(X.shape[0], dtype=bool)
    elif key == "box":
        if not _is_list(value) or len(value) != 2:
            raise ValueError(f"select: 'box' must be [[x0, y0, z0], [x1, y1, z1]], got {value!r} in {spec!r}")
        lo = _numbers(value[0], 3, "box corner", spec, finite=False)
        hi = _numbers(value[1], 3, "box corner", spec, finite=False)
        if np.any(hi < lo):
            raise ValueError(f"select: box upper corner must be >= lower corner in {spec!r}")
        mask = np.all((X >= lo - tol) & (X <= hi + tol), axis=1)
    elif key == "plane":
        _fields(value, {"axis", "value"}, set(), key, spec)
        c = _axis(value["axis"], spec)
        mask = np.abs(X[:, c] - _number(value["value"], "plane value", spec)) <= tol
    elif key == "cylinder":
        _fields(value, {"axis", "center"}, {"r_min", "r_max"}, key, spec)
        c = _axis(value["axis"], spec)
        center = _numbers(value["center"], 2, "cylinder center", spec)
        r_min = _number(value.get("r_min", 0.0), "r_min", spec)
        r_max = _number(value.get("r_max", np.inf), "r_max", spec, finite=False)
        if not 0.0 <= r_min <= r_max:
            raise ValueError(f"select: need 0 <= r_min <= r_max in {spec!r}")
        others = [a for a in range(3) if a != c]
        r = np.linalg.norm(X[:, others] - center, axis=1)
        mask = (r >= r_min - tol) & (r <= r_max + tol)
    elif key in ("node_set", "part"):
        ok = isinstance(value, str) or (
            key == "part" and isinstance(value, numbers.Integral) and not isinstance(value, bool))
        if not ok:
            raise ValueError(f"select: {key!r} must be {'a set name' if key == 'node_set' else 'a part name or an integer part id'}, "
                             f"got {value!r} in {spec!r}")
        sets = sets or {}
        name = f"{key}:{value}"
        if name not in sets:
            known = sorted(sets) or ["none: the geometry is no mesh file with node_set:NAME / part:ID point data, "
                                     "and the scene has no named parts"]
            raise ValueError(f"select: the mesh has no {key} {value!r} in {spec!r}; its sets: {known}")
        mask = np.zeros(X.shape[0], dtype=bool)
        mask[np.asarray(sets[name], dtype=np.int64)] = True
    else:  # indices
        if not _is_list(value) or not all(
            isinstance(i, numbers.Integral) and not isinstance(i, bool) for i in value
        ):
            raise ValueError(f"select: 'indices' must be a list of integers, got {value!r} in {spec!r}")
        idx = np.asarray(value, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= X.shape[0]):
            raise ValueError(f"select: indices must lie in [0, {X.shape[0]}) in {spec!r}")
        mask = np.zeros(X.shape[0], dtype=bool)
        mask[idx] = True

    selected = np.flatnonzero(mask)
    if selected.size == 0:
        raise ValueError(f"select: {spec!r} selects no particle (tol={tol:.3g} m)")
    return selected


def jitter(X, spacing, fraction: float, seed: int = 0, fixed=None) -> np.ndarray:
    """Randomly displaced positions [N, 3] (m) for irregular particle clouds.

    Each coordinate moves by ``u * spacing`` with u uniform in
    [-fraction, fraction] (0 <= fraction < 0.5, so that lattice neighbours
    cannot cross). ``spacing`` is [N, 3] (m). Particles listed in ``fixed``
    (indices), or on the faces of the bounding box of X (``fixed="boundary"``,
    within 1e-6 * diagonal), do not move.
    """
    X = np.asarray(X, dtype=np.float64)
    spacing = np.asarray(spacing, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or spacing.shape != X.shape:
        raise ValueError(
            f"jitter: X and spacing must both have shape [N, 3], got {list(X.shape)} and {list(spacing.shape)}"
        )
    if isinstance(fraction, bool) or not isinstance(fraction, numbers.Real) or not 0.0 <= fraction < 0.5:
        raise ValueError(f"jitter: fraction must be in [0, 0.5), got {fraction!r}")
    rng = np.random.default_rng(seed)
    offset = rng.uniform(-fraction, fraction, size=X.shape) * spacing
    if isinstance(fixed, str):
        if fixed != "boundary":
            raise ValueError(f"jitter: fixed must be None, 'boundary' or indices, got {fixed!r}")
        tol = default_tol(X)
        on_face = (np.abs(X - X.min(axis=0)) <= tol) | (np.abs(X - X.max(axis=0)) <= tol)
        offset[np.any(on_face, axis=1)] = 0.0
    elif fixed is not None:
        idx = np.asarray(fixed)
        if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"jitter: fixed must be None, 'boundary' or indices, got {fixed!r}")
        if idx.size and (idx.min() < 0 or idx.max() >= X.shape[0]):
            raise ValueError(f"jitter: fixed indices must lie in [0, {X.shape[0]})")
        offset[idx.astype(np.int64)] = 0.0
    return X + offset
