"""Kernel updates (KERNEL, SMSTEP) and bond failure (FS, STRETCH, IDAM): conservation,
irreversibility, tension-only failure, reproduction after failure, SMSTEP independence, robustness."""
import dataclasses
from functools import lru_cache

import jax.numpy as jnp
import numpy as np
import pytest

import jax

from spg_jax.integrate import make_step, update_kernel
from spg_jax.kernel_update import damage
from spg_jax.scene import SceneError, load_scene
from spg_fixtures import with_sections
from spg_jax.integrate import masses
from spg_jax.problem import initial_state, make_static, run_params, setup
from spg_jax.runner import run, simulate

H = 1.0e-3  # m, lattice spacing
L = 4 * H   # m, block edge (5 x 5 x 5 particles)
BLOCK = {
    "name": "kernel_block",
    "geometry": {"shape": "box", "lo": [0.0, 0.0, 0.0], "hi": [L, L, L], "spacing": H},
    "material": {"model": "johnson_cook", "density": 7800.0, "E": 2.0e11, "nu": 0.3,
                 "A": 2.0e8, "B": 5.0e8, "n": 1.0, "C": 0.0},
    "spg": {"KERNEL": 0, "SMSTEP": 5, "FS": 0.01, "STRETCH": 1.0},
    "time": {"end_time": 2.0e-5},
    "output": {"frames": 1},
}


def block(**sections):
    return load_scene(with_sections(BLOCK, **sections))


def pairs(idx, alive):
    """Set of (row, partner) of the alive off-diagonal slots."""
    rows, cols = np.nonzero(np.asarray(alive))
    j = np.asarray(idx)[rows, cols]
    return {(int(r), int(c)) for r, c in zip(rows, j) if r != c}


@lru_cache(maxsize=None)
def free_run():
    """A free block pulled apart along x (and spinning and drifting) until bonds break."""
    problem = setup(block())
    params = run_params(problem)
    X = problem.particles.X
    c = X.mean(0)
    rate = np.diag([2.0e4, -1.0e4, -1.0e4])  # 1/s, isochoric stretching along x
    omega = np.array([300.0, -500.0, 2000.0])  # rad/s
    v0 = (X - c) @ rate.T + np.cross(omega, X - c) + np.array([1.0, 2.0, -3.0])
    state, rec = simulate(problem, params, jnp.asarray(v0), n_steps=60)
    return problem, params, jnp.asarray(v0), state, rec


def test_free_run_with_failure_conserves_mass_and_momenta():
    problem, params, v0, state, rec = free_run()
    assert rec["broken_bonds"][-1] > 0  # the run does break bonds
    assert np.all(np.diff(np.asarray(rec["broken_bonds"])) >= 0)  # and never heals one
    m = np.asarray(masses(make_static(problem), params))
    # mass is a constant of the run: no particle is removed or changed
    assert state.x.shape[0] == problem.n and np.all(np.isfinite(np.asarray(state.x)))
    assert m.sum() == pytest.approx(problem.base_mass.sum(), rel=1e-15)
    p0, p1 = ((m[:, None] * np.asarray(v)).sum(0) for v in (v0, state.v))
    # round-off: forces sum to zero per step to ~1e-16 of their size, over 60 steps
    scale = np.sum(m * np.linalg.norm(np.asarray(state.v), axis=1))
    assert np.abs(p1 - p0).max() < 1e-12 * scale


