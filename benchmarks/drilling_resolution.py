"""The paper's FS and DX findings (docs/drilling.md: FS 0.4 vs 0.7 and DX 1.6 vs 1.8 each
change peak thrust and torque by less than 10 %) against the particle spacing; writes a markdown
report.

Every run is ``drilling --preset quick_uniform`` (the whole 18 mm disk, m2, COF 0.2, SMSTEP 30, time_scale
1600) at spacing h with the mass-scaling step scaled with it, ``mass_scaling_dt`` = 1.2 us x h /
0.5 mm: the critical step scales with h, so the mass-scaling factor, hence the inertia, stays
close to the quick_uniform preset's (103 at 0.3 mm, 110 at 0.2 mm; each run's ``mass_scale`` is in its
summary), and mostly the discretization changes. At each spacing: the base (FS 0.4,
DX 1.6), FS 0.7 and DX 1.8. Runs are kept in ``--out`` (shared with ``drilling_findings.py``: the
0.5 mm runs are its ``base``, ``fs07`` and ``dx18``) and a finished run is not run again, so the
script can be stopped and resumed.

Before the rise of the rebuild's step factor was capped (``integrate.KERNEL_STEP_GROWTH``), the
0.2 mm base run met a contact event at 3.7 mm of travel that lifted the energy balance error to
5.1 % (docs/drilling.md, "Against the spacing"), past the scene's stop at
``output.energy_tolerance`` = 0.05; with the cap every run of the study finishes at the default.
``--energy-tolerance`` raises the stop for such runs (a stored run that stopped is then run
again); the report records the largest error of every base run.

    python benchmarks/drilling_resolution.py [--spacings 0.5e-3 0.4e-3 0.3e-3 0.2e-3] [--kinds base fs07 dx18]
        [--energy-tolerance 0.9]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import drilling_findings as findings
from spg_jax.output import device_description, plot_panels, read_history_csv

QUICK_SPACING, QUICK_DT = 0.5e-3, 1.2e-6  # m, s: the quick_uniform preset's
KINDS = {
    "base": ({}, "FS 0.4, DX 1.6"),
    "fs07": ({"spg.FS": 0.7}, "FS 0.7"),
    "dx18": ({"spg.DX": 1.8, "spg.DY": 1.8, "spg.DZ": 1.8}, "DX 1.8"),
}
LIMIT = 0.10  # the paper's finding: each knob changes peak thrust and torque by less than 10 %
MEASURES = (("peak_thrust_filtered_N", "peak thrust"), ("peak_torque_filtered_Nm", "peak torque"),
            ("mean_thrust_filtered_N", "mean thrust"), ("mean_torque_filtered_Nm", "mean torque"))


def run_name(kind: str, spacing: float) -> str:
    """Directory name of a run; at 0.5 mm the quick_uniform preset's own (drilling_findings' names); the
    0.4 mm runs are "_h04s" (scaled dt) to keep them apart from drilling_findings' "_h04" (1.2 us)."""
    if np.isclose(spacing, QUICK_SPACING):
        return kind
    tag = f"h{spacing * 1e4:02.0f}"
    return f"{kind}_{tag}s" if tag == "h04" else f"{kind}_{tag}"


def register(kind: str, spacing: float, energy_tolerance: float | None = None) -> str:
    """Add the run to ``drilling_findings.VARIANTS`` (so its ``run_variant`` runs it); its name.
    The energy tolerance only decides whether a run stops, so it does not enter the name."""
    name = run_name(kind, spacing)
    extra, label = KINDS[kind]
    overrides = {} if np.isclose(spacing, QUICK_SPACING) else {
        "geometry.spacing": spacing, "time.mass_scaling_dt": QUICK_DT * spacing / QUICK_SPACING}
    if energy_tolerance is not None:
        overrides["output.energy_tolerance"] = energy_tolerance
    findings.VARIANTS.setdefault(name, ({**overrides, **extra}, f"{spacing * 1e3:.1f} mm", f"{spacing * 1e3:.1f} mm, {label}"))
    return name


def dx_trend(spacings, results: dict) -> list[str]:
    """Markdown lines: DX 1.8's changes of the peaks against the spacing h, fitted by
    c0 + c1 h (least squares). DX enters only the discretization (support radius a = DX h), so
    its effect must vanish as h -> 0 and c0 estimates what is left at h = 0; a change that is
    mostly c1 h is a discretization error of first order in the support radius. Empty with
    fewer than three spacings."""
    have = [h for h in spacings if ("base", h) in results and ("dx18", h) in results]
    if len(have) < 3:
        return []
    h = np.array(have)
    lines = ["", f"DX 1.8's change against the spacing, least-squares fit c0 + c1 h over {len(h)} spacings "
             "(DX enters only the discretization, through the support radius DX h, so its effect must vanish "
             "as h -> 0; c0 is the fit's value there):", ""]
    for key, label in MEASURES[:2]:
        change = np.array([results[("dx18", x)][key] / results[("base", x)][key] - 1.0 for x in have])
        (c1, c0), residual = np.polyfit(h * 1e3, change, 1, full=True)[:2]
        rms = float(np.sqrt(residual[0] / len(h))) if residual.size else 0.0
        lines.append(f"- {label}: c0 = {c0:+.1%}, c1 = {c1:+.1%} per mm of spacing, RMS residual {rms:.1%} "
                     f"(changes {', '.join(f'{c:+.1%}' for c in change)} at "
                     f"{', '.join(f'{x * 1e3:.1f}' for x in have)} mm)")
    return lines


