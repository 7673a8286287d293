"""The paper's friction-drilling findings (docs/drilling.md) on the quick_uniform preset (or
another), the effect of time and mass scaling, and of the modelled outer boundary; writes a
markdown report.

Each variant is one run of ``drilling --preset PRESET`` with overrides; results are kept in
``--out`` (default runs/drilling_findings/NAME, runs/drilling_findings_PRESET/NAME for another
preset) and a finished variant is not run again, so the script can be stopped and resumed. The
report (``--report``, default docs/drilling_findings.md, docs/drilling_findings_PRESET.md for
another preset; its summaries in docs/data/ under the report's name, .json) lists peak and mean filtered thrust and torque, their change against the base
run, run times, and checks each finding. Machine, precision and device are stated in it.

    python benchmarks/drilling_findings.py [--preset paper] [--only base m1 ...] [--report FILE] [--report-only]
"""
from __future__ import annotations

import argparse
import json
import re
import time
import warnings
from pathlib import Path

import numpy as np

from spg_jax.output import device_description, plot_history, read_history_csv
from spg_jax.scenes import square_plate
from spg_jax.summary import ScalingWarning
from spg_jax.runner import SimulationError, run
from spg_jax.problem import setup


# name -> (overrides, group, label). The quick_uniform preset: the whole 18 mm disk clamped at its rim,
# 0.5 mm, SMSTEP 30, time_scale 1600, mass_scaling_dt 1.2e-6 s, m2, COF 0.2 (DC = 0: mu =
# tool.FS), FS 0.4, DX 1.6.
VARIANTS = {
    "base": ({}, "all", "base: the preset (m2, COF 0.2)"),
    "m1": ({"material.library": "aisi304_m1"}, "material/COF", "m1 (E 207.8 GPa, yield 280 MPa)"),
    "cof015": ({"tool.FS": 0.15, "tool.FD": 0.15}, "material/COF", "COF 0.15"),
    "cof030": ({"tool.FS": 0.3, "tool.FD": 0.3}, "material/COF", "COF 0.30"),
    "fs07": ({"spg.FS": 0.7}, "FS", "FS 0.7"),
    "smstep5": ({"spg.SMSTEP": 5}, "SMSTEP", "SMSTEP 5"),
    "smstep15": ({"spg.SMSTEP": 15}, "SMSTEP", "SMSTEP 15"),
    "dx18": ({"spg.DX": 1.8, "spg.DY": 1.8, "spg.DZ": 1.8}, "DX", "DX 1.8"),
    "plate12": (square_plate(6.0e-3), "boundary", "plate 12 x 12 mm, lateral faces clamped"),
    "plate15": (square_plate(7.5e-3), "boundary", "plate 15 x 15 mm, lateral faces clamped"),
    "graded45": ({"geometry.fine_radius": 4.5e-3}, "boundary", "whole disk, spacing graded beyond r = 4.5 mm"),
    "graded60": ({"geometry.fine_radius": 6.0e-3}, "boundary", "whole disk, spacing graded beyond r = 6 mm"),
    # the paper's own FS comparison (its Fig. 6) ran with m1 and COF 0.3; at the preset's time.safety
    # 0.9 the FS 0.4 run went unstable at 5.4 mm of travel (a cluster of particles squeezed between
    # the forming cone and the bushing, the energy check stopped it): both at safety 0.8
    "m1_cof030": ({"material.library": "aisi304_m1", "tool.FS": 0.3, "tool.FD": 0.3, "time.safety": 0.8},
                  "FS (m1, COF 0.3)", "m1, COF 0.30, safety 0.8 (FS 0.4)"),
    "m1_cof030_fs07": ({"material.library": "aisi304_m1", "tool.FS": 0.3, "tool.FD": 0.3, "time.safety": 0.8,
                        "spg.FS": 0.7}, "FS (m1, COF 0.3)", "m1, COF 0.30, safety 0.8, FS 0.7"),
    # the FS and DX findings again at 0.4 mm (the quick scaling, so the same number of steps; 8,005
    # particles), against their own base: does the change shrink with the spacing?
    "base_h04": ({"geometry.spacing": 0.4e-3}, "0.4 mm", "0.4 mm spacing (base)"),
    "fs07_h04": ({"geometry.spacing": 0.4e-3, "spg.FS": 0.7}, "0.4 mm", "0.4 mm, FS 0.7"),
    "dx18_h04": ({"geometry.spacing": 0.4e-3, "spg.DX": 1.8, "spg.DY": 1.8, "spg.DZ": 1.8}, "0.4 mm", "0.4 mm, DX 1.8"),
    "ts800": ({"time.time_scale": 800.0}, "time scaling", "time_scale 800"),
    "ts3200": ({"time.time_scale": 3200.0}, "time scaling", "time_scale 3200"),
    "ms06": ({"time.mass_scaling_dt": 0.6e-6}, "mass scaling", "mass_scaling_dt 0.6 us"),
    "ms24": ({"time.mass_scaling_dt": 2.4e-6}, "mass scaling", "mass_scaling_dt 2.4 us"),
}
OUTPUTS = (("thrust_filtered_N", "thrust [N]"), ("torque_filtered_Nm", "torque [N m]"))
# what each preset runs (the report's header)
PRESETS = {
    "quick_uniform": "the whole 18 mm disk clamped at its rim, 0.5 mm spacing, 4,580 particles, Eulerian kernel, "
                     "SMSTEP 30, time_scale 1600, mass_scaling_dt 1.2 us, 6 mm of travel",
    "paper": "the whole 18 mm disk clamped at its rim, 0.2 mm spacing inside r = 3.5 mm and graded outside, 21,177 "
             "particles, Eulerian kernel, SMSTEP 30, time_scale 1600, mass_scaling_dt 0.48 us, 6 mm of travel",
}
PRESET = "quick_uniform"  # the preset of this invocation (``--preset``)