def test_angular_momentum_changes_only_by_the_carried_stabilization_torque():
    """The free run of ``free_run`` (KERNEL 0, SMSTEP 5, bonds breaking), step by step.

    Central difference changes sum m x^n x v^(n+1/2) (= sum m x^(n+1) x v^(n+1/2)) by exactly
    dt_v sum x^n x f^n. The stress force is torque-free; the stabilization force -(q - A^T q) has
    the torque -sum (x - A x) x q, and with q = q_c + kappa (d - A d) only the part q_c carried
    over from earlier intervals can contribute (x - A x = d - A d for linearly complete rows).
    So angular momentum is exact through the first interval (no carried force) and afterwards
    changes by that torque alone. Round-off bound as for the linear momentum: 1e-11 of
    sum m r |v| over 60 steps.
    """
    problem, params, v0, _, _ = free_run()
    model = problem.model
    static = make_static(problem)
    m = np.asarray(masses(static, params))
    step = jax.jit(make_step(model))
    update = jax.jit(update_kernel, static_argnums=0)
    s = initial_state(problem, params, v0)

    def angular(s, v):
        return np.sum(m[:, None] * np.cross(np.asarray(s.x), np.asarray(v)), 0)

    r = np.linalg.norm(problem.particles.X - problem.particles.X.mean(0), axis=1)
    scale = np.sum(m * r * np.linalg.norm(np.asarray(v0), axis=1))
    L_prev, carried = None, 0.0
    smstep = model.kernel.smstep
    for n in range(60):
        ops = s.kernel.ops
        x, q = np.asarray(s.x), np.asarray(s.q)
        residual = x - np.asarray(ops.P.apply(ops.P.apply(s.x)))  # x - A x
        torque = -np.sum(np.cross(residual, q), 0)
        new, _ = step(static, params, s)
        dt_v = 0.5 * (float(new.time - s.time) + (float(s.dt_prev) if n else float(new.time - s.time)))
        L_n = angular(s, new.v)  # sum m x^n x v^(n+1/2)
        if L_prev is not None:
            assert np.abs(L_n - L_prev - dt_v * torque).max() < 1e-11 * scale
        if n < smstep:  # nothing carried yet: the torque vanishes (q parallel to x - A x)
            assert np.abs(torque).max() * dt_v < 1e-14 * scale
        else:
            carried = max(carried, np.abs(torque).max() * dt_v / scale)
        L_prev, s = L_n, new
        if (n + 1) % smstep == 0:
            s = update(model, static, params, s)
    assert carried > 0  # the carried force does act (bonds broke, the block deforms)
    print(f"\n[kernel] carried stabilization torque: up to {carried:.2e} of sum m r |v| per step")


def test_reproduction_holds_for_particles_that_lost_bonds():
    problem, _, _, state, _ = free_run()
    ks = state.kernel
    ops = ks.ops
    lost = np.asarray(ks.n_broken > 0) & ~np.asarray(ops.degenerate)
    assert lost.sum() > 0
    Xr = np.asarray(state.x_ref)
    cols, phi, dphi = np.asarray(ops.P.cols), np.asarray(ops.P.vals), np.asarray(ops.D.vals)
    Xj = Xr[cols] - Xr[:, None, :]  # offsets: identities relative to the row's point
    # float64 RK identities after removing the broken neighbours before the correction: 1e-10
    np.testing.assert_allclose(phi.sum(1)[lost], 1.0, atol=1e-10)
    np.testing.assert_allclose(np.einsum("nk,nka->na", phi, Xj)[lost] / H, 0.0, atol=1e-10)
    np.testing.assert_allclose(dphi.sum(1)[lost] * H, 0.0, atol=1e-10)
    np.testing.assert_allclose(np.einsum("nkc,nka->nac", dphi, Xj)[lost], np.broadcast_to(np.eye(3), (lost.sum(), 3, 3)), atol=1e-10)
    # broken partners carry no weight
    broken = np.asarray(ks.broken)
    for n in np.flatnonzero(lost)[:20]:
        gone = set(broken[n][broken[n] < problem.n].tolist())
        assert not gone & {int(c) for c, w in zip(cols[n], phi[n]) if w != 0.0}


