"""What importing a large LS-DYNA deck costs: a generated deck of a block of hexahedra (every
seventh a degenerate tetrahedron, LS-DYNA's form with nodes 4-8 equal) with an SPG section, an
elastic material and a node set, read by ``spg-jax import`` (``keyword_deck.import_deck``) and
written as a scene (``write_scene``).

For each size it reports the wall time of the import (reading with ansys-dyna-core, the mapping,
the meshes) and of writing the scene, the fastest of ``--repeat`` rounds, and writes
``docs/data/deck_import.json``.

    python benchmarks/deck_import.py [--cells 10 20 40] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from spg_jax import keyword_deck
from spg_jax.output import device_description
from spg_jax.particles import box_mesh

OUT = Path(__file__).resolve().parents[1] / "docs" / "data" / "deck_import.json"


def write_deck(path: Path, cells: int) -> int:
    """A cube of cells^3 hexahedra, 1 mm cells (mm-ms-kg); returns the element count."""
    pts, mesh = box_mesh([0.0, 0.0, 0.0], [float(cells)] * 3, 1.0)
    conn = mesh["hexahedron"] + 1
    conn[::7, 4:] = conn[::7, [3]]  # degenerate tetrahedra
    lines = ["*KEYWORD", "*CONTROL_UNITS", "mm,ms,kg,k", "*CONTROL_TERMINATION", "0.001", "*NODE"]
    lines += [f"{i + 1},{float(x)!r},{float(y)!r},{float(z)!r}" for i, (x, y, z) in enumerate(pts)]
    lines += ["*ELEMENT_SOLID"] + [",".join(map(str, [e + 1, 1, *row])) for e, row in enumerate(conn)]
    base = np.flatnonzero(pts[:, 2] == 0.0) + 1
    lines += ["*SET_NODE_LIST", f"{1:10d}"] + ["".join(f"{n:10d}" for n in base[i:i + 8]) for i in range(0, base.size, 8)]
    lines += ["*BOUNDARY_SPC_SET", "1,0,1,1,1", "*PART", "block", "1,1,1", "*SECTION_SOLID_SPG", "1,47",
              "1.6,1.6,1.6", "*MAT_ELASTIC", "1,7.8e-6,200.0,0.3", "*END", ""]
    path.write_text("\n".join(lines))
    return int(conn.shape[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[10, 20, 40], help="cells along each edge of the block")
    ap.add_argument("--repeat", type=int, default=3, help="timed rounds (the fastest is reported)")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cells in args.cells:
            deck = Path(tmp) / f"block{cells}.k"
            elements = write_deck(deck, cells)
            read, write = [], []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                imported = keyword_deck.import_deck(deck)
                t1 = time.perf_counter()
                keyword_deck.write_scene(imported, Path(tmp) / f"block{cells}.toml")
                read.append(t1 - t0)
                write.append(time.perf_counter() - t1)
            tets = len(imported.mesh.cells_dict.get("tetra", []))
            rows.append({"cells": cells, "elements": elements, "tetrahedra": tets, "nodes": int((cells + 1) ** 3),
                         "import_s": min(read), "write_s": min(write)})
            print(f"{elements:>8} elements ({tets} tetrahedra): import {min(read):7.2f} s, write {min(write):6.2f} s")
    OUT.write_text(json.dumps({"device": device_description(), "precision": "host (NumPy float64)", "rounds": args.repeat,
                               "note": "fastest of the rounds; this 2-core CPU, otherwise idle", "rows": rows},
                              indent=2) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
