"""Graded resolution of the drilling disk against the uniform lattice, and what it costs.

Every variant is the built-in ``drilling`` scene over the whole 6 mm plunge with the quick
preset's scaling (time_scale 1600, SMSTEP 30, capacity headroom 1.25) and a mass-scaling step
proportional to the spacing (1.2 us x spacing / 0.5 mm, as ``drilling_resolution.py``), so that
only the discretization differs between the variants at one spacing. ``geometry.fine_radius``
= r_f > 0 keeps the spacing inside r_f and grows the in-plane spacing in proportion to r
outside (O-grid rings out to the clamped rim at 9 mm; the thickness keeps its layers).

Each variant runs as ``spg-jax run drilling --set ...`` in a subprocess (its whole-command wall
time is measured, set-up and compilation included) into ``--out``/NAME. A run whose folder holds
a completed run of the same resolved scene is reused; any other is run again, so the report never
rests on a stale run. The summaries (cost, the filtered peaks and means, their errors against the
uniform run at the same spacing and against the uniform 0.2 mm run) go to
``docs/data/drilling_grading.json``, with the filtered thrust and torque curves sampled every
0.05 mm of travel.

    python benchmarks/drilling_grading.py [--only u02 g35 ...] [--out runs/grading] [--report-only]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from spg_jax.output import device_description, plot_panels, read_history_csv
from spg_jax.scene import load_scene, scene_digest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data" / "drilling_grading.json"
REPORT = ROOT / "docs" / "drilling_grading.md"
QUICK_SPACING, QUICK_DT = 0.5e-3, 1.2e-6  # m, s: the quick_uniform preset's spacing and mass-scaling step
SCALING = {"time.time_scale": 1600.0, "spg.SMSTEP": 30, "spg.capacity_headroom": 1.25}
MEASURES = ("peak_thrust_filtered_N", "mean_thrust_filtered_N", "peak_torque_filtered_Nm", "mean_torque_filtered_Nm")
REFERENCE = "u02"  # the uniform 0.2 mm disk: the answer the graded runs must reproduce
CURVE_STEP_MM = 0.05  # travel between the stored curve samples (mm)


def variant(spacing: float, fine_radius: float = 0.0, mass_dt: float | None = None, time_scale: float | None = None) -> dict:
    """Scene overrides of one variant (on the scene without preset): spacing and fine_radius (m),
    mass_dt (s, default proportional to the spacing), time_scale (default the quick preset's)."""
    out = {"geometry.spacing": spacing, "geometry.fine_radius": fine_radius,
           "time.mass_scaling_dt": QUICK_DT * spacing / QUICK_SPACING if mass_dt is None else mass_dt, **SCALING}
    return out if time_scale is None else {**out, "time.time_scale": time_scale}


VARIANTS = {
    "u02": variant(0.2e-3),
    "g35": variant(0.2e-3, 3.5e-3),
    "g45": variant(0.2e-3, 4.5e-3),
    "g40": variant(0.2e-3, 4.0e-3),
    "g35s800": variant(0.2e-3, 3.5e-3, time_scale=800.0),
    "g35s3200": variant(0.2e-3, 3.5e-3, time_scale=3200.0),
    "u05": variant(0.5e-3),
    "q04g35": variant(0.4e-3, 3.5e-3, mass_dt=QUICK_DT),
    "q04g35s": variant(0.4e-3, 3.5e-3),
    "q04g30s": variant(0.4e-3, 3.0e-3),
}
SCALING_LADDER = ("g35s800", "g35", "g35s3200")  # one discretization at time_scale 800, 1600, 3200
SCALING_TOLERANCE = 0.01  # a scaling is accepted when every measure is within 1 % of the next slower one
KINETIC_LIMIT = 0.1  # and the kinetic energy stays below this share of the internal one (output.kinetic_warning)


def uniform_of(name: str) -> str | None:
    """The uniform variant with this variant's spacing and mass-scaling step (None if none)."""
    o = VARIANTS[name]
    same = lambda u: (VARIANTS[u]["geometry.fine_radius"] == 0.0 and
                      all(np.isclose(VARIANTS[u][k], o[k]) for k in ("geometry.spacing", "time.mass_scaling_dt")))
    return next((u for u in VARIANTS if same(u)), None)


def resolved(name: str) -> dict:
    """The variant's resolved scene without its preset table (which a run's scene.toml omits)."""
    return {k: v for k, v in load_scene("drilling", VARIANTS[name]).items() if k != "preset"}


def is_current(run_dir: Path, name: str) -> bool:
    """A completed run of exactly this variant's resolved scene is in run_dir."""
    return holds_run_of(run_dir, resolved(name))


def holds_run_of(run_dir: Path, scene: dict) -> bool:
    """Whether run_dir holds a completed run of exactly this resolved scene (without its preset
    table, which a run's scene.toml omits)."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        stored = load_scene(run_dir / "scene.toml")
    except (OSError, ValueError):
        return False
    stored = {k: v for k, v in stored.items() if k != "preset"}
    return summary.get("status") == "completed" and scene_digest(stored) == scene_digest(scene)


def run_drilling(run_dir: Path, options: list[str], overrides: dict) -> None:
    """``spg-jax run drilling OPTIONS --set KEY=VALUE ...`` (no frames) into run_dir, in a
    subprocess, recording its whole-command wall time and the load in run_dir/timing.json."""
    cmd = [sys.executable, "-m", "spg_jax", "run", "drilling", *options, "--out", str(run_dir), "--overwrite",
           "--no-frames", "--quiet"]
    for key, value in overrides.items():
        cmd += ["--set", f"{key}={value!r}"]
    print(" ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT)
    (run_dir / "timing.json").write_text(json.dumps({
        "command_wall_s": time.perf_counter() - t0, "returncode": proc.returncode,
        "load_average_1_5_15_min_at_end": os.getloadavg()}) + "\n")


def run_variant(name: str, root: Path) -> None:
    """Run the variant with the CLI (no frames), recording its whole-command wall time."""
    run_drilling(root / name, [], VARIANTS[name])


def read_run(run_dir: Path) -> tuple[dict, dict, dict, np.ndarray, np.ndarray]:
    """(summary, timing, history, travel in mm, the curves' travel grid in mm) of a run folder."""
    s = json.loads((run_dir / "summary.json").read_text())
    timing = json.loads((run_dir / "timing.json").read_text()) if (run_dir / "timing.json").exists() else {}
    hist = read_history_csv(run_dir / "history.csv")
    travel_mm = hist["tool_travel_m"] * 1e3
    return s, timing, hist, travel_mm, np.arange(0.0, travel_mm[-1] + 1e-9, CURVE_STEP_MM)


def collect(name: str, run_dir: Path) -> dict:
    s, timing, hist, travel_mm, grid = read_run(run_dir)
    return {
        "overrides": VARIANTS[name], "particles": s["n_particles"], "steps": s["n_steps"],
        "neighbor_capacity": s.get("neighbor_capacity"),
        "command_wall_s": timing.get("command_wall_s"), "load_at_end": timing.get("load_average_1_5_15_min_at_end"),
        "time_loop_s": s["wall_s"], "compile_s": s["compile_s"],
        "particle_steps_per_s": s["particle_steps_per_s"], "mass_scale": s["mass_scale"],
        "kinetic_to_internal_max": s["kinetic_to_internal_max"], "energy_error": s["energy_error"],
        **{k: s[k] for k in MEASURES},
        "curves": {"travel_mm": grid.round(4).tolist(),
                   "thrust_filtered_N": np.interp(grid, travel_mm, hist["thrust_filtered_N"]).round(2).tolist(),
                   "torque_filtered_Nm": np.interp(grid, travel_mm, hist["torque_filtered_Nm"]).round(5).tolist()},
    }


def errors(result: dict, base: dict | None) -> dict | None:
    return None if base is None else {k: result[k] / base[k] - 1.0 for k in MEASURES}


def cheapest_scaling(results: dict) -> tuple[str | None, list[str]]:
    """The largest time scale of ``SCALING_LADDER`` whose measures are all within
    ``SCALING_TOLERANCE`` of the next slower scaling's and whose kinetic energy stays below
    ``KINETIC_LIMIT`` of the internal energy; (its variant or None, markdown lines)."""
    lines = []
    chosen = SCALING_LADDER[0] if SCALING_LADDER[0] in results else None
    for slower, faster in zip(SCALING_LADDER, SCALING_LADDER[1:]):
        if slower not in results or faster not in results:
            continue
        change = errors(results[faster], results[slower])
        worst = max(abs(v) for v in change.values())
        ki = results[faster]["kinetic_to_internal_max"]
        ok = worst <= SCALING_TOLERANCE and ki < KINETIC_LIMIT
        ts = lambda n: f"{VARIANTS[n]['time.time_scale']:.0f}"
        lines.append(f"- time_scale {ts(faster)} against {ts(slower)}: "
                     + ", ".join(f"{label(k)} {v:+.1%}" for k, v in change.items())
                     + f"; kinetic / internal energy {ki:.3f} (at {ts(slower)}: "
                     f"{results[slower]['kinetic_to_internal_max']:.3f}): {'accepted' if ok else 'not accepted'}")
        if ok and chosen == slower:
            chosen = faster
    return chosen, lines


def label(key: str) -> str:
    return key.replace("_filtered_Nm", "").replace("_filtered_N", "").replace("_", " ")


def describe(name: str) -> str:
    o = VARIANTS[name]
    graded = (f"graded beyond r = {o['geometry.fine_radius'] * 1e3:.1f} mm" if o["geometry.fine_radius"] > 0
              else "uniform")
    return (f"{o['geometry.spacing'] * 1e3:.1f} mm, {graded}, time_scale {o['time.time_scale']:.0f}, "
            f"mass dt {o['time.mass_scaling_dt'] * 1e6:.2f} us")


def report(results: dict, path: Path) -> None:
    """Markdown report of the variants (table, errors, the scaling choice) and the curves' figure."""
    fmt = lambda v, f: "–" if v is None else format(v, f)
    lines = [
        "# Friction drilling: graded resolution against the uniform disk",
        "",
        f"Machine: {device_description()}; float64. Produced by `python benchmarks/drilling_grading.py` "
        f"(data: `docs/data/{DATA.name}`). Every run is the `drilling` scene over the whole 6 mm plunge "
        "(SMSTEP 30, capacity headroom 1.25, no frames); `command s` is the whole command's wall time (set-up "
        "and compilation included), `loop s` the time loop's. Peaks and means are of the filtered curves "
        f"(0.1 mm of travel moving average). Errors are against the uniform 0.2 mm disk (`{REFERENCE}`).",
        "",
        "| run | discretization and scaling | particles | K | steps | command s | loop s | KE/IE max | energy error "
        "| peak thrust N | mean thrust N | peak torque N m | mean torque N m "
        "| peak thrust | mean thrust | peak torque | mean torque |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        err = r["error_vs_uniform_0.2mm"]
        cells = [f"{err[k]:+.1%}" for k in MEASURES] if err else ["(reference)" if name == REFERENCE else "–"] * 4
        lines.append(
            f"| `{name}` | {describe(name)} | {r['particles']:,} | {r['neighbor_capacity']} | {r['steps']:,} | "
            f"{fmt(r['command_wall_s'], '.0f')} | {r['time_loop_s']:.0f} | {r['kinetic_to_internal_max']:.3f} | "
            f"{r['energy_error']:.4f} | {r['peak_thrust_filtered_N']:.0f} | {r['mean_thrust_filtered_N']:.0f} | "
            f"{r['peak_torque_filtered_Nm']:.3f} | {r['mean_torque_filtered_Nm']:.3f} | " + " | ".join(cells) + " |")
    chosen, scaling = cheapest_scaling(results)
    if scaling:
        lines += ["", "## Time scaling at the graded 0.2 mm discretization", "",
                  f"Each scaling against the next slower one (accepted: every measure within "
                  f"{SCALING_TOLERANCE:.0%} and kinetic / internal energy below {KINETIC_LIMIT}):", ""] + scaling
        if chosen:
            lines += ["", f"Cheapest accepted scaling: `{chosen}` (time_scale "
                          f"{VARIANTS[chosen]['time.time_scale']:.0f})."]
    path.write_text("\n".join(lines) + "\n")
    curves = {n: results[n]["curves"] for n in ("u02", "g45", "g40", "g35", "u05") if n in results}
    if len(curves) >= 2:
        grid = np.array(min((c["travel_mm"] for c in curves.values()), key=len))
        panels = [{"series": {n: np.interp(grid, c["travel_mm"], c[col]) for n, c in curves.items()}, "ylabel": ylabel}
                  for col, ylabel in (("thrust_filtered_N", "thrust [N]"), ("torque_filtered_Nm", "torque [N m]"))]
        plot_panels(path.parent / "figures" / "drilling_grading.png", grid, panels, xlabel="tool travel [mm]",
                    title="drilling: graded and uniform disks (filtered)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--out", default="runs/grading")
    ap.add_argument("--report-only", action="store_true", help="collect the runs already in --out")
    args = ap.parse_args()
    root = Path(args.out)
    results = {}
    for name in args.only:
        if not is_current(root / name, name):
            if args.report_only:
                print(f"{name}: no current run in {root / name}")
                continue
            run_variant(name, root)
            if not is_current(root / name, name):
                print(f"{name}: the run did not complete (see {root / name})")
                continue
        results[name] = collect(name, root / name)
    if DATA.exists():  # keep the stored variants not collected now, while their definition holds
        stored = json.loads(DATA.read_text())["variants"]
        results = {**{k: v for k, v in stored.items() if k in VARIANTS and v["overrides"] == VARIANTS[k]}, **results}
    results = {k: results[k] for k in VARIANTS if k in results}
    for name, r in results.items():
        uniform = uniform_of(name)
        r["error_vs_uniform_same_spacing"] = errors(r, results.get(uniform)) if uniform != name else None
        r["error_vs_uniform_0.2mm"] = errors(r, results.get(REFERENCE)) if name != REFERENCE else None
    data = {"machine": device_description(), "precision": "float64", "variants": results}
    DATA.write_text(json.dumps(data, indent=1) + "\n")
    report(results, REPORT)
    for name, r in results.items():
        err = r["error_vs_uniform_0.2mm"]
        err_s = ("  ".join(f"{k.split('_filtered')[0]} {v:+.1%}" for k, v in err.items()) if err else
                 "(the reference)" if name == REFERENCE else f"(no {REFERENCE} run yet)")
        wall = f"{r['command_wall_s']:.0f} s" if r["command_wall_s"] else "?"
        print(f"{name:8s} N {r['particles']:6d} steps {r['steps']:6d} command {wall:>7s} loop {r['time_loop_s']:6.0f} s  "
              f"vs uniform 0.2 mm: {err_s}")
    print(f"-> {DATA.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
