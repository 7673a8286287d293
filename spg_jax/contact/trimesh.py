"""Closed triangle surface as a rigid tool: exact signed distance through a static voxel grid.

The surface is given in the tool frame of ``contact.drill`` (spindle axis = local +z through the
local origin; the tool rotates about it), in metres after ``scale``. It must be closed and
consistently oriented: every edge shared by exactly two faces, traversed once in each direction.
Faces are turned outward if the enclosed volume comes out negative.

Signed distance: the distance to the closest point over all triangles (vertex, edge or face
region, Ericson's closest-point test), with the sign of (p - c) . n_pseudo, where n_pseudo is
the angle-weighted pseudo-normal of the closest feature (face normal, the sum of the two face
normals of an edge, the angle-weighted vertex normal): exact for closed surfaces (Baerentzen and
Aanaes 2005). The outward normal is sign (p - c) / |p - c| (the gradient of the gap), the
pseudo-normal on the surface itself.

Static grid (built once on the host; the tool is rigid): cubic cells of edge h over the surface's
bounding box padded by ``margin + 2 h``. With rho = sqrt(3) h / 2 the half-diagonal of a cell,
centre c, and d_min(c) its distance to the surface, a point p of the cell has its closest
triangle T* within |p - c| + dist(p, T*) <= d_min(c) + 2 rho of c. A cell is *near* when
d_min(c) <= margin + rho (it may hold points within ``margin`` of the surface); its row lists
every triangle within d_min(c) + 2 rho of c, so the distance of *every* point of a near cell is
exact. The row capacity C is the longest row, so no list is ever truncated. Points in far cells
are farther than ``margin`` from the surface: they get gap = ``far_gap`` (no contact). Far cells
are all-outside or all-inside (face-adjacent far cells cannot be separated by the surface, so
each connected far region has one sign, found by brute force at one of its cells); a point in
an inside far cell has gone deeper than ``margin`` into the tool and is reported as
``unresolved``. Points outside the padded box are outside the tool (gap = ``far_gap``).
Contact is therefore only evaluated within ``margin`` of the surface (exactly, and further
where a near cell reaches), which must exceed the deepest penetration expected.

Cost: every point scans the C slots of its cell's row (C closest-point tests, masked), so C, set
by the most crowded cell (e.g. a fan apex where many facets meet), drives both the run time and
the memory of ``rows`` (n_near x C int32). Smaller cells shorten the rows and add cells.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import meshio
import numpy as np
from jax import lax

_FAR_OUTSIDE, _FAR_INSIDE = -1, -2  # cell_row codes of far cells
_CHUNK = 1 << 16  # pairs per host distance evaluation
BOUND_SLABS = 16  # slabs of equal height of the bounding cylinders (``TriangleSurface.bounding_cylinders``)
MAX_GRID_ENTRIES = 1 << 24  # cells, and cell-triangle pairs, of the host build (memory: ~0.5 GB each)


def closest_point_on_triangle(p, a, b, c, xp=jnp):
    """Closest point q [..., 3] (m) on triangles (a, b, c) [..., 3] to points p [..., 3] and the
    closest feature [...] int32 (0 face, 1-3 vertices a, b, c, 4-6 edges ab, bc, ca).
    Ericson, Real-Time Collision Detection, §5.1.5; divisions guarded for degenerate branches.
    xp: array module, jax.numpy (traceable) or numpy (the host grid build)."""
    def dot(u, v):
        return xp.sum(u * v, axis=-1)

    def ratio(num, den):
        return (num / xp.where(den != 0.0, den, 1.0))[..., None]

    ab, ac, bc = b - a, c - a, c - b
    d1, d2 = dot(ab, p - a), dot(ac, p - a)
    d3, d4 = dot(ab, p - b), dot(ac, p - b)
    d5, d6 = dot(ab, p - c), dot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    den = va + vb + vc
    cases = [  # Ericson's order: the first region that holds wins
        ((d1 <= 0) & (d2 <= 0), a, 1),
        ((d3 >= 0) & (d4 <= d3), b, 2),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ratio(d1, d1 - d3) * ab, 4),
        ((d6 >= 0) & (d5 <= d6), c, 3),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ratio(d2, d2 - d6) * ac, 6),
        ((va <= 0) & (d4 >= d3) & (d5 >= d6), b + ratio(d4 - d3, (d4 - d3) + (d5 - d6)) * bc, 5),
    ]
    q = a + ratio(vb, den) * ab + ratio(vc, den) * ac
    feature = xp.zeros(d1.shape, xp.int32)
    for cond, point, code in reversed(cases):
        q = xp.where(cond[..., None], point, q)
        feature = xp.where(cond, code, feature)
    return q, feature


def _signed_from_closest(p, q, pn, xp=jnp):
    """Signed distance [..] and outward normal [.., 3] from closest points q and the
    pseudo-normals pn of their features (double-where guarded at zero distance)."""
    diff = p - q
    d2 = xp.sum(diff**2, axis=-1)
    on = d2 > 0.0
    d = xp.where(on, xp.sqrt(xp.where(on, d2, 1.0)), 0.0)
    sign = xp.where(xp.sum(diff * pn, axis=-1) < 0.0, -1.0, 1.0)
    unit = diff / xp.where(on, d, 1.0)[..., None]
    normal = xp.where(on[..., None], sign[..., None] * unit, pn)
    return sign * d, normal


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class TriangleSurface:
    """Closed triangle surface in the tool frame with its static voxel grid (pytree).

    vertices: [T, 3, 3] triangle corners (m), outward counter-clockwise.
    pseudo_normals: [T, 7, 3] unit pseudo-normals of each triangle's features (face, vertices
        0-2, edges 01, 12, 20).
    cell_row: [n_cells] int32, row of a near cell in ``rows``; -1 far outside, -2 far inside.
    rows: [n_near, C] int32 candidate triangles of the near cells; row_mask: [n_near, C] bool.
    cylinders: [BOUND_SLABS, 3] coaxial cylinders (radius, z_min, z_max; m) holding the solid.
    origin (m), cell_size (m), dims: the grid (static); margin: contact evaluation margin (m);
    far_gap: gap reported for points beyond the margin (m, the grid diagonal).
    """

    vertices: jax.Array
    pseudo_normals: jax.Array
    cell_row: jax.Array
    rows: jax.Array
    row_mask: jax.Array
    cylinders: jax.Array
    origin: tuple = field(metadata=dict(static=True))
    cell_size: float = field(metadata=dict(static=True))
    dims: tuple = field(metadata=dict(static=True))
    margin: float = field(metadata=dict(static=True))
    far_gap: float = field(metadata=dict(static=True))

    @property
    def capacity(self) -> int:
        """Static candidate capacity C per cell (the longest row: nothing is truncated)."""
        return self.rows.shape[1]

    @classmethod
    def from_file(cls, path, margin: float, scale: float = 1.0,
                  cell_size: float | None = None) -> TriangleSurface:
        """Read a closed triangle surface with meshio (STL, OBJ, PLY, VTK, ...).

        path: mesh file whose coordinates times ``scale`` are tool-frame metres; margin: contact
        evaluation margin (m); cell_size: grid cell edge (m, default ``margin``). Raises
        ValueError for a missing or unreadable file, no triangle cells, or an open surface.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"tool surface file {path} does not exist")
        try:
            mesh = meshio.read(path)
        except Exception as err:  # meshio raises many types for bad files
            raise ValueError(f"cannot read tool surface {path}: {err}") from err
        tris = [c.data for c in mesh.cells if c.type == "triangle"]
        if not tris:
            types = sorted({c.type for c in mesh.cells}) or "none"
            raise ValueError(f"tool surface {path} has no triangle cells (cell types: {types})")
        return cls.from_arrays(np.asarray(mesh.points, np.float64)[:, :3] * scale,
                               np.concatenate(tris), margin, cell_size, name=str(path))

    @classmethod
    def from_arrays(cls, points, triangles, margin: float, cell_size: float | None = None,
                    name: str = "tool surface") -> TriangleSurface:
        """Build from points [P, 3] (m, tool frame) and triangles [T, 3] (vertex indices);
        margin and cell_size as in ``from_file``. Raises ValueError for bad surfaces."""
        if not margin > 0.0:
            raise ValueError(f"{name}: margin must be > 0 m, got {margin}")
        h = float(margin if cell_size is None else cell_size)
        if not h > 0.0:
            raise ValueError(f"{name}: cell_size must be > 0 m, got {cell_size}")
        verts, pn = _closed_surface(points, triangles, name)
        origin, dims, cell_row, rows, mask = _build_grid(verts, pn, float(margin), h, name)
        far_gap = float(h * np.linalg.norm(dims))
        return cls(jnp.asarray(verts), jnp.asarray(pn), jnp.asarray(cell_row), jnp.asarray(rows),
                   jnp.asarray(mask), jnp.asarray(_bounding_cylinders(verts)), origin, h, dims, float(margin),
                   far_gap)

    def bounding_cylinders(self) -> jax.Array:
        """[BOUND_SLABS, 3] coaxial cylinders (radius, z_min, z_max; m, tool frame) that hold the
        solid (``_bounding_cylinders``)."""
        return self.cylinders

    def signed_distance(self, p):
        """Signed distance of points p [N, 3] (m, tool frame): gap [N] (m, negative inside;
        ``far_gap`` beyond the margin), outward unit normal [N, 3] (+z beyond the margin) and
        unresolved [N] bool (the point is deeper than ``margin`` inside the tool)."""
        u = (p - jnp.asarray(self.origin)) / self.cell_size
        dims = jnp.asarray(self.dims)
        in_grid = jnp.all((u >= 0) & (u < dims), axis=1)
        c = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, dims - 1)
        flat = (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]
        code = jnp.where(in_grid, self.cell_row[flat], _FAR_OUTSIDE)
        near = code >= 0
        row = jnp.maximum(code, 0)
        best = self._closest_candidate(lax.stop_gradient(p), self.rows[row],
                                       self.row_mask[row] & near[:, None])
        tri = self.vertices[best]
        q, feature = closest_point_on_triangle(p, tri[:, 0], tri[:, 1], tri[:, 2])
        gap, normal = _signed_from_closest(p, q, self.pseudo_normals[best, feature])
        gap = jnp.where(near, gap, self.far_gap)
        normal = jnp.where(near[:, None], normal, jnp.array([0.0, 0.0, 1.0], p.dtype))
        return gap, normal, code == _FAR_INSIDE

    def _closest_candidate(self, p, cand, ok):
        """Index [N] int32 of the closest of the candidate triangles cand [N, C] (mask ok)."""
        def slot(carry, inputs):
            best_d2, best = carry
            t, valid = inputs
            tri = self.vertices[t]
            q, _ = closest_point_on_triangle(p, tri[:, 0], tri[:, 1], tri[:, 2])
            d2 = jnp.sum((p - q) ** 2, axis=1)
            better = valid & (d2 < best_d2)
            return (jnp.where(better, d2, best_d2), jnp.where(better, t, best)), None

        init = (jnp.full(p.shape[0], jnp.inf, p.dtype), jnp.zeros(p.shape[0], jnp.int32))
        return lax.scan(slot, init, (cand.T, ok.T))[0][1]


