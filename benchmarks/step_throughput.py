"""Throughput of the stabilized SPG elastic step (lax.scan), ~8k and ~32k particles.

Prints particle-steps per second, compile time, peak memory, precision and device. Also times a
bare dense-gather elastic step of the same shape for comparison (the project's reference point:
about 1.2 M particle-steps/s in f32 and 2.0 M in f64 on the 2-core CPU).

    python benchmarks/step_throughput.py [--steps 200] [--sizes 8192 32768]
"""
from __future__ import annotations

import argparse
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from spg_jax.integrate import run_chunk, init_state
from spg_jax.output import device_description
from spg_jax.problem import make_static, run_params, setup


def lattice_dims(n_target):
    # 16 x 16 x 32 = 8192 ; 32 x 32 x 32 = 32768
    return {8192: (32, 16, 16), 32768: (32, 32, 32)}.get(n_target, (round(n_target ** (1 / 3)),) * 3)


def problem_for(n_target, precision, variant="elastic"):
    nx, ny, nz = lattice_dims(n_target)
    h = 1.0e-3
    scene = {
        "name": f"throughput_{n_target}",
        "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [(nx - 1) * h, (ny - 1) * h, (nz - 1) * h], "spacing": h},
        "material": {"model": "elastic", "density": 7800.0, "E": 2.0e11, "nu": 0.3},
        # the bare SPG step on the initial kernel (kernel-update cost: benchmarks/kernel_updates.py)
        "spg": {"total_lagrangian": True},
        "time": {"end_time": 1e-6},
        "initial": {"velocity": [0.0, 0.0, 0.0]},
        "output": {"precision": precision, "frames": 1},
    }
    if variant in ("johnson_cook", "jc_shared_yield"):
        scene["material"] = {"model": "johnson_cook", "library": "aisi304_m2"}
    if variant == "jc_shared_yield":
        scene["spg"]["plastic_stabilization"] = "shared_yield"
    if variant == "wall":
        scene["wall"] = {"enabled": True, "point": [0.0, 0.0, -1e-4], "normal": [0.0, 0.0, 1.0]}
    if variant == "prescribed":
        scene["bc"] = [{"name": "clamp", "set": {"plane": {"axis": "x", "value": 0.0}}, "fixed": ["x", "y", "z"]}]
    return setup(scene)


def bare_gather_step(n, k, dtype, steps):
    """Reference: a dense-gather elastic-like step x[N,3], nbr[N,K] (one gather, one reduce)."""
    rng = np.random.default_rng(0)
    nbr = jnp.asarray(rng.integers(0, n, (n, k)), jnp.int32)
    w = jnp.asarray(rng.standard_normal((n, k, 3)), dtype) * 1e-3
    def body(c, _):
        x, v = c
        g = jnp.einsum("nkc,nka->nac", w, x[nbr])  # gradient from a neighbour gather
        eps = 0.5 * (g + jnp.swapaxes(g, 1, 2))
        sig = jnp.trace(eps, axis1=1, axis2=2)[:, None, None] * jnp.eye(3, dtype=dtype) + eps
        f = -jnp.einsum("nkc,nkac->na", w, sig[nbr])  # force from a stress gather
        v = v + 1e-3 * f
        return (x + 1e-3 * v, v), None
    x = jnp.asarray(rng.standard_normal((n, 3)), dtype)
    run = jax.jit(lambda x: jax.lax.scan(body, (x, jnp.zeros_like(x)), None, length=steps)[0])
    run(x)[0].block_until_ready()
    t = time.perf_counter()
    run(x)[0].block_until_ready()
    return n * steps / (time.perf_counter() - t)


def measure(n_target, precision, steps, variant="elastic"):
    t0 = time.perf_counter()
    problem = problem_for(n_target, precision, variant)
    setup_s = time.perf_counter() - t0
    static, params = make_static(problem), run_params(problem)
    rng = np.random.default_rng(0)
    v0 = jnp.asarray(rng.standard_normal((problem.n, 3)) * 1e-2, problem.dtype)
    state = init_state(problem.model, jnp.asarray(problem.particles.X, problem.dtype), v0, params.material, problem.dtype)
    t0 = time.perf_counter()
    compiled = run_chunk.lower(problem.model, static, params, state, n_steps=steps).compile()
    compile_s = time.perf_counter() - t0
    s, _ = compiled(static, params, state)
    jax.block_until_ready(s.x)
    t0 = time.perf_counter()
    s, _ = compiled(static, params, s)
    jax.block_until_ready(s.x)
    wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "n": problem.n, "K": problem.neighbor_capacity, "precision": precision, "setup_s": setup_s,
        "compile_s": compile_s, "steps": steps, "wall_s": wall,
        "particle_steps_per_s": problem.n * steps / wall, "peak_rss_MB": peak_mb,
        "bare_gather_particle_steps_per_s": bare_gather_step(problem.n, 32, problem.dtype, steps),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", type=int, nargs="+", default=[8192, 32768])
    ap.add_argument("--precisions", nargs="+", default=["f32", "f64"])
    ap.add_argument("--variants", nargs="+", default=["elastic"],
                    help="elastic | prescribed | wall | johnson_cook | jc_shared_yield (Johnson-Cook with "
                         "spg.plastic_stabilization = shared_yield): the step compiles only these components")
    args = ap.parse_args()
    print(f"device: {device_description()}, jax {jax.__version__}")
    print(f"{'variant':>12} {'N':>7} {'K':>4} {'prec':>4} {'setup s':>8} {'compile s':>9} {'Mpart-steps/s':>13} {'us/part-step':>12} {'bare gather M/s':>15} {'peak RSS MB':>11}")
    runs = [(v, n, p) for v in args.variants for n in args.sizes for p in args.precisions]
    for variant, n, prec in runs:
        r = measure(n, prec, args.steps, variant)
        print(f"{variant:>12} {r['n']:7d} {r['K']:4d} {prec:>4} {r['setup_s']:8.2f} {r['compile_s']:9.2f} "
              f"{r['particle_steps_per_s'] / 1e6:13.3f} {1e6 / r['particle_steps_per_s']:12.3f} "
              f"{r['bare_gather_particle_steps_per_s'] / 1e6:15.3f} {r['peak_rss_MB']:11.0f}", flush=True)


if __name__ == "__main__":
    main()
