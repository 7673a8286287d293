"""Fixed-capacity gather lists of SPG supports on a uniform cell grid (jax-md style).

For evaluation points y_n [M,3] (m) and particles J with centres x_J [N,3] (m) and support
half-widths a_J [N,3] (m), the gather list of n is S(n) = {J : y_n inside the support of J}:

* ``"cubical"``: |y_c - x_Jc| < a_Jc for every axis c;
* ``"spherical"``: sum_c ((y_c - x_Jc) / a_Jc)^2 < 1 (an ellipsoid when the a_Jc differ).

The inequalities are strict (the kernel vanishes on the support edge) and the relation is not
symmetric (supports differ per particle). Lists have a static capacity K; nothing is ever
dropped silently: ``count`` holds the true list length and ``overflow`` is set whenever the list
may be incomplete (a row longer than K, a cell row over capacity, a centre outside the grid, or
a support wider than a cell).

Algorithm: centres are sorted by cell (cells at least as wide as the widest half-width along
each axis, so the 27 cells around y_n hold every candidate; the cells are boxes, as flat as the
supports: a disk whose supports are 3x wider than thick has 3x fewer candidates per cell than
with cubes). The three x-adjacent cells of each of the 9 (y, z)
cell columns around y_n are contiguous in that order, so candidates are read as 9 fixed-length
windows, tested, and packed into 32-bit masks; the K output slots are filled by selecting set
bits, then ordered by a rank sort.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

SHAPES = ("cubical", "spherical")

# Relative guard between the widest half-width and the cell size: it absorbs the rounding of
# the cell coordinates, so that |y - x_J| < a_J always puts x_J within one cell of y.
_GUARD = 1e-3
_COLUMNS = np.array([(dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1)], np.int32)  # [9,2]
_INT32_MAX = 2**31 - 1


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class NeighborList:
    """Gather lists of M evaluation points with static capacity K.

    idx: [M,K] int32 neighbour indices J, ascending over the valid slots of a row; invalid slots
        hold the row's own index n (clipped to N-1).
    mask: [M,K] bool, valid slots (the first min(count, K) of each row).
    count: [M] int32, true number of neighbours (may exceed K; then the row is truncated).
    overflow: [] bool, the lists may be incomplete: rebuild with more capacity or a new grid.
    """

    idx: jax.Array
    mask: jax.Array
    count: jax.Array
    overflow: jax.Array

    @property
    def capacity(self) -> int:
        """Static row capacity K."""
        return self.idx.shape[1]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Transposed:
    """Transpose of a NeighborList, so that a scatter over its slots becomes a gather.

    slot: [N_src,KT] int32 flat slots n*K + k of the [M,K] list with idx[n,k] == j for row j,
        ascending; invalid slots hold 0.
    mask: [N_src,KT] bool, valid slots.
    overflow: [] bool, some source has more than KT valid slots (rows are truncated).
    """

    slot: jax.Array
    mask: jax.Array
    overflow: jax.Array

    @property
    def capacity(self) -> int:
        """Static row capacity KT."""
        return self.slot.shape[1]


def _round_up(v: float, multiple: int) -> int:
    return max(multiple, int(math.ceil(v / multiple)) * multiple)


@dataclass(frozen=True)
class GridSpec:
    """Uniform cell grid (hashable, static).

    origin: lower corner of cell (0, 0, 0) (m).
    cell_size: edges of the box cells along x, y, z (m); each must exceed the widest support
        half-width along its axis.
    dims: number of cells per axis.
    """

    origin: tuple[float, float, float]
    cell_size: tuple[float, float, float]
    dims: tuple[int, int, int]

    @classmethod
    def for_points(cls, x, a, margin: float = 0.1, cell_slack: float = 0.01,
                   max_cells: int | None = None) -> GridSpec:
        """Grid around centres x [N,3] (m) for half-widths a [N,3] (m).

        margin: padding on each side as a fraction of the largest bounding-box extent (one cell
            more is always added), so that moderate motion keeps the centres inside.
        cell_slack: relative headroom of the cell edges over the widest half-width along each
            axis, so that supports may grow.
        max_cells: cap on the number of cells (default 16 N + 4096); cells grow to respect it.
        Dims are rounded up to multiples of 4 so that small changes reuse compiled searches.
        """
        x = np.asarray(x, np.float64).reshape(-1, 3)
        amax = np.max(np.asarray(a, np.float64).reshape(-1, 3), axis=0)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(amax)) and np.all(amax > 0.0)):
            raise ValueError("GridSpec.for_points needs finite centres and positive half-widths")
        if max_cells is None:
            max_cells = 16 * x.shape[0] + 4096
        lo, hi = x.min(0), x.max(0)
        centre = 0.5 * (lo + hi)
        cell = amax * (1.0 + _GUARD) * (1.0 + cell_slack)
        while True:
            span = (hi - lo) + 2.0 * (margin * float(np.max(hi - lo)) + cell)
            dims = tuple(_round_up(s / c, 4) for s, c in zip(span, cell))
            if math.prod(dims) <= max_cells:
                break
            cell = cell * (math.prod(dims) / max_cells) ** (1.0 / 3.0) * 1.01
        origin = centre - 0.5 * cell * np.asarray(dims)
        return cls(tuple(float(o) for o in origin), tuple(float(c) for c in cell), dims)

    @property
    def num_cells(self) -> int:
        return math.prod(self.dims)

    def fits(self, x, a) -> bool:
        """Host check that centres x [N,3] lie inside and half-widths a [N,3] fit the cells."""
        cell = np.asarray(self.cell_size)
        u = (np.asarray(x, np.float64) - np.asarray(self.origin)) / cell
        inside = np.all((u >= 0.0) & (u < np.asarray(self.dims)))
        widest = np.max(np.asarray(a, np.float64).reshape(-1, 3), axis=0)
        return bool(inside and np.all(widest * (1.0 + _GUARD) <= cell))

    def cell_index(self, p) -> np.ndarray:
        """Host cell coordinates [P,3] int64 of points p [P,3] (m), clipped into the grid."""
        u = np.floor((np.asarray(p, np.float64) - np.asarray(self.origin)) / np.asarray(self.cell_size))
        return np.clip(u, 0, np.asarray(self.dims) - 1).astype(np.int64)

    def cell_sums(self, x, weights=None) -> np.ndarray:
        """Host sums [dims] of weights [N] (default 1) over the cells of centres x [N,3] (m);
        centres outside are counted in the nearest boundary cell."""
        flat = np.ravel_multi_index(tuple(self.cell_index(x).T), self.dims)
        return np.bincount(flat, weights, minlength=self.num_cells).reshape(self.dims)


def _sort_order(keys, bound: int):
    """Stable argsort [P] int32 of non-negative int32 keys [P] that are < bound."""
    p = keys.shape[0]
    ar = jnp.arange(p, dtype=jnp.int32)
    # One fused key (key * P + position) sorts several times faster than a (key, position) pair.
    if bound * p <= _INT32_MAX:
        return jnp.sort(keys * p + ar) % p
    if jax.config.jax_enable_x64:
        return (jnp.sort(keys.astype(jnp.int64) * p + ar) % p).astype(jnp.int32)
    return lax.sort((keys, ar), num_keys=1, is_stable=True)[1]


def _cell_coords(p, origin, inv_cell, dims):
    """Cell coordinates [P,3] int32 of points p [P,3] in the grid padded by one empty ring
    (1..dims; points outside are clipped to the boundary cells) and an outside flag [P]."""
    u = (p - origin) * inv_cell
    hi = jnp.asarray(dims, p.dtype)
    outside = jnp.any(~((u >= 0) & (u < hi)), axis=1)  # NaN counts as outside
    c = jnp.floor(jnp.clip(u, 0, hi - 1)).astype(jnp.int32)
    return jnp.clip(c, 0, jnp.asarray(dims, jnp.int32) - 1) + 1, outside


def _select_bit(m, j):
    """Bit position [..] int32 of the j-th (0-based) set bit of the uint32 masks m [..]."""
    pos = jnp.zeros(m.shape, jnp.uint32)
    j = j.astype(jnp.uint32)
    for w in (16, 8, 4, 2, 1):
        c = lax.population_count((m >> pos) & jnp.uint32((1 << w) - 1))
        up = j >= c
        pos = pos + jnp.where(up, jnp.uint32(w), jnp.uint32(0))
        j = j - jnp.where(up, c, jnp.uint32(0))
    return pos.astype(jnp.int32)


def _rank_sort(keys):
    """Rows of keys [M,K] sorted ascending; keys must be distinct within a row.

    Rank counting and a one-hot pull, both reduced in chunks of 16: XLA:CPU splits reductions
    longer than 32 into materialized [M,K,K] trees, and some chunkings of 32 compile to slow
    loops (measured 5-20x slower at K = 40-64).
    """
    k = keys.shape[1]
    chunks = [slice(c, min(c + 16, k)) for c in range(0, k, 16)]
    rank = sum(jnp.sum(keys[:, None, c] < keys[:, :, None], axis=2, dtype=jnp.int32)
               for c in chunks)
    target = jnp.arange(k, dtype=jnp.int32)[None, :, None]
    return sum(jnp.sum(jnp.where(rank[:, None, c] == target, keys[:, None, c], 0), axis=2,
                       dtype=keys.dtype) for c in chunks)


@partial(jax.jit, static_argnames=("dims", "capacity", "cell_capacity", "shape"))
def cell_list_search(y, x, a, origin, cell_size, *, dims, capacity, cell_capacity, shape):
    """One cell-list search of the centres y in the points x, the body of ``make_search`` (origin [3] and cell_size [3] in m; traced, so the grid may move)."""
    dtype = jnp.result_type(y, x, a)
    y, x, a = (jnp.asarray(v, dtype) for v in (y, x, a))
    m_pts, n_pts = y.shape[0], x.shape[0]
    cell_size = jnp.asarray(cell_size, dtype)
    origin = jnp.asarray(origin, dtype)
    inv_cell = 1 / cell_size
    px, py, pz = (d + 2 for d in dims)  # grid padded by one empty ring of cells
    n_cells = px * py * pz
    # Run windows of >= 3*cell_capacity slots, as `words` bit masks of `width` bits each.
    width = min(3 * cell_capacity, 32)
    words = -(-3 * cell_capacity // width)
    window = words * width

    # Centres sorted by cell. Sorted copies (padded by one window) are written by scatter
    # through the inverse permutation: a scatter's output is materialized, whereas XLA fuses a
    # gather x[perm] into (and repeats it in) every window read, several times slower.
    cx, outside = _cell_coords(x, origin, inv_cell, dims)
    cid = cx[:, 0] + px * (cx[:, 1] + py * cx[:, 2])
    perm = _sort_order(cid, n_cells)
    ar = jnp.arange(n_pts, dtype=jnp.int32)
    rank = jnp.zeros(n_pts, jnp.int32).at[perm].set(ar, unique_indices=True)
    sorted_pts = jnp.zeros((6, n_pts + window), dtype).at[:, rank].set(
        jnp.concatenate([x, a], axis=1).T, unique_indices=True)  # [6, N + window], SoA
    order = jnp.zeros(n_pts + window, jnp.int32).at[rank].set(ar, unique_indices=True)

    # Sorted-position range [row_first, row_end) of the cells c-1..c+1 along x, for every c
    # (empty: row_end <= row_first); then of the 9 such rows around each y's cell [M,9].
    first = jnp.full(n_cells + 2, n_pts, jnp.int32).at[cid + 1].min(rank)
    end = jnp.zeros(n_cells + 2, jnp.int32).at[cid + 1].max(rank + 1)
    row_first = jnp.minimum(jnp.minimum(first[:-2], first[1:-1]), first[2:])
    row_end = jnp.maximum(jnp.maximum(end[:-2], end[1:-1]), end[2:])
    cy, _ = _cell_coords(y, origin, inv_cell, dims)
    ycell = cy[:, 0] + px * (cy[:, 1] + py * cy[:, 2])
    rows = ycell[:, None] + np.array([px * (dy + py * dz) for dy, dz in _COLUMNS], np.int32)
    ends = jnp.stack([row_first, row_end], axis=1)[rows]  # [M,9,2]
    run0, run_len = ends[..., 0], jnp.maximum(ends[..., 1] - ends[..., 0], 0)
    win = [jax.vmap(jax.vmap(lambda f, v=v: lax.dynamic_slice(v, (f,), (window,))))(run0)
           for v in sorted_pts]  # 6 x [M,9,window]
    slots = jnp.arange(window, dtype=jnp.int32)
    d = [y[:, c, None, None] - win[c] for c in range(3)]
    if shape == "cubical":
        inside = (jnp.abs(d[0]) < win[3]) & (jnp.abs(d[1]) < win[4]) & (jnp.abs(d[2]) < win[5])
    else:
        z = [d[c] / win[3 + c] for c in range(3)]
        inside = z[0] ** 2 + z[1] ** 2 + z[2] ** 2 < 1
    inside = inside & (slots < run_len[..., None])
    bit = jnp.uint32(1) << (slots % width).astype(jnp.uint32)
    bits = jnp.sum(jnp.where(inside, bit, jnp.uint32(0)).reshape(m_pts, 9 * words, width),
                   axis=-1, dtype=jnp.uint32)  # [M,R] masks of the R = 9*words segments
    seg0 = (run0[..., None] + width * jnp.arange(words, dtype=jnp.int32)).reshape(m_pts, -1)

    # Slot k of a row takes the (k - before)-th set bit of the segment whose span holds k.
    cnt = lax.population_count(bits).astype(jnp.int32)
    n_seg = cnt.shape[1]
    lower = np.tril(np.ones((n_seg, n_seg), bool))  # a masked sum: XLA:CPU's cumsum is slow
    incl = jnp.sum(jnp.where(lower, cnt[:, None, :], 0), axis=2, dtype=jnp.int32)
    before = incl - cnt
    count = incl[:, -1]
    k = jnp.arange(capacity, dtype=jnp.int32)
    seg = jnp.minimum(jnp.sum(incl[:, None, :] <= k[:, None], axis=2, dtype=jnp.int32),
                      n_seg - 1)  # [M,K]
    pick = lambda v: jnp.take_along_axis(v, seg, axis=1)
    pos = pick(seg0) + _select_bit(pick(bits), k - pick(before))
    valid = k < count[:, None]
    key = jnp.where(valid, order[pos], n_pts + k)
    pad = jnp.minimum(jnp.arange(m_pts, dtype=jnp.int32), n_pts - 1)[:, None]
    idx = jnp.where(valid, _rank_sort(key), pad)

    # One reduction for all causes: centre outside the grid or support wider than a cell,
    # a row of 3 cells longer than the window, a list longer than K.
    centre_bad = outside | ~jnp.all(a * (1 + _GUARD) <= cell_size, axis=1)
    row_bad = jnp.any(run_len > window, axis=1) | (count > capacity)
    overflow = jnp.any(jnp.concatenate([centre_bad, row_bad]))
    return NeighborList(idx=idx, mask=valid, count=count, overflow=overflow)


def make_search(grid: GridSpec, capacity: int, cell_capacity: int, shape: str = "cubical"):
    """Jit-able ``search(y [M,3], x [N,3], a [N,3]) -> NeighborList`` on a fixed grid.

    capacity: row capacity K. cell_capacity: particles per cell; candidates are read in rows of
    three x-adjacent cells, exact while no such row holds more than 3*cell_capacity centres.
    Compiled code is cached by (grid.dims, capacity, cell_capacity, shape) and input shapes and
    dtypes; the grid origin and cell size are runtime values.
    """
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    if capacity < 1 or cell_capacity < 1:
        raise ValueError("capacity and cell_capacity must be positive")
    origin = np.asarray(grid.origin, np.float64)
    cell = np.asarray(grid.cell_size, np.float64)

    def search(y, x, a) -> NeighborList:
        return cell_list_search(y, x, a, origin, cell, dims=grid.dims, capacity=int(capacity),
                       cell_capacity=int(cell_capacity), shape=shape)

    return search


def _support_volume(a, shape: str) -> np.ndarray:
    return (8.0 if shape == "cubical" else 4.0 * np.pi / 3.0) * np.prod(a, axis=1)


def row_cell_capacity(grid: GridSpec, x) -> int:
    """Smallest cell_capacity whose 3*cell_capacity bounds every row of 3 x-adjacent cells."""
    c = np.pad(grid.cell_sums(x), ((1, 1), (0, 0), (0, 0)))
    rows = c[:-2] + c[1:-1] + c[2:]
    return max(1, -(-int(rows.max()) // 3))


def _estimate_capacity(y, x, a, grid: GridSpec, shape: str, safety: float) -> int:
    """Row capacity: safety times the largest ratio, over the 3x3x3 cell blocks around the y,
    of the summed support volumes of the centres in the block to the block volume."""
    vol = np.pad(grid.cell_sums(x, _support_volume(a, shape)), 1)
    nx, ny, nz = grid.dims
    block = sum(vol[i:i + nx, j:j + ny, k:k + nz]
                for i in range(3) for j in range(3) for k in range(3))
    c = grid.cell_index(y)
    expected = block[c[:, 0], c[:, 1], c[:, 2]].max() / (27.0 * math.prod(grid.cell_size))
    return _round_up(safety * expected, 8)


def build_neighbors(y, x, a, shape: str = "cubical", capacity: int | None = None,
                    cell_capacity: int | None = None, max_tries: int = 6,
                    grid: GridSpec | None = None, safety: float = 1.25) -> NeighborList:
    """Host wrapper: gather lists of y [M,3] for supports (x [N,3], a [N,3]) (m), never truncated.

    capacity (K) defaults to ``safety`` times the local support-volume / particle-volume ratio;
    cell_capacity defaults to the fullest row of 3 cells; grid defaults to
    ``GridSpec.for_points(x, a)`` (kept if given and the centres still fit). On overflow the grid,
    cell capacity and/or K are grown and the search retried; RuntimeError after max_tries
    searches. Compiled searches are reused for equal (grid dims, K, cell capacity, shape, input
    shapes and dtypes): in a time loop, pass the previous capacities and grid to keep them.
    """
    y_h, x_h, a_h = (np.asarray(v, np.float64).reshape(-1, 3) for v in (y, x, a))
    if grid is None or not grid.fits(x_h, a_h):
        grid = GridSpec.for_points(x_h, a_h)
    if cell_capacity is None:
        cell_capacity = row_cell_capacity(grid, x_h)
    if capacity is None:
        capacity = _estimate_capacity(y_h, x_h, a_h, grid, shape, safety)
    for _ in range(max_tries):
        nl = make_search(grid, capacity, cell_capacity, shape)(y, x, a)
        if not bool(nl.overflow):
            return nl
        # `count` is a lower bound of the true row lengths (exact when only K was too small).
        grew = False
        if not grid.fits(x_h, a_h):
            grid, grew = GridSpec.for_points(x_h, a_h), True
        need_cells = row_cell_capacity(grid, x_h)
        if need_cells > cell_capacity:
            cell_capacity, grew = need_cells, True
        longest = int(np.max(nl.count))
        if longest > capacity:
            capacity, grew = _round_up(1.1 * longest, 8), True
        if not grew:  # host and device disagree on a cell boundary: grow both
            capacity, cell_capacity = _round_up(1.5 * capacity, 8), cell_capacity + 1
    raise RuntimeError(
        f"neighbour search still overflows after {max_tries} tries (capacity={capacity}, "
        f"cell_capacity={cell_capacity}, grid dims={grid.dims}, cells {' x '.join(f'{c:.3g}' for c in grid.cell_size)} m)")


def brute_force_neighbors(y, x, a, shape: str = "cubical") -> list[np.ndarray]:
    """NumPy reference: for each y_n [M,3], the ascending indices J with y_n in support J.

    Uses the same arithmetic as the search, in the dtype of the inputs.
    """
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    y, x, a = (np.asarray(v) for v in (y, x, a))
    dtype = np.result_type(y, x, a)
    y, x, a = (v.astype(dtype, copy=False) for v in (y, x, a))
    out = []
    for s in range(0, y.shape[0], 256):
        d = y[s:s + 256, None, :] - x[None]
        if shape == "cubical":
            inside = np.all(np.abs(d) < a, axis=-1)
        else:
            z = d / a
            inside = z[..., 0] ** 2 + z[..., 1] ** 2 + z[..., 2] ** 2 < 1
        out.extend(np.nonzero(row)[0] for row in inside)
    return out


@partial(jax.jit, static_argnames=("n_sources", "capacity"))
def transpose(nl: NeighborList, n_sources: int, capacity: int) -> Transposed:
    """Transpose [N_src,KT] (KT = capacity) of a gather list whose indices are < n_sources.

    For values w [M,K], ``sum(where(t.mask, w.ravel()[t.slot], 0), axis=1)`` equals the
    scatter-add of the valid w[n,k] into idx[n,k].
    """
    m_k = nl.idx.size
    key = jnp.where(nl.mask, nl.idx, n_sources).ravel()
    order = _sort_order(key, n_sources + 1)
    degree = jnp.zeros(n_sources + 1, jnp.int32).at[key].add(1)[:n_sources]
    start = jnp.cumsum(degree, dtype=jnp.int32) - degree
    t = jnp.arange(capacity, dtype=jnp.int32)
    mask = t < degree[:, None]
    slot = jnp.where(mask, order[jnp.minimum(start[:, None] + t, m_k - 1)], 0)
    return Transposed(slot=slot, mask=mask, overflow=jnp.any(degree > capacity))


def build_transpose(nl: NeighborList, n_sources: int, capacity: int | None = None) -> Transposed:
    """Host wrapper of ``transpose``: KT defaults to the max in-degree (rounded up to 8); on
    overflow it is regrown to that and the transpose redone."""
    key = np.where(np.asarray(nl.mask), np.asarray(nl.idx), n_sources).ravel()
    if key.min() < 0 or key.max() > n_sources:
        raise ValueError(f"neighbour indices must lie in [0, {n_sources})")
    need = _round_up(int(np.bincount(key, minlength=n_sources + 1)[:n_sources].max()), 8)
    tr = transpose(nl, n_sources, need if capacity is None else int(capacity))
    if bool(tr.overflow):
        tr = transpose(nl, n_sources, need)
    return tr
