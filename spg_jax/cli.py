"""The ``spg-jax`` command: parses arguments and calls the package (no physics here)."""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

from .keyword_deck import DeckError, is_deck
from .summary import RunWarning


# exit codes: 0 done, 2 bad input or output folder, 3 the run stopped (a host check), 130 interrupted
INTERRUPTED = 130


def _run(args) -> int:
    from .analysis import PLOTS
    from .problem import setup
    from .run_folder import SCENE_NAME, RunFolderError, claim
    from .runner import SimulationError, run
    from .scene import SceneError, load_scene

    import jax

    shared = jax.process_count() > 1  # one run shared by processes: process 0 writes the folder
    if shared and (args.resume is not None or (args.scene and is_deck(args.scene))):
        print("spg-jax: error: a run of several processes starts from a scene: resume it in one process, and "
              "import a deck first (spg-jax import)", file=sys.stderr)
        return 2
    if args.resume is not None:
        if args.scene is not None or args.set or args.preset or args.precision or args.out or args.overwrite:
            print("spg-jax: error: --resume DIR continues the run in DIR with its own scene.toml: give no scene, "
                  "--set, --preset, --precision, --out or --overwrite with it", file=sys.stderr)
            return 2
        out, mode = Path(args.resume), "resume"
    elif args.scene is None:
        print("spg-jax: error: give a scene (built-in name or .toml file), or --resume DIR", file=sys.stderr)
        return 2
    else:
        out = Path(args.out) if args.out else None
        mode = "overwrite" if args.overwrite else "new"
    if (args.units or args.strict) and not (args.scene and is_deck(args.scene)):
        print("spg-jax: error: --units and --strict are for LS-DYNA keyword decks (.k, .key, .dyn, .kw)", file=sys.stderr)
        return 2
    try:
        scene = out / SCENE_NAME if mode == "resume" else args.scene
        if mode != "resume" and is_deck(scene):
            out = out or Path("runs") / Path(scene).stem
            scene = _import_into(Path(scene), out, mode, args)
            mode = "new"  # the folder is claimed, holding only the imported scene
        if out is None:
            out = Path("runs") / load_scene(scene, args.set, args.preset)["name"]
        # before the set-up: a folder that cannot be used fails now (in every process)
        refused = _process_0_error(lambda: claim(out, mode, create=False), RunFolderError)
        if refused:
            raise RunFolderError(refused)
        problem = setup(scene, overrides=args.set, preset=args.preset, precision=args.precision)
    except (SceneError, RunFolderError, DeckError) as e:
        print(f"spg-jax: error: {e}", file=sys.stderr)
        return 2
    from .partition import run_devices
    try:
        run_devices(problem.model, args.devices)
    except ValueError as e:
        print(f"spg-jax: error: --devices {args.devices}: {e}", file=sys.stderr)
        return 2
    print(f"spg-jax: {problem.scene['name']}: {problem.n} particles, {_steps_line(problem)}, "
          f"{problem.scene['output']['precision']} -> {out}", file=sys.stderr)
    try:
        with warnings.catch_warnings():  # the warnings are printed in the report below
            warnings.simplefilter("ignore", RunWarning)
            result = run(problem, out, progress=not args.quiet, write_frames=not args.no_frames, mode=mode,
                         devices=args.devices)
    except SimulationError as e:
        print(f"spg-jax: run stopped: {e}", file=sys.stderr)
        print(f"spg-jax: wrote {out}/summary.json, history.csv (up to the stop)", file=sys.stderr)
        return 3
    except RunFolderError as e:
        print(f"spg-jax: error: {e}", file=sys.stderr)
        return 2
    summary = result.summary
    if jax.process_index() != 0:  # process 0 reports and writes
        return INTERRUPTED if summary["status"] == "interrupted" else 0
    kind = problem.scene["analysis"]
    if result.history:
        if kind in PLOTS:
            PLOTS[kind](out / f"{kind}.png", problem.scene, result.history)
        plot_history_png(out / "history.png", problem, result.history)
    print(report(summary, kind))
    if summary["status"] == "interrupted":
        print(f"spg-jax: interrupted; continue with: spg-jax run --resume {out}", file=sys.stderr)
        return INTERRUPTED
    frames = "" if args.no_frames else ", particles.pvd (open in ParaView)"
    print(f"spg-jax: wrote {out}/summary.json, history.csv, history.png, scene.toml, run.json{frames}")
    return 0


