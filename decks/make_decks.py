"""Write the LS-DYNA keyword decks of this folder from spg-jax's built-in scenes.

    python decks/make_decks.py [--preset quick_uniform] [--out decks]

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
# The drilling deck's speed-up of the process (the scene's time.time_scale is 1600). A triangle
# tool is no surface of revolution: spinning, its facets sweep at the rim speed, which must stay
# below a particle spacing per step for the contact to see every particle (spg-jax refuses the
# run otherwise): at the quick_uniform preset's step (1.2 us) and spacing that allows about 300 x.
DRILLING_SPEEDUP = 100.0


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


def revolved_tool_tets(profile, n_theta: int = 24, n_radial: int = 3):
    """Tetrahedra of a solid of revolution about +z: profile [(z, R(z))] from the tip (R = 0)
    upwards; a structured (radius fraction, angle, z) grid of hexahedra cut into six
    tetrahedra each (Freudenthal: conforming across the grid), coincident nodes merged (the
    axis, the tip) and the collapsed tetrahedra dropped. Returns (points [P, 3], tets [E, 4])
    positively oriented."""
    z = np.array([p[0] for p in profile], float)
    radius = np.array([p[1] for p in profile], float)
    keys, points = {}, []

    def node(i, j, k):
        r = radius[k] * i / n_radial
        key = (0, 0, k) if r == 0.0 else (i, j % n_theta, k)
        if key not in keys:
            keys[key] = len(points)
            t = 2.0 * np.pi * (j % n_theta) / n_theta
            points.append((r * np.cos(t), r * np.sin(t), z[k]))
        return keys[key]

    kuhn = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))
    tets = []
    for k in range(len(z) - 1):
        for i in range(n_radial):
            for j in range(n_theta):
                corner = [node(i + a, j + b, k + c) for c in (0, 1) for b in (0, 1) for a in (0, 1)]
                for t in kuhn:
                    tet = [corner[q] for q in t]
                    if len(set(tet)) == 4:
                        tets.append(tet)
    pts = np.asarray(points)
    tets = np.asarray(tets)
    vol = np.linalg.det(pts[tets[:, 1:]] - pts[tets[:, :1]]) / 6.0
    keep = np.abs(vol) > 1e-12 * np.ptp(pts, axis=0).max() ** 3
    tets, vol = tets[keep], vol[keep]
    flip = vol < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2].copy(), tets[flip, 1].copy()
    return pts, tets


def drilling(preset: str, out: Path) -> list:
    """``drilling.k`` (mesh in ``drilling_mesh.k``): the built-in ``drilling`` scene's disk as
    SPG hexahedra clamped at its rim (``*BOUNDARY_SPC_SET``), and a rigid tool (``*MAT_RIGID``)
    meshed with tetrahedra: a 90-degree cone to the scene tool's cylinder diameter and the
    cylinder above it, spun and fed by ``*BOUNDARY_PRESCRIBED_MOTION_RIGID`` at the scene's
    rpm and feed sped up ``DRILLING_SPEEDUP`` times (a deck has no time scaling: the process is
    written sped up), friction by ``*CONTACT_AUTOMATIC_NODES_TO_SURFACE``. Units mm, ms, kg."""
    from spg_jax.particles import cylinder_mesh
    from spg_jax.scene import load_scene

    s = load_scene("drilling", preset=preset or None)
    g, m, spg, t, tool = s["geometry"], s["material"], s["spg"], s["time"], s["tool"]
    scale = DRILLING_SPEEDUP
    points, cells = cylinder_mesh(g["radius"], g["length"], g["spacing"], g["axis"], g["base"],
                                  axis_node=g["axis_node"])
    hexes = cells["hexahedron"]
    half = tool["cylinder_diameter"] / 2.0
    cone = half  # 90-degree tip: the cone's height is its radius
    tip_z = tool["origin"][2]
    profile = [(tip_z + cone * f, cone * f) for f in (0.0, 0.25, 0.5, 0.75, 1.0)]
    profile += [(tip_z + cone + h, half) for h in (1.5e-3, 3.0e-3, 4.5e-3)]
    tool_pts, tets = revolved_tool_tets(profile)
    n_disk = points.shape[0]
    rim = np.flatnonzero(np.hypot(points[:, 0], points[:, 1]) >= g["radius"] * (1.0 - 1e-9)) + 1
    mesh = ["*KEYWORD", "$ the drilling disk (SPG, part 1) and the tool (rigid, part 2), mm, written by make_decks.py",
            "*NODE"]
    mesh += [_row(i + 1, *(float(c) for c in p / MM)) for i, p in enumerate(points)]
    mesh += [_row(n_disk + i + 1, *(float(c) for c in p / MM)) for i, p in enumerate(tool_pts)]
    mesh += ["*ELEMENT_SOLID"]
    mesh += [_row(e + 1, 1, *(int(n) + 1 for n in h)) for e, h in enumerate(hexes)]
    mesh += [_row(len(hexes) + e + 1, 2, *(int(n) + n_disk + 1 for n in (*tt, tt[3], tt[3], tt[3], tt[3])))
             for e, tt in enumerate(tets)]
    mesh += ["*SET_NODE_LIST", "$ the clamped rim", f"{1:10d}"]
    mesh += ["".join(f"{n:10d}" for n in rim[i:i + 8]) for i in range(0, rim.size, 8)]
    mesh += ["*END", ""]

    e, nu = m["E"], m["nu"]
    shear, bulk = e / (2.0 * (1.0 + nu)), e / (3.0 * (1.0 - 2.0 * nu))
    end = t["end_time"] / scale                                   # s of model time
    feed = tool["feed"] * scale                                   # m/s
    omega = tool["rpm"] * scale * 2.0 * np.pi / 60.0              # rad/s
    deck = [
        "*KEYWORD", "*TITLE",
        f"friction drilling (spg-jax drilling scene, preset {preset or 'default'}, sped up {scale:g} x), "
        f"units mm ms kg",
        "*CONTROL_UNITS", "mm,ms,kg,k",
        "*CONTROL_TERMINATION", _row(end / MS),
        "*CONTROL_TIMESTEP", "$ dtinit, tssfac, isdo, tslimt, dt2ms (< 0: mass added where the step is below "
                             "tssfac x |dt2ms|)",
        _row(0.0, t["safety"], 0, 0.0, -t["mass_scaling_dt"] / t["safety"] / MS),
        "*DATABASE_BINARY_D3PLOT", _row(end / MS / s["output"]["frames"]),
        "*INCLUDE", "drilling_mesh.k",
        "*PART", "AISI 304 sheet", "1,1,1,1",
        "*PART", "tool", "2,2,2",
        "*SECTION_SOLID_SPG", "1,47",
        "$ dx, dy, dz, ispline, kernel, unused, smstep",
        _row(spg["DX"], spg["DY"], spg["DZ"], spg["ISPLINE"], spg["KERNEL"], 0, spg["SMSTEP"]),
        "$ idam, fs, stretch", _row(spg["IDAM"], spg["FS"], spg["STRETCH"]),
        "*SECTION_SOLID", "2,1",
        "*MAT_JOHNSON_COOK", "$ mid, ro (kg/mm3), g (GPa)", _row(1, m["density"] * MM ** 3 / KG, shear / GPA),
        "$ a, b, n, c, m, tm, tr, epso (1/ms)",
        _row(m["A"] / GPA, m["B"] / GPA, m["n"], m["C"], m["m"], m["T_melt"], m["T_room"], m["eps_dot0"] * MS),
        "$ cp, pc, spall, it", _row(m["cp"], 0.0, 2.0, 1 if m["return_mapping"] == "newton" else 0), "",
        "*EOS_LINEAR_POLYNOMIAL", "$ eosid, c0, c1 (bulk modulus, GPa)", _row(1, 0.0, bulk / GPA),
        "*MAT_RIGID", "$ mid, ro, e (GPa), pr", _row(2, 7.85e-6, 210.0, 0.3),
        "*BOUNDARY_SPC_SET", "$ the clamped rim", "1,0,1,1,1,0,0,0",
        "*BOUNDARY_PRESCRIBED_MOTION_RIGID", "$ pid, dof (3: z), vad (0: velocity), lcid, sf (mm/ms)",
        _row(2, 3, 0, 1, -feed * MS / MM),
        "*BOUNDARY_PRESCRIBED_MOTION_RIGID", "$ pid, dof (7: rotation about z), vad, lcid, sf (rad/ms)",
        _row(2, 7, 0, 1, omega * MS),
        "*DEFINE_CURVE", "1", "0.0,1.0", _row(10.0 * end / MS, 1.0),
        "*CONTACT_AUTOMATIC_NODES_TO_SURFACE", "$ ssid, msid, sstyp, mstyp (part 1 on part 2)", "1,2,3,3",
        "$ fs, fd, dc", _row(tool["FS"], tool["FD"], tool["DC"] * MM / MS), "",
        "*END", "",
    ]
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "drilling.k", out / "drilling_mesh.k"]
    paths[0].write_text("\n".join(deck))
    paths[1].write_text("\n".join(mesh))
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="quick_uniform", help="the scene preset the decks are written at ('' for none)")
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args(argv)
    for p in taylor_bar(args.preset, Path(args.out)) + drilling(args.preset, Path(args.out)):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
