"""Benchmark of the cell-list neighbour search (spg_jax.neighbors) on a cubic lattice.

Lattices of 16x16x32 (8,192) and 32x32x32 (32,768) particles, spacing h = 1 mm, cubical
supports a = 1.6 h (27 neighbours each), float32 and float64. Prints the compile time, the mean
and best search times after compilation (block_until_ready), the capacities chosen by
build_neighbors, the transpose time, and for 8,192 particles the brute-force NumPy time and a
check against it. Run: ``python benchmarks/neighbor_search.py [--repeats 20]``.
"""
from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import spg_jax  # noqa: F401  (enables x64)
from spg_jax import neighbors as nb

H = 1e-3  # lattice spacing (m)


def lattice(nx: int, ny: int, nz: int) -> np.ndarray:
    """Particle centres [nx*ny*nz, 3] (m) of a cubic lattice of spacing H."""
    ijk = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
    return ijk.reshape(-1, 3) * H


def timed(fn, repeats: int) -> tuple[float, float, float]:
    """(first-call, mean, best) wall times (s) of fn(); the first call includes compilation."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, float(np.mean(times)), float(np.min(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    print(f"device: {jax.devices()[0]} ({jax.devices()[0].platform}), jax {jax.__version__}, "
          f"CPU threads visible: {len(os.sched_getaffinity(0))}, "
          f"load average {os.getloadavg()[0]:.1f} (other processes inflate the times)")
    print(f"{'N':>6} {'precision':>9} {'K':>3} {'C':>3} {'compile s':>9} {'mean ms':>8} "
          f"{'best ms':>8} {'transpose ms':>12} {'brute-force s':>13} {'exact':>5}")
    for shape3 in ((16, 16, 32), (32, 32, 32)):
        x64 = lattice(*shape3)
        a64 = np.full_like(x64, 1.6 * H)
        for dtype in (np.float32, np.float64):
            x = jax.device_put(x64.astype(dtype))
            a = jax.device_put(a64.astype(dtype))
            ref, bf_time = None, ""
            if x.shape[0] == 8192:
                t0 = time.perf_counter()
                ref = nb.brute_force_neighbors(np.asarray(x), np.asarray(x), np.asarray(a))
                bf_time = f"{time.perf_counter() - t0:.2f}"
            nl = nb.build_neighbors(x, x, a, "cubical")  # chooses grid, K and cell capacity
            grid = nb.GridSpec.for_points(x64, a64)
            cell_cap = nb.row_cell_capacity(grid, x64)
            for capacity in sorted({nl.capacity, 32}):
                # A fresh jit of the search: its first call is the compile time.
                search = jax.jit(nb.make_search(grid, capacity, cell_cap, "cubical"))
                first, mean, best = timed(lambda: search(x, x, a), args.repeats)
                out = search(x, x, a)
                assert not bool(out.overflow), "benchmark lists overflowed"
                tr = nb.build_transpose(out, x.shape[0])
                _, t_mean, _ = timed(lambda: nb.transpose(out, x.shape[0], tr.capacity),
                                     args.repeats)
                exact = ""
                if ref is not None:
                    idx, mask = np.asarray(out.idx), np.asarray(out.mask)
                    exact = str(all(np.array_equal(idx[n][mask[n]], r)
                                    for n, r in enumerate(ref)))
                print(f"{x.shape[0]:>6} {np.dtype(dtype).name:>9} {capacity:>3} {cell_cap:>3} "
                      f"{first:>9.2f} {mean * 1e3:>8.2f} {best * 1e3:>8.2f} "
                      f"{t_mean * 1e3:>12.2f} {bf_time:>13} {exact:>5}", flush=True)
    print("K: row capacity (the larger one is build_neighbors' choice); C: cell capacity; "
          "compile s: first call incl. compilation; transpose: jitted transpose of the lists.")


if __name__ == "__main__":
    main()
