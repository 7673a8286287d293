"""Friction drilling with finite elements against SPG: element erosion (the paper's first finding)
and the paper's layout (an SPG core in a ring of elements).

Two studies of the built-in ``drilling`` scene, whole 6 mm plunges, each run as ``spg-jax run`` in
a subprocess into ``--out``/NAME (a folder that holds a completed run of the same resolved scene is
reused):

* ``erosion``: the SPG ``quick_uniform`` preset, ``fem_erosion`` (the disk as one-point hexahedra at the
  same spacing and scaling, deleted at an effective plastic strain of 0.4) and ``fem_erosion`` at
  0.7. Writes ``docs/data/drilling_erosion.json`` and ``docs/figures/drilling_erosion.png``.
* ``layout``: the whole-disk SPG presets ``quick_uniform`` and ``paper`` against the same discretizations
  with the cells beyond r = 3.5 mm as hexahedra sharing the nodes with the SPG core
  (``quick_uniform_layout``, ``paper_layout``). Writes ``docs/data/drilling_layout.json`` and
  ``docs/figures/drilling_layout.png``.

The JSON holds the summaries (filtered peaks and means of thrust and torque, the eroded elements
and mass (kg with the mass scaling, and as a fraction of the disk's), cost) and the curves every
0.05 mm of travel; the figure shows thrust, torque and eroded mass against travel; the comparison
is printed as markdown.

    python benchmarks/drilling_fem.py erosion|layout [--only NAME ...] [--out runs/fem] [--report-only]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from spg_jax.output import device_description, plot_panels
from spg_jax.scene import load_scene

from drilling_grading import holds_run_of, read_run, run_drilling

ROOT = Path(__file__).resolve().parents[1]
RING = {"geometry.fem_cells": {"cylinder": {"axis": "z", "center": [0.0, 0.0], "r_min": 3.5e-3}}}
# study: (its variants {name: (preset, overrides)}, the run its table is relative to, figure title)
STUDIES = {
    "erosion": ({"quick_uniform": ("quick_uniform", {}), "fem_erosion": ("fem_erosion", {}),
                 "fem_erosion_0.7": ("fem_erosion", {"fem.EFFEPS": 0.7})}, "quick_uniform",
                "friction drilling: SPG against finite elements with erosion (0.5 mm, S = 1600)"),
    "layout": ({"quick_uniform": ("quick_uniform", {}), "quick_uniform_layout": ("quick_uniform", RING), "paper": ("paper", {}),
                "paper_layout": ("paper", RING)}, None,
               "friction drilling: whole-disk SPG against an SPG core in elements (r > 3.5 mm)"),
}
MEASURES = ("peak_thrust_filtered_N", "mean_thrust_filtered_N", "peak_torque_filtered_Nm", "mean_torque_filtered_Nm")
CURVES = {"thrust_filtered_N": 2, "torque_filtered_Nm": 5, "eroded_fraction": 6, "eroded_elements": 0}


def resolved(variant: tuple) -> dict:
    preset, overrides = variant
    return {k: v for k, v in load_scene("drilling", overrides, preset).items() if k != "preset"}


def is_current(run_dir: Path, variant: tuple) -> bool:
    """A completed run of exactly this variant's resolved scene is in run_dir."""
    return holds_run_of(run_dir, resolved(variant))


