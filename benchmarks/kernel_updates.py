"""Kernel updates: SMSTEP independence of a large-deformation compression, and the
cost of the updates.

1. Upsetting of a Johnson–Cook steel block (4340 steel, rate term off, no heating), 6 x 6 x 6 mm:
   the bottom face is clamped (all components), the top face is a sticking platen pushed down
   at 20 m/s (ramped over 10 us) to 35 % engineering strain; the lateral faces are free, so the
   block barrels (an inhomogeneous flow: a homogeneous one would be reproduced exactly by any
   linearly consistent kernel and could not show an effect of the updates). A
   ``reaction_force`` probe on the pushed face gives the force history. Runs: KERNEL 0 (and 1)
   at SMSTEP 1, 5, 15, 30, and the total-Lagrangian kernel as a reference. For each: the force
   error against SMSTEP = 1 of the same scheme (RMS difference / peak force, raw and low-passed,
   and the peak-force difference), wall and compile time, steps, particle-steps/s and the cost
   per step relative to total Lagrangian.
2. The cost of one kernel rebuild (neighbour search + RK shape functions + transposed list) at
   8,192 particles: the jitted ``integrate.update_kernel`` and its parts, against one plain step.

Time step: ``time.safety`` is 0.5 here instead of 0.9. With kernel updates and no bond failure
the adaptive step only follows the deformation since the last update (F is reset to I), not the
stiffening of the rebuilt kernel in the compressed configuration, so at 0.9 every kernel-update
run goes unstable near 25-30 % strain (see docs/kernel_updates.md). At 0.5 the step stays below
0.9 of the critical step of the rebuilt kernel up to 35 % strain. (Fixed afterwards: the step is
now re-estimated at every rebuild; 0.5 is kept so reruns match the tables in the docs.)

    python benchmarks/kernel_updates.py            # ~1331 particles, KERNEL 0 and 1 (< 10 min, 2 cores)
    python benchmarks/kernel_updates.py --quick    # 343 particles, KERNEL 0 only (~2-3 min)
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from spg_jax.integrate import make_step, run_chunk, update_kernel  # noqa: E402
from spg_jax.output import device_description  # noqa: E402
from spg_jax.problem import initial_state, make_static, run_params, setup  # noqa: E402
from spg_jax.runner import run  # noqa: E402

SIZE = 6.0e-3  # m, block edge
VELOCITY = 20.0  # m/s, platen speed (strain rate 3.3e3 1/s; the elastic wave crosses the block in 1 us)
RAMP = 10.0e-6  # s
STRAIN = 0.35  # final engineering strain
SAFETY = 0.5
# neighbour-array capacity over the initial widest row: the default 1.5 (K = 48) overflows near
# 35 % strain (the widest row grows from 27 to ~50 in the compressed layers next to the platens),
# and ``run`` then regrows it and recompiles inside the measured wall time; 2.0 gives K = 56
CAPACITY_HEADROOM = 2.0
FILTER_WINDOW = 2.0e-6  # s, centred moving average for the low-passed comparison (two wave transits)
SCHEME_NAMES = {0: "updated Lagrangian (KERNEL 0)", 1: "Eulerian (KERNEL 1)", 2: "pseudo-Lagrangian (KERNEL 2)",
                "TL": "total Lagrangian"}


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line() -> str:
    return (f"{cpu_model()}, {os.cpu_count()} cores, {device_description()}, jax {jax.__version__}, "
            f"float64, load average {os.getloadavg()[0]:.2f}")


def compression_scene(spacing: float, spg: dict, *, size=SIZE, strain=STRAIN, velocity=VELOCITY, ramp=RAMP,
                      safety=SAFETY, frames=4) -> dict:
    """Scene of the block upsetting test (see module docstring); spg: the kernel fields."""
    top = {"plane": {"axis": "z", "value": size}}
    return {
        "name": "kernel_compression",
        "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [size, size, size], "spacing": spacing},
        "material": {"model": "johnson_cook", "library": "steel_4340", "C": 0.0},
        "spg": {"capacity_headroom": CAPACITY_HEADROOM, **spg},
        "time": {"end_time": strain * size / velocity + 0.5 * ramp, "safety": safety},
        "output": {"frames": frames},
        "bc": [{"name": "bottom", "set": {"plane": {"axis": "z", "value": 0.0}}, "fixed": ["x", "y", "z"]},
               {"name": "platen", "set": top, "velocity": [0.0, 0.0, -velocity], "ramp": ramp}],
        "probe": [{"name": "platen_force_N", "set": top, "quantity": "reaction_force", "component": "z"}],
    }


def platen_displacement(t, velocity=VELOCITY, ramp=RAMP):
    """Prescribed platen travel (m) at time t (s)."""
    t = np.asarray(t, float)
    return velocity * np.where(t < ramp, 0.5 * t * t / ramp, t - 0.5 * ramp)


def force_curve(history: dict):
    """(t (s), compressive platen force (N)) of a run. The reaction of step n acts at t^n, the
    record's time_s is t^{n+1}: shift by one step (the steps differ between runs)."""
    t = np.concatenate([[0.0], np.asarray(history["time_s"], float)[:-1]])
    return t, -np.asarray(history["platen_force_N"], float)