def report(root: Path, path: Path, spacings, results: dict) -> None:
    ok = lambda b: "yes" if b else "**no**"
    lines = [
        "# Friction drilling: the FS and DX findings against the spacing",
        "",
        f"Machine: {device_description()}; float64. Every run is `drilling --preset quick_uniform` (the whole 18 mm disk "
        "clamped at its rim, m2, COF 0.2, Eulerian kernel, SMSTEP 30, time_scale 1600, 6 mm of travel) at the "
        "spacing of the row, with `time.mass_scaling_dt` = 1.2 us x spacing / 0.5 mm (nearly the same "
        "mass-scaling factor at every spacing: mostly the discretization changes). Peaks and means are of the filtered "
        "curves (0.1 mm travel moving average). Produced by `python benchmarks/drilling_resolution.py`. "
        "`run s` is the wall time of the base run's time loop.",
        "",
        "| spacing mm | particles | steps | run s | KE/IE max | energy error | base peak thrust N | base peak torque N m "
        "| FS 0.7: peak thrust | peak torque | mean thrust | mean torque "
        "| DX 1.8: peak thrust | peak torque | mean thrust | mean torque |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    verdicts = []
    for h in spacings:
        base = results.get(("base", h))
        if base is None:
            continue
        cells = []
        for kind in ("fs07", "dx18"):
            s = results.get((kind, h))
            changes = [s[k] / base[k] - 1.0 for k, _ in MEASURES] if s else None
            cells += [f"{c:+.1%}" for c in changes] if changes else ["–"] * 4
            if changes:
                worst = max(abs(changes[0]), abs(changes[1]))
                verdicts.append(f"- {h * 1e3:.1f} mm, {KINDS[kind][1]} against FS 0.4 / DX 1.6: peak thrust "
                                f"{changes[0]:+.1%}, peak torque {changes[1]:+.1%}; both within 10 %: {ok(worst < LIMIT)}")
        lines.append(
            f"| {h * 1e3:.1f} | {base['n_particles']} | {base['n_steps']} | {base['wall_s']:.0f} | "
            f"{base['kinetic_to_internal_max']:.3f} | {base['energy_error']:.3f} | {base['peak_thrust_filtered_N']:.0f} | "
            f"{base['peak_torque_filtered_Nm']:.3f} | " + " | ".join(cells) + " |")
    lines += ["", "## Findings", ""] + verdicts + dx_trend(spacings, results)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")

    # the changes against the spacing, and the filtered curves at the finest spacing run
    have = [h for h in spacings if ("base", h) in results]
    if not have:
        return
    x = np.array(have) * 1e3
    panels = []
    for key, label in MEASURES[:2]:
        series = {}
        for kind in ("fs07", "dx18"):
            series[KINDS[kind][1]] = np.array([
                100.0 * (results[(kind, h)][key] / results[("base", h)][key] - 1.0) if (kind, h) in results else np.nan
                for h in have])
        series["+10 %"] = np.full(x.shape, 100.0 * LIMIT)
        series["-10 %"] = np.full(x.shape, -100.0 * LIMIT)
        panels.append({"series": series, "ylabel": f"{label} change [%]"})
    plot_panels(path.parent / "figures" / "drilling_resolution_changes.png", x, panels, xlabel="spacing [mm]",
                title="drilling: FS 0.7 and DX 1.8 against FS 0.4 / DX 1.6")
    finest = min(have)
    hists = {KINDS[k][1]: read_history_csv(root / run_name(k, finest) / "history.csv")
             for k in KINDS if (k, finest) in results}
    grid = np.linspace(0.0, min(h["tool_travel_m"][-1] for h in hists.values()) * 1e3, 300)
    panels = [{"series": {k: np.interp(grid, h["tool_travel_m"] * 1e3, h[col]) for k, h in hists.items()}, "ylabel": ylabel}
              for col, ylabel in findings.OUTPUTS]
    plot_panels(path.parent / "figures" / "drilling_resolution_finest.png", grid, panels, xlabel="tool travel [mm]",
                title=f"drilling at {finest * 1e3:.1f} mm (filtered)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacings", nargs="+", type=float, default=[0.5e-3, 0.4e-3, 0.3e-3, 0.2e-3], help="m")
    ap.add_argument("--kinds", nargs="+", choices=sorted(KINDS), default=list(KINDS))
    ap.add_argument("--out", default="runs/drilling_findings")
    ap.add_argument("--report", default="docs/drilling_resolution.md")
    ap.add_argument("--report-only", action="store_true", help="write the report from the runs already in --out")
    ap.add_argument("--energy-tolerance", type=float, default=None,
                    help="output.energy_tolerance of the runs (default: the scene's 0.05); stopped runs are run again")
    args = ap.parse_args()
    root = Path(args.out)
    spacings = sorted(args.spacings, reverse=True)
    results = {}
    for h in spacings:
        for kind in ["base"] + [k for k in args.kinds if k != "base"]:
            name = register(kind, h, args.energy_tolerance)
            done = root / name / "summary.json"
            if args.energy_tolerance is not None and done.is_file() and not args.report_only \
                    and json.loads(done.read_text()).get("status") == "failed":
                done.unlink()  # stopped at a lower tolerance: run it again
            if args.report_only:
                if done.is_file():
                    results[(kind, h)] = json.loads(done.read_text())
                continue
            s = findings.run_variant(name, root)
            if s is not None and "peak_thrust_filtered_N" in s and s.get("status") != "failed":
                results[(kind, h)] = s
            report(root, Path(args.report), spacings, results)
    if args.report_only:
        report(root, Path(args.report), spacings, results)


if __name__ == "__main__":
    main()