def run_variant(name: str, root: Path) -> dict | None:
    out = root / name
    if (out / "summary.json").is_file():
        return json.loads((out / "summary.json").read_text())
    overrides, _, _ = VARIANTS[name]
    problem = setup("drilling", overrides=overrides, preset=PRESET)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ScalingWarning)  # recorded in the summary
            res = run(problem, out, progress=False, write_frames=False, mode="overwrite")
    except SimulationError as e:
        print(f"{name}: stopped: {e}", flush=True)
        return json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else None
    from spg_jax.analysis import drilling

    summary = {**res.summary, **drilling(problem.scene, res.history), "total_s": time.perf_counter() - t0}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(f"{name}: {summary['wall_s']:.0f} s, peak thrust {summary['peak_thrust_filtered_N']:.0f} N, "
          f"peak torque {summary['peak_torque_filtered_Nm']:.3f} N m", flush=True)
    return summary


def partial(run_dir: Path, summary: dict) -> dict:
    """Summary of a run that stopped, with the drilling analysis of the history it wrote."""
    from spg_jax.analysis import drilling
    from spg_jax.summary import filtered_tool_reactions

    h = read_history_csv(run_dir / "history.csv")
    if "thrust_filtered_N" not in h:
        h.update(filtered_tool_reactions(h, 1e-4))
    return {**summary, **drilling({}, h)}


def change(s: dict, base: dict, key: str) -> float:
    return s[key] / base[key] - 1.0