def lowpass(t_grid, f, window=FILTER_WINDOW):
    """Centred moving average over ``window`` seconds of f on the uniform grid t_grid."""
    n = max(1, int(round(window / (t_grid[1] - t_grid[0]))) | 1)
    c = np.concatenate([[0.0], np.cumsum(f)])
    i = np.arange(f.size)
    lo, hi = np.clip(i - n // 2, 0, f.size), np.clip(i + n // 2 + 1, 0, f.size)
    return (c[hi] - c[lo]) / (hi - lo)


def compare(ref, other, n_grid=2000):
    """Force-history differences of ``other`` against ``ref`` (each (t, F)) on a common time grid:
    RMS / peak of the reference (raw and low-passed) and the peak-force difference / peak."""
    t_end = min(ref[0][-1], other[0][-1])
    grid = np.linspace(0.0, t_end, n_grid)
    a, b = np.interp(grid, *ref), np.interp(grid, *other)
    peak = np.max(np.abs(a))
    fa, fb = lowpass(grid, a), lowpass(grid, b)
    return {
        "rms_rel": float(np.sqrt(np.mean((b - a) ** 2)) / peak),
        "rms_lowpass_rel": float(np.sqrt(np.mean((fb - fa) ** 2)) / np.max(np.abs(fa))),
        "peak_rel": float((np.max(other[1]) - np.max(ref[1])) / np.max(ref[1])),
        "max_lowpass_rel": float(np.max(np.abs(fb - fa)) / np.max(np.abs(fa))),
    }


def force_at_strain(curve, strain, size=SIZE, window=FILTER_WINDOW):
    """Low-passed force (N) when the platen has travelled strain * size."""
    t, f = curve
    grid = np.linspace(0.0, t[-1], 2000)
    fl = lowpass(grid, np.interp(grid, t, f), window)
    return float(np.interp(strain * size, platen_displacement(grid), fl))


def run_case(spacing, kernel, smstep, **scene_kw):
    spg = {"total_lagrangian": True} if kernel == "TL" else {"KERNEL": kernel, "SMSTEP": smstep}
    t0 = time.perf_counter()
    problem = setup(compression_scene(spacing, spg, **scene_kw))
    setup_s = time.perf_counter() - t0
    k0 = problem.model.kernel.capacity if problem.model.kernel is not None else problem.neighbor_capacity
    res = run(problem, progress=False, write_frames=False)
    s = res.summary
    curve = force_curve(res.history)
    return {
        "scheme": kernel, "smstep": smstep, "n": problem.n, "steps": s["n_steps"], "model_dt_s": s["model_dt_s"],
        "dt_min_s": s["model_dt_min_s"], "K0": k0, "K": s["neighbor_capacity"], "setup_s": setup_s,
        "compile_s": s["compile_s"], "wall_s": s["wall_s"], "particle_steps_per_s": s["particle_steps_per_s"],
        "us_per_step": 1e6 * s["wall_s"] / s["n_steps"], "energy_error": s["energy_error"],
        "max_eps_p": float(res.history["max_eps_p"][-1]), "peak_N": float(np.max(curve[1])),
        "F30_N": force_at_strain(curve, 0.30), "final_strain": float(platen_displacement(curve[0][-1]) / SIZE),
        "curve": curve,
    }


def compression_study(spacing, kernels, smsteps, **scene_kw):
    rows = []
    tl = run_case(spacing, "TL", None, **scene_kw)
    print(f"  total Lagrangian: {tl['steps']} steps, {tl['wall_s']:.1f} s", flush=True)
    rows.append(tl)
    for k in kernels:
        ref = None
        for m in smsteps:
            r = run_case(spacing, k, m, **scene_kw)
            ref = r if ref is None else ref
            r.update({f"vs_s1_{key}": v for key, v in compare(ref["curve"], r["curve"]).items()})
            r.update({f"vs_tl_{key}": v for key, v in compare(tl["curve"], r["curve"]).items()})
            r["cost_vs_tl"] = r["us_per_step"] / tl["us_per_step"]
            print(f"  KERNEL {k} SMSTEP {m}: {r['steps']} steps, {r['wall_s']:.1f} s, "
                  f"RMS/peak vs SMSTEP {smsteps[0]} {r['vs_s1_rms_rel']:.2%}", flush=True)
            rows.append(r)
    tl["cost_vs_tl"] = 1.0
    return rows


def print_compression_table(rows, smstep_ref):
    print(f"\n| scheme | SMSTEP | steps | dt min ns | K | compile s | wall s | M part-steps/s | µs/step "
          f"| cost/step vs TL | peak kN | F(30 %) kN | peak diff vs S{smstep_ref} | RMS/peak vs S{smstep_ref} "
          f"| RMS/peak low-pass | max low-pass diff | energy err |")
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        name = "TL" if r["scheme"] == "TL" else f"KERNEL {r['scheme']}"
        k = f"{r['K0']}" if r["K0"] == r["K"] else f"{r['K0']}→{r['K']}"
        cmp = ("–", "–", "–", "–") if "vs_s1_rms_rel" not in r else (
            f"{r['vs_s1_peak_rel']:+.2%}", f"{r['vs_s1_rms_rel']:.2%}", f"{r['vs_s1_rms_lowpass_rel']:.2%}",
            f"{r['vs_s1_max_lowpass_rel']:.2%}")
        print(f"| {name} | {r['smstep'] or '–'} | {r['steps']} | {1e9 * r['model_dt_min_s']:.1f} | {k} | {r['compile_s']:.1f} "
              f"| {r['wall_s']:.1f} | {r['particle_steps_per_s'] / 1e6:.3f} | {r['us_per_step']:.0f} "
              f"| {r['cost_vs_tl']:.1f} | {r['peak_N'] / 1e3:.1f} | {r['F30_N'] / 1e3:.1f} | {' | '.join(cmp)} "
              f"| {r['energy_error']:.2%} |")
    tl = rows[0]
    print("\nAgainst the total-Lagrangian reference (RMS / peak, low-passed RMS / peak, peak difference):")
    for r in rows[1:]:
        print(f"  KERNEL {r['scheme']} SMSTEP {r['smstep']}: {r['vs_tl_rms_rel']:.2%}, {r['vs_tl_rms_lowpass_rel']:.2%}, "
              f"{r['vs_tl_peak_rel']:+.2%} (TL peak {tl['peak_N'] / 1e3:.1f} kN)")


def best_ms(f, *args, repeat=10):
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return 1e3 * min(ts), 1e3 * float(np.median(ts))


def rebuild_cost(dims=(32, 16, 16), steps=30, repeat=10):
    """Milliseconds of one kernel rebuild at a dims lattice (1 mm spacing, JC steel, KERNEL 0)
    and of its parts, against one plain step. Returns a dict of (best, median) pairs."""
    from spg_jax import kernel_update as K
    from spg_jax.neighbors import NeighborList, cell_list_search, transpose

    h = 1.0e-3
    scene = {"name": "rebuild", "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0],
                                             "hi": [(d - 1) * h for d in dims], "spacing": h},
             "material": {"model": "johnson_cook", "library": "steel_4340", "C": 0.0},
             "spg": {"KERNEL": 0, "SMSTEP": 15}, "time": {"end_time": 1e-6}, "output": {"frames": 1}}
    problem = setup(scene)
    static, params = make_static(problem), run_params(problem)
    ctx = (static, params)  # the chunk function's static arrays and parameters
    rng = np.random.default_rng(0)
    s = initial_state(problem, params, jnp.asarray(rng.standard_normal((problem.n, 3)) * 1e-2))
    # a slightly moved configuration, so that nothing is trivially the initial build
    s = s.__class__(**{**s.__dict__, "x": s.x + jnp.asarray(rng.uniform(-0.05, 0.05, (problem.n, 3)) * h)})
    model, cfg, kg, ks = problem.model, problem.model.kernel, static.kernel_geometry, s.kernel
    out = {"n": problem.n, "K": cfg.capacity, "KT": cfg.transpose_capacity}

    upd = jax.jit(update_kernel, static_argnums=0)
    t0 = time.perf_counter()
    upd.lower(model, static, params, s).compile()
    out["update_compile_s"] = time.perf_counter() - t0
    out["update_kernel"] = best_ms(lambda c, st: upd(model, *c, st).kernel.ops.P.vals, ctx, s, repeat=repeat)
    # its parts, as kernel.update calls them
    a, _ = K.supports(cfg, kg, ks.ops.volume)
    search = jax.jit(lambda x, a: cell_list_search(x, x, a, kg.grid_origin, kg.cell_size, dims=cfg.grid_dims,
                                          capacity=cfg.capacity, cell_capacity=cfg.cell_capacity, shape=cfg.shape))
    nl = search(s.x, a)
    out["search"] = best_ms(lambda x, a: search(x, a).idx, s.x, a, repeat=repeat)
    tr_f = jax.jit(lambda idx, mask, count: transpose(NeighborList(idx, mask, count, False), problem.n,
                                                      cfg.transpose_capacity))
    out["transpose"] = best_ms(lambda *a: tr_f(*a).slot, nl.idx, nl.mask, nl.count, repeat=repeat)
    tr = tr_f(nl.idx, nl.mask, nl.count)
    ops_f = jax.jit(lambda x, vol, idx, alive, slot, sm, n_broken:
                    K.rebuilt_operators(cfg, kg, x, vol, idx, alive, alive.astype(x.dtype), slot, sm, n_broken))
    out["shape_functions"] = best_ms(lambda *a: ops_f(*a).D.vals, s.x, ks.ops.volume, nl.idx, nl.mask, tr.slot,
                                     tr.mask, ks.n_broken, repeat=repeat)
    # one plain step: a single jitted call, and per step inside a scan (no update), with the
    # kernel-update model's operators (K with headroom) ...
    step = make_step(model)
    one = jax.jit(step)
    out["step_single"] = best_ms(lambda c, st: one(*c, st)[0].x, ctx, s, repeat=repeat)
    scan = jax.jit(lambda c, st: jax.lax.scan(lambda q, _: step(*c, q), st, None, length=steps)[0])
    b, m = best_ms(lambda c, st: scan(c, st).x, ctx, s, repeat=max(3, repeat // 3))
    out["step_in_scan"] = (b / steps, m / steps)
    # ... and the total-Lagrangian step (exact K of the initial build) with run_chunk
    tl = setup({**scene, "spg": {"total_lagrangian": True}})
    tl_ctx = (make_static(tl), run_params(tl))
    tl_s = initial_state(tl, tl_ctx[1], s.v)
    tl_run = run_chunk.lower(tl.model, *tl_ctx, tl_s, n_steps=steps).compile()
    b, m = best_ms(lambda c, st: tl_run(*c, st)[0].x, tl_ctx, tl_s, repeat=max(3, repeat // 3))
    out["tl_step_in_scan"] = (b / steps, m / steps)
    out["K_tl"] = tl.neighbor_capacity
    return out


def print_rebuild_table(r):
    print(f"\nKernel rebuild at N = {r['n']:,} (K = {r['K']}, KT = {r['KT']}; update compile {r['update_compile_s']:.1f} s), "
          f"ms, best / median of repeated calls:\n")
    print("| operation | best ms | median ms | vs TL step |")
    print("|---|---:|---:|---:|")
    tl = r["tl_step_in_scan"][0]
    rows = [("update_kernel (jitted, whole rebuild)", "update_kernel"), ("  neighbour search", "search"),
            ("  transposed list", "transpose"), ("  RK shape functions + operators", "shape_functions"),
            (f"one step, single jitted call (K = {r['K']})", "step_single"),
            (f"one step inside lax.scan (K = {r['K']})", "step_in_scan"),
            (f"one total-Lagrangian step inside run_chunk (K = {r['K_tl']})", "tl_step_in_scan")]
    for label, key in rows:
        b, m = r[key]
        print(f"| {label} | {b:.2f} | {m:.2f} | {b / tl:.1f} |")
    u = r["update_kernel"][0]
    print(f"\nRebuild target: < 20 ms at 8,192 particles; measured {u:.0f} ms ({u / 20:.1f}x the target). "
          f"Amortized per step at SMSTEP 1/5/15/30: " + ", ".join(f"{u / m:.1f}" for m in (1, 5, 15, 30))
          + f" ms, against {r['step_in_scan'][0]:.1f} ms per step.")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 mm spacing (343 particles), KERNEL 0 only, smaller rebuild repeat")
    ap.add_argument("--spacing", type=float, default=None, help="lattice spacing (m); default 0.6e-3 (1331 particles)")
    ap.add_argument("--kernels", type=int, nargs="+", default=None, help="KERNEL values (default 0 1; --quick: 0)")
    ap.add_argument("--smsteps", type=int, nargs="+", default=[1, 5, 15, 30])
    ap.add_argument("--safety", type=float, default=SAFETY)
    ap.add_argument("--rebuild-dims", type=int, nargs=3, default=[32, 16, 16], help="lattice of the rebuild timing")
    ap.add_argument("--no-compression", action="store_true")
    ap.add_argument("--no-rebuild", action="store_true")
    ap.add_argument("--json", default=None, help="write all numbers (and force curves) to this JSON file")
    args = ap.parse_args()
    spacing = args.spacing or (1.0e-3 if args.quick else 0.6e-3)
    kernels = args.kernels or ([0] if args.quick else [0, 1])
    t_start = time.perf_counter()
    print(f"machine: {machine_line()}")
    out = {"machine": machine_line(), "spacing_m": spacing, "safety": args.safety}
    if not args.no_compression:
        print(f"\nCompression of a {SIZE * 1e3:.0f} mm JC steel cube to {STRAIN:.0%} at {VELOCITY:g} m/s, "
              f"spacing {spacing * 1e3:g} mm, safety {args.safety}:", flush=True)
        rows = compression_study(spacing, kernels, args.smsteps, safety=args.safety)
        print(f"\nN = {rows[0]['n']} particles, final engineering strain {rows[0]['final_strain']:.1%}, "
              f"max eps_p (all runs) {max(r['max_eps_p'] for r in rows):.2f}; differences against SMSTEP {args.smsteps[0]} "
              f"of the same scheme on a common time grid; low-pass = {FILTER_WINDOW * 1e6:g} us moving average")
        print_compression_table(rows, args.smsteps[0])
        out["compression"] = [{k: (v if k != "curve" else [c.tolist() for c in v]) for k, v in r.items()} for r in rows]
    if not args.no_rebuild:
        r = rebuild_cost(tuple(args.rebuild_dims), repeat=5 if args.quick else 10)
        print_rebuild_table(r)
        out["rebuild"] = r
    print(f"\nmachine at the end: {machine_line()}; total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f)


if __name__ == "__main__":
    main()
