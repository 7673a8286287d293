"""Correctness and throughput on whatever device JAX sees, against the CPU results.

Runs, on the default JAX device (a GPU when one is visible, else the CPU):

1. the core correctness tests (``--tests``, default the SPG core, the integrator and the tool
   contact, without the slow ones) in a pytest subprocess on the same device;
2. the check scenes (``--scenes``, default the bar wave, the Taylor bar and the drilling quick and
   paper presets over their first ``--travel`` mm) in float64 and float32, timing each run's time
   loop.

For every run it prints the particle count, steps, the time loop's wall time, particle-steps/s and
the headline results (``spg_jax.analysis.HEADLINE``), the float32 results' relative differences
from the float64 ones on the same device, and each run's relative differences from the CPU
results stored in ``docs/data/device_check_cpu.json``. ``--write-reference`` (on the CPU) writes
that file; it is committed with the commit that changed the results. On a CPU the differences are
then run-to-run (zero to round-off). Results go to ``--out`` (JSON).

    python benchmarks/device_check.py [--precisions f64 f32] [--scenes bar_wave taylor_bar drilling_quick drilling_paper]
        [--travel 0.5] [--tests ...] [--no-tests] [--write-reference] [--out runs/device_check.json]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax

from spg_jax.analysis import HEADLINE
from spg_jax.output import device_description
from spg_jax.problem import setup
from spg_jax.runner import run
from spg_jax.scene import scene_digest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs" / "data" / "device_check_cpu.json"
TESTS = ["tests/test_spg_core.py", "tests/test_integrate.py", "tests/test_tool_contact.py"]
FEED = 1.6667e-3  # m/s: the drilling scene's physical feed (its tool.feed)


def check_runs(travel_mm: float) -> dict:
    """Name -> (scene, preset, overrides) of the check runs; drilling over ``travel_mm`` of travel
    (the tip starts 0.1 mm above the plate, so 0.5 mm of travel takes it 0.4 mm into the 1.5 mm sheet)."""
    end_time = travel_mm * 1e-3 / FEED  # s of physical time
    return {
        "bar_wave": ("bar_wave", None, {}),
        "taylor_bar": ("taylor_bar", None, {}),
        "drilling_quick": ("drilling", "quick", {"time.end_time": end_time}),
        "drilling_paper": ("drilling", "paper", {"time.end_time": end_time}),
    }


def run_one(scene: str, preset, overrides: dict, precision: str) -> dict:
    """One run without frames on the default device: cost and headline results."""
    t0 = time.perf_counter()
    problem = setup(scene, overrides=overrides, preset=preset, precision=precision)
    setup_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the run's own warnings (in its summary) are not what is checked here
        result = run(problem, Path(tmp) / "run", progress=False, write_frames=False)
    s = result.summary
    analysis = problem.scene.get("analysis", "")
    headline = {k: s[k] for k in HEADLINE.get(analysis, ()) if isinstance(s.get(k), (int, float))
                and not isinstance(s.get(k), bool)}
    return {
        "scene_digest": scene_digest({**problem.scene, "output": {k: v for k, v in problem.scene["output"].items()
                                                                  if k != "precision"}}),
        "status": s["status"], "particles": problem.n, "steps": s["n_steps"], "setup_s": setup_s,
        "time_loop_s": s["wall_s"], "compile_s": s["compile_s"], "particle_steps_per_s": s["particle_steps_per_s"],
        "energy_error": s["energy_error"], "headline": headline,
    }


def relative_differences(result: dict, reference: dict | None) -> dict:
    """Headline key -> (value - reference) / |reference| (NaN where the reference lacks it); empty
    without a reference or when the reference ran another scene (regenerate it: --write-reference)."""
    if reference is None or reference.get("scene_digest") != result["scene_digest"]:
        return {}
    out = {}
    for key, value in result["headline"].items():
        ref = reference["headline"].get(key)
        out[key] = (value - ref) / abs(ref) if ref not in (None, 0) else float("nan")
    return out


def run_tests(tests: list[str]) -> dict:
    """The tests in a pytest subprocess on the same device; its exit code and last lines."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-rf", "-m", "not slow", *tests]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    tail = (proc.stdout + proc.stderr).strip().splitlines()[-15:]
    return {"command": " ".join(cmd[2:]), "returncode": proc.returncode, "wall_s": time.perf_counter() - t0,
            "tail": tail}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precisions", nargs="+", choices=["f64", "f32"], default=["f64", "f32"])
    ap.add_argument("--scenes", nargs="+", choices=sorted(check_runs(1.0)), default=sorted(check_runs(1.0)))
    ap.add_argument("--travel", type=float, default=0.5, help="mm of tool travel of the drilling runs")
    ap.add_argument("--tests", nargs="+", default=TESTS)
    ap.add_argument("--no-tests", action="store_true")
    ap.add_argument("--write-reference", action="store_true",
                    help=f"store these results as the CPU reference ({REFERENCE.relative_to(ROOT)}); CPU only")
    ap.add_argument("--out", default="runs/device_check.json")
    args = ap.parse_args()

    device = jax.devices()[0]
    if args.write_reference and device.platform != "cpu":
        ap.error(f"--write-reference needs the CPU; the default device is {device.platform}")
    reference = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else None
    if reference is not None and not math.isclose(reference.get("travel_mm", args.travel), args.travel):
        print(f"note: the CPU reference drilled {reference['travel_mm']} mm, this run {args.travel} mm: "
              "the drilling differences compare different runs")
    report = {"device": device_description(), "platform": device.platform, "travel_mm": args.travel,
              "runs": {}, "differences_from_cpu": {}}
    print(f"device: {report['device']}")
    if not args.no_tests:
        report["tests"] = run_tests(args.tests)
        status = "passed" if report["tests"]["returncode"] == 0 else "FAILED"
        print(f"tests {status} ({report['tests']['wall_s']:.0f} s): {report['tests']['command']}")
        if status == "FAILED":
            print("\n".join(report["tests"]["tail"]))
    runs = check_runs(args.travel)
    for name in args.scenes:
        scene, preset, overrides = runs[name]
        for precision in args.precisions:
            key = f"{name}/{precision}"
            result = run_one(scene, preset, overrides, precision)
            report["runs"][key] = result
            ref = (reference or {}).get("runs", {}).get(key)
            diff = relative_differences(result, ref)
            if ref is not None and not diff and not args.write_reference:
                print(f"note: the CPU reference of {key} ran another scene (regenerate it on a CPU with --write-reference)")
            report["differences_from_cpu"][key] = diff
            worst = max((abs(v) for v in diff.values() if not math.isnan(v)), default=float("nan"))
            print(f"{key:22s} {result['status']:10s} N {result['particles']:6d} steps {result['steps']:6d} "
                  f"loop {result['time_loop_s']:7.2f} s {result['particle_steps_per_s'] / 1e6:7.3f} M p-steps/s  "
                  f"largest headline difference from the CPU: {worst:.2e}")
            for k, v in result["headline"].items():
                d = diff.get(k)
                print(f"    {k:28s} {v:14.6g}" + (f"   {d:+.2e}" if d is not None else ""))
        if {"f64", "f32"} <= set(args.precisions):
            f32, f64 = report["runs"][f"{name}/f32"], report["runs"][f"{name}/f64"]
            diff = relative_differences(f32, f64)
            report["differences_f32_from_f64"] = {**report.get("differences_f32_from_f64", {}), name: diff}
            print("    f32 against f64 on this device: " + ", ".join(f"{k} {v:+.1e}" for k, v in diff.items()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"-> {out}")
    if args.write_reference:
        REFERENCE.write_text(json.dumps({"device": report["device"], "travel_mm": args.travel,
                                         "runs": report["runs"]}, indent=1) + "\n")
        print(f"-> {REFERENCE}")
    tests_failed = not args.no_tests and report["tests"]["returncode"] != 0
    return 1 if tests_failed or any(r["status"] != "completed" for r in report["runs"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