def toml_literal(value) -> str:
    """A value as a TOML literal for ``--set`` (inline tables for dicts)."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_literal(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    return json.dumps(value)


def collect(variant: tuple, run_dir: Path) -> dict:
    s, timing, hist, travel_mm, grid = read_run(run_dir)
    mass = s["mass_kg"]
    hist = {**hist, "eroded_fraction": hist.get("eroded_mass_kg", np.zeros_like(travel_mm)) / mass}
    curves = {"travel_mm": grid.round(4).tolist()}
    for column, digits in CURVES.items():
        if column in hist:
            curves[column] = np.interp(grid, travel_mm, hist[column]).round(digits).tolist()
    out = {
        "preset": variant[0], "overrides": variant[1], "particles": s["n_particles"],
        "spg_particles": s.get("spg_particles", s["n_particles"]), "elements": s.get("elements", 0),
        "steps": s["n_steps"], "command_wall_s": timing.get("command_wall_s"),
        "load_at_end": timing.get("load_average_1_5_15_min_at_end"), "time_loop_s": s["wall_s"],
        "particle_steps_per_s": s["particle_steps_per_s"], "mass_scale": s["mass_scale"],
        "kinetic_to_internal_max": s["kinetic_to_internal_max"], "energy_error": s["energy_error"],
        "mass_kg": mass, **{k: s[k] for k in MEASURES}, "curves": curves,
    }
    if "eroded_mass_kg" in hist:
        out.update(eroded_elements=int(hist["eroded_elements"][-1]), eroded_mass_kg=float(hist["eroded_mass_kg"][-1]),
                   eroded_mass_fraction=float(hist["eroded_mass_kg"][-1]) / mass)
    return out


def report(results: dict, base_name: str | None) -> str:
    """The markdown table; means relative to base_name's run, or in the layout study each
    NAME_layout relative to NAME."""
    lines = ["| run | particles / nodes | steps | time loop (s) | peak thrust (N) | mean thrust (N) | peak torque (N m) "
             "| mean torque (N m) | eroded elements | eroded mass |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        base = results.get(base_name or name.removesuffix("_layout"))
        rel = "" if base is None or base is r else " ({:+.1%})".format(r["mean_thrust_filtered_N"] / base["mean_thrust_filtered_N"] - 1)
        eroded = (f"{r['eroded_elements']:,}", f"{r['eroded_mass_fraction']:.1%}") if "eroded_elements" in r else ("–", "–")
        lines.append(f"| `{name}` | {r['particles']:,} | {r['steps']:,} | {r['time_loop_s']:.0f} | "
                     f"{r['peak_thrust_filtered_N']:.0f} | {r['mean_thrust_filtered_N']:.0f}{rel} | "
                     f"{r['peak_torque_filtered_Nm']:.3f} | {r['mean_torque_filtered_Nm']:.3f} | {eroded[0]} | {eroded[1]} |")
    return "\n".join(lines)


def figure(results: dict, path: Path, title: str) -> None:
    """Thrust, torque and eroded mass against travel, every run on the shortest run's grid."""
    size = min(len(r["curves"]["travel_mm"]) for r in results.values())
    x = np.asarray(next(iter(results.values()))["curves"]["travel_mm"][:size])
    panels = []
    for ylabel, column, scale in [("thrust, filtered (N)", "thrust_filtered_N", 1.0),
                                  ("torque, filtered (N m)", "torque_filtered_Nm", 1.0),
                                  ("eroded mass (% of the disk's)", "eroded_fraction", 100.0)]:
        series = {name: np.asarray(r["curves"][column][:size]) * scale for name, r in results.items()
                  if column in r["curves"]}
        if any(np.any(y != 0) for y in series.values()):
            panels.append({"series": series, "ylabel": ylabel})
    plot_panels(path, x, panels, xlabel="tool travel (mm)", title=title)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", choices=list(STUDIES))
    ap.add_argument("--only", nargs="*", help="run only these variants of the study")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "fem")
    ap.add_argument("--report-only", action="store_true", help="rewrite the table and figure from the JSON")
    args = ap.parse_args()
    variants, base_name, title = STUDIES[args.study]
    data_path = ROOT / "docs" / "data" / f"drilling_{args.study}.json"
    if args.report_only:
        data = json.loads(data_path.read_text())
    else:
        data = {"machine": device_description(), "precision": "f64", "runs": {}}
        if data_path.exists():
            data["runs"] = json.loads(data_path.read_text()).get("runs", {})
        for name in args.only or variants:
            run_dir = args.out / name
            if not is_current(run_dir, variants[name]):
                preset, overrides = variants[name]
                sets = [a for k, v in overrides.items() for a in ("--set", f"{k}={toml_literal(v)}")]
                run_drilling(run_dir, ["--preset", preset, *sets], {})
            data["runs"][name] = collect(variants[name], run_dir)
        data_path.write_text(json.dumps(data, indent=1) + "\n")
    results = {name: data["runs"][name] for name in variants if name in data["runs"]}
    figure(results, ROOT / "docs" / "figures" / f"drilling_{args.study}.png", title)
    print(report(results, base_name))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