# the total-Lagrangian case is slow (about 25 s); default-suite time
@pytest.mark.parametrize("kernel", [0, *(pytest.param(k, marks=pytest.mark.slow) for k in (1, 2, "total"))])
def test_broken_pairs_stay_broken_through_updates_and_recontact(kernel):
    spg = {"KERNEL": 0, "total_lagrangian": True} if kernel == "total" else {"KERNEL": kernel}
    problem = setup(block(spg={**spg, "FS": 0.0, "STRETCH": 1.0}))
    params = run_params(problem)
    static = make_static(problem)
    s = initial_state(problem, params, jnp.zeros((problem.n, 3)))
    X = jnp.asarray(problem.particles.X)
    right = X[:, 0] > 0.5 * L
    s = s.__class__(**{**s.__dict__, "history": {"eps_p": jnp.ones(problem.n)}})
    # open a gap of half a spacing between the halves: pairs across it are stretched
    opened = X + jnp.where(right[:, None], jnp.array([0.5 * H, 0.0, 0.0]), 0.0)
    s = update_kernel(problem.model, static, params, s.__class__(**{**s.__dict__, "x": opened}))
    before = pairs(problem.kernel_build.idx, problem.kernel_build.mask)
    cut = before - pairs(s.kernel.idx, s.kernel.alive)
    r = np.asarray(right)
    assert cut and all(r[a] != r[b] for a, b in cut)  # exactly the pairs across the gap broke
    # push the halves back together (the pairs are inside each other's support again)
    s = s.__class__(**{**s.__dict__, "x": X})
    for _ in range(3):
        s = update_kernel(problem.model, static, params, s)
        alive = pairs(s.kernel.idx, s.kernel.alive)
        assert not cut & alive
        # everything else is connected again (the pairs at rest length do not break: STRETCH 1 is strict)
        assert alive == before - cut
    assert int(s.status) == 0


def test_compression_keeps_every_bond():
    """Boundary particles follow v = Ldot (X - c), Ldot = diag(-0.05, -0.05, -1) 2e3/s: every
    pair shortens on average while the block flows plastically far past FS; no bond may break.

    STRETCH = 1.01: the discrete dynamic response lengthens a few pairs next to the boundary by
    up to 2.5e-4 (measured) while the block as a whole compresses; a pair must be 1 % longer than
    at rest, 40 times that fluctuation, to count as in tension.
    """
    rate = np.diag([-0.05, -0.05, -1.0]) * 2.0e3  # 1/s
    X = setup(block(spg={"total_lagrangian": True})).particles.X
    c = X.mean(0)
    surface = np.flatnonzero(np.any((X < 1e-9) | (X > L - 1e-9), axis=1))
    bcs = [{"name": f"b{i}", "set": {"indices": [int(i)]}, "ramp": 5e-6,
            "velocity": (rate @ (X[i] - c)).tolist()} for i in surface]
    problem = setup(block(bc=bcs, spg={"FS": 0.001, "STRETCH": 1.01}, time={"end_time": 2.5e-5}))
    res = run(problem, progress=False, write_frames=False)
    assert res.history["max_eps_p"][-1] > 20 * 0.001  # far past FS
    assert res.summary["broken_bonds"] == 0


def test_failure_settings_are_validated():
    with pytest.raises(SceneError, match="STRETCH"):
        block(spg={"STRETCH": 0.9})
    with pytest.raises(SceneError, match="needs a plastic material"):
        setup(block(material={"model": "elastic"}))
    for band in (-0.1, 2.0):  # the band's lower edge FS (1 - b/2) must stay above 0
        with pytest.raises(SceneError, match="failure_band"):
            block(spg={"failure_band": band})


def test_many_broken_bonds_and_fallback_particles_stay_finite():
    """A block pulled apart along x at 10 m/s per face with FS = 0.02: most bonds break, many
    particles become inactive; the run must pass the host checks of every run (no NaN, energy
    balance within output.energy_tolerance 5 %; measured 1.7 %)."""
    v = 10.0  # m/s per face, ramped over 2 us
    bcs = [{"name": f"x{k}", "set": {"plane": {"axis": "x", "value": k * L}}, "ramp": 2e-6,
            "velocity": [(v if k else -v), "free", "free"]} for k in (0, 1)]
    problem = setup(block(bc=bcs, spg={"FS": 0.02, "KERNEL": 1}, time={"end_time": 6.0e-5}))
    res = run(problem, progress=False, write_frames=False)
    assert res.summary["status"] == "completed"
    assert res.summary["broken_fraction"] > 0.5
    assert np.all(np.isfinite(np.asarray(res.state.x))) and np.all(np.isfinite(np.asarray(res.state.sigma)))
    dmg = np.asarray(damage(make_static(problem).kernel_geometry, res.state.kernel))
    assert 0.0 <= dmg.min() and dmg.max() <= 1.0
    assert int((res.state.kernel.ops.weight == 0).sum()) > 0  # some particles became inactive


