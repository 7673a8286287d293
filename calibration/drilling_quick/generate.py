"""Generate the synthetic drilling targets of this folder with spg-jax itself.

Runs the calibration forward model (``spg_jax.calibration.forward``: the run ``spg-jax run
drilling --preset quick_uniform`` makes, adaptive steps and kernel updates included) of the built-in
``drilling`` scene at the true values ``TRUE`` over the whole 6 mm plunge, and writes

* ``target.csv``: travel_mm, time_s (physical), thrust_N, torque_N_m at every time step;
* ``target_noise5.csv``: the same with Gaussian noise of 5 % of each curve's RMS (over the job's
  range) added to thrust and torque (seed ``SEED``);
* ``job.toml``: the job fitting material.A and tool.COF from 30 % off (``START``);
* ``target_rpm2000.csv`` and ``job_joint.toml``: the same at 2000 rpm (``SECOND``) and the job
  fitting both process conditions jointly;
* ``fingerprint.json``: the validated scene (preset and overrides applied) and a hash of the
  package's source, so that a recovery test sees when its targets are stale and regenerates them.

    python calibration/drilling_quick/generate.py                  # this folder
    python calibration/drilling_quick/generate.py --out /tmp/short --set time.end_time=0.36

``--set`` replaces or adds scene overrides (as ``spg-jax run --set``); ``--range LO HI`` (mm)
sets the job's abscissa window (default: from the first contact to the end of the run).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SCENE, PRESET = "drilling", "quick_uniform"
# the scene as users run it, with one override: graded bond failure over FS 0.4 x (1 -/+ 0.25).
# With the sharp rule which bonds break at which kernel update changes with the parameters, so
# the curves jump (+0.5 % of A moved the mean torque by -3.3 %); with the graded rule they are
# continuous in A and the gradient sees failure (README.md)
OVERRIDES = {"spg.failure_band": 0.5}
TRUE = {"material.A": 205.0e6, "tool.COF": 0.2}          # aisi304_m2 yield, the paper's COF
START = {"material.A": 266.5e6, "tool.COF": 0.14}       # +30 %, -30 %
BOUNDS = {"material.A": (1.0e8, 5.0e8), "tool.COF": (0.05, 0.6)}
UNITS = {"material.A": "Pa", "tool.COF": "-"}
NOISE, SEED = 0.05, 5
# the second process condition of the joint job (job_joint.toml): the spindle at 2000 rpm
SECOND = ("rpm2000", {"tool.rpm": 2000.0})
FILTER_WINDOW = 1.0e-4      # m: moving average over 0.1 mm of travel (the scene's tool.filter_window)


# modules that only consume what the forward computes (the fit and its report, the command
# line and its compilation cache, deck import, d3plot output): the targets do not depend on them
NOT_FORWARD = ("cli.py", "compilation_cache.py", "keyword_deck.py", "d3plot.py", "calibration/cli.py",
               "calibration/optimize.py", "calibration/levenberg_marquardt.py", "calibration/identifiability.py")


def fingerprint(overrides: dict) -> dict:
    """What the targets depend on: the validated scene and the package's source (sha256 of every
    module but ``NOT_FORWARD``)."""
    import hashlib

    import spg_jax
    from spg_jax.scene import load_scene

    src = hashlib.sha256()
    package = Path(spg_jax.__file__).parent
    for f in sorted(package.rglob("*.py")):
        if f.relative_to(package).as_posix() not in NOT_FORWARD:
            src.update(f.read_bytes())
    scene = {k: v for k, v in load_scene(SCENE, overrides, PRESET).items() if k != "preset"}
    return json.loads(json.dumps({"scene": scene, "source_sha256": src.hexdigest()}))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else repr(v)


def job_text(overrides: dict, range_m: tuple, second: tuple | None = None) -> str:
    """job.toml for these targets (scene overrides, abscissa window in m); with second = (name,
    overrides, window): the joint job, with that condition's target too."""
    ov = ", ".join(f'"{k}" = {_toml_value(v)}' for k, v in overrides.items())
    lines = [
        "# Written by generate.py (edits here are lost when it runs again): fit material.A and tool.COF",
        "# of the quick_uniform drilling preset (the uniform 0.5 mm disk) over the whole plunge, started 30 % off, to targets spg-jax generated at",
        f"# material.A = {TRUE['material.A']:g} Pa, tool.COF = {TRUE['tool.COF']:g} (see README.md)"
        + (f"; jointly with the test at {second[1]}." if second else "."),
        f'name = "drilling_quick{"_joint" if second else ""}"',
        f'scene = "{SCENE}"',
        f'preset = "{PRESET}"',
        f"overrides = {{ {ov} }}",
        "",
        "[gradient]",
        'mode = "auto"       # 2 parameters: forward mode',
        "",
        "[optimizer]",
        'method = "levenberg_marquardt"   # one residual Jacobian per iteration, no line search',
        "max_iter = 30",
        "ftol = 1e-4        # relative loss change that ends the fit (the default 1e-10 chases the forward's small jumps)",
        "xtol = 1e-3        # and a next step below 0.1 % of every parameter (the forward's loss jumps near the answer)",
        "",
        "[loss]",
        'metric = "mse"',
        'normalize = "rms"',
        "",
        "[uncertainty]",
        "forward_noise = true   # the forward's roughness in the standard errors: its loss jumps at the 0.3 % level",
        "noise_step = 2.0e-3    # of the parameters (the step schedule and kernel rebuilds move with them); 16 runs",
        "noise_points = 9",
    ]
    for n in TRUE:
        lines += ["", "[[parameter]]", f'name = "{n}"', f"start = {START[n]!r}",
                  f"lower = {BOUNDS[n][0]!r}", f"upper = {BOUNDS[n][1]!r}", f'unit = "{UNITS[n]}"']
    lines += [
        "", "[[target]]", 'name = "synthetic"', 'file = "target.csv"', 'abscissa = "travel_mm"',
        'curves = { thrust = "thrust_N", torque = "torque_N_m" }',
        f"range = [{range_m[0]!r}, {range_m[1]!r}]   # m of tool travel",
        "points = 200",
        f'filter = {{ kind = "moving_average", window = {FILTER_WINDOW!r} }}   # m', "",
    ]
    if second:
        name, ov2, (lo, hi) = second
        lines += [
            "[[target]]", f'name = "{name}"', f'file = "target_{name}.csv"', 'abscissa = "travel_mm"',
            'curves = { thrust = "thrust_N", torque = "torque_N_m" }',
            f"range = [{lo!r}, {hi!r}]   # m of tool travel", "points = 200",
            f'filter = {{ kind = "moving_average", window = {FILTER_WINDOW!r} }}   # m',
            "overrides = { " + ", ".join(f'"{k}" = {_toml_value(v)}' for k, v in ov2.items()) + " }", "",
        ]
    return "\n".join(lines)