def brute_force_signed_distance(vertices, pseudo_normals, p, xp=np):
    """Reference signed distance over all triangles: gap [N] (m) and outward normal [N, 3] of
    points p [N, 3] against vertices [T, 3, 3], pseudo_normals [T, 7, 3] (memory N x T);
    xp: numpy (host, default) or jax.numpy."""
    vertices, pseudo_normals, p = xp.asarray(vertices), xp.asarray(pseudo_normals), xp.asarray(p)
    a, b, c = (vertices[None, :, k] for k in range(3))
    q, feature = closest_point_on_triangle(p[:, None], a, b, c, xp)  # [N, T, 3], [N, T]
    best = xp.argmin(xp.sum((p[:, None] - q) ** 2, axis=2), axis=1)
    q = xp.take_along_axis(q, best[:, None, None], axis=1)[:, 0]
    pn = pseudo_normals[best, xp.take_along_axis(feature, best[:, None], axis=1)[:, 0]]
    return _signed_from_closest(p, q, pn, xp)


def _bounding_cylinders(verts):
    """Host: [BOUND_SLABS, 3] coaxial cylinders (radius, z_min, z_max; m) of equal height over
    the z range of the triangles verts [T, 3, 3], each as wide as the widest triangle reaching
    into it. A radial ray from a point inside leaves the closed surface through a triangle at
    the point's height, and a triangle's farthest point from the axis is a vertex."""
    z, r = verts[..., 2], np.hypot(verts[..., 0], verts[..., 1]).max(axis=1)
    edges = np.linspace(z.min(), z.max(), BOUND_SLABS + 1)
    reach = (z.min(axis=1)[:, None] <= edges[1:]) & (z.max(axis=1)[:, None] >= edges[:-1])  # [T, B]
    return np.stack([np.max(np.where(reach, r[:, None], 0.0), axis=0), edges[:-1], edges[1:]], axis=1)


