"""Write the LS-DYNA keyword decks of this folder from spg-jax's built-in scenes.

    python decks/make_decks.py [--preset quick] [--out decks]

``taylor_bar.k`` (with its mesh in ``taylor_bar_mesh.k``, read by ``*INCLUDE``): the built-in
``taylor_bar`` scene as an LS-DYNA user would write it, in the unit system mm, ms, kg (kN, GPa;
declared by ``*CONTROL_UNITS``): the scene's O-grid hexahedra as ``*NODE`` / ``*ELEMENT_SOLID``,
``*SECTION_SOLID_SPG`` (ELFORM 47, the scene's support, KERNEL 0 with LS-DYNA's SMSTEP),
``*MAT_JOHNSON_COOK`` with ``*EOS_LINEAR_POLYNOMIAL`` (bulk modulus C1), the impact velocity by
``*INITIAL_VELOCITY_GENERATION``, the rigid wall by ``*RIGIDWALL_PLANAR``, the impact-face
roller by ``*BOUNDARY_SPC_SET``. Cards are comma-separated (LS-DYNA's free format), so every
number keeps its full double precision, except the node list of ``*SET_NODE_LIST`` (fixed
10-column fields: ansys-dyna-core 0.12 drops fields of comma-separated list lines).

What a deck cannot say, and the scene does: spg-jax's ``spg.total_lagrangian`` (the deck runs
LS-DYNA's updated-Lagrangian kernel, KERNEL 0) and ``geometry.curved_volume`` (the deck's nodal
volumes are those of its hexahedra). ``spg-jax run decks/taylor_bar.k`` is therefore the scene
run with ``--set spg.total_lagrangian=false geometry.curved_volume=false``; the tests compare
the two.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MM, MS, KG = 1e-3, 1e-3, 1.0           # the decks' units in SI
GPA = KG / (MM * MS ** 2)              # their stress unit (1e9 Pa)


def _row(*values) -> str:
    return ",".join(repr(float(v)) if isinstance(v, float) else str(v) for v in values)


def taylor_bar(preset: str, out: Path) -> list:
    from spg_jax.particles import cylinder_mesh
    from spg_jax.scene import load_scene

    s = load_scene("taylor_bar", preset=preset or None)
    g, m, spg = s["geometry"], s["material"], s["spg"]
    points, cells = cylinder_mesh(g["radius"], g["length"], g["spacing"], g["axis"], g["base"])
    hexes = cells["hexahedron"]
    mesh = ["*KEYWORD", "$ nodes (mm) and solid elements of the Taylor bar, written by make_decks.py", "*NODE"]
    mesh += [_row(i + 1, *(float(c) for c in p / MM)) for i, p in enumerate(points)]
    mesh += ["*ELEMENT_SOLID"]
    mesh += [_row(e + 1, 1, *(int(n) + 1 for n in h)) for e, h in enumerate(hexes)]
    face = np.flatnonzero(np.abs(points[:, 2] - g["base"][2]) <= 1e-9 * g["length"]) + 1
    # fixed format (8 fields of 10 columns): the keyword reader misreads comma-separated node lists
    mesh += ["*SET_NODE_LIST", "$ the impact face (z = 0)", f"{1:10d}"]
    mesh += ["".join(f"{n:10d}" for n in face[i:i + 8]) for i in range(0, face.size, 8)]
    mesh += ["*END", ""]

    e, nu = m["E"], m["nu"]
    shear, bulk = e / (2.0 * (1.0 + nu)), e / (3.0 * (1.0 - 2.0 * nu))
    v = s["initial"]["velocity"]
    end = s["time"]["end_time"]
    frames = s["output"]["frames"]
    deck = [
        "*KEYWORD",
        "*TITLE",
        f"Taylor bar (spg-jax taylor_bar scene, preset {preset or 'default'}), units mm ms kg",
        "*CONTROL_UNITS",
        "mm,ms,kg,k",
        "*CONTROL_TERMINATION",
        _row(end / MS),
        "*CONTROL_TIMESTEP",
        _row(0.0, s["time"]["safety"]),
        "*DATABASE_BINARY_D3PLOT",
        _row(end / MS / frames),
        "*INCLUDE",
        "taylor_bar_mesh.k",
        "*PART",
        "copper bar",
        "1,1,1,1",
        "*SECTION_SOLID_SPG",
        "$ secid, elform",
        "1,47",
        "$ dx, dy, dz, ispline, kernel, unused, smstep",
        _row(spg["DX"], spg["DY"], spg["DZ"], spg["ISPLINE"], 0, 0, spg["SMSTEP"]),
        "$ idam, fs (blank: no failure), stretch",
        _row(1),
        "*MAT_JOHNSON_COOK",
        "$ mid, ro (kg/mm3), g (GPa), e, pr",
        _row(1, m["density"] * MM ** 3 / KG, shear / GPA),
        "$ a, b, n, c, m, tm, tr, epso (1/ms)",
        _row(m["A"] / GPA, m["B"] / GPA, m["n"], m["C"], m["m"], m["T_melt"], m["T_room"], m["eps_dot0"] * MS),
        "$ cp (mm2/(ms2 K) = J/(kg K)), pc, spall, it",
        _row(m["cp"], 0.0, 2.0, 1 if m["return_mapping"] == "newton" else 0),
        "",
        "*EOS_LINEAR_POLYNOMIAL",
        "$ eosid, c0, c1 (bulk modulus, GPa)",
        _row(1, 0.0, bulk / GPA),
        "*INITIAL_VELOCITY_GENERATION",
        "$ id (part), styp (2: part), omega, vx, vy, vz (mm/ms = m/s)",
        _row(1, 2, 0.0, *(float(c) * MS / MM for c in v)),
        "0.0,0.0,0.0,0.0,0.0,0.0",
        "*RIGIDWALL_PLANAR",
        "$ nsid (0: all nodes)",
        "0",
        "$ xt, yt, zt, xh, yh, zh, fric",
        _row(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
        "*BOUNDARY_SPC_SET",
        "$ the impact-face roller: z held, free radial sliding",
        "1,0,0,0,1,0,0,0",
        "*END",
        "",
    ]
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "taylor_bar.k", out / "taylor_bar_mesh.k"]
    paths[0].write_text("\n".join(deck))
    paths[1].write_text("\n".join(mesh))
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="quick", help="the scene preset the decks are written at ('' for none)")
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args(argv)
    for p in taylor_bar(args.preset, Path(args.out)):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