# ---------------------------------------------------------------- graded failure (spg.failure_band)

def test_fading_weight_is_a_c1_ramp_over_the_band():
    """The weight a stretched bond may keep: 1 below FS (1 - b/2), 0 above FS (1 + b/2), 1/2 at FS
    (the band is centred on the sharp rule's threshold), monotone, with a continuous slope (C1
    smoothstep: slope 0 at both ends, -1.5 / (FS b) in the middle)."""
    from spg_jax.kernel_update import fading_weight
    import jax
    from types import SimpleNamespace
    fs, b = 0.02, 0.5
    kp = SimpleNamespace(fs=jnp.asarray(fs), fs_band=jnp.asarray(b))  # the two fields fading_weight reads
    q = jnp.linspace(0.0, 0.04, 401)
    w = np.asarray(fading_weight(kp, q))
    assert np.all(w[np.asarray(q) <= fs * (1 - b / 2)] == 1.0) and np.all(w[np.asarray(q) >= fs * (1 + b / 2)] == 0.0)
    assert np.all(np.diff(w) <= 0)
    assert float(fading_weight(kp, jnp.asarray(fs))) == pytest.approx(0.5, abs=1e-15)
    slope = jax.vmap(jax.grad(lambda x: fading_weight(kp, x)))
    edges = jnp.asarray([fs * (1 - b / 2), fs * (1 + b / 2), fs])
    np.testing.assert_allclose(np.asarray(slope(edges)), [0.0, 0.0, -1.5 / (fs * b)], rtol=1e-12, atol=1e-12)
    kp.fs = jnp.asarray(0.0)  # FS = 0: every stretched bond breaks, as in the sharp rule
    assert float(fading_weight(kp, jnp.asarray(0.0))) == 0.0


def hot_stretched_block(d5, band=0.0):
    """(problem, params, static, state, T_room, T_melt) of the block with a temperature field
    (material.heating), the failure's temperature term D5 = d5 and band b = band, every bond
    stretched by 1 %."""
    problem = setup(block(material={**BLOCK["material"], "heating": True},
                          spg={**BLOCK["spg"], "FS": 0.3, "failure_thermal": d5, "failure_band": band}))
    params = run_params(problem)
    s = initial_state(problem, params, jnp.zeros((problem.n, 3)))
    s = dataclasses.replace(s, x=1.01 * s.x)
    return problem, params, make_static(problem), s, float(params.material.T_room), float(params.material.T_melt)


def test_bond_failure_sees_the_temperature_through_d5():
    """With failure_thermal = D5 a bond fails at FS (1 + D5 T*) of the pair: every stretched
    bond of a block at a uniform effective plastic strain breaks at a kernel update when the
    strain is 0.1 % above FS (1 + D5 T*), none when it is 0.1 % below (T* = 0, 1/2, 1; D5 = 1 and
    -1/2), and D5 = 0 leaves the room-temperature rule at any temperature."""
    fs = 0.3
    problem, params, static, s, t_room, t_melt = hot_stretched_block(0.0)
    total = int(np.sum(problem.kernel_build.mask)) - problem.n  # the bonds, self slots excluded
    update = jax.jit(update_kernel, static_argnums=0)
    for d5 in (1.0, -0.5, 0.0):
        p = dataclasses.replace(params, failure=dataclasses.replace(params.failure, fs_thermal=jnp.asarray(d5)))
        for t_star in (0.0, 0.5, 1.0):
            threshold = fs * (1.0 + d5 * t_star)
            for factor, broken in ((0.999, 0), (1.001, total)):
                history = {"eps_p": jnp.full(problem.n, factor * threshold),
                           "T": jnp.full(problem.n, t_room + t_star * (t_melt - t_room))}
                new = update(problem.model, static, p, dataclasses.replace(s, history=history))
                assert int(np.sum(np.asarray(new.kernel.n_broken))) == broken, (d5, t_star, factor)