def _process_0_error(check, error: type) -> str | None:
    """Run ``check()`` in process 0 alone; the message of the ``error`` it raised (None if none),
    in every process (a collective with several processes; one process: just the check)."""
    import jax

    from .devices import share_bytes

    message = ""
    if jax.process_index() == 0:
        try:
            check()
        except error as e:
            message = str(e)
    return share_bytes(message.encode()).decode() or None


def _import_into(deck: Path, out: Path, mode: str, args) -> Path:
    """Import the keyword deck into ``out/imported/`` (the run folder claimed for ``mode``;
    nothing is left there when the deck is refused) and return the imported scene's path."""
    import shutil

    from .keyword_deck import import_deck, write_scene
    from .run_folder import IMPORTED_NAME, claim

    claim(out, mode, create=False)
    imported = import_deck(deck, units=args.units, strict=args.strict)
    created = not out.exists()
    claim(out, mode)
    target = out / IMPORTED_NAME
    if target.exists():
        shutil.rmtree(target)
    try:
        path = write_scene(imported, target / "scene.toml")[0]
    except OSError:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    print(imported.report(), file=sys.stderr)
    print(f"spg-jax: imported {deck} -> {path}", file=sys.stderr)
    return path


def _import(args) -> int:
    from .keyword_deck import import_deck, write_scene

    out = Path(args.out)
    if out.suffix != ".toml":
        print(f"spg-jax: error: --out {out}: give the scene file to write (a .toml path); its mesh is written "
              f"beside it", file=sys.stderr)
        return 2
    if out.exists() and not args.overwrite:
        print(f"spg-jax: error: {out} exists: use --overwrite to replace it", file=sys.stderr)
        return 2
    try:
        imported = import_deck(args.deck, units=args.units, strict=args.strict)
    except DeckError as e:
        print(f"spg-jax: error: {e}", file=sys.stderr)
        return 2
    paths = write_scene(imported, out)
    print(imported.report())
    print("spg-jax: wrote " + ", ".join(str(p) for p in paths) + f"; run it with: spg-jax run {paths[0]}")
    return 0


def _steps_line(problem) -> str:
    """The time stepping of a run as planned: fixed steps, or the adaptive step's start."""
    if problem.model.adaptive_dt:
        return (f"adaptive steps from {problem.dt:.4g} s (critical {problem.dt_critical:.4g} s) to "
                f"{problem.end_time:.4g} s of model time (about {problem.n_steps} steps at the initial step)")
    return f"{problem.n_steps} steps of {problem.dt:.4g} s (critical {problem.dt_critical:.4g} s)"


def report(summary: dict, analysis: str) -> str:
    """The end-of-run report: status, cost, energy balance, mass scaling, the scene's headline
    results and every warning."""
    from .analysis import HEADLINE

    lines = [f"spg-jax: {summary['scene']} {summary['status']}"
             + (f": {summary['error']}" if summary.get("error") else "")]
    row = lambda k, v: lines.append(f"  {k:30s} {v}")
    row("steps", f"{summary['n_steps']} ({summary['n_particles']} particles)")
    row("wall time", f"{summary['wall_s']:.1f} s (+ {summary['compile_s']:.1f} s compile), "
                     f"{summary['particle_steps_per_s']:.3g} particle-steps/s on {summary['device']}")
    row("physical end time", f"{summary['physical_end_time_s']:.4g} s"
        + (f" ({summary['model_end_time_s']:.4g} s of model time, time scale {summary['time_scale']:g})"
           if summary["time_scale"] != 1.0 else ""))
    row("energy error", f"{summary['energy_error']:.3g}")
    energy = summary.get("energy", {})
    if "tool_work_J" in energy:
        row("tool work", f"{energy['tool_work_J']:.4g} J, of which friction {energy['friction_work_J']:.4g} J, "
                         f"work on the material {energy['work_on_material_J']:.4g} J")
    row("stabilization / internal", f"{summary['stabilization_share_max']:.3g} (max)")
    if summary["added_mass_fraction"] > 0:
        row("mass scaling", f"{summary['mass_scale']:.4g} x the physical mass; kinetic / internal energy "
                            f"{summary['kinetic_to_internal_max']:.3g} (max)")
    for key in HEADLINE.get(analysis, ()):
        if key in summary:
            value = summary[key]
            row(key, f"{value:.5g}" if isinstance(value, float) else value)
    for text in summary.get("warnings", []):
        lines.append(f"  warning: {text}")
    return "\n".join(lines)


