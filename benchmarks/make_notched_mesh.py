"""Write the hexahedral mesh of the ``notched_tension`` scene (spg_jax/scenes/notched_tension_mesh.vtu).

    python benchmarks/make_notched_mesh.py [--out PATH] [--spacing 0.5e-3]

A box lattice (``particles.box_mesh``) of a bar 10.5 x 4 x 1 mm (x along the pull, 21 x 8 x 2
cells of 0.5 mm) with the cells of a single-edge U-notch removed: three cells wide
(x in [4.5, 6.0] mm, centred at mid-length x = 5.25 mm), cut from the face y = 0 to the depth
1.5 mm (a / W = 0.375). The nodes left without a cell (the two node columns inside the notch)
are dropped, so the notch flanks are three spacings apart, farther than the support half-width
DX h = 0.8 mm of the scene: no particle interacts across the notch, which is a true free surface
for SPG (a notch one cell wide would leave its flanks inside each other's supports: no notch).

Why three cells and 21 along the bar: the bar and the notch are then mirror-symmetric about a
plane *between* two lattice planes (x = 5.25 mm), and the crack runs there, cutting the bonds
between the node planes x = 5.0 and 5.5 mm. With the symmetry plane *on* a lattice plane (a
two-cell notch in a 20-cell bar) the bonds on both sides of the mid-plane nodes break together
and the crack sheds the whole mid-plane column as loose particles (measured: 24 of them).

The points are in metres; the file is written as ASCII VTU (meshio warns that ASCII is meant for
debugging) so that it is reproducible byte for byte and readable in a diff.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import meshio
import numpy as np

from spg_jax.particles import box_mesh

LENGTH, WIDTH, THICKNESS = 10.5e-3, 4.0e-3, 1.0e-3  # m: x (pull), y (notch depth direction), z
SPACING = 0.5e-3  # m
NOTCH_WIDTH, NOTCH_DEPTH = 1.5e-3, 1.5e-3  # m: along x (three cells), along y from y = 0
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "spg_jax" / "scenes" / "notched_tension_mesh.vtu"


def notched_bar(spacing: float = SPACING):
    """(points [P, 3] m, hexahedra [E, 8]) of the notched bar, unused nodes removed."""
    points, cells = box_mesh([0.0, 0.0, 0.0], [LENGTH, WIDTH, THICKNESS], spacing)
    hexes = cells["hexahedron"]
    centre = points[hexes].mean(axis=1)
    x0 = 0.5 * (LENGTH - NOTCH_WIDTH)
    in_notch = (centre[:, 0] > x0) & (centre[:, 0] < x0 + NOTCH_WIDTH) & (centre[:, 1] < NOTCH_DEPTH)
    hexes = hexes[~in_notch]
    used = np.unique(hexes)
    renumber = np.full(points.shape[0], -1, np.int64)
    renumber[used] = np.arange(used.size)
    return points[used], renumber[hexes]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--spacing", type=float, default=SPACING, help="lattice spacing (m)")
    args = ap.parse_args(argv)
    points, hexes = notched_bar(args.spacing)
    meshio.write(args.out, meshio.Mesh(points, [("hexahedron", hexes)]), binary=False)
    print(f"wrote {args.out}: {points.shape[0]} nodes, {hexes.shape[0]} hexahedra (spacing {args.spacing:g} m)")


if __name__ == "__main__":
    main()