@pytest.mark.slow  # the default suite's 15-minute budget (about 12 s)
def test_graded_failure_has_gradients_in_d5_and_the_temperature():
    """Graded failure (b = 0.5) with D5 = 1: the bond weights left after a kernel update of the
    stretched block at eps_p = FS, T* = 0.3 (inside the band), differentiated in D5 and in the
    temperature: jvp against central differences in float64, 1e-6."""
    problem, params, static, s, t_room, t_melt = hot_stretched_block(1.0, band=0.5)
    update = jax.jit(update_kernel, static_argnums=0)

    def kept(x):
        d5, temperature = x
        p = dataclasses.replace(params, failure=dataclasses.replace(params.failure, fs_thermal=d5))
        history = {"eps_p": jnp.full(problem.n, 0.3), "T": jnp.full(problem.n, temperature)}
        return jnp.sum(update(problem.model, static, p, dataclasses.replace(s, history=history)).kernel.bond)

    x0 = jnp.asarray([1.0, t_room + 0.3 * (t_melt - t_room)])
    for i, step in ((0, 1e-6), (1, 1e-3)):
        e = jnp.zeros(2).at[i].set(1.0)
        _, tangent = jax.jvp(kept, (x0,), (e,))
        fd = (kept(x0 + step * e) - kept(x0 - step * e)) / (2 * step)
        assert abs(float(tangent)) > 0
        np.testing.assert_allclose(float(tangent), float(fd), rtol=1e-6)


def test_a_narrow_failure_band_reproduces_the_sharp_rule():
    """b = 1e-9: a pair mean falls inside the band FS (1 -/+ 5e-10) only by accident, so the graded
    rule must break the same bonds at the same checks as the sharp one and give the same motion
    (float64 round-off: the weights multiply the windows by exactly 1)."""
    problem, params, v0, state, rec = free_run()
    graded = setup(block(spg={**BLOCK["spg"], "failure_band": 1e-9}))
    assert graded.model.kernel.graded
    s2, rec2 = simulate(graded, run_params(graded), v0, n_steps=60)
    np.testing.assert_array_equal(np.asarray(rec2["broken_bonds"]), np.asarray(rec["broken_bonds"]))
    np.testing.assert_allclose(np.asarray(s2.x), np.asarray(state.x), rtol=0, atol=1e-12 * L)


def test_graded_failure_fades_bonds_irreversibly_and_conserves_mass_and_momentum():
    """The free block of ``free_run`` with a wide band (b = 1): bonds first fade (weights strictly
    between 0 and 1, damage counted fractionally), weights never grow between checks, some bonds
    break completely, and mass and linear momentum are conserved as with the sharp rule."""
    problem, params, v0, _, _ = free_run()
    graded = setup(block(spg={**BLOCK["spg"], "failure_band": 1.0}))
    static, params = make_static(graded), run_params(graded)
    s = initial_state(graded, params, v0)
    bond_prev = {}
    seen_fading = False
    from spg_jax.integrate import run_chunk
    for _ in range(12):  # 12 intervals of SMSTEP 5 steps, a check at the end of each
        s, rec = run_chunk(graded.model, static, params, s, 5)
        ks = s.kernel
        # weights are inherited through each re-search: compare them per (row, partner) pair that
        # stayed in the list (a pair that left the support and comes back is a new pair)
        now = {(r, int(j)): float(w) for r, row in enumerate(np.asarray(ks.idx))
               for j, w, a in zip(row, np.asarray(ks.bond)[r], np.asarray(ks.alive)[r]) if a}
        assert all(w <= bond_prev[k] for k, w in now.items() if k in bond_prev)
        bond_prev = now
        seen_fading |= any(0.0 < w < 1.0 for w in now.values())
    assert seen_fading and int(np.sum(np.asarray(ks.n_broken))) > 0
    dmg = np.asarray(damage(static.kernel_geometry, ks))
    assert np.all((dmg >= 0) & (dmg <= 1)) and np.any((dmg > 0) & (ks.n_broken == 0))
    m = np.asarray(masses(static, params))
    assert m.sum() == pytest.approx(graded.base_mass.sum(), rel=1e-15)
    p0, p1 = ((m[:, None] * np.asarray(v)).sum(0) for v in (v0, s.v))
    assert np.abs(p1 - p0).max() < 1e-12 * np.sum(m * np.linalg.norm(np.asarray(s.v), axis=1))