def plot_history_png(path, problem, h):
    """history.png: thrust and torque (raw and filtered) against tool travel when the scene has
    a tool, else the energies and probes against time."""
    from .output import plot_panels

    energy = {k: h[k] for k in ("kinetic_energy_J", "internal_energy_J", "stabilization_energy_J", "external_work_J",
                                "tool_work_J", "friction_work_J") if k in h}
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


def parameter_table(scene: dict) -> str:
    """The run parameters of a validated scene: scalar name, value, unit, whether a calibration
    job can fit it, meaning (``parameters.scalar_names``)."""
    from .calibration.forward import fittable_fields
    from .parameters import AXES, locate, material_part, scalar_names
    from .scene import material_tables, part_materials

    fit = set(fittable_fields(scene))
    rows = []
    for name in scalar_names(scene):
        _, _, index, field = locate(name, scene["material"]["model"])
        section, _, rest = name.partition(".")
        part = material_part(name)
        if part is not None:  # part.I.material.FIELD
            value = material_tables(scene)[part_materials(scene)[part]][name.rpartition(".")[2]]
        elif len(index) == 2:  # bc.I.velocity.AXIS
            value = scene["bc"][index[0]]["velocity"][index[1]]
        else:
            value = scene[section][rest.rpartition(".")[0] if index else rest]
            value = value[AXES.index(rest.rpartition(".")[2])] if index else value
        rows.append((name, f"{value:.6g}", field.unit, "yes" if name in fit else "", " ".join(field.doc.split())))
    head = ("parameter", "value", "unit", "fittable", "meaning")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(4)]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4][:100]
    return "\n".join([line(head)] + [line(r) for r in rows]) + "\n"


def _scenes(args) -> int:
    from .run_folder import resolved_toml
    from .scene import SceneError, builtin_scene_names, describe, load_scene

    if args.fields:
        print(describe())
        return 0
    if args.parameters and args.name is None:
        print("spg-jax: error: --parameters lists one scene's run parameters: give the scene", file=sys.stderr)
        return 2
    if args.name is not None:  # one scene's resolved fields, as `spg-jax run` would use them
        try:
            scene = load_scene(args.name, args.set, args.preset)
        except SceneError as e:
            print(f"spg-jax: error: {e}", file=sys.stderr)
            return 2
        print(parameter_table(scene) if args.parameters else resolved_toml(scene), end="")
        return 0
    for name in builtin_scene_names():
        desc = " ".join(load_scene(name)["description"].split())
        print(f"{name:16s} {desc}")
    return 0


def _study(args) -> int:
    from .run_folder import RunFolderError
    from .scene import SceneError
    from .study import parse_vary, run_study

    try:
        varies = parse_vary(args.vary)
        out = Path(args.out or Path("runs") / "study" / Path(args.scene).stem)
        study = run_study(args.scene, varies, preset=args.preset, overrides=args.set, precision=args.precision,
                          out_dir=out, progress=not args.quiet, batch=not args.no_batch, overwrite=args.overwrite,
                          devices=args.devices)
    except (SceneError, RunFolderError) as e:
        print(f"spg-jax: error: {e}", file=sys.stderr)
        return 2
    import jax

    statuses = {r["status"] for r in study.rows}
    code = 0 if statuses == {"completed"} else INTERRUPTED if "interrupted" in statuses else 3
    if jax.process_index() != 0:  # process 0 reports and writes
        return code
    cols = [k for k, _ in varies] + ["status"] + [f"peak_{o}" for o in study.outputs] + ["wall_s"]
    print("  ".join(f"{c:>22s}" for c in cols))
    for r in study.rows:
        print("  ".join(f"{(f'{r[c]:.4g}' if isinstance(r[c], float) else str(r[c])[:22]):>22s}" for c in cols))
    print(f"spg-jax: wrote {out}/study.csv, study.json, " + ", ".join(f"{o}.png" for o in study.outputs))
    return code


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


