"""The ``spg-jax`` command: parses arguments and calls the package (no physics here)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _run(args) -> int:
    from .analysis import ANALYSES, PLOTS
    from .output import write_summary
    from .scene import SceneError
    from .runner import SimulationError, run
    from .problem import setup

    try:
        problem = setup(args.scene, overrides=args.set, preset=args.preset, precision=args.precision)
    except SceneError as e:
        print(f"spg-jax: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out or Path("runs") / problem.scene["name"])
    print(
        f"spg-jax: {problem.scene['name']}: {problem.n} particles, {problem.n_steps} steps of "
        f"{problem.dt:.4g} s (critical {problem.dt_critical:.4g} s), {problem.scene['output']['precision']} -> {out}",
        file=sys.stderr,
    )
    try:
        result = run(problem, out, progress=not args.quiet, write_frames=not args.no_frames)
    except SimulationError as e:
        print(f"spg-jax: run stopped: {e}", file=sys.stderr)
        return 3
    summary = result.summary
    kind = problem.scene["analysis"]
    if kind:
        summary.update(ANALYSES[kind](problem.scene, result.history))
        write_summary(out / "summary.json", summary)
        if kind in PLOTS:
            PLOTS[kind](out / f"{kind}.png", problem.scene, result.history)
    plot_history_png(out / "history.png", problem, result.history)
    keys = ("status", "n_particles", "n_steps", "wall_s", "compile_s", "particle_steps_per_s", "energy_error")
    for k in keys + tuple(k for k in summary if k.endswith("_error") and k != "energy_error"):
        print(f"  {k:24s} {summary[k]}")
    frames = "" if args.no_frames else ", particles.pvd (open in ParaView)"
    print(f"spg-jax: wrote {out}/summary.json, history.csv, history.png{frames}")
    return 0


def plot_history_png(path, problem, h):
    """history.png: thrust and torque (raw and filtered) against tool travel when the scene has
    a tool, else the energies and probes against time."""
    from .output import plot_panels

    energy = {k: h[k] for k in ("kinetic_energy_J", "internal_energy_J", "stabilization_energy_J", "external_work_J")}
    panels = []
    if "thrust_N" in h:
        for name, unit in (("thrust", "N"), ("torque", "Nm")):
            series = {"raw": h[f"{name}_{unit}"]}
            if f"{name}_filtered_{unit}" in h:
                series["filtered"] = h[f"{name}_filtered_{unit}"]
            panels.append({"series": series, "ylabel": f"{name} [{unit.replace('Nm', 'N m')}]"})
        panels.append({"series": energy, "ylabel": "energy [J]"})
        return plot_panels(path, h["tool_travel_m"] * 1e3, panels, xlabel="tool travel [mm]", title=problem.scene["name"])
    panels = [{"series": energy, "ylabel": "energy [J]"}]
    panels += [{"series": {p[0]: h[p[0]]}, "ylabel": p[0]} for p in problem.model.probes]
    return plot_panels(path, h["time_s"], panels, xlabel="time [s]", title=problem.scene["name"])


def _scenes(args) -> int:
    from .scene import builtin_scene_names, describe, load_scene

    if args.fields:
        print(describe())
        return 0
    for name in builtin_scene_names():
        desc = " ".join(load_scene(name)["description"].split())
        print(f"{name:16s} {desc}")
    return 0


def _study(args) -> int:
    from .scene import SceneError
    from .study import parse_vary, run_study

    try:
        varies = parse_vary(args.vary)
        out = Path(args.out or Path("runs") / "study" / Path(args.scene).stem)
        study = run_study(args.scene, varies, preset=args.preset, overrides=args.set, precision=args.precision,
                          out_dir=out, progress=not args.quiet, batch=not args.no_batch)
    except SceneError as e:
        print(f"spg-jax: error: {e}", file=sys.stderr)
        return 2
    cols = [k for k, _ in varies] + ["status"] + [f"peak_{o}" for o in study.outputs] + ["wall_s"]
    print("  ".join(f"{c:>22s}" for c in cols))
    for r in study.rows:
        print("  ".join(f"{(f'{r[c]:.4g}' if isinstance(r[c], float) else str(r[c])[:22]):>22s}" for c in cols))
    print(f"spg-jax: wrote {out}/study.csv, study.json, " + ", ".join(f"{o}.png" for o in study.outputs))
    return 0 if all(r["status"] == "completed" for r in study.rows) else 3


def _bench(args) -> int:
    from .tradeoff import PLANS, run_tradeoff

    unknown = [s for s in args.scenes if s not in PLANS]
    if unknown:
        print(f"spg-jax: error: no trade-off plan for {unknown}; plans: {sorted(PLANS)}", file=sys.stderr)
        return 2
    for scene in args.scenes or ["taylor_bar", "bar_wave"]:
        res = run_tradeoff(scene, out_dir=args.out, only=args.only, report_only=args.report_only)
        print((Path(args.out) / scene / "tradeoff.md").read_text())
        print("spg-jax: wrote " + ", ".join(str(f) for f in res["files"]))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="spg-jax", description="Smoothed Particle Galerkin simulations on JAX")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene (built-in name or .toml file)")
    r.add_argument("scene")
    r.add_argument("--out", help="output folder (default runs/SCENE)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scene field, e.g. material.E=2e11")
    r.add_argument("--preset", help="a preset defined by the scene")
    r.add_argument("--precision", choices=["f32", "f64"])
    r.add_argument("--no-frames", action="store_true", help="skip the ParaView frames")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_run)
    s = sub.add_parser("scenes", help="list the built-in scenes")
    s.add_argument("--fields", action="store_true", help="describe every scene field with unit and default")
    s.set_defaults(func=_scenes)
    st = sub.add_parser("study", help="run every combination of varied scene fields; overlaid plots and a table of peaks")
    st.add_argument("scene")
    st.add_argument("--vary", action="append", default=[], required=True, metavar="FIELD=V1,V2,...",
                    help="a scene field and its values, e.g. material.library=aisi304_m1,aisi304_m2 (repeatable: all combinations run)")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a fixed override for every run")
    st.add_argument("--preset", help="a preset defined by the scene")
    st.add_argument("--precision", choices=["f32", "f64"])
    st.add_argument("--out", help="output folder (default runs/study/SCENE)")
    st.add_argument("--no-batch", action="store_true", help="run the combinations one by one even where they could be vmapped together")
    st.add_argument("--quiet", action="store_true", help="no per-run lines")
    st.set_defaults(func=_study)
    b = sub.add_parser("bench", help="benchmarks: the speed-accuracy map")
    bsub = b.add_subparsers(dest="bench", required=True)
    t = bsub.add_parser("tradeoff", help="sweep spacing, DX, SMSTEP, precision, time and mass scaling; table and Pareto plot")
    t.add_argument("scenes", nargs="*", metavar="SCENE",
                   help="taylor_bar, bar_wave, drilling (default: taylor_bar bar_wave; drilling takes about an hour on 2 cores)")
    t.add_argument("--out", default="runs/tradeoff", help="output folder (default runs/tradeoff); finished points are reused")
    t.add_argument("--only", nargs="+", metavar="POINT", help="run only these points (others are reported if done)")
    t.add_argument("--report-only", action="store_true", help="write the report from the finished points, run nothing")
    t.set_defaults(func=_bench)
    from .calibration.cli import add_parser as add_calibrate
    add_calibrate(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