# the elastic block and the tangent-scaled Johnson-Cook: slow, for the default suite's time
ROUGH = [pytest.param("elastic", 0, 200, 2.0, marks=pytest.mark.slow),
         pytest.param("elastic", 1, 200, 2.0, marks=pytest.mark.slow),
         pytest.param("elastic", 2, 200, 2.0, marks=pytest.mark.slow),
         pytest.param("johnson_cook", 1, 400, 20.0, marks=pytest.mark.slow),
         ("johnson_cook_shared_yield", 1, 400, 20.0)]


@pytest.mark.parametrize("material, kernel, n_steps, rms", ROUGH)
def test_kernel_updates_do_not_create_energy_in_a_rough_block(material, kernel, n_steps, rms):
    """A free 6^3 block with a random velocity field (rms m/s, on top of a stretch of 10 rms /
    mm), so that the stiffest lattice modes, which only the stabilization restrains, are excited;
    a kernel update every 5 steps, near the stability limit (safety 0.9). Elastic, and Johnson–
    Cook (A = 200 MPa) at a rms speed that makes it yield.

    The stabilization force is carried across each update with its stored energy (``kernel_update``).
    Two variants this rules out, measured on these runs: resetting q to zero at each update
    (the elastic block gained 14 times its initial energy in 200 steps, the plastic one 5 times
    in 400); carrying q without rescaling it to the new kappa (the plastic block: the
    stabilization supplied 139 times the initial energy, the balance broke by 72 times).

    Checks: (1) the energy balance stays within the energy check's default tolerance, 5 % (here
    0.9 % elastic, 2.7 % plastic; without any update, SMSTEP 200, the elastic block keeps
    0.06 %: the rest is the jump of the operators at each update, which central difference does
    not conserve); (2) the stabilization work equals the energy stored in the final forces,
    sum |q|^2 / (2 kappa): trapezoidal work on a linear spring is exact and the rescaling keeps
    the stored energy across updates. What remains is the turning of the carried part during an
    interval (it is rotated with the particle, the interval's own part is not): a relative
    mismatch of the order of the angle turned per interval, at most 20 m/s / 1 mm x 5 steps x
    0.12 us = 0.012 rad in the plastic run, hence the bound 1e-2 (measured 1.7e-3 plastic,
    6e-5 elastic; with the rotation switched off both agreed to 1e-14).

    With ``plastic_stabilization = "shared_yield"`` the stabilization force is returned with the
    stress, so part of its work is dissipated: (2) becomes stored <= work (within the same 1e-2).
    """
    mat = {"model": "elastic", "density": 7800.0, "E": 2.0e11, "nu": 0.3}
    shared = material == "johnson_cook_shared_yield"
    if material.startswith("johnson_cook"):
        mat = {**mat, "model": "johnson_cook", "A": 2.0e8, "B": 5.0e8, "n": 0.5, "C": 0.0}
    spg = {"KERNEL": kernel, "SMSTEP": 5, "plastic_stabilization": "shared_yield" if shared else "tangent"}
    raw = {"name": "rough_block", "geometry": {"shape": "box", "lo": [0.0] * 3, "hi": [5 * H] * 3, "spacing": H},
           "material": mat, "spg": spg, "time": {"end_time": 1.0e-3},
           "output": {"frames": 0}}
    problem = setup(load_scene(raw))
    params = run_params(problem)
    X = problem.particles.X
    c = X.mean(0)
    v0 = rms * np.random.default_rng(0).standard_normal(X.shape)
    v0 += 10.0 * rms / H * 1e-3 * np.stack([X[:, 0] - c[0], -(X[:, 1] - c[1]), 0.0 * X[:, 2]], axis=1)
    v0 -= v0.mean(0)
    state, rec = simulate(problem, params, jnp.asarray(v0), n_steps=n_steps)
    balance = np.asarray(rec["energy_balance_J"])
    e0 = float(rec["kinetic_energy_J"][0])
    drift = np.abs(balance - balance[0]).max() / e0
    kappa, q = np.asarray(state.kernel.kappa), np.asarray(state.q)
    stored = np.sum(np.where(kappa > 0, np.sum(q * q, 1) / (2 * np.where(kappa > 0, kappa, 1.0)), 0.0))
    e_stab = float(state.e_stab)
    print(f"\n[kernel] {material} KERNEL {kernel}: energy balance within {drift:.2e} of the initial energy over "
          f"{n_steps} steps; stabilization work {e_stab / e0:.4e} of it, stored energy off by {(e_stab - stored) / e_stab:.2e}")
    assert np.all(np.isfinite(balance)) and drift < 0.05
    if shared:
        assert stored - e_stab < 1e-2 * e_stab
    else:
        assert abs(e_stab - stored) < 1e-2 * e_stab


