"""Parameter studies: ``spg-jax study SCENE --vary FIELD=V1,V2,... [--vary ...]``.

Every combination of the varied scene fields is set up; combinations that differ only in
values (run parameters, ``parameters.RunParams``: material, velocities and the tool's rpm and
feed, wall, contact or failure parameters; or values of the set-up's arrays: same particles,
capacities and static settings) run as one ``vmap``-ed batch (``runner.run_batch``: one compile, all members advance together,
which amortizes the per-step overhead that dominates small scenes on a CPU), the others one after
the other (``runner.run``). A run that stops (``SimulationError``) is recorded with its message
and the study goes on. Outputs in the study folder:

* ``study.csv``: one row per run: the varied values, status, wall and compile time (s), the energy
  error, the peak and mean of every study output as ``spg-jax run`` reports them (the filtered
  thrust and torque of the drilling analysis; a probe's raw maximum and mean), and the scene
  analysis's headline results;
* ``OUTPUT.png`` per output: the runs' curves overlaid, against tool travel (mm) for scenes
  with a tool, else against time (s);
* ``study.json``: the same table with each run's full summary;
* ``runs/NN/``: each run's summary.json and history.csv.

Study outputs: filtered thrust (N) and torque (N m) when the scene has a tool (raw if no filter
is set), else the scene's probes.
"""
from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import time
import warnings
from pathlib import Path

import numpy as np

from .scene import SceneError, load_raw, parse_override

__all__ = ["Study", "parse_vary", "combinations", "run_study"]


def parse_vary(items) -> list[tuple[str, list]]:
    """['material.A=2e8,3e8', ...] -> [('material.A', [2e8, 3e8]), ...] (values as TOML literals).

    A value list is split at commas outside brackets and quotes, so a list value can be varied:
    ``tool.origin=[0,0,1e-4],[0,0,2e-4]``. Fields joined by ``+`` are varied together (each run
    sets all of them to the value): ``spg.DX+spg.DY+spg.DZ=1.6,1.8``.
    """
    out = []
    for item in items:
        if "=" not in item:
            raise SceneError(f"--vary {item!r}: expected FIELD=V1,V2,..., e.g. material.A=2.05e8,2.8e8")
        key, text = item.split("=", 1)
        if any(not k.strip() for k in key.split("+")):
            raise SceneError(f"--vary {item!r}: an empty field name in {key!r}")
        values = [parse_override(f"{key.split('+')[0]}={v}")[1] for v in _split_values(text)]
        if not values or any(v == "" for v in values):
            raise SceneError(f"--vary {item!r}: give at least one value after '='")
        if key.strip() in (k for k, _ in out):
            raise SceneError(f"--vary {key.strip()!r} is given twice: list all its values in one --vary")
        out.append((key.strip(), values))
    return out


def _split_values(text: str) -> list[str]:
    parts, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
            continue
        cur += ch
    parts.append(cur.strip())
    return parts


def combinations(varies) -> list[dict]:
    """Cartesian product of the varied values: [{field: value, ...}, ...] in --vary order."""
    keys = [k for k, _ in varies]
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in varies))]


@dataclasses.dataclass
class Study:
    """Results of ``run_study``: rows (one dict per run: varied values, status, peaks) and each
    run's history (None for a run that failed before its first chunk)."""

    rows: list
    histories: list
    outputs: tuple
    abscissa: str
    out_dir: Path | None


def _outputs(scene: dict) -> tuple[str, ...]:
    if scene["tool"]["enabled"]:
        suffix = "_filtered" if scene["tool"]["filter_window"] > 0 else ""
        return (f"thrust{suffix}_N", f"torque{suffix}_Nm")
    return tuple(p["name"] for p in scene["probe"])


def _label(values: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items())


