"""Friction drilling with heat against the isothermal run, and the heat's time-scaling check.

Runs the built-in ``drilling`` scene over the whole 6 mm plunge (``VARIANTS``: the ``quick_uniform``
preset, ``quick_thermal``, ``quick_thermal`` at time_scale 800 instead of 1600 and without
its friction limit, and ``paper_thermal``), each as
``spg-jax run`` in a subprocess (its whole-command wall time measured) into ``--out``/NAME. A
folder that holds a completed run of the same resolved scene is reused, any other run again.
Writes ``docs/data/drilling_heat.json`` (the summaries: filtered peaks and means of thrust and
torque, the peak temperatures, the heat by source, cost; the curves every 0.05 mm of travel)
and ``docs/figures/drilling_heat.png`` (thrust, torque and the entry face's peak temperature
against travel), and prints the comparison as markdown.

    python benchmarks/drilling_heat.py [--only quick_uniform quick_thermal ...] [--out runs/heat] [--report-only]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from spg_jax.output import device_description, plot_panels
from spg_jax.scene import load_scene

from drilling_grading import CURVE_STEP_MM, holds_run_of, read_run, run_drilling

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data" / "drilling_heat.json"
FIGURE = ROOT / "docs" / "figures" / "drilling_heat.png"
# name: (preset, overrides)
VARIANTS = {
    "quick_uniform": ("quick_uniform", {}),
    "quick_thermal": ("quick_thermal", {}),
    "quick_thermal_s800": ("quick_thermal", {"time.time_scale": 800.0}),
    "quick_thermal_no_limit": ("quick_thermal", {"tool.VC": 0.0}),
    "paper_thermal": ("paper_thermal", {}),
}
MEASURES = ("peak_thrust_filtered_N", "mean_thrust_filtered_N", "peak_torque_filtered_Nm", "mean_torque_filtered_Nm")
HEAT = ("max_temperature_K", "surface_max_temperature_K", "heat_J", "plastic_heat_J", "friction_heat_J",
        "boundary_heat_J")
CURVES = {"thrust_filtered_N": 2, "torque_filtered_Nm": 5, "surface_max_temperature_K": 2, "max_temperature_K": 2,
          "heat_J": 3, "friction_work_J": 3}
TEST_SURFACE_PEAK_C = 569.0  # the test's upper-side temperature at the contact zone (docs/drilling.md)


def resolved(name: str) -> dict:
    preset, overrides = VARIANTS[name]
    return {k: v for k, v in load_scene("drilling", overrides, preset).items() if k != "preset"}


def is_current(run_dir: Path, name: str) -> bool:
    """A completed run of exactly this variant's resolved scene is in run_dir."""
    return holds_run_of(run_dir, resolved(name))


def run_variant(name: str, root: Path) -> None:
    preset, overrides = VARIANTS[name]
    run_drilling(root / name, ["--preset", preset], overrides)


def collect(name: str, run_dir: Path) -> dict:
    s, timing, hist, travel_mm, grid = read_run(run_dir)
    curves = {"travel_mm": grid.round(4).tolist()}
    for column, digits in CURVES.items():
        if column in hist:
            curves[column] = np.interp(grid, travel_mm, hist[column]).round(digits).tolist()
    return {
        "preset": VARIANTS[name][0], "overrides": VARIANTS[name][1], "particles": s["n_particles"],
        "steps": s["n_steps"], "command_wall_s": timing.get("command_wall_s"),
        "load_at_end": timing.get("load_average_1_5_15_min_at_end"), "time_loop_s": s["wall_s"],
        "particle_steps_per_s": s["particle_steps_per_s"], "kinetic_to_internal_max": s["kinetic_to_internal_max"],
        "energy_error": s["energy_error"], "friction_work_J": s.get("friction_work_J"),
        "tool_work_J": s.get("tool_work_J"), **{k: s[k] for k in MEASURES}, **{k: s[k] for k in HEAT if k in s},
        "curves": curves,
    }


def at_travel(result: dict, column: str, travel_mm: float) -> float:
    c = result["curves"]
    return float(np.interp(travel_mm, c["travel_mm"], c[column]))