def write_csv(path: Path, travel, t, thrust, torque, note: str) -> None:
    table = np.stack([np.asarray(travel) * 1e3, np.asarray(t), np.asarray(thrust), np.asarray(torque)], axis=1)
    header = (f"# {note}\n# spg-jax drilling --preset quick_uniform (spg.failure_band 0.5), calibration forward at "
              f"material.A = {TRUE['material.A']:g} Pa, tool.COF = {TRUE['tool.COF']:g}\n"
              "travel_mm,time_s,thrust_N,torque_N_m")
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.10e")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(HERE), help="output folder (default: this folder)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="scene override")
    p.add_argument("--range", nargs=2, type=float, metavar=("LO", "HI"), help="job window, mm of travel")
    args = p.parse_args(argv)

    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from spg_jax.calibration.forward import make_scene_forward
    from spg_jax.calibration.job import ParameterSpec
    from spg_jax.scene import parse_override

    overrides = dict(OVERRIDES)
    overrides.update(parse_override(s) for s in args.set)
    params = [ParameterSpec(n, TRUE[n], *BOUNDS[n], UNITS[n]) for n in TRUE]

    def curves(ov):
        """(travel m, physical time s, thrust N, torque N m) of the forward at TRUE, on the steps
        that advanced the clock (t: t^n x time_scale, where each step evaluates the contact)."""
        t0 = time.perf_counter()
        fwd = make_scene_forward(SCENE, params, ["thrust", "torque"], "travel", PRESET, ov)
        print(f"{fwd} (set-up and start check {time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        t0 = time.perf_counter()
        state, rec = jax.block_until_ready(jax.jit(fwd.run)({n: jnp.asarray(v) for n, v in TRUE.items()}))
        print(f"forward run: {time.perf_counter() - t0:.1f} s (with compilation)", file=sys.stderr)
        if not bool(fwd.usable(state)):
            raise SystemExit(f"the run is not usable (status {int(state.status)}, t = {float(state.time):.4g} s)")
        moved = np.asarray(fwd.genuine(rec))
        travel, thrust, torque = (np.asarray(rec[k])[moved] for k in ("tool_travel_m", "thrust_N", "torque_Nm"))
        t = np.concatenate([[0.0], np.asarray(rec["time_s"])[moved][:-1]]) * fwd.time_scale
        return travel, t, thrust, torque

    def window(travel, thrust):
        if args.range:
            lo, hi = args.range[0] * 1e-3, args.range[1] * 1e-3
        else:  # from the first contact (rounded up to 0.01 mm) to the end (rounded down)
            lo, hi = math.ceil(travel[np.argmax(thrust > 0)] * 1e5) / 1e5, math.floor(travel[-1] * 1e5) / 1e5
        return max(lo, float(travel[0])), math.floor(min(hi, float(travel[-1])) * 1e5) / 1e5

    travel, t, thrust, torque = curves(overrides)
    lo, hi = window(travel, thrust)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "target.csv", travel, t, thrust, torque, "synthetic, noise-free")
    rng = np.random.default_rng(SEED)
    win = (travel >= lo) & (travel <= hi)
    noisy = [y + NOISE * np.sqrt(np.mean(y[win] ** 2)) * rng.standard_normal(y.size) for y in (thrust, torque)]
    write_csv(out / "target_noise5.csv", travel, t, *noisy,
              f"synthetic with Gaussian noise of {NOISE:.0%} of each curve's RMS over [{lo * 1e3:g}, {hi * 1e3:g}] mm, seed {SEED}")
    (out / "job.toml").write_text(job_text(overrides, (lo, hi)), encoding="utf-8")
    name, ov2 = SECOND
    travel2, t2, thrust2, torque2 = curves({**overrides, **ov2})
    write_csv(out / f"target_{name}.csv", travel2, t2, thrust2, torque2, f"synthetic, noise-free, at {ov2}")
    (out / "job_joint.toml").write_text(job_text(overrides, (lo, hi), (name, ov2, window(travel2, thrust2))),
                                        encoding="utf-8")
    (out / "fingerprint.json").write_text(json.dumps(fingerprint(overrides), indent=1) + "\n", encoding="utf-8")
    print(f"wrote {out}/target.csv, target_noise5.csv, job.toml, target_{name}.csv, job_joint.toml, fingerprint.json: "
          f"{travel.size} steps, travel "
          f"{travel[0] * 1e3:.3f}..{travel[-1] * 1e3:.3f} mm, peak thrust {thrust.max():.4g} N, peak torque "
          f"{torque.max():.4g} N m, window [{lo * 1e3:g}, {hi * 1e3:g}] mm", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
