"""The speed–accuracy map: what each knob that costs time costs in accuracy (``spg-jax bench tradeoff``).

A *plan* is a scene, a base configuration and a list of *points*: the base with one knob moved
(particle spacing, support size DX, kernel-update interval SMSTEP, float32, time and mass
scaling). Every point runs in its own Python process (``python -m spg_jax.tradeoff --point``),
so the peak resident memory it reports (``ru_maxrss``) is that run's own, and the JAX compile
cache of one point does not shorten another's compile time. A finished point is not run again:
its ``result.json`` stays in ``OUT/SCENE/NAME/``, so a sweep can be stopped and resumed.

Errors (fractions, signed where a single output is compared):

* ``taylor_bar``: final length and impact-face radius against the FE reference at 80 us
  (``analysis.TAYLOR_REFERENCE``, docs/references.md);
* ``bar_wave``: wave speed and stress jump against the uniaxial-strain solution;
* ``drilling``: peak and mean filtered thrust and torque against the plan's reference run
  (the finest setting of every knob at once that this machine affords), and the curve error,
  the RMS difference of the filtered curve on the reference's travel grid over the reference's
  peak.

The headline error of a point is the largest magnitude among its errors. The recommended
settings follow from the measured table by fixed rules (``RULES``): the cheapest completed
point (by wall time) whose headline error is at most 10 % ("fast look"), 3 % ("design study")
or 1 % ("final answer"; if no point reaches 1 %, the most accurate one).

Observed convergence order under refinement (``convergence_orders``): for consecutive spacing
levels h1 > h2 with errors e1, e2, p = ln(|e1| / |e2|) / ln(h1 / h2).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import resource
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

RULES = (("fast look", 0.10), ("design study", 0.03), ("final answer", 0.01))


@dataclasses.dataclass(frozen=True)
class Point:
    """One run of a plan: ``name`` (folder), the ``knob`` it moves and its ``value`` label,
    the scene ``overrides`` (``key=value`` strings, on top of the plan's preset and base) and
    the ``precision``."""

    name: str
    knob: str
    value: str
    overrides: tuple = ()
    precision: str = "f64"


@dataclasses.dataclass(frozen=True)
class Plan:
    """A scene's sweep: ``preset`` and ``base`` overrides shared by every point, the points, and
    for scenes without an analytic reference the ``reference`` point the errors are taken against."""

    scene: str
    preset: str | None
    base: tuple
    points: tuple
    reference: Point | None = None
    description: str = ""


def _dx(v: float) -> tuple:
    return tuple(f"spg.{k}={v}" for k in ("DX", "DY", "DZ"))


TAYLOR = Plan(
    scene="taylor_bar", preset=None, base=("geometry.spacing=1.067e-3",),
    description="Taylor bar (bilinear copper, 227 m/s, 80 us; base: 1.067 mm, 1,271 particles, DX 1.6, "
                "total-Lagrangian kernel, adaptive step), errors against the FE reference",
    points=(
        Point("base", "base", "1.067 mm, DX 1.6, TL, f64"),
        Point("h0.8", "spacing", "0.8 mm", ("geometry.spacing=0.8e-3",)),
        Point("h0.6", "spacing", "0.6 mm", ("geometry.spacing=0.6e-3",)),
        Point("dx1.4", "DX", "1.4", _dx(1.4)),
        Point("dx1.8", "DX", "1.8", _dx(1.8)),
        Point("dx2.0", "DX", "2.0", _dx(2.0)),
        Point("ul_s1", "SMSTEP", "KERNEL 0, SMSTEP 1", ("spg.total_lagrangian=false", "spg.KERNEL=0", "spg.SMSTEP=1")),
        Point("ul_s15", "SMSTEP", "KERNEL 0, SMSTEP 15", ("spg.total_lagrangian=false", "spg.KERNEL=0", "spg.SMSTEP=15")),
        Point("ul_s30", "SMSTEP", "KERNEL 0, SMSTEP 30", ("spg.total_lagrangian=false", "spg.KERNEL=0", "spg.SMSTEP=30")),
        Point("f32", "precision", "float32", (), "f32"),
        Point("ms3e-7", "mass scaling", "mass_scaling_dt 0.3 us", ("time.mass_scaling_dt=3.0e-7",)),
        Point("ms6e-7", "mass scaling", "mass_scaling_dt 0.6 us", ("time.mass_scaling_dt=6.0e-7",)),
    ),
)

BAR_WAVE = Plan(
    scene="bar_wave", preset=None, base=(),
    description="elastic bar wave (uniaxial strain), errors against c_P and rho c_P v",
    points=(
        Point("h4", "spacing", "4 mm", ("geometry.spacing=0.004", "geometry.hi=[0.076,0.008,0.008]",
                                         'bc.2.set={plane={axis="y",value=0.008}}',
                                         'bc.4.set={plane={axis="z",value=0.008}}')),
        Point("base", "spacing", "2 mm", ()),
        Point("h1", "spacing", "1 mm", ("geometry.spacing=0.001",)),
        Point("f32", "precision", "2 mm, float32", (), "f32"),
    ),
)

_DRILL_REF = ("geometry.spacing=0.4e-3", "time.time_scale=800.0", "time.mass_scaling_dt=0.6e-6", "spg.SMSTEP=15")
DRILLING = Plan(
    scene="drilling", preset="quick_uniform", base=(),
    description="friction drilling, quick_uniform preset (the 18 mm disk uniform at 0.5 mm, 4,580 particles, time_scale "
                "1600, mass_scaling_dt 1.2 us, SMSTEP 30, DX 1.6), errors against the reference run",
    reference=Point("reference", "reference", "0.4 mm, time_scale 800, mass dt 0.6 us, SMSTEP 15", _DRILL_REF),
    points=(
        Point("base", "base", "quick_uniform preset"),
        Point("h0.6", "spacing", "0.6 mm", ("geometry.spacing=0.6e-3",)),
        Point("h0.4", "spacing", "0.4 mm", ("geometry.spacing=0.4e-3",)),
        Point("dx1.4", "DX", "1.4", _dx(1.4)),
        Point("dx1.8", "DX", "1.8", _dx(1.8)),
        Point("dx2.0", "DX", "2.0", _dx(2.0)),
        Point("s5", "SMSTEP", "5", ("spg.SMSTEP=5",)),
        Point("s15", "SMSTEP", "15", ("spg.SMSTEP=15",)),
        Point("f32", "precision", "float32", (), "f32"),
        Point("ts800", "time scaling", "time_scale 800", ("time.time_scale=800.0",)),
        Point("ts3200", "time scaling", "time_scale 3200", ("time.time_scale=3200.0",)),
        Point("ms0.6", "mass scaling", "mass_scaling_dt 0.6 us", ("time.mass_scaling_dt=0.6e-6",)),
        Point("ms2.4", "mass scaling", "mass_scaling_dt 2.4 us", ("time.mass_scaling_dt=2.4e-6",)),
    ),
)

PLANS = {p.scene: p for p in (TAYLOR, BAR_WAVE, DRILLING)}


# ---------------------------------------------------------------- one point (child process)

def _point_main(spec: dict) -> int:
    """Run one point and write ``result.json`` (run in a fresh process by ``run_point``)."""
    from .output import write_summary
    from .scene import SceneError
    from .summary import RunWarning
    from .runner import SimulationError, run
    from .problem import setup

    out = Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").unlink(missing_ok=True)  # a point that did not finish runs again
    t0 = time.perf_counter()
    result = {"status": "failed", "error": None, "load_before": os.getloadavg()[0]}
    try:
        problem = setup(spec["scene"], overrides=list(spec["overrides"]), preset=spec["preset"], precision=spec["precision"])
        result["setup_s"] = time.perf_counter() - t0
        with warnings.catch_warnings():  # run warnings are in the summary's "warnings"
            warnings.simplefilter("ignore", RunWarning)
            res = run(problem, out, progress=False, write_frames=False, mode="overwrite")
        result.update(res.summary)  # with the scene's analysis
    except (SimulationError, SceneError) as e:
        result["error"] = f"{type(e).__name__}: {e}"
        summary_path = out / "summary.json"  # a stopped run still wrote its summary
        if summary_path.exists():
            old = json.loads(summary_path.read_text())
            result.update({k: old[k] for k in ("n_particles", "n_steps", "wall_s", "compile_s", "precision", "device")
                           if k in old})
    usage = resource.getrusage(resource.RUSAGE_SELF)
    result.update({
        "total_s": time.perf_counter() - t0,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "peak_rss_mib": usage.ru_maxrss / 1024.0,  # Linux: KiB
        "load_after": os.getloadavg()[0],
    })
    write_summary(out / "result.json", result)
    return 0


def run_point(plan: Plan, point: Point, out_root: Path, force: bool = False) -> dict:
    """Run ``point`` of ``plan`` in a child process (unless already done); return its result."""
    out = out_root / plan.scene / point.name
    path = out / "result.json"
    if path.exists() and not force:
        return json.loads(path.read_text())
    spec = {"scene": plan.scene, "preset": plan.preset, "overrides": list(plan.base) + list(point.overrides),
            "precision": point.precision, "out": str(out)}
    proc = subprocess.run([sys.executable, "-m", "spg_jax.tradeoff", "--point", json.dumps(spec)],
                          capture_output=True, text=True)
    if not path.exists():
        raise RuntimeError(f"tradeoff point {plan.scene}/{point.name} died (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(path.read_text())


# ---------------------------------------------------------------- errors

def _curve_error(out_root: Path, plan: Plan, name: str, column: str) -> float:
    """RMS of (point - reference) of a filtered drilling curve on the reference's travel grid,
    over the reference's peak (NaN if either history is missing)."""
    from .output import read_history_csv

    ref_path = out_root / plan.scene / plan.reference.name / "history.csv"
    pt_path = out_root / plan.scene / name / "history.csv"
    if not (ref_path.exists() and pt_path.exists()):
        return float("nan")
    ref, pt = read_history_csv(ref_path), read_history_csv(pt_path)
    x_ref, x_pt = ref["tool_travel_m"], pt["tool_travel_m"]
    inside = x_ref <= x_pt[-1]  # a stopped run is compared over the travel it reached
    y = np.interp(x_ref[inside], x_pt, pt[column])
    return float(np.sqrt(np.mean((y - ref[column][inside]) ** 2)) / np.max(ref[column]))


_DRILLING_ERRORS = {"peak_thrust_filtered_N": "peak_thrust_error", "peak_torque_filtered_Nm": "peak_torque_error",
                    "mean_thrust_filtered_N": "mean_thrust_error", "mean_torque_filtered_Nm": "mean_torque_error"}


def point_errors(plan: Plan, result: dict, ref: dict | None, out_root: Path, name: str) -> dict:
    """The errors of one point (fractions); empty for a failed run."""
    if result.get("status") != "completed":
        return {}
    if plan.scene == "taylor_bar":
        return {"length_error": result["final_length_mm"] / result["reference_final_length_mm"] - 1.0,
                "radius_error": result["final_radius_mm"] / result["reference_final_radius_mm"] - 1.0}
    if plan.scene == "bar_wave":
        return {"wave_speed_error": result["wave_speed_error"], "stress_jump_error": result["stress_jump_error"]}
    if ref is None or ref.get("status") != "completed":
        return {}
    out = {name: result[key] / ref[key] - 1.0 for key, name in _DRILLING_ERRORS.items()}
    out["thrust_curve_error"] = _curve_error(out_root, plan, name, "thrust_filtered_N")
    out["torque_curve_error"] = _curve_error(out_root, plan, name, "torque_filtered_Nm")
    return out


def headline(errors: dict) -> float:
    """Largest error magnitude of a point (NaN when it has none)."""
    vals = [abs(v) for v in errors.values() if np.isfinite(v)]
    return max(vals) if vals else float("nan")


def convergence_orders(rows: list[dict], key: str) -> list[dict]:
    """Observed order between consecutive spacing levels of the ``spacing`` (and base) rows."""
    levels = sorted(((r["spacing_mm"], r["errors"].get(key)) for r in rows
                     if r["knob"] in ("spacing", "base") and r["status"] == "completed"
                     and r["errors"].get(key) is not None), reverse=True)
    out = []
    for (h1, e1), (h2, e2) in zip(levels, levels[1:]):
        p = math.log(abs(e1) / abs(e2)) / math.log(h1 / h2) if e1 and e2 else float("nan")
        out.append({"h1_mm": h1, "h2_mm": h2, "e1": e1, "e2": e2, "order": p})
    return out


def recommend(rows: list[dict]) -> dict:
    """Recommended settings per ``RULES`` from the measured rows. Where no point meets a limit
    and the plan has a completed reference run, the reference settings are recommended: they are
    the only ones known to be that close to the reference (an error picked below the limit by
    cancellation, e.g. a smaller support offsetting a coarse spacing, is no recommendation).
    Without a reference, the final answer falls back to the most accurate point."""
    done = [r for r in rows if r["status"] == "completed" and np.isfinite(r["error"]) and r["knob"] != "reference"]
    ref = next((r for r in rows if r["knob"] == "reference" and r["status"] == "completed"), None)
    rec = {}
    for label, limit in RULES:
        ok = [r for r in done if r["error"] <= limit]
        if ok:
            pick = min(ok, key=lambda r: r["wall_s"])
            rec[label] = {"point": pick["name"], "setting": pick["value"], "error": pick["error"],
                          "wall_s": pick["wall_s"], "rule": f"cheapest with error <= {limit:.0%}"}
        elif ref is not None:
            rec[label] = {"point": ref["name"], "setting": ref["value"], "error": None, "wall_s": ref["wall_s"],
                          "rule": f"no cheaper point reaches {limit:.0%}: the reference settings (their own error unmeasured)"}
        elif label == "final answer" and done:
            pick = min(done, key=lambda r: r["error"])
            rec[label] = {"point": pick["name"], "setting": pick["value"], "error": pick["error"],
                          "wall_s": pick["wall_s"], "rule": f"no point reaches {limit:.0%}: the most accurate one"}
        else:
            rec[label] = None
    return rec


def pareto(rows: list[dict]) -> set:
    """Names of the completed points (not the reference) that no other point beats in both wall
    time and error."""
    done = [r for r in rows if r["status"] == "completed" and np.isfinite(r["error"]) and r["knob"] != "reference"]
    return {r["name"] for r in done
            if not any(o["wall_s"] <= r["wall_s"] and o["error"] <= r["error"]
                       and (o["wall_s"] < r["wall_s"] or o["error"] < r["error"]) for o in done)}


# ---------------------------------------------------------------- the sweep

def _row(plan: Plan, point: Point, result: dict, ref: dict | None, out_root: Path) -> dict:
    errors = point_errors(plan, result, ref, out_root, point.name)
    steps, n = result.get("n_steps"), result.get("n_particles")
    wall = result.get("wall_s", float("nan"))
    return {
        "scene": plan.scene, "name": point.name, "knob": point.knob, "value": point.value,
        "precision": point.precision, "status": result.get("status"), "error_message": result.get("error"),
        "n_particles": n, "n_steps": steps, "spacing_mm": _spacing_mm(plan, point),
        "wall_s": wall, "compile_s": result.get("compile_s", float("nan")), "cpu_s": result.get("cpu_s"),
        "particle_steps_per_s": result.get("particle_steps_per_s", float("nan")),
        "peak_rss_mib": result.get("peak_rss_mib"), "energy_error": result.get("energy_error"),
        "load": max(result.get("load_before", 0.0), result.get("load_after", 0.0)),
        "errors": errors, "error": headline(errors), "outputs": {k: result.get(k) for k in _OUTPUTS[plan.scene]},
        "device": result.get("device"),
    }


_OUTPUTS = {
    "taylor_bar": ("final_length_mm", "final_radius_mm", "max_eps_p"),
    "bar_wave": ("wave_speed_m_s", "stress_jump_Pa"),
    "drilling": ("peak_thrust_filtered_N", "peak_torque_filtered_Nm", "mean_thrust_filtered_N", "mean_torque_filtered_Nm"),
}


def _spacing_mm(plan: Plan, point: Point) -> float:
    from .scene import load_scene

    for item in reversed(list(plan.base) + list(point.overrides)):
        if item.startswith("geometry.spacing="):
            return float(item.split("=", 1)[1]) * 1e3
    return load_scene(plan.scene, preset=plan.preset)["geometry"]["spacing"] * 1e3


def run_tradeoff(scene: str, out_dir="runs/tradeoff", only=None, report_only: bool = False, progress: bool = True) -> dict:
    """Run (or resume) a plan and write ``tradeoff.csv``, ``tradeoff.md`` and ``pareto.png``
    into ``out_dir/SCENE``. ``only``: point names to run (others are reported if already done).
    Returns {"rows", "recommended", "orders", "files"}."""
    if scene not in PLANS:
        raise ValueError(f"no trade-off plan for scene {scene!r}; plans: {sorted(PLANS)}")
    plan = PLANS[scene]
    root = Path(out_dir)
    points = ([plan.reference] if plan.reference else []) + list(plan.points)
    results = {}
    for p in points:
        path = root / plan.scene / p.name / "result.json"
        wanted = not report_only and (only is None or p.name in only)
        if wanted or path.exists():
            if progress and not path.exists():
                print(f"spg-jax bench tradeoff: {plan.scene}/{p.name} ({p.value}) ...", file=sys.stderr, flush=True)
            results[p.name] = run_point(plan, p, root) if wanted else json.loads(path.read_text())
            if progress:
                r = results[p.name]
                print(f"  {p.name:10s} {r.get('status'):9s} wall {r.get('wall_s', float('nan')):8.1f} s", file=sys.stderr)
    ref = results.get(plan.reference.name) if plan.reference else None
    rows = [_row(plan, p, results[p.name], ref, root) for p in points if p.name in results]
    rec = recommend(rows)
    orders = {k: convergence_orders(rows, k) for k in (_ORDER_KEYS.get(scene) or ())}
    files = write_report(plan, rows, rec, orders, root / plan.scene)
    return {"rows": rows, "recommended": rec, "orders": orders, "files": files}


_ORDER_KEYS = {"taylor_bar": ("length_error", "radius_error"), "bar_wave": ("wave_speed_error", "stress_jump_error")}


def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return format(v, spec)


def write_report(plan: Plan, rows: list[dict], rec: dict, orders: dict, folder: Path) -> list[Path]:
    """tradeoff.csv, tradeoff.md (tables, orders, recommendations) and pareto.png."""
    import csv

    from .output import device_description

    folder.mkdir(parents=True, exist_ok=True)
    err_keys = sorted({k for r in rows for k in r["errors"]})
    cols = ["name", "knob", "value", "precision", "status", "n_particles", "n_steps", "spacing_mm", "wall_s",
            "compile_s", "cpu_s", "particle_steps_per_s", "peak_rss_mib", "energy_error", "load", "error"]
    with open(folder / "tradeoff.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols + err_keys + list(_OUTPUTS[plan.scene]) + ["error_message"])
        for r in rows:
            w.writerow([r[c] for c in cols] + [r["errors"].get(k) for k in err_keys]
                       + [r["outputs"].get(k) for k in _OUTPUTS[plan.scene]] + [r["error_message"] or ""])
    front = pareto(rows)
    device = next((r["device"] for r in rows if r.get("device")), device_description())
    lines = [f"### `{plan.scene}`: {plan.description}", "",
             f"Device: {device}; jax {_jax_version()}; each point in its own process; wall = the time loop "
             f"(`wall_s`), compile = XLA compile of the chunk, peak RSS = the process's peak resident memory; "
             f"load = the 1-min load average around the run (2 = both cores busy). * = on the Pareto front.", "",
             "| point | knob | setting | prec. | status | particles | steps | wall s | compile s | M part-steps/s | "
             "peak RSS MiB | energy err | " + " | ".join(err_keys) + " | headline error | load |",
             "|" + "---|" * (13 + len(err_keys) + 1)]
    for r in rows:
        mark = "*" if r["name"] in front else ""
        status = r["status"] if r["status"] == "completed" else f"stopped: {(r['error_message'] or '')[:80]}"
        lines.append(
            f"| {r['name']}{mark} | {r['knob']} | {r['value']} | {r['precision']} | {status} | {r['n_particles']} | "
            f"{r['n_steps']} | {_fmt(r['wall_s'], '.1f')} | {_fmt(r['compile_s'], '.1f')} | "
            f"{_fmt(r['particle_steps_per_s'] / 1e6 if r['particle_steps_per_s'] else None, '.3f')} | "
            f"{_fmt(r['peak_rss_mib'], '.0f')} | {_fmt(r['energy_error'], '.2%')} | "
            + " | ".join(_fmt(r["errors"].get(k), "+.2%") for k in err_keys)
            + f" | {_fmt(r['error'], '.2%')} | {_fmt(r['load'], '.1f')} |")
    for key, table in orders.items():
        if table:
            lines += ["", f"Observed convergence order of `{key}` under refinement:", "",
                      "| h1 mm | h2 mm | error at h1 | error at h2 | order p |", "|---|---|---|---|---|"]
            lines += [f"| {o['h1_mm']:.3g} | {o['h2_mm']:.3g} | {o['e1']:+.3%} | {o['e2']:+.3%} | {_fmt(o['order'], '.2f')} |"
                      for o in table]
    lines += ["", "Recommended settings (rules in `spg_jax/tradeoff.py`):", ""]
    for label, _ in RULES:
        r = rec.get(label)
        error = "" if r is None or r["error"] is None else f"error {r['error']:.2%}, "
        lines.append(f"- **{label}**: " + (f"`{r['point']}` ({r['setting']}): {error}{r['wall_s']:.1f} s ({r['rule']})"
                                            if r else "no measured point qualifies"))
    md = folder / "tradeoff.md"
    md.write_text("\n".join(lines) + "\n")
    return [folder / "tradeoff.csv", md, plot_pareto(plan, rows, front, folder / "pareto.png")]


def _jax_version() -> str:
    import jax

    return jax.__version__


def plot_pareto(plan: Plan, rows: list[dict], front: set, path: Path) -> Path:
    """Headline error against wall time, one marker per knob, the Pareto front joined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["status"] == "completed" and np.isfinite(r["error"]) and r["error"] > 0]
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    for knob in dict.fromkeys(r["knob"] for r in done):
        pts = [r for r in done if r["knob"] == knob]
        ax.scatter([r["wall_s"] for r in pts], [r["error"] * 100 for r in pts], label=knob, s=36)
        for r in pts:
            ax.annotate(r["value"], (r["wall_s"], r["error"] * 100), fontsize=7, xytext=(3, 3), textcoords="offset points")
    fr = sorted((r for r in done if r["name"] in front), key=lambda r: r["wall_s"])
    if fr:
        ax.plot([r["wall_s"] for r in fr], [r["error"] * 100 for r in fr], "k--", lw=0.8, label="Pareto front")
    for label, limit in RULES:
        ax.axhline(limit * 100, color="0.7", lw=0.6)
        ax.text(ax.get_xlim()[0] if done else 1, limit * 100, f" {label} ({limit:.0%})", fontsize=7, va="bottom", color="0.4")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time of the time loop [s]")
    ax.set_ylabel("headline error [%]")
    ax.set_title(f"{plan.scene}: speed against accuracy")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spg_jax.tradeoff")
    ap.add_argument("--point", help=argparse.SUPPRESS)
    ap.add_argument("scenes", nargs="*")
    args = ap.parse_args(argv)
    if args.point:
        return _point_main(json.loads(args.point))
    for scene in args.scenes or sorted(PLANS):
        run_tradeoff(scene)
    return 0


if __name__ == "__main__":
    sys.exit(main())