def report(results: dict) -> list[str]:
    """Markdown lines: the table of every run, the changes heat makes, the time-scaling check."""
    c = lambda k: k - 273.15
    lines = ["| run | steps | command s | peak thrust N | mean thrust N | peak torque N m | mean torque N m "
             "| peak T °C (entry face) | peak T °C (anywhere) | friction heat J | plastic heat J | to the clamp J |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in results.items():
        hot = "surface_max_temperature_K" in r
        lines.append(
            f"| `{name}` | {r['steps']:,} | {'–' if r['command_wall_s'] is None else format(r['command_wall_s'], '.0f')} | "
            f"{r['peak_thrust_filtered_N']:.0f} | "
            f"{r['mean_thrust_filtered_N']:.0f} | {r['peak_torque_filtered_Nm']:.3f} | {r['mean_torque_filtered_Nm']:.3f} | "
            + (f"{c(r['surface_max_temperature_K']):.0f} | {c(r['max_temperature_K']):.0f} | {r['friction_heat_J']:.0f} | "
               f"{r['plastic_heat_J']:.0f} | {r['boundary_heat_J']:.1f} |" if hot else "– | – | – | – | – |"))
    if "quick_uniform" in results and "quick_thermal" in results:
        base, hot = results["quick_uniform"], results["quick_thermal"]
        lines += ["", "Heat against the isothermal run: " + ", ".join(
            f"{k.replace('_filtered_Nm', '').replace('_filtered_N', '').replace('_', ' ')} {hot[k] / base[k] - 1:+.1%}"
            for k in MEASURES) + f"; the entry face peaks at {c(hot['surface_max_temperature_K']):.0f} °C (the test: "
            f"{TEST_SURFACE_PEAK_C:.0f} °C)."]
    if "quick_thermal" in results and "quick_thermal_s800" in results:
        a, b = results["quick_thermal"], results["quick_thermal_s800"]
        end = min(a["curves"]["travel_mm"][-1], b["curves"]["travel_mm"][-1])
        points = [t for t in (1.0, 2.0, 4.0, end) if t <= end]
        lines += ["", "Time scaling of the heat, time_scale 800 against 1600, at a travel:", "",
                  "| travel mm | heat held J | friction work J | entry-face peak °C |", "|---:|---:|---:|---:|"]
        pair = lambda col, t, f: f"{f(at_travel(b, col, t)):.0f} / {f(at_travel(a, col, t)):.0f}"
        for t in points:
            lines.append(f"| {t:.1f} | {pair('heat_J', t, float)} | {pair('friction_work_J', t, float)} | "
                         f"{pair('surface_max_temperature_K', t, c)} |")
    return lines


def figure(results: dict) -> None:
    end = min(r["curves"]["travel_mm"][-1] for r in results.values())
    grid = np.arange(0.0, end + 1e-9, CURVE_STEP_MM)
    def series(column, shift=0.0, isothermal=None):
        """Every run's curve on the grid; a run without the column (the isothermal one) at
        ``isothermal`` when given, so that each run keeps its colour in every panel."""
        out = {}
        for name, r in results.items():
            if column in r["curves"]:
                out[name] = np.interp(grid, r["curves"]["travel_mm"], r["curves"][column]) + shift
            elif isothermal is not None:
                out[name] = np.full(grid.shape, isothermal)
        return out

    plot_panels(FIGURE, grid, [
        {"series": series("thrust_filtered_N"), "ylabel": "thrust [N]"},
        {"series": series("torque_filtered_Nm"), "ylabel": "torque [N m]"},
        {"series": series("surface_max_temperature_K", shift=-273.15, isothermal=20.0),
         "ylabel": "entry face peak [°C]"},
    ], xlabel="tool travel [mm]", title="drilling: heat against isothermal (0.5 mm; paper_thermal 0.2 mm where the tool works)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=list(VARIANTS), help="run only these variants")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "heat", help="folder of the run folders")
    ap.add_argument("--report-only", action="store_true", help="use the runs there, run nothing")
    args = ap.parse_args(argv)
    names = args.only or list(VARIANTS)
    if not args.report_only:
        for name in names:
            if not is_current(args.out / name, name):
                run_variant(name, args.out)
    results = {}
    if DATA.exists():  # keep the variants not rerun now
        results = {k: v for k, v in json.loads(DATA.read_text()).get("runs", {}).items() if k in VARIANTS}
    for name in names:
        if is_current(args.out / name, name):
            results[name] = collect(name, args.out / name)
    results = {k: results[k] for k in VARIANTS if k in results}
    DATA.parent.mkdir(parents=True, exist_ok=True)
    DATA.write_text(json.dumps({"machine": device_description(), "precision": "f64",
                                "date": time.strftime("%Y-%m-%d"), "runs": results}, indent=1) + "\n")
    if results:
        figure(results)
    print("\n".join(report(results)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