def run_study(scene, varies, preset=None, overrides=None, precision=None, out_dir=None, progress=False,
              batch=True, overwrite=False, command=None, devices: int | None = None) -> Study:
    """Run every combination of ``varies`` ([(field, [values])], see ``parse_vary``) on ``scene``
    (name, path or dict) with ``preset`` and ``overrides`` (--set items) applied first.

    batch: run the combinations as one ``vmap``-ed batch when they differ only in values (same
    particles, kernel capacities and static settings: ``runner.batchable``), else one by one.
    devices: how many of the visible devices share a batch (None: all; ``devices``): its
    members are split over them; one-by-one runs use the default device. Under several
    processes (``devices.initialize_processes``) every process runs the study, the batches span
    the devices of all of them, and only process 0 writes ``out_dir``.
    A batch whose capacity (kernel or contact) overflows is rerun one by one (``run`` regrows capacities).
    out_dir: must be new or empty, or an earlier study's folder with ``overwrite`` (cleared);
    it gets a ``run.json`` (command, versions, device, times) like a run's folder. A run that is
    interrupted (SIGINT / SIGTERM) ends the study: the runs not started are reported as such."""
    from .analysis import HEADLINE
    from .devices import batch_devices
    from .output import device_description, write_summary
    from .run_folder import claim, finish_provenance, start_provenance
    from .runner import BatchUnavailable, RunResult, SimulationError, batchable, run, run_batch
    from .summary import RunWarning
    from .problem import setup

    if not varies:
        raise SceneError("a study needs at least one --vary FIELD=V1,V2,...")
    import jax

    if jax.process_index() != 0:  # several processes share the batches: the first one writes
        out_dir, progress = None, False
    raw = scene if isinstance(scene, dict) else load_raw(scene)[0]
    combos = combinations(varies)
    for values in combos:  # every combination must be a valid scene before anything runs
        _check(scene, preset, overrides, values)
    try:
        batch_devices(len(combos), devices)
    except ValueError as e:
        raise SceneError(f"study: {e}") from None
    out = claim(out_dir, "overwrite" if overwrite else "new") if out_dir is not None else None
    provenance = start_provenance(out, device_description(), command, resumed=False) if out is not None else None
    problems = [setup(scene, overrides=list(overrides or []) + _sets(v), preset=preset, precision=precision) for v in combos]
    outputs = _outputs(problems[0].scene)
    abscissa = "tool_travel_m" if problems[0].scene["tool"]["enabled"] else "time_s"
    run_dirs = [out / "runs" / f"{i:02d}" if out is not None else None for i in range(len(combos))]
    results, batched = None, False
    if batch and len(problems) > 1 and batchable(problems) is None:
        t0 = time.perf_counter()
        try:
            results = run_batch(problems, run_dirs, devices=devices)
            batched = True
            walls = [(time.perf_counter() - t0) / len(problems)] * len(problems)
        except BatchUnavailable as e:  # a capacity overflow: one by one, with regrowth
            if progress:
                print(f"study: batch abandoned ({e}); running one by one", flush=True)
    if results is None:
        results, walls = [], []
        for i, problem in enumerate(problems):
            if any(isinstance(r, RunResult) and r.summary["status"] == "interrupted" for r in results):
                results.append(SimulationError("not run: the study was interrupted"))
                walls.append(0.0)
                continue
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():  # a run warning is in the run's summary and row
                    warnings.simplefilter("ignore", RunWarning)
                    # overwrite: a batch abandoned for a capacity overflow left its member folders
                    results.append(run(problem, run_dirs[i], progress=False, write_frames=False, mode="overwrite"))
            except SimulationError as e:
                results.append(e)
            walls.append(time.perf_counter() - t0)
            if progress:
                print(f"study {i + 1}/{len(combos)} {_label(combos[i])}: {walls[-1]:.1f} s", flush=True)
    rows, histories = [], []
    for i, (values, problem, res) in enumerate(zip(combos, problems, results)):
        row = {**values}
        if isinstance(res, SimulationError):
            summary, hist = _read_back(run_dirs[i]), None
            row["status"] = f"failed: {res}"
        else:
            summary, hist = res.summary, res.history
            row["status"] = summary["status"]
        row["warnings"] = "; ".join(summary.get("warnings", [])) if summary else ""
        row["batched"] = batched
        row["wall_s"] = walls[i]
        row["compile_s"] = summary.get("compile_s", float("nan")) if summary else float("nan")
        row["n_particles"] = problem.n
        row["energy_error"] = summary.get("energy_error", float("nan")) if summary else float("nan")
        for name in outputs:  # the run's own figures where its analysis reports them (filtered peaks)
            y = hist.get(name) if hist else None
            for stat, reduce in (("peak", np.max), ("mean", np.mean)):
                key = f"{stat}_{name}"
                if summary and key in summary:
                    row[key] = summary[key]
                else:
                    row[key] = float(reduce(y)) if y is not None and y.size else float("nan")
        for key in HEADLINE.get(problem.scene["analysis"], ()):  # and the rest of its headline results
            row.setdefault(key, summary.get(key, float("nan")) if summary else float("nan"))
        rows.append({**row, "summary": summary})
        histories.append(hist)
    study = Study([{k: v for k, v in r.items() if k != "summary"} for r in rows], histories, outputs, abscissa, out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_table(out / "study.csv", study.rows)
        write_summary(out / "study.json", {"scene": raw.get("name", str(scene)), "preset": preset,
                                           "vary": {k: v for k, v in varies}, "runs": rows})
        plot_study(study)
        finish_provenance(out, provenance, "completed" if all(r["status"] == "completed" for r in study.rows) else "failed")
    return study


def _toml(v) -> str:
    """A value back as the TOML literal that ``parse_override`` reads."""
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}={_toml(x)}" for k, x in v.items()) + "}"
    return repr(v)


