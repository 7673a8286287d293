"""Kernel updates (the paper's Fig. 8 claim on a simpler scene): the force history of a
large-deformation elastic-plastic compression does not depend on SMSTEP.

Scene (as ``benchmarks/kernel_updates.py``): a Johnson–Cook 4340 steel cube (rate term off, no
heating), bottom face clamped, top face a sticking platen pushed down at 20 m/s (ramped), lateral
faces free, so the block barrels; a ``reaction_force`` probe on the platen. With kernel updates
the step is adaptive and n_steps is rounded to whole SMSTEP intervals, so histories are compared
on a common time grid (np.interp on the force's time; the platen travel is a fixed function of
time, so this is the same as comparing against the compression).

time.safety = 0.5 (not 0.9): with kernel updates and no bond failure the adaptive step does not
follow the stiffening of the rebuilt kernel in the compressed configuration (it only scales with
F since the last update, which is reset to I), and at 0.9 every kernel-update run of this scene
goes unstable near 25-30 % strain (docs/kernel_updates.md). That was fixed afterwards (the step
is re-estimated at every rebuild); 0.5 is kept so the test matches the measured tables.
"""
import jax
import numpy as np
import pytest

from spg_jax.integrate import make_step, update_kernel
from spg_jax.problem import initial_state, make_static, run_params, setup
from spg_jax.runner import run

VELOCITY = 20.0  # m/s


def compression(size, spacing, strain, ramp, spg):
    """Scene dict (raw, for setup) of the upsetting test (see the module docstring)."""
    top = {"plane": {"axis": "z", "value": size}}
    return {
        "name": "smstep_compression",
        "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [size, size, size], "spacing": spacing},
        "material": {"model": "johnson_cook", "library": "steel_4340", "C": 0.0},
        # headroom 2: the widest row grows from 27 to ~50 by 35 % strain (no regrowth mid-run)
        "spg": {"capacity_headroom": 2.0, **spg},
        "time": {"end_time": strain * size / VELOCITY + 0.5 * ramp, "safety": 0.5},
        "output": {"frames": 4},
        "bc": [{"name": "bottom", "set": {"plane": {"axis": "z", "value": 0.0}}, "fixed": ["x", "y", "z"]},
               {"name": "platen", "set": top, "velocity": [0.0, 0.0, -VELOCITY], "ramp": ramp}],
        "probe": [{"name": "platen_force_N", "set": top, "quantity": "reaction_force", "component": "z"}],
    }


def force_curve(time_s, reaction):
    """(t, compressive force): the reaction of step n acts at t^n, time_s holds t^{n+1}."""
    t = np.concatenate([[0.0], np.asarray(time_s, float)[:-1]])
    return t, -np.asarray(reaction, float)


