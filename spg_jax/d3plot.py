"""LS-PrePost's d3plot of a run's frames, written with lasso-python (``pip install
"spg-jax[lsdyna]"``), as ``output.d3plot = true`` asks.

The particles are drawn as the solid elements of the mesh they came from (as LS-DYNA draws SPG
parts): hexahedra, and tetrahedra as hexahedra with nodes 4-8 equal. Per state (one per VTU
frame, at the frame's physical time): nodal current coordinates (d3plot's "displacement"
array holds them, LS-DYNA's convention) and velocities, and per element the mean over its
nodes of the particles' stress and effective plastic strain. Units are the run's: m, s, kg, N,
Pa (d3plot stores no units; LS-PrePost shows the numbers as they are). The file is rewritten
after every frame, so a stopped run keeps one up to its last frame; values are single
precision, as in LS-DYNA's d3plot. lasso writes a family of files: ``d3plot`` (geometry) and
``d3plot01`` (the states); LS-PrePost opens ``d3plot``.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["D3plotWriter", "require_library", "D3PLOT_NAME"]

D3PLOT_NAME = "d3plot"
_VOIGT = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))  # LS-DYNA's solid stress order xx yy zz xy yz zx


def require_library():
    """The lasso-python D3plot and ArrayType, or ImportError naming the extra."""
    try:
        from lasso.dyna import ArrayType, D3plot
    except ImportError:
        raise ImportError("output.d3plot needs lasso-python: pip install \"spg-jax[lsdyna]\"") from None
    return D3plot, ArrayType


def _solid_nodes(cells) -> np.ndarray:
    """[E, 8] node indexes of d3plot solids: hexahedra as they are, tetrahedra n1 n2 n3 n4 n4 n4 n4 n4."""
    blocks = []
    if "hexahedron" in cells:
        blocks.append(np.asarray(cells["hexahedron"], np.int64))
    if "tetra" in cells:
        t = np.asarray(cells["tetra"], np.int64)
        blocks.append(np.concatenate([t, np.repeat(t[:, 3:4], 4, axis=1)], axis=1))
    if not blocks:
        raise ValueError("d3plot: the particles carry no mesh cells to draw as solid elements")
    return np.concatenate(blocks)


class D3plotWriter:
    """Collects frames (``add``: a VTU frame ``output.FrameWriter`` wrote) and rewrites
    ``out_dir/d3plot``. particles: the run's ``ParticleSet`` (reference positions, cells,
    part ids)."""

    def __init__(self, out_dir, particles):
        self.D3plot, self.A = require_library()
        self.path = Path(out_dir) / D3PLOT_NAME
        self.X = np.asarray(particles.X, float)
        self.solids = _solid_nodes(particles.cells)
        unique = np.unique(particles.part)
        first = np.asarray(particles.part)[self.solids[:, 0]]
        self.part_ids = unique
        self.part_index = np.searchsorted(unique, first)
        self.times, self.coords, self.velocity, self.stress, self.eps = [], [], [], [], []

    def _element_mean(self, nodal):
        """[N, ...] nodal values -> [E, ...] means over each element's 8 node slots (a
        tetrahedron's 4th node counts five times, as its degenerate hexahedron lists it)."""
        return nodal[self.solids].mean(axis=1)

    def add(self, time_s: float, vtu_path) -> Path:
        """Append the frame in ``vtu_path`` (at physical time ``time_s``, s) and rewrite the file."""
        import meshio

        mesh = meshio.read(vtu_path)
        data = mesh.point_data
        sigma = np.asarray(data["stress_Pa"], float).reshape(-1, 3, 3)
        self.times.append(float(time_s))
        self.coords.append(np.asarray(mesh.points, float))
        self.velocity.append(np.asarray(data["velocity_m_s"], float))
        self.stress.append(self._element_mean(np.stack([sigma[:, i, j] for i, j in _VOIGT], axis=1)))
        self.eps.append(self._element_mean(np.asarray(data["effective_plastic_strain"], float)))
        return self._write()

    def _write(self) -> Path:
        A = self.A
        d = self.D3plot()
        n, e = self.X.shape[0], self.solids.shape[0]
        d.arrays[A.node_coordinates] = self.X
        d.arrays[A.node_ids] = np.arange(1, n + 1)
        d.arrays[A.element_solid_node_indexes] = self.solids
        d.arrays[A.element_solid_ids] = np.arange(1, e + 1)
        d.arrays[A.element_solid_part_indexes] = self.part_index
        d.arrays[A.part_ids] = self.part_ids + 1  # LS-DYNA part ids start at 1
        d.arrays[A.global_timesteps] = np.asarray(self.times)
        d.arrays[A.node_displacement] = np.stack(self.coords)
        d.arrays[A.node_velocity] = np.stack(self.velocity)
        d.arrays[A.element_solid_stress] = np.stack(self.stress)[:, :, None, :]
        d.arrays[A.element_solid_effective_plastic_strain] = np.stack(self.eps)[:, :, None]
        # lasso writes a family (d3plot, d3plot01 with the states, ...): written apart, then moved
        tmp = self.path.with_name(f".{D3PLOT_NAME}.tmp")
        tmp.mkdir(exist_ok=True)
        for old in tmp.iterdir():
            old.unlink()
        d.write_d3plot(str(tmp / D3PLOT_NAME))
        written = sorted(tmp.iterdir())
        for stale in self.path.parent.glob(f"{D3PLOT_NAME}[0-9][0-9]*"):
            if not (tmp / stale.name).exists():
                stale.unlink()
        for f in written:
            os.replace(f, self.path.parent / f.name)
        tmp.rmdir()
        return self.path