def test_the_rebuilt_step_falls_at_once_and_rises_by_at_most_the_growth_cap():
    """The step factor re-estimated at a rebuild (``integrate.update_kernel``) on the undeformed
    5^3 block (Eulerian kernel, nothing breaks).

    The power iteration's Rayleigh quotient is a lower bound of omega_max^2, so a *smaller* factor
    than the previous one is certain and taken at once, a larger one may be an unconverged iterate
    and is taken by at most KERNEL_STEP_GROWTH per rebuild. From a previous factor 1 the factor
    falls straight to the estimate: safety 2 / sqrt(1.1 omega^2) / dt = 1 / sqrt(1.1) = 0.953 of
    the initial step (which is safety 2 / omega of the same kernel), to 1 % (10 warm-started
    iterations against the 60 of the initial estimate: a few per mille here). From 0.5 (as after
    a stiff kernel) it grows by exactly x 1.05 per rebuild until it reaches that estimate.
    """
    from spg_jax.integrate import KERNEL_OMEGA_MARGIN, KERNEL_STEP_GROWTH
    problem = setup(block(spg={"KERNEL": 1, "FS": 0.0}))
    static, params = make_static(problem), run_params(problem)
    update = jax.jit(update_kernel, static_argnums=0)
    s = initial_state(problem, params, jnp.zeros((problem.n, 3)))
    target = KERNEL_OMEGA_MARGIN ** -0.5
    fell = float(update(problem.model, static, params, s).kernel.step_factor)
    assert fell == pytest.approx(target, rel=0.01)
    s = dataclasses.replace(s, kernel=dataclasses.replace(s.kernel, step_factor=jnp.asarray(0.5)))
    factors = []
    for _ in range(16):
        s = update(problem.model, static, params, s)
        factors.append(float(s.kernel.step_factor))
    grown = 0.5 * KERNEL_STEP_GROWTH ** np.arange(1, 17)
    rising = grown < fell - 0.01
    assert rising[:10].all()  # 0.5 x 1.05^10 = 0.81: ten capped rebuilds before the estimate
    assert np.allclose(np.array(factors)[rising], grown[rising], rtol=1e-12)
    assert factors[-1] == pytest.approx(fell, rel=0.01)  # 0.5 x 1.05^16 = 1.09: the cap is reached