def lowpass(f, n):
    """Centred moving average over n (odd) samples, truncated at the ends."""
    c = np.concatenate([[0.0], np.cumsum(f)])
    i = np.arange(f.size)
    lo, hi = np.clip(i - n // 2, 0, f.size), np.clip(i + n // 2 + 1, 0, f.size)
    return (c[hi] - c[lo]) / (hi - lo)


def differences(ref, other, window_s=2.0e-6, n_grid=2000):
    """RMS of the low-passed difference / low-passed peak of ref, and the relative peak difference.

    The low-pass (a 2 us moving average, two elastic transits of the block) removes the ringing of
    the prescribed face, which is not what SMSTEP changes."""
    grid = np.linspace(0.0, min(ref[0][-1], other[0][-1]), n_grid)
    n = max(1, int(round(window_s / (grid[1] - grid[0])))) | 1
    a, b = (lowpass(np.interp(grid, *c), n) for c in (ref, other))
    return np.sqrt(np.mean((b - a) ** 2)) / np.max(a), (np.max(other[1]) - np.max(ref[1])) / np.max(ref[1])


@pytest.mark.slow
def test_large_compression_force_history_is_independent_of_smstep():
    """35 % engineering strain (max eps_p ~ 1), 343 particles, KERNEL 0 at SMSTEP 1, 5, 15, 30.

    Tolerance: RMS of the (2 us low-passed) force difference <= 2 % of the peak force, peak force
    within 5 %. Argument: an update changes only the operators (stress, eps_p and mass stay with
    the particles), so SMSTEP can only move the curve by a part of the kernel's geometric effect,
    whose extreme is never updating (the total-Lagrangian kernel): 4.5 % RMS and +18 % on the peak
    against SMSTEP 1 here (113.1 kN against TL 96.0 kN). The spatial discretization error of this
    coarse model is larger still: at 0.6 mm spacing SMSTEP 1 peaks at 79.9 kN and gives 75.3 kN at
    30 % strain (88.3 kN here; benchmarks/kernel_updates.py, docs/kernel_updates.md). "Little
    effect" (the paper's words) means well inside both: below half the never-update RMS gap and
    below a third of its peak gap. The peak bound also covers a stale reference at the end, where
    the force is steepest: one SMSTEP 30 interval is 30 x 0.1 us x 3.3e3 1/s = 1 % strain and
    d ln F / d eps reaches ~5 between 30 and 35 %. Measured (2-core CPU, float64): RMS/peak
    0.12 / 0.40 / 0.75 %, peak -0.3 / -1.7 / -3.1 % at SMSTEP 5 / 15 / 30; at 0.6 mm spacing the
    same comparison gives 0.03 / 0.06 / 0.09 % and +0.0 / +0.8 / +1.0 % (the effect shrinks with
    resolution).
    """
    size, spacing, strain = 6.0e-3, 1.0e-3, 0.35
    curves = {}
    for m in (1, 5, 15, 30):
        problem = setup(compression(size, spacing, strain, 10.0e-6, {"KERNEL": 0, "SMSTEP": m}))
        res = run(problem, progress=False, write_frames=False)
        assert res.summary["status"] == "completed"
        assert res.summary["neighbor_capacity"] == problem.model.kernel.capacity  # no regrowth
        h = res.history
        assert h["time_s"][-1] == pytest.approx(problem.scene["time"]["end_time"], rel=1e-9)
        assert h["max_eps_p"][-1] > 0.5  # large plastic deformation
        curves[m] = force_curve(h["time_s"], h["platen_force_N"])
    travel = VELOCITY * (curves[1][0][-1] - 5.0e-6)
    assert travel / size > 0.30
    for m in (5, 15, 30):
        rms, peak = differences(curves[1], curves[m])
        assert rms <= 0.02, (m, rms)
        assert abs(peak) <= 0.05, (m, peak)


# the fast test compiles its step and update at a low XLA optimization level: ~2.5x faster to
# compile (about 4 s instead of 9 s for both on the 2-core CPU), and ~120 steps run in < 1 s either way
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def drive(static, params, state, smstep, step, update):
    """Run to the end time with a kernel update after every ``smstep`` steps: the schedule of
    ``integrate.run_chunk`` (a scan of SMSTEP steps, then ``update_kernel``), driven from Python so
    that one compiled step and update serve every SMSTEP (run_chunk compiles once per SMSTEP:
    ~10 s each on the 2-core CPU). step(static, params, state) -> (state, record);
    update(static, params, state) -> state.
    Returns (force curve, final state)."""
    times, forces = [], []
    end = float(static.end_time)
    while float(state.time) < end * (1 - 1e-12):
        for _ in range(smstep):
            t_before = float(state.time)
            state, rec = step(static, params, state)
            if float(rec["time_s"]) > t_before:  # steps past the end time do nothing
                times.append(float(rec["time_s"]))
                forces.append(float(rec["platen_force_N"]))
        state = update(static, params, state)
    return force_curve(times, forces), state


# slow (about 35 s: SMSTEP 1 rebuilds the kernel every step); default-suite time. SMSTEP independence is
# also shown by benchmarks/kernel_updates.py (docs/kernel_updates.md)
@pytest.mark.slow
def test_smstep_1_and_15_agree_at_small_strain():
    """5 x 5 x 5 block (4 mm) compressed to 5 % (max eps_p ~ 0.1), ramp 5 us (seven elastic
    transits: a quasi-static start; with a 2 us ramp the ringing of the first microseconds
    dominates the difference, 1.2 % RMS): SMSTEP 1 against 15.

    Tolerance: RMS <= 1 % of the peak, peak within 2 %. Argument: an update changes only the
    operators, and between updates the kernel reference lags the configuration by at most one
    interval's strain, 15 steps x 0.106 us x 5e3 1/s = 0.8 %: the force can differ by about that
    much times d ln F / d eps (~1 in this plastic, slowly hardening range), i.e. ~1 % (2 % on
    the peak, a single sample). Measured (2-core CPU, float64): RMS/peak 0.27 %, peak +0.09 %.
    """
    size, strain, ramp = 4.0e-3, 0.05, 5.0e-6
    problem = setup(compression(size, 1.0e-3, strain, ramp, {"KERNEL": 0, "SMSTEP": 1}))
    static, params = make_static(problem), run_params(problem)
    state0 = initial_state(problem, params)
    model = problem.model  # make_step and update_kernel do not read model.kernel.smstep
    step = jax.jit(make_step(model)).lower(static, params, state0).compile(compiler_options=FAST_COMPILE)
    update = jax.jit(update_kernel, static_argnums=0).lower(model, static, params, state0).compile(
        compiler_options=FAST_COMPILE)
    (c1, s1), (c15, s15) = (drive(static, params, state0, m, step, update) for m in (1, 15))
    for s in (s1, s15):
        assert int(s.status) == 0
        assert np.all(np.isfinite(np.asarray(s.x)))
    assert float(s15.history["eps_p"].max()) > 0.05  # plastic, not just elastic
    rms, peak = differences(c1, c15)
    assert rms <= 0.01, rms
    assert abs(peak) <= 0.02, peak