def report(root: Path, path: Path, summaries: dict) -> None:
    base = summaries.get("base")
    failures = []
    lines = [
        f"# Friction drilling: the paper's findings, scaling and boundary effects ({PRESET} preset)",
        "",
        f"Machine: {device_description()}; float64; `drilling --preset {PRESET}` ({PRESETS[PRESET]}) with the overrides "
        "listed. Peaks and means are of the filtered curves (0.1 mm travel moving average). Produced by "
        f"`python benchmarks/drilling_findings.py{'' if PRESET == 'quick_uniform' else ' --preset ' + PRESET}`. "
        "`run s` is the wall time of the time loop; the runs "
        "shared the two cores with other jobs at times (load 1-3), so times compare only roughly. "
        "Measured with the scene's `spg.plastic_stabilization = \"shared_yield\"` (since 2026-12-18, "
        "docs/benchmarks.md), the stabilization force carried across kernel rebuilds, the rebuild's critical step "
        "re-estimated by Lanczos steps and the tool's penalty stiffness sized for the base step (both since "
        "2026-12-22, docs/drilling.md \"Against the spacing\"); the earlier reports (power-iteration re-estimate "
        "and a stiffness that followed the adaptive step; before 2026-12-18 the tangent-scaled stabilization) are "
        "in git history.",
        "",
        "| variant | particles | peak thrust (N) | vs base | mean thrust (N) | peak torque (N m) | vs base | mean torque (N m) | max eps_p | KE/IE max | energy error | steps | run s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in list(summaries.items()):
        if s is not None and "peak_thrust_filtered_N" not in s and (root / name / "history.csv").is_file():
            s = summaries[name] = partial(root / name, s)  # a run that stopped: its curves up to there
        if s is None or "peak_thrust_filtered_N" not in s:
            lines.append(f"| {VARIANTS[name][2]} | failed: {s.get('error') if s else 'no result'} |||||||||||")
            continue
        if s.get("status") == "failed":
            failures.append(f"- {VARIANTS[name][2]}: stopped at {s['final_travel_mm']:.2f} mm of travel: {s['error']}")
        dt = f"{change(s, base, 'peak_thrust_filtered_N'):+.1%}" if base and name != "base" else ""
        dq = f"{change(s, base, 'peak_torque_filtered_Nm'):+.1%}" if base and name != "base" else ""
        lines.append(
            f"| {VARIANTS[name][2]} | {s['n_particles']} | {s['peak_thrust_filtered_N']:.0f} | {dt} | "
            f"{s['mean_thrust_filtered_N']:.0f} | {s['peak_torque_filtered_Nm']:.3f} | {dq} | {s['mean_torque_filtered_Nm']:.3f} | "
            f"{s['max_eps_p']:.2f} | {s['kinetic_to_internal_max']:.1e} | "
            f"{s['energy_error']:.3f} | {s['n_steps']} | {s['wall_s']:.0f} |")
    if failures:
        lines += ["", "Runs that stopped (their peaks are over the travel they reached):", ""] + failures
    lines += ["", "## Findings", ""]
    ok = lambda b: "yes" if b else "**no**"
    got = {k: v for k, v in summaries.items()
           if v is not None and "peak_thrust_filtered_N" in v and v.get("status") != "failed"}
    if base and "m1" in got and "cof015" in got:
        dm, dc = abs(change(got["m1"], base, "peak_thrust_filtered_N")), abs(change(got["cof015"], base, "peak_thrust_filtered_N"))
        lines.append(f"- Thrust changes much more between m1 and m2 ({dm:.1%}) than between COF 0.15 and 0.20 ({dc:.1%}): {ok(dm > 2 * dc)}")
        mm, mc = (abs(change(got[n], base, "mean_thrust_filtered_N")) for n in ("m1", "cof015"))
        lines.append(f"- The same on the mean thrust over the plunge (less sensitive to one spike of the filtered "
                     f"curve): m1 {mm:.1%}, COF 0.15 {mc:.1%}: {ok(mm > 2 * mc)}")
    if base and "cof015" in got and "cof030" in got:
        t = [got["cof015"]["peak_torque_filtered_Nm"], base["peak_torque_filtered_Nm"], got["cof030"]["peak_torque_filtered_Nm"]]
        lines.append(f"- Torque grows with COF (0.15, 0.20, 0.30: {t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f} N m): {ok(t[0] < t[1] < t[2])}")
    pairs = [(n, "base") for n in ("fs07", "smstep5", "smstep15", "dx18")] + [("m1_cof030_fs07", "m1_cof030"), ("fs07_h04", "base_h04"), ("dx18_h04", "base_h04")]
    for name, ref in pairs:
        if ref in got and name in got:
            a, b = (change(got[name], got[ref], k) for k in ("peak_thrust_filtered_N", "peak_torque_filtered_Nm"))
            c, d = (change(got[name], got[ref], k) for k in ("mean_thrust_filtered_N", "mean_torque_filtered_Nm"))
            lines.append(f"- {VARIANTS[name][2]} vs {VARIANTS[ref][2]}: peak thrust {a:+.1%}, peak torque {b:+.1%}; "
                         f"both within 10 %: {ok(max(abs(a), abs(b)) < 0.1)} (mean thrust {c:+.1%}, mean torque {d:+.1%})")
    for name in ("fs07", "smstep5", "smstep15", "dx18", "m1_cof030_fs07", "fs07_h04", "dx18_h04"):
        if name in summaries and name not in got and summaries[name] is not None:
            lines.append(f"- {VARIANTS[name][2]}: not compared (the run stopped, see above)")
    for name in ("plate12", "plate15", "graded45", "graded60"):
        if base and name in got:
            a, b = change(got[name], base, "peak_thrust_filtered_N"), change(got[name], base, "peak_torque_filtered_Nm")
            lines.append(f"- Outer boundary, {VARIANTS[name][2]} ({got[name]['n_particles']} particles, "
                         f"{got[name]['wall_s']:.0f} s) vs the whole disk ({base['n_particles']}, {base['wall_s']:.0f} s): "
                         f"peak thrust {a:+.1%}, peak torque {b:+.1%}; both within 3 %: {ok(max(abs(a), abs(b)) < 0.03)}")
    if "ts3200" in got and "ms24" in got:
        a, b = got["ts3200"], got["ms24"]
        worst = max(abs(a[k] / b[k] - 1) for k in ("peak_thrust_filtered_N", "peak_torque_filtered_Nm", "energy_error"))
        # the two runs differ by round-off only, which chaotic contact and failure amplify
        # along the plunge: compare the raw curves per millimetre of travel
        ha, hb = (read_history_csv(root / n / "history.csv") for n in ("ts3200", "ms24"))
        x = ha["tool_travel_m"] * 1e3
        gaps = []
        for lo in range(int(np.ceil(x[-1]))):
            inside = (x >= lo) & (x < lo + 1)
            gaps.append(max(np.abs(ha[c] - hb[c])[inside].max() / np.abs(ha[c]).max() for c in ("thrust_N", "torque_Nm")))
        per_mm = ", ".join(f"{g:.0e}" for g in gaps)
        same = len(ha["step"]) == len(hb["step"]) and a["n_steps"] == b["n_steps"]
        lines.append(f"- time_scale x 2 and added mass x 4 are the same model (m d2x/dt2 is invariant, the rate term "
                     f"sees the physical rate in both, the steps are the same), so they may differ by round-off "
                     f"only: the largest difference of the raw thrust and torque curves per millimetre of travel, "
                     f"relative to the curve's maximum, is {per_mm} (round-off growing along the plunge; the peaks "
                     f"and energy error agree to {worst:.1e}); same step count and below 1e-5 over the first 4 mm: "
                     f"{ok(same and max(gaps[:4]) < 1e-5)} (a consistency check of the two scalings)")
    if base:
        lines.append(f"- Peak effective plastic strain {base['max_eps_p']:.2f} exceeds FS = 0.4 (the paper: 0.7 or more): {ok(base['max_eps_p'] > 0.4)}")
        lines.append(f"- Mass error of the base run: {base['mass_error']:g} (no particle is removed)")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    # the summaries behind the table (the run folders do not outlive the machine)
    keys = ("status", "n_particles", "n_steps", "wall_s", "peak_thrust_filtered_N", "mean_thrust_filtered_N",
            "peak_torque_filtered_Nm", "mean_torque_filtered_Nm", "max_eps_p", "kinetic_to_internal_max",
            "energy_error", "mass_error")
    data = path.parent / "data" / f"{path.stem}.json"
    data.parent.mkdir(parents=True, exist_ok=True)
    data.write_text(json.dumps({"machine": device_description(), "preset": PRESET, "variants": {
        name: {"label": VARIANTS[name][2], "overrides": VARIANTS[name][0], **{k: s.get(k) for k in keys}}
        for name, s in summaries.items() if s is not None}}, indent=1, default=str) + "\n")
    for group in dict.fromkeys(g for _, g, _ in VARIANTS.values()):
        names = ["base"] + [n for n, (_, g, _) in VARIANTS.items() if g == group and n != "base"]
        names = [n for n in names if (root / n / "history.csv").is_file()]
        if len(names) < 2:
            continue
        hists = {VARIANTS[n][2]: read_history_csv(root / n / "history.csv") for n in names}
        grid = np.linspace(0.0, min(h["tool_travel_m"][-1] for h in hists.values()) * 1e3, 300)
        for col, ylabel in OUTPUTS:
            series = {k: np.interp(grid, h["tool_travel_m"] * 1e3, h[col]) for k, h in hists.items()}
            slug = re.sub(r"[^A-Za-z0-9.]+", "_", group).strip("_")
            suffix = "" if PRESET == "quick_uniform" else f"_{PRESET}"
            plot_history(path.parent / "figures" / f"drilling{suffix}_{slug}_{col.split('_')[0]}.png", grid, series,
                         xlabel="tool travel [mm]", ylabel=ylabel, title=f"drilling, {PRESET} preset: {group}")


def main():
    global PRESET
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=sorted(PRESETS), default="quick_uniform")
    ap.add_argument("--only", nargs="+", choices=sorted(VARIANTS), help="run only these variants")
    ap.add_argument("--out", help="the runs' folder (default runs/drilling_findings[_PRESET])")
    ap.add_argument("--report", help="the report (default docs/drilling_findings[_PRESET].md)")
    ap.add_argument("--report-only", action="store_true", help="write the report from the runs already in --out")
    args = ap.parse_args()
    PRESET = args.preset
    suffix = "" if PRESET == "quick_uniform" else f"_{PRESET}"
    root = Path(args.out or f"runs/drilling_findings{suffix}")
    args.report = args.report or f"docs/drilling_findings{suffix}.md"
    names = ["base"] + [n for n in (args.only or VARIANTS) if n != "base"]  # the reference first
    summaries = {}
    for name in names:
        if args.report_only:
            if (root / name / "summary.json").is_file():
                summaries[name] = json.loads((root / name / "summary.json").read_text())
            continue
        summaries[name] = run_variant(name, root)
        report(root, Path(args.report), summaries)
    if args.report_only:
        report(root, Path(args.report), summaries)


if __name__ == "__main__":
    main()