def _cache(args) -> int:
    from .compilation_cache import CACHE_ENV, MAX_SIZE_BYTES, clear, directory, usage

    path = directory()
    if path is None:
        print(f"spg-jax: the compilation cache is off ({CACHE_ENV}=off)")
        return 0
    if args.clear:
        freed = clear(path)
        print(f"spg-jax: cleared the compilation cache {path} ({freed / 1e6:.1f} MB)")
        return 0
    programs, size = usage(path)
    print(f"spg-jax: compilation cache {path}: {programs} compiled programs, {size / 1e6:.1f} MB "
          f"(at most {MAX_SIZE_BYTES / 2**30:.0f} GiB, the least recently used go first; {CACHE_ENV}=off turns it off)")
    return 0


def main(argv=None) -> int:
    from . import __version__

    parser = argparse.ArgumentParser(prog="spg-jax", description="Smoothed Particle Galerkin simulations on JAX")
    parser.add_argument("--version", action="version", version=f"spg-jax {__version__}")
    parser.add_argument("--coordinator", metavar="HOST:PORT",
                        help="several processes (hosts) share a study's or a calibration's batches: the address of process 0")
    parser.add_argument("--num-processes", type=int, metavar="N", help="with --coordinator: how many processes")
    parser.add_argument("--process-id", type=int, metavar="I", help="with --coordinator: this process, 0 .. N-1")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene (built-in name or .toml file)",
                       description="Run a scene. Exit codes: 0 completed, 2 bad input or output folder, "
                                   "3 stopped by a check (the summary says why), 130 interrupted (resumable).")
    r.add_argument("scene", nargs="?", help="built-in scene name, .toml file or LS-DYNA keyword deck (.k, .key, .dyn; "
                                            "imported into OUT/imported/ first); not with --resume")
    r.add_argument("--units", help="a deck's unit system LENGTH-TIME-MASS[-TEMP], e.g. mm-ms-kg (unless the deck has "
                                   "*CONTROL_UNITS)")
    r.add_argument("--strict", action="store_true", help="a deck keyword spg-jax does not understand is an error")
    r.add_argument("--out", help="output folder (default runs/SCENE); must be empty or new unless --overwrite")
    r.add_argument("--overwrite", action="store_true",
                   help="clear the output folder first (only a folder that holds an earlier spg-jax run)")
    r.add_argument("--resume", metavar="DIR",
                   help="continue the interrupted run in DIR (its scene.toml and checkpoint) to the result of an uninterrupted run")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scene field, e.g. material.E=2e11")
    r.add_argument("--preset", help="a preset defined by the scene")
    r.add_argument("--precision", choices=["f32", "f64"])
    r.add_argument("--no-frames", action="store_true", help="skip the ParaView frames")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--devices", type=int, metavar="N",
                   help="split the particles over N of the visible devices (default 1; GPUs, or a CPU split with "
                        "XLA_FLAGS=--xla_force_host_platform_device_count=N); a fixed kernel without a tool")
    r.set_defaults(func=_run)
    im = sub.add_parser("import", help="turn an LS-DYNA keyword deck into a scene (TOML and mesh)",
                        description="Import an LS-DYNA keyword deck: writes the scene (TOML) and its mesh (VTU, with "
                                    "the deck's node sets and parts) and reports what was understood. Needs "
                                    "pip install \"spg-jax[lsdyna]\".")
    im.add_argument("deck", help="the keyword file (*INCLUDE files are read from its folder)")
    im.add_argument("--out", required=True, help="scene file to write (.toml); the mesh goes beside it")
    im.add_argument("--units", help="the deck's unit system LENGTH-TIME-MASS[-TEMP], e.g. mm-ms-kg, m-s-kg (unless "
                                    "the deck has *CONTROL_UNITS)")
    im.add_argument("--strict", action="store_true", help="a keyword spg-jax does not understand is an error")
    im.add_argument("--overwrite", action="store_true", help="replace an existing scene file")
    im.set_defaults(func=_import)
    s = sub.add_parser("scenes", help="list the built-in scenes, or print one scene's resolved fields")
    s.add_argument("name", nargs="?", help="print this scene's resolved fields as TOML (built-in name or .toml file)")
    s.add_argument("--preset", help="with NAME: apply this preset")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="with NAME: apply an override")
    s.add_argument("--fields", action="store_true", help="describe every scene field with unit and default")
    s.add_argument("--parameters", action="store_true",
                   help="with NAME: list the scene's run parameters (what a study can vary and a calibration fit), "
                        "with value and unit")
    s.set_defaults(func=_scenes)
    st = sub.add_parser("study", help="run every combination of varied scene fields; overlaid plots and a table of peaks",
                        description="Run every combination of varied scene fields. Exit codes: 0 every run completed, "
                                    "2 bad input or output folder, 3 a run failed (study.csv says why), "
                                    "130 interrupted (a signal to any of its processes stops all).")
    st.add_argument("scene")
    st.add_argument("--vary", action="append", default=[], required=True, metavar="FIELD=V1,V2,...",
                    help="a scene field and its values, e.g. material.library=aisi304_m1,aisi304_m2 (repeatable: all combinations run)")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a fixed override for every run")
    st.add_argument("--preset", help="a preset defined by the scene")
    st.add_argument("--precision", choices=["f32", "f64"])
    st.add_argument("--out", help="output folder (default runs/study/SCENE); must be empty or new unless --overwrite")
    st.add_argument("--overwrite", action="store_true", help="clear the output folder of an earlier study first")
    st.add_argument("--no-batch", action="store_true", help="run the combinations one by one even where they could be vmapped together")
    st.add_argument("--quiet", action="store_true", help="no per-run lines")
    st.add_argument("--devices", type=int, metavar="N",
                    help="split a batch over N of the visible devices (default: all; GPUs, or a CPU split with "
                         "XLA_FLAGS=--xla_force_host_platform_device_count=N)")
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
    c = sub.add_parser("cache", help="where the compiled programs are kept, and how much; --clear removes them",
                       description="Every command keeps the programs it compiles on disk (JAX's persistent "
                                   "compilation cache), so that later commands with the same shapes skip their "
                                   "compilation. Location: $SPG_JAX_CACHE_DIR, else $XDG_CACHE_HOME/spg-jax/xla "
                                   "(~/.cache/spg-jax/xla); SPG_JAX_CACHE_DIR=off turns it off.")
    c.add_argument("--clear", action="store_true", help="remove the compiled programs")
    c.set_defaults(func=_cache)
    args = parser.parse_args(argv)
    if args.command != "cache":
        from .compilation_cache import enable

        enable()  # before the first compile
    if args.coordinator is not None or args.num_processes is not None or args.process_id is not None:
        if None in (args.coordinator, args.num_processes, args.process_id):
            print("spg-jax: error: a multi-process run needs --coordinator, --num-processes and --process-id",
                  file=sys.stderr)
            return 2
        from .devices import initialize_processes

        try:
            initialize_processes(args.coordinator, args.num_processes, args.process_id)
        except (ValueError, RuntimeError) as e:
            print(f"spg-jax: error: joining the processes at {args.coordinator}: {e}", file=sys.stderr)
            return 2
    try:
        return args.func(args)
    except KeyboardInterrupt:  # a second Ctrl-C during a run, or one outside the time loop
        print("spg-jax: aborted (files written so far are kept; a run folder's last checkpoint resumes)",
              file=sys.stderr)
        return INTERRUPTED
    except BrokenPipeError:  # output piped into a reader that stopped (spg-jax scenes | head)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush is silent
        return 0


if __name__ == "__main__":
    sys.exit(main())