def _closed_surface(points, triangles, name):
    """Host validation: outward triangles [T, 3, 3] (merged vertices), pseudo-normals [T, 7, 3]."""
    points = np.asarray(points, np.float64)
    triangles = np.asarray(triangles, np.int64)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
        raise ValueError(f"{name} has no triangles")
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"{name}: points must be finite [P, 3]")
    if triangles.min() < 0 or triangles.max() >= len(points):
        raise ValueError(f"{name}: triangle vertex index out of range")
    points, remap = np.unique(points, axis=0, return_inverse=True)  # merge STL duplicates
    tris = remap.reshape(-1)[triangles]
    v = points[tris]
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    degenerate = area2 <= 1e-12 * np.max(np.ptp(points, axis=0)) ** 2
    if np.any(degenerate):
        raise ValueError(f"{name}: {np.sum(degenerate)} degenerate (zero-area) triangles")
    edges = tris[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)  # directed, per face: 01, 12, 20
    n_p = len(points)
    key = np.minimum(edges[:, 0], edges[:, 1]) * n_p + np.maximum(edges[:, 0], edges[:, 1])
    _, edge_id, count = np.unique(key, return_inverse=True, return_counts=True)
    if np.any(count != 2):
        raise ValueError(f"{name} is not closed (watertight): {np.sum(count != 2)} edges are "
                         "not shared by exactly two faces")
    if len(np.unique(edges[:, 0] * n_p + edges[:, 1])) != len(edges):
        raise ValueError(f"{name} is not consistently oriented (an edge is traversed twice in "
                         "the same direction by its two faces)")
    volume = np.sum(v[:, 0] * np.cross(v[:, 1], v[:, 2])) / 6.0
    if volume < 0.0:
        tris, v, cross = tris[:, [0, 2, 1]], v[:, [0, 2, 1]], -cross
        edges = tris[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
        key = np.minimum(edges[:, 0], edges[:, 1]) * n_p + np.maximum(edges[:, 0], edges[:, 1])
        _, edge_id = np.unique(key, return_inverse=True)
    n_face = cross / area2[:, None]
    # angle-weighted vertex normals
    angles = np.empty((len(tris), 3))
    for k in range(3):
        e1, e2 = v[:, (k + 1) % 3] - v[:, k], v[:, (k + 2) % 3] - v[:, k]
        cosang = np.sum(e1 * e2, 1) / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
        angles[:, k] = np.arccos(np.clip(cosang, -1.0, 1.0))
    n_vertex = np.zeros((n_p, 3))
    np.add.at(n_vertex, tris.reshape(-1), (angles[:, :, None] * n_face[:, None]).reshape(-1, 3))
    n_edge = np.zeros((edge_id.max() + 1, 3))
    np.add.at(n_edge, edge_id.reshape(-1), np.repeat(n_face, 3, axis=0))
    pn = np.concatenate([n_face[:, None], n_vertex[tris], n_edge[edge_id.reshape(-1, 3)]], axis=1)
    norm = np.linalg.norm(pn, axis=2, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError(f"{name} has a folded edge or vertex (opposite faces touching)")
    return v, pn / norm


def _build_grid(verts, pn, margin, h, name):
    """Host build of the near-cell candidate rows (see the module docstring). ValueError when
    the grid or its cell-triangle pairs would exceed ``MAX_GRID_ENTRIES``."""
    lo, hi = verts.min(axis=(0, 1)), verts.max(axis=(0, 1))
    pad = margin + 2.0 * h
    origin = lo - pad
    dims = tuple(int(d) for d in np.ceil((hi - lo + 2.0 * pad) / h))
    n_cells = math.prod(dims)
    if n_cells > MAX_GRID_ENTRIES:
        raise ValueError(f"{name}: its contact grid, cells of {h:.4g} m (the margin) over its extent "
                         f"{(hi - lo).max():.4g} m, would hold {n_cells:,} cells (at most {MAX_GRID_ENTRIES:,}): the "
                         f"tool is large against its margin; raise tool.margin (m), or check tool.scale and the units")
    rho = 0.5 * math.sqrt(3.0) * h
    slack = 1e-9 * float(np.max(hi - lo + 2.0 * pad))  # absorbs host/device rounding differences
    reach = margin + 3.0 * rho + slack
    dims_a = np.asarray(dims)
    i0 = np.clip(np.floor((verts.min(1) - reach - origin) / h).astype(np.int64), 0, dims_a - 1)
    i1 = np.clip(np.floor((verts.max(1) + reach - origin) / h).astype(np.int64), 0, dims_a - 1)
    n = i1 - i0 + 1  # [T, 3] cells per axis of each triangle's reach box
    count = np.prod(n, axis=1)
    if count.sum() > MAX_GRID_ENTRIES:
        raise ValueError(f"{name}: its {len(verts):,} triangles reach {int(count.sum()):,} cells of the contact grid "
                         f"(at most {MAX_GRID_ENTRIES:,}): raise tool.margin (m), or coarsen the surface")
    tri_id = np.repeat(np.arange(len(verts)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    nyz = (n[:, 1] * n[:, 2])[tri_id]
    ix = i0[tri_id, 0] + local // nyz
    iy = i0[tri_id, 1] + (local % nyz) // n[tri_id, 2]
    iz = i0[tri_id, 2] + local % n[tri_id, 2]
    cell = (ix * dims[1] + iy) * dims[2] + iz
    centre = origin + (np.stack([ix, iy, iz], 1) + 0.5) * h
    dist = _pair_distances(centre, verts[tri_id])
    d_min = np.full(n_cells, np.inf)
    np.minimum.at(d_min, cell, dist)
    near = d_min <= margin + rho + slack
    keep = near[cell] & (dist <= d_min[cell] + 2.0 * rho + slack)
    cell, tri_id = cell[keep], tri_id[keep]
    order = np.lexsort((tri_id, cell))
    cell, tri_id = cell[order], tri_id[order]
    cell_row = np.full(n_cells, _FAR_OUTSIDE, np.int64)
    near_cells = np.flatnonzero(near)
    cell_row[near_cells] = np.arange(len(near_cells))
    row = cell_row[cell]
    per_row = np.bincount(row, minlength=len(near_cells))
    slot = np.arange(len(row)) - np.repeat(np.cumsum(per_row) - per_row, per_row)
    rows = np.zeros((len(near_cells), int(per_row.max())), np.int32)
    mask = np.zeros(rows.shape, bool)
    rows[row, slot], mask[row, slot] = tri_id, True
    labels = _components(~near.reshape(dims)).reshape(-1)
    reps = np.unique(labels[labels >= 0])  # label = smallest flat cell index of the region
    rep_centre = origin + (np.stack(np.unravel_index(reps, dims), 1) + 0.5) * h
    gap, _ = brute_force_signed_distance(verts, pn, rep_centre)
    inside_label = np.zeros(n_cells, bool)
    inside_label[reps] = np.asarray(gap) < 0.0
    far_inside = (labels >= 0) & inside_label[np.maximum(labels, 0)]
    cell_row[far_inside] = _FAR_INSIDE
    return tuple(float(o) for o in origin), dims, cell_row.astype(np.int32), rows, mask


def _pair_distances(centre, tri):
    """Distances [P] from centres [P, 3] to triangles [P, 3, 3], in fixed-size chunks (one
    compilation; XLA is about 2x faster than numpy here)."""
    out = np.empty(len(centre))
    for s in range(0, len(centre), _CHUNK):
        c, t = centre[s:s + _CHUNK], tri[s:s + _CHUNK]
        m = len(c)
        c = np.pad(c, ((0, _CHUNK - m), (0, 0)))
        t = np.pad(t, ((0, _CHUNK - m), (0, 0), (0, 0)))
        out[s:s + m] = np.asarray(_distance_jit(c, t))[:m]
    return out


@jax.jit
def _distance_jit(p, tri):
    q, _ = closest_point_on_triangle(p, tri[:, 0], tri[:, 1], tri[:, 2])
    return jnp.sqrt(jnp.sum((p - q) ** 2, axis=1))


def _components(mask):
    """Face-connected components of a boolean grid [dims]: per cell the smallest flat index of
    its component (-1 outside the mask). Minimum propagation along whole runs of each axis,
    repeated until nothing changes (a few sweeps: one per turn of the longest path)."""
    big = mask.size
    lab = np.where(mask, np.arange(mask.size).reshape(mask.shape), big)
    while True:
        old = lab
        for axis in range(3):
            m = np.moveaxis(mask, axis, -1)
            shape = m.shape
            m = m.reshape(-1)
            l = np.moveaxis(lab, axis, -1).reshape(-1).copy()
            first = np.arange(m.size) % shape[-1] == 0
            start = m & (first | ~np.roll(m, 1))
            idx = np.flatnonzero(m)
            if idx.size:
                runs = np.flatnonzero(start[idx])
                l[idx] = np.minimum.reduceat(l[idx], runs)[np.cumsum(start[idx]) - 1]
            lab = np.moveaxis(l.reshape(shape), -1, axis)
        if np.array_equal(lab, old):
            return np.where(mask, lab, -1)