def _sets(values: dict) -> list[str]:
    """--set items of one combination (a 'a+b' key sets both fields)."""
    return [f"{k.strip()}={_toml(v)}" for key, v in values.items() for k in key.split("+")]


def _check(scene, preset, overrides, values):
    from .scene import load_scene

    try:
        load_scene(scene, list(overrides or []) + _sets(values), preset)
    except SceneError as e:
        raise SceneError(f"study combination {_label(values)}: {e}") from None


def _read_back(run_dir) -> dict:
    if run_dir is None or not (Path(run_dir) / "summary.json").is_file():
        return {}
    return json.loads((Path(run_dir) / "summary.json").read_text())


def write_table(path, rows) -> Path:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (_toml(v) if isinstance(v, (list, dict)) else v) for k, v in r.items()})
    return Path(path)


def plot_study(study: Study) -> list[Path]:
    """One PNG per output with every completed run's curve overlaid."""
    from .output import plot_history

    paths = []
    scale, xlabel = (1e3, "tool travel [mm]") if study.abscissa == "tool_travel_m" else (1.0, "time [s]")
    for name in study.outputs:
        xs = [h[study.abscissa] * scale for h in study.histories if h is not None]
        if not xs:
            continue
        grid = np.linspace(min(x.min() for x in xs), max(x.max() for x in xs), 400)
        series = {}
        for row, h in zip(study.rows, study.histories):
            if h is None:
                continue
            label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in row.items() if k not in _NOT_VARIED and not k.startswith(("peak_", "mean_")))
            series[label] = _on_grid(h[study.abscissa] * scale, h[name], grid)
        paths.append(plot_history(study.out_dir / f"{name}.png", grid, series, xlabel=xlabel, ylabel=name))
    return paths


_NOT_VARIED = {"status", "warnings", "batched", "wall_s", "compile_s", "n_particles"}


def _on_grid(x, y, grid):
    """y(x) on a common grid (NaN outside the run's range), for overlaying runs of other lengths."""
    order = np.argsort(x, kind="stable")
    out = np.interp(grid, x[order], y[order])
    out[(grid < x.min()) | (grid > x.max())] = np.nan
    return out
