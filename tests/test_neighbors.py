"""Tests for spg_jax.neighbors: cell-list gather lists against brute force, overflow handling,
reallocation, float32, and the transpose. Small shapes; compiled searches are shared."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax import neighbors as nb

H = 1e-3  # lattice spacing (m)


def _scene(seed=0):
    """Jittered 6x7x8 lattice (m) with per-particle, per-axis half-widths in [1.1h, 2.0h]."""
    rng = np.random.default_rng(seed)
    ijk = np.stack(np.meshgrid(np.arange(6), np.arange(7), np.arange(8), indexing="ij"), -1)
    x = ijk.reshape(-1, 3) * H + rng.uniform(-0.3 * H, 0.3 * H, (336, 3))
    a = rng.uniform(1.1 * H, 2.0 * H, (336, 3))
    return x, a


X, A = _scene()
N = X.shape[0]


def _lists(nl):
    idx, mask = np.asarray(nl.idx), np.asarray(nl.mask)
    return [idx[n][mask[n]] for n in range(idx.shape[0])]


def _assert_exact(nl, ref):
    assert not bool(nl.overflow)
    assert np.array_equal(np.asarray(nl.count), [len(r) for r in ref])
    for got, want in zip(_lists(nl), ref):
        np.testing.assert_array_equal(got, want)


@pytest.fixture(scope="module")
def cubical():
    """(NeighborList from build_neighbors defaults, its search function, brute force)."""
    nl = nb.build_neighbors(X, X, A, "cubical")
    grid = nb.GridSpec.for_points(X, A)
    search = nb.make_search(grid, nl.capacity, nb.row_cell_capacity(grid, X), "cubical")
    return nl, search, nb.brute_force_neighbors(X, X, A, "cubical")


def test_scene_relation_is_asymmetric(cubical):
    _, _, ref = cubical
    sets = [set(r.tolist()) for r in ref]
    assert any(n not in sets[j] for n, s in enumerate(sets) for j in s)


def test_cubical_matches_brute_force(cubical):
    nl, _, ref = cubical
    assert nl.capacity >= max(len(r) for r in ref)
    _assert_exact(nl, ref)


def test_spherical_matches_brute_force():
    ref = nb.brute_force_neighbors(X, X, A, "spherical")
    cub = nb.brute_force_neighbors(X, X, A, "cubical")
    assert sum(map(len, ref)) < sum(map(len, cub))  # the ellipsoid is a strict subset
    # cell_capacity 11: candidate windows of 33 slots, packed in two 32-bit masks per row.
    _assert_exact(nb.build_neighbors(X, X, A, "spherical", capacity=24, cell_capacity=11), ref)


def test_support_edge_is_excluded(cubical):
    """Exact lattice (dyadic spacings, exact differences) with a = spacing: neighbours lie on
    the support edge, so each list holds only the particle itself."""
    h = np.array([2.0**-9, 2.0**-10, 2.0**-10])
    ijk = np.stack(np.meshgrid(np.arange(6), np.arange(7), np.arange(8), indexing="ij"), -1)
    x = ijk.reshape(-1, 3) * h
    a = np.broadcast_to(h, x.shape)
    grid = nb.GridSpec.for_points(X, A)
    assert grid.fits(x, a)
    for search in (cubical[1], nb.make_search(grid, 24, 11, "spherical")):
        nl = search(x, x, a)
        assert not bool(nl.overflow)
        np.testing.assert_array_equal(np.asarray(nl.count), 1)
        np.testing.assert_array_equal(np.asarray(nl.idx)[:, 0], np.arange(N))


def test_rows_sorted_and_self_included(cubical):
    nl, _, _ = cubical
    for n, row in enumerate(_lists(nl)):
        assert np.all(np.diff(row) > 0)
        assert n in row


def test_other_evaluation_points_and_points_outside_grid(cubical):
    _, search, _ = cubical
    rng = np.random.default_rng(1)
    y = X + rng.uniform(-0.5 * H, 0.5 * H, X.shape)
    y[:5] += 1.0  # far outside the grid: no neighbours, and no overflow (y is not a centre)
    nl = search(y, X, A)
    ref = nb.brute_force_neighbors(y, X, A, "cubical")
    assert all(len(r) == 0 for r in ref[:5])
    _assert_exact(nl, ref)


def test_repeated_build_does_not_recompile(cubical, caplog):
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        nl = nb.build_neighbors(jnp.asarray(X), jnp.asarray(X), jnp.asarray(A), "cubical")
        jax.jit(lambda v: v + 1)(jnp.ones(3))  # shows that compiles are logged
    assert nl.capacity == cubical[0].capacity
    assert "Compiling jit(<lambda>)" in caplog.text
    assert "Compiling jit(_search)" not in caplog.text


def test_overflow_keeps_true_count():
    ref = nb.brute_force_neighbors(X, X, A, "cubical")
    grid = nb.GridSpec.for_points(X, A)
    nl = nb.make_search(grid, 8, nb.row_cell_capacity(grid, X), "cubical")(X, X, A)
    counts = np.array([len(r) for r in ref])
    assert counts.max() > 8
    assert bool(nl.overflow)
    np.testing.assert_array_equal(np.asarray(nl.count), counts)  # nothing dropped silently
    mask = np.asarray(nl.mask)
    np.testing.assert_array_equal(mask.sum(1), np.minimum(counts, 8))
    for got, want in zip(_lists(nl), ref):
        assert set(got) <= set(want)
        if len(want) <= 8:
            np.testing.assert_array_equal(got, want)


def test_build_neighbors_grows_capacity_and_raises_when_out_of_tries():
    ref = nb.brute_force_neighbors(X, X, A, "cubical")
    nl = nb.build_neighbors(X, X, A, "cubical", capacity=8)
    assert nl.capacity >= max(len(r) for r in ref)
    _assert_exact(nl, ref)
    with pytest.raises(RuntimeError, match="overflows after 1 tries"):
        nb.build_neighbors(X, X, A, "cubical", capacity=8, max_tries=1)


def test_cell_capacity_overflow_and_recovery(cubical):
    nl0, _, ref = cubical
    grid = nb.GridSpec.for_points(X, A)
    assert nb.row_cell_capacity(grid, X) > 1
    small = nb.make_search(grid, nl0.capacity, 1, "cubical")(X, X, A)
    assert bool(small.overflow)
    assert np.all(np.asarray(small.count) <= [len(r) for r in ref])  # only ever a lower bound
    nl = nb.build_neighbors(X, X, A, "cubical", capacity=nl0.capacity, cell_capacity=1)
    _assert_exact(nl, ref)


def test_centre_outside_grid_or_too_wide_support_sets_overflow(cubical):
    _, search, _ = cubical
    moved = X.copy()
    moved[7] += np.array([0.0, 0.0, 1.0])  # 1 m away: outside the grid
    assert bool(search(X, moved, A).overflow)
    moved[7] = np.nan
    assert bool(search(X, moved, A).overflow)
    assert bool(search(X, X, 3.0 * A).overflow)  # wider than a cell
    assert not bool(search(X, X, A).overflow)


def test_build_neighbors_regrids_when_centres_leave_the_grid(cubical):
    grid = nb.GridSpec.for_points(X, A)
    moved = X + np.array([0.0, 0.0, 0.01])  # a rigid 10 mm shift: same dims, new origin
    assert not grid.fits(moved, A)
    nl = nb.build_neighbors(moved, moved, A, "cubical", grid=grid)
    _assert_exact(nl, nb.brute_force_neighbors(moved, moved, A, "cubical"))


def test_float32_inside_jit(cubical):
    _, search, _ = cubical
    x32, a32 = X.astype(np.float32), A.astype(np.float32)
    nl = jax.jit(search)(jnp.asarray(x32), jnp.asarray(x32), jnp.asarray(a32))
    _assert_exact(nl, nb.brute_force_neighbors(x32, x32, a32, "cubical"))


def test_transpose_equals_segment_sum(cubical):
    nl, _, _ = cubical
    tr = nb.build_transpose(nl, N)
    assert not bool(tr.overflow)
    w = np.random.default_rng(2).normal(size=nl.idx.shape)

    @jax.jit
    def both(w):
        gathered = jnp.sum(jnp.where(tr.mask, w.ravel()[tr.slot], 0.0), axis=1)
        flat = jnp.where(nl.mask, w, 0.0).ravel()
        return gathered, jax.ops.segment_sum(flat, nl.idx.ravel(), N)

    gathered, scattered = both(w)
    assert float(jnp.max(jnp.abs(scattered))) > 1.0
    np.testing.assert_allclose(gathered, scattered, rtol=1e-12, atol=1e-12)
    slot, mask = np.asarray(tr.slot), np.asarray(tr.mask)
    idx = np.asarray(nl.idx).ravel()
    for j in range(N):
        assert np.all(idx[slot[j][mask[j]]] == j)
        assert np.all(np.diff(slot[j][mask[j]]) > 0)


def test_transpose_overflow_and_regrow(cubical):
    nl, _, _ = cubical
    degree = np.bincount(np.asarray(nl.idx)[np.asarray(nl.mask)], minlength=N)
    small = nb.transpose(nl, N, 4)
    assert degree.max() > 4 and bool(small.overflow)
    tr = nb.build_transpose(nl, N, capacity=4)
    assert not bool(tr.overflow) and tr.capacity >= degree.max()
    np.testing.assert_array_equal(np.asarray(tr.mask).sum(1), degree)
