"""Taylor-bar convergence table: final length and impact-face radius against docs/references.md.

    python benchmarks/taylor_convergence.py [--spacings 1.067e-3 0.8e-3 0.6e-3] [--precision f64]
                                            [--perturb 0.01] [--stabilization tangent]
                                            [--wall penalty] [--unilateral]

Each row is one `taylor_bar` run (the scene as shipped, with geometry.spacing overridden).
Prints a markdown table with wall and compile times, machine and precision. ``--perturb F``
adds, per spacing, a run at time.safety x (1 - F): the change of the final length and radius
under a perturbation that does not change the discretization's order (a step F shorter) shows
how sensitive the answer at that resolution is to small perturbations. ``--stabilization``
overrides spg.plastic_stabilization (the scene's: shared_yield), ``--wall`` wall.method (the
scene's: kinematic); ``--unilateral`` drops the scene's roller on the impact face (bc=[]), so the
face may leave the wall. "face lift" is the largest height above the wall, at 80 us, of a particle
that started on the impact face (0 with the roller). "separated" counts the particles
that left the reach of all their kernel neighbours (slid through them: a spurious mode).
"dr 10 / 40 us" is the impact-face radius minus the FE reference history (docs/references.md)
at 10 and 40 us; "stab. work" the work done on the stabilization by 80 us, as a share of the
initial kinetic energy (its share of the dissipation: it should fall as the spacing shrinks).
"""
from __future__ import annotations

import argparse

import numpy as np

from spg_jax.analysis import TAYLOR_BAND, TAYLOR_REFERENCE, taylor_bar
from spg_jax.output import device_description
from spg_jax.scene import load_scene
from spg_jax.problem import initial_state, run_params, setup
from spg_jax.runner import run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacings", type=float, nargs="+", default=[1.067e-3, 0.8e-3, 0.6e-3])
    ap.add_argument("--precision", default="f64")
    ap.add_argument("--perturb", type=float, default=0.0, help="also run at time.safety x (1 - F)")
    ap.add_argument("--stabilization", choices=["tangent", "shared_yield"], default=None,
                    help="spg.plastic_stabilization (default: the scene's)")
    ap.add_argument("--wall", choices=["penalty", "kinematic"], default=None,
                    help="wall.method (default: the scene's)")
    ap.add_argument("--unilateral", action="store_true",
                    help="without the scene's roller on the impact face (bc=[]): the face may leave the wall")
    args = ap.parse_args()
    scene = load_scene("taylor_bar")
    print(f"device: {device_description()}, precision {args.precision}, "
          f"plastic_stabilization {args.stabilization or scene['spg']['plastic_stabilization']}, "
          f"wall {args.wall or scene['wall']['method']}, "
          f"{'unilateral (no roller)' if args.unilateral else 'roller on the impact face'}")
    print(f"acceptance: radius {TAYLOR_BAND['final_radius_mm']} mm, length {TAYLOR_BAND['final_length_mm']} mm\n")
    print("| spacing mm | safety | particles | steps | final length mm | final radius mm | max eps_p | energy error "
          "| dr 10 / 40 us mm | face lift mm | stab. work | separated | wall s | compile s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for h in args.spacings:
        for f in ([0.0, args.perturb] if args.perturb else [0.0]):
            over = {"geometry.spacing": h, "output.frames": 8}
            if args.stabilization:
                over["spg.plastic_stabilization"] = args.stabilization
            if args.wall:
                over["wall.method"] = args.wall
            if args.unilateral:
                over["bc"] = []
            if f:
                over["time.safety"] = load_scene("taylor_bar", over)["time"]["safety"] * (1 - f)
            problem = setup("taylor_bar", overrides=over, precision=args.precision)
            res = run(problem, progress=False, write_frames=False)
            m = taylor_bar(problem.scene, res.history)
            s = res.summary
            hist = res.history
            dr = [float(np.interp(t * 1e-6, hist["time_s"], hist["face_radius_m"])) * 1e3
                  - TAYLOR_REFERENCE["radius_mm"][TAYLOR_REFERENCE["time_us"].index(t)] for t in (10, 40)]
            v0 = np.asarray(initial_state(problem, run_params(problem)).v, float)
            e0 = 0.5 * float(np.sum((problem.base_mass + problem.added_mass) * np.sum(v0 * v0, axis=1)))
            stab = float(hist["stabilization_energy_J"][-1]) / e0
            on_face = np.abs(problem.particles.X[:, 2]) < 1e-9
            lift = float(np.max(np.asarray(res.state.x)[on_face, 2])) * 1e3
            print(f"| {h * 1e3:.3g} | {problem.scene['time']['safety']:.4g} | {s['n_particles']} | {s['n_steps']} | "
                  f"{m['final_length_mm']:.3f} | {m['final_radius_mm']:.3f} | {m['max_eps_p']:.2f} | "
                  f"{s['energy_error']:.2%} | {dr[0]:+.3f} / {dr[1]:+.3f} | {lift:.3f} | {stab:.2%} | {s['separated_particles']} | {s['wall_s']:.1f} | {s['compile_s']:.1f} |",
                  flush=True)

if __name__ == "__main__":
    main()
