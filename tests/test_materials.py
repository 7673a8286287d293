"""Tests of spg_jax.materials: objective rotation, hypoelasticity, Johnson–Cook return mapping,
the material library. float64 unless stated; drivers are jitted once and reused."""
import dataclasses
import functools
import importlib.resources
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spg_jax.materials as M

jc = jax.jit(M.jc_update, static_argnums=1)
NEWTON = M.JohnsonCookOptions()
LINEARIZED = M.JohnsonCookOptions(return_mapping="linearized")
HEATING = M.JohnsonCookOptions(heating=True)
T_ROOM = 293.15
K_STEPS = 400  # every driver path has this many increments, so each driver compiles once per options


def f64(x):
    """A strong (not weakly typed) float64 array, so jitted functions compile once."""
    return jnp.asarray(x, dtype=jnp.float64)


def params(name, dtype=jnp.float64, **overrides):
    return M.make_params(M.load_material(name, overrides), dtype)


def jc_reference(d, eps_p, rate, T):
    """Johnson–Cook flow stress in NumPy with the exact max(., 1) and the exact power."""
    t_star = np.clip((T - d["T_room"]) / (d["T_melt"] - d["T_room"]), 0.0, 1.0)
    return ((d["A"] + d["B"] * np.asarray(eps_p) ** d["n"])
            * (1.0 + d["C"] * np.log(np.maximum(rate / d["eps_dot0"], 1.0)))
            * (1.0 - t_star ** d["m"]))


def rel(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b)))


# ------------------------------------------------------------------ material-point drivers

@functools.partial(jax.jit, static_argnums=1)
def uniaxial_driver(prm, options, d11, dts, T):
    """Uniaxial stress: axial increments d11 [K] over steps dts [K]; the lateral increment b
    (eps22 = eps33) is found each step so that sigma22 = sigma33 = 0, by a fixed-point
    iteration with the elastic lateral stiffness 2(lambda + mu). Its contraction factor is
    1 - k_ep/k_el <= 1 - (lambda + 2 mu/3)/(lambda + mu) = 0.13 for nu = 0.29 (perfect
    plasticity is the worst case), so 16 iterations reduce the residual by < 1e-14.
    Returns per-step (sigma11, sigma22, eps11, eps_p)."""

    def step(carry, inc):
        sigma, eps_p, eps11, ratio = carry
        a, dt = inc

        def update(b):
            return M.jc_update(prm, options, sigma, eps_p, T, jnp.diag(jnp.stack([a, b, b])), dt)

        b = jax.lax.fori_loop(0, 16, lambda _, b: b - update(b)[0][1, 1] / k_lateral, ratio * a)
        s, ep, _, _ = update(b)
        return (s, ep, eps11 + a, b / a), (s[0, 0], s[1, 1], eps11 + a, ep)

    k_lateral = 2.0 * (prm.lame_lambda + prm.shear_modulus)
    init = (jnp.zeros((3, 3)), jnp.zeros(()), jnp.zeros(()), -prm.nu)
    return jax.lax.scan(step, init, (d11, dts))[1]


@functools.partial(jax.jit, static_argnums=1)
def shear_driver(prm, options, dgam, dts, T0):
    """Simple shear (small strain, no spin): engineering shear increments dgam [K] over dts [K].
    Returns per-step (tau, von Mises q, gamma, eps_p, T after the step)."""

    def step(carry, inc):
        sigma, eps_p, gam, T = carry
        g, dt = inc
        d = jnp.zeros((3, 3)).at[0, 1].set(0.5 * g).at[1, 0].set(0.5 * g)
        s, ep, T_new, _ = M.jc_update(prm, options, sigma, eps_p, T, d, dt)
        return (s, ep, gam + g, T_new), (s[0, 1], M.von_mises(s), gam + g, ep, T_new)

    init = (jnp.zeros((3, 3)), jnp.zeros(()), jnp.zeros(()), jnp.asarray(T0, jnp.float64))
    return jax.lax.scan(step, init, (dgam, dts))[1]


def constant_rate_path(total, rate):
    inc = np.full(K_STEPS, total / K_STEPS)
    return f64(inc), f64(inc / rate)


@pytest.mark.parametrize("name", ["copper_taylor_bilinear", "aisi304_m2"])
def test_uniaxial_stress_follows_jc_curve(name):
    d, prm = M.load_material(name), params(name)
    rate = 1.0e3  # axial strain rate, 1/s: far from the rate kink at eps_dot0 = 1
    s11, s22, e11, ep = map(np.asarray, uniaxial_driver(prm, NEWTON, *constant_rate_path(0.2, rate), T_ROOM))
    # the lateral Newton solve converged: 1e-9 of the stress is far below any tolerance below
    assert np.max(np.abs(s22)) < 1e-9 * np.max(np.abs(s11))
    plastic = ep > 0
    assert plastic.sum() > 0.9 * K_STEPS
    # additive split: axial plastic strain = eps11 - sigma11/E = equivalent plastic strain
    ep_kin = e11 - s11 / d["E"]
    np.testing.assert_allclose(ep[plastic], ep_kin[plastic], rtol=1e-9, atol=1e-12)
    err = np.abs(s11[plastic] / jc_reference(d, ep_kin[plastic], rate, T_ROOM) - 1.0)
    if name == "copper_taylor_bilinear":
        # C = 0: backward-Euler radial return is exact for linear hardening under this
        # proportional path; only round-off of the lateral solve remains
        assert err.max() < 1e-9
    else:
        # The model sees the total equivalent rate, not the axial one. In the step that crosses
        # yield part of the increment is elastic (equivalent rate down to 2(1 + nu)/3 = 0.86 of
        # the axial rate): C ln(0.86)/(1 + C ln 1e3) = 7e-3 at worst, so the 0.5% bound.
        assert err.max() < 5e-3
        # Later the difference is the elastic part ~(1 - 2 nu)/3 E_t/E with E_t/E < 5%, i.e.
        # < 1e-3 after the factor C/(1 + C ln 1e3) = 0.05
        assert err[1:].max() < 1e-3


@pytest.mark.parametrize("name", ["copper_taylor_bilinear", "aisi304_m2"])
def test_simple_shear_follows_jc_curve(name):
    d, prm = M.load_material(name), params(name)
    gamma_rate = 1.0e3
    tau, q, gam, ep, _ = map(np.asarray, shear_driver(prm, NEWTON, *constant_rate_path(0.5, gamma_rate), T_ROOM))
    plastic = ep > 0
    assert plastic.sum() > 0.9 * K_STEPS
    np.testing.assert_allclose(q, np.sqrt(3.0) * np.abs(tau), rtol=1e-12)
    G = d["E"] / (2 * (1 + d["nu"]))
    ep_kin = (gam - tau / G) / np.sqrt(3.0)  # equivalent plastic strain from gamma_p = gamma - tau/G
    np.testing.assert_allclose(ep[plastic], ep_kin[plastic], rtol=1e-9)
    # a pure shear increment is purely deviatoric, so the model's rate is exactly
    # gamma_rate/sqrt(3) (= 577, far from the kink): only Newton/round-off error remains
    assert rel(q[plastic], jc_reference(d, ep_kin[plastic], gamma_rate / np.sqrt(3.0), T_ROOM)) < 1e-9


def test_strain_rate_jumps_move_flow_stress():
    d, prm = M.load_material("aisi304_m2"), params("aisi304_m2")
    # shear rates 0.1 (below eps_dot0: rate factor exactly 1), 10, 1e4 1/s, one third each
    rates = np.repeat([0.1, 10.0, 1.0e4], [134, 133, 133])
    dgam = np.full(K_STEPS, 1.0e-3)
    tau, q, gam, ep, _ = map(np.asarray, shear_driver(prm, NEWTON, f64(dgam), f64(dgam / rates), T_ROOM))
    flowing = np.diff(ep, prepend=0.0) > 0
    eq_rate = rates / np.sqrt(3.0)  # 0.058, 5.8, 5774: all >= 0.9 from the kink, smoothing error < 1e-30
    # exact rate in shear (see test_simple_shear_follows_jc_curve): Newton/round-off only
    assert rel(q[flowing], jc_reference(d, ep[flowing], eq_rate[flowing], T_ROOM)) < 1e-9
    G = d["E"] / (2 * (1 + d["nu"]))
    for j in (134, 267):
        first = j + np.argmax(flowing[j:])  # first plastic step at the new rate
        # until then the material is elastic: q grows by sqrt(3) G dgamma per step
        np.testing.assert_allclose(np.diff(q[j - 1:first]), np.sqrt(3.0) * G * 1e-3, rtol=1e-9)
        # at equal eps_p the flow stress ratio is the rate-factor ratio (hardening cancels)
        ratio = q[first] / jc_reference(d, ep[first], eq_rate[j - 1], T_ROOM)
        expected = (1 + d["C"] * np.log(eq_rate[j])) / (1 + d["C"] * np.log(max(eq_rate[j - 1], 1.0)))
        assert expected > 1.1
        np.testing.assert_allclose(ratio, expected, rtol=1e-9)
    assert np.argmax(flowing[267:]) > 0  # the 1e4 jump is large enough to give elastic steps


def test_temperature_softens_flow_stress():
    d, prm = M.load_material("ti6al4v"), params("ti6al4v")  # m = 0.8
    path = constant_rate_path(0.3, 1.0e3)
    q_room = np.asarray(shear_driver(prm, NEWTON, *path, T_ROOM)[1])
    T = 900.0
    tau, q, gam, ep, T_out = map(np.asarray, shear_driver(prm, NEWTON, *path, T))
    plastic = ep > 0
    np.testing.assert_array_equal(T_out, T)  # heating off: T passes through
    assert rel(q[plastic], jc_reference(d, ep[plastic], 1.0e3 / np.sqrt(3.0), T)) < 1e-9
    assert q[-1] < 0.6 * q_room[-1]  # 1 - T*^m = 0.55 at 900 K
    fs = jax.jit(M.flow_stress)
    # clipping: below T_room no change, at and above T_melt no strength
    assert float(fs(prm, 0.1, 10.0, 200.0)) == float(fs(prm, 0.1, 10.0, T_ROOM))
    assert float(fs(prm, 0.1, 10.0, d["T_melt"])) == 0.0
    assert float(fs(prm, 0.1, 10.0, 3000.0)) == 0.0


def test_elastic_unloading_follows_elastic_slope():
    d, prm = M.load_material("copper_taylor_bilinear"), params("copper_taylor_bilinear")
    # 300 steps loading to eps11 = 0.15, then 100 steps unloading by 0.004 in total: the stress
    # drops by E*0.004 = 468 MPa, less than the 2*sigma_y needed for reverse yield
    d11 = np.concatenate([np.full(300, 5.0e-4), np.full(100, -4.0e-5)])
    s11, s22, e11, ep = map(np.asarray, uniaxial_driver(prm, NEWTON, f64(d11), f64(np.full(K_STEPS, 1e-6)), T_ROOM))
    assert ep[299] > 0.1
    np.testing.assert_array_equal(ep[300:], ep[299])  # no plastic flow while unloading
    slope = np.diff(s11[299:]) / np.diff(e11[299:])
    np.testing.assert_allclose(slope, d["E"], rtol=1e-8)  # uniaxial elastic slope is E; round-off
    assert s11[-1] > -d["A"]


# ------------------------------------------------------------------ single return mappings

fs = jax.jit(M.flow_stress)
vm = jax.jit(M.von_mises)
rate_of = jax.jit(M.equivalent_strain_rate)
trial_deviator = jax.jit(lambda prm, sigma, d_eps: M.deviator(M.elastic_update(prm, sigma, d_eps)))


def random_states(prm, n, seed, eps_p_max=0.5, T_max=1200.0):
    """Random start-of-step states and strain increments, most of them plastic."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 3, 3))
    sigma = 2e8 * (a + np.swapaxes(a, 1, 2))
    b = rng.normal(size=(n, 3, 3))
    d_eps = 10.0 ** rng.uniform(-4, -2, size=(n, 1, 1)) * (b + np.swapaxes(b, 1, 2))
    eps_p = rng.uniform(0.0, eps_p_max, n)
    eps_p[: n // 4] = 0.0
    T = rng.uniform(float(prm.T_room), T_max, n)
    dt = 10.0 ** rng.uniform(-7, -3, n)
    return tuple(f64(x) for x in (sigma, eps_p, T, d_eps, dt))


def deviator_np(a):
    return a - np.trace(a, axis1=-2, axis2=-1)[..., None, None] / 3 * np.eye(3)


@pytest.mark.parametrize("name", ["aisi304_m2", "ofhc_copper"])
def test_newton_returns_to_yield_surface(name):
    prm = params(name)
    sigma, eps_p, T, d_eps, dt = random_states(prm, 128, seed=1)
    s, ep, _, dg = jc(prm, NEWTON, sigma, eps_p, T, d_eps, dt)
    plastic = np.asarray(dg) > 0
    assert plastic.sum() > 64
    sy = np.asarray(fs(prm, ep, rate_of(d_eps, dt), T))
    assert rel(np.asarray(vm(s))[plastic], sy[plastic]) < 1e-8
    # radial return keeps the trial deviator's direction and the elastic pressure
    s_new, s_tr = deviator_np(np.asarray(s)), np.asarray(trial_deviator(prm, sigma, d_eps))
    cos = np.sum(s_new * s_tr, axis=(1, 2)) / (np.linalg.norm(s_new, axis=(1, 2)) * np.linalg.norm(s_tr, axis=(1, 2)))
    np.testing.assert_allclose(cos, 1.0, rtol=1e-12)
    p_expected = -np.trace(sigma, axis1=1, axis2=2) / 3 - float(prm.bulk_modulus) * np.trace(d_eps, axis1=1, axis2=2)
    np.testing.assert_allclose(-np.trace(s, axis1=1, axis2=2) / 3, p_expected, rtol=1e-12, atol=1e-3)


jc_shared = jax.jit(M.jc_update, static_argnums=1)


@pytest.mark.parametrize("name", ["aisi304_m2", "ofhc_copper"])
def test_shared_shear_is_returned_with_the_stress(name):
    """The shared shear of ``jc_update`` (the stabilization's share of the yield surface,
    ``plastic_stabilization = "shared_yield"``) is a further deviatoric component orthogonal to s.

    (1) tau = 0 gives the plain update bit for bit; (2) with tau the returned equivalent stress
    sqrt(3/2 |s|^2 + 3 tau^2) lies on the yield surface to 1e-8 (Newton, as
    ``test_newton_returns_to_yield_surface``) and s and tau are scaled by the same returned
    factor (the deviator keeps its trial value times it to rounding); (3) elastic points keep
    factor 1; (4) the shared shear makes the point yield earlier: more plastic flow than without.
    """
    prm = params(name)
    sigma, eps_p, T, d_eps, dt = random_states(prm, 128, seed=2)
    # the last 16 points start unstressed with a tiny increment: elastic (tau below is at most
    # 0.5 sigma_y, an equivalent stress of at most 0.87 sigma_y)
    sigma, d_eps = sigma.at[-16:].set(0.0), d_eps.at[-16:].multiply(1e-6)
    plain = jc(prm, NEWTON, sigma, eps_p, T, d_eps, dt)
    zero = jc_shared(prm, NEWTON, sigma, eps_p, T, d_eps, dt, 1.0, jnp.zeros_like(eps_p))
    for a, b in zip(plain, zero[:4]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    sy0 = np.asarray(fs(prm, eps_p, rate_of(d_eps, dt), T))
    tau_tr_sq = f64((np.random.default_rng(3).uniform(0.0, 0.5, 128) * sy0) ** 2)
    s, ep, _, dg, factor = jc_shared(prm, NEWTON, sigma, eps_p, T, d_eps, dt, 1.0, tau_tr_sq)
    dg, factor = np.asarray(dg), np.asarray(factor)
    plastic = dg > 0
    assert 64 < plastic.sum() <= 112 and np.all(dg >= np.asarray(plain[3]))
    assert np.all(factor[~plastic] == 1.0) and np.all((factor[plastic] > 0) & (factor[plastic] < 1))
    s_dev = deviator_np(np.asarray(s))
    q_new = np.sqrt(1.5 * np.sum(s_dev**2, axis=(1, 2)) + 3.0 * factor**2 * np.asarray(tau_tr_sq))
    sy = np.asarray(fs(prm, ep, rate_of(d_eps, dt), T))
    assert rel(q_new[plastic], sy[plastic]) < 1e-8
    s_tr = np.asarray(trial_deviator(prm, sigma, d_eps))
    np.testing.assert_allclose(s_dev, factor[:, None, None] * s_tr, rtol=0, atol=1e-9 * np.abs(s_tr).max())


def test_shared_shear_alone_yields_in_shear_with_linear_hardening():
    """No stress, no strain increment, a trial shear tau_tr above the shear yield stress A / sqrt(3):
    with linear hardening the return is closed-form, d_eps_p = (sqrt(3) tau_tr - A) / (3 G + B)
    and sqrt(3) tau = A + B d_eps_p (exact up to rounding: the Newton iteration solves a linear
    equation); heating adds beta tau sqrt(3) d_eps_p / (rho cp). The return factor, d eps_p and
    T_new are differentiable and match central differences in A and tau_tr^2, at tau_tr = 0
    (elastic, gradients exactly zero) too."""
    prm = params("copper_taylor_bilinear")
    A, B, G = float(prm.A), float(prm.B), float(prm.shear_modulus)
    zero = (f64(np.zeros((3, 3))), f64(0.0), f64(T_ROOM), f64(np.zeros((3, 3))), f64(1e-7), 1.0)
    tau_tr = 2.0 * A / np.sqrt(3.0)
    s, ep, T_new, dg, factor = jc_shared(prm, HEATING, *zero, f64(tau_tr**2))
    dg_exact = (np.sqrt(3.0) * tau_tr - A) / (3.0 * G + B)
    np.testing.assert_allclose(float(dg), dg_exact, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(3.0) * tau_tr * float(factor), A + B * dg_exact, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(s), 0.0)
    heat = float(prm.taylor_quinney) * (A + B * dg_exact) * dg_exact / (float(prm.density) * float(prm.cp))
    np.testing.assert_allclose(float(T_new) - T_ROOM, heat, rtol=1e-10)

    def outputs(a, tau_sq):
        out = M.jc_update(dataclasses.replace(prm, A=a), HEATING, *zero, tau_sq)
        return jnp.stack([out[4], out[3], out[2]])

    jac = jax.jit(jax.jacfwd(outputs, argnums=(0, 1)))
    for t2 in (tau_tr**2, 0.0):
        d_a, d_t = (np.asarray(j) for j in jac(f64(A), f64(t2)))
        assert np.all(np.isfinite(d_a)) and np.all(np.isfinite(d_t))
        if t2 == 0.0:  # elastic: nothing depends on A or tau there
            np.testing.assert_array_equal(d_a, 0.0)
            np.testing.assert_array_equal(d_t, 0.0)
            continue
        for x0, ad, f in ((A, d_a, lambda h: outputs(f64(A + h), f64(t2))),
                          (t2, d_t, lambda h: outputs(f64(A), f64(t2 + h)))):
            h = 1e-6 * x0
            fd = (np.asarray(f(h)) - np.asarray(f(-h))) / (2 * h)
            # smooth (plastic on both sides): FD truncation ~1e-12, round-off ~1e-10 relative
            np.testing.assert_allclose(x0 * ad, x0 * fd, rtol=1e-6, atol=1e-9 * np.abs(np.asarray(outputs(f64(A), f64(t2)))).max())


def test_rate_scale_gives_the_physical_rate():
    d, prm = M.load_material("aisi304_m2"), params("aisi304_m2")
    sigma, eps_p, T, d_eps, dt = random_states(prm, 128, seed=11)
    # time sped up 1e3 times: the rate term must see the rate of a step 1e3 times longer
    fast = jc(prm, NEWTON, sigma, eps_p, T, d_eps, dt, 1.0e3)
    slow = jc(prm, NEWTON, sigma, eps_p, T, d_eps, dt * 1.0e3)
    plain = jc(prm, NEWTON, sigma, eps_p, T, d_eps, dt)
    np.testing.assert_allclose(fast[0], slow[0], rtol=1e-13, atol=1e-4)  # round-off of dt*1e3
    plastic = np.asarray(plain[3]) > 0
    assert np.all(np.asarray(fast[3])[plastic] > np.asarray(plain[3])[plastic])  # lower rate, softer
    rate = np.asarray(rate_of(d_eps, dt)) / 1.0e3
    # away from the rate kink (|r - 1| > 0.2) the smoothing error is < 2e-11 (RATE_SMOOTHING_WIDTH)
    check = plastic & (np.abs(rate - 1.0) > 0.2)
    assert check.sum() > 32
    reference = jc_reference(d, np.asarray(fast[1]), rate, np.asarray(T))
    assert rel(np.asarray(vm(fast[0]))[check], reference[check]) < 1e-9


def test_default_newton_iterations_converge_for_all_sets():
    """Consistency residual < 1e-10 relative for every JC set, eps_p 0..2, plastic increments
    1e-10..1, T room and 900 K (the claim in JohnsonCookOptions.newton_iterations)."""
    ep, delta, T = (f64(x.ravel()) for x in np.meshgrid(
        [0.0, 1e-7, 1e-6, 1e-5, 1e-4, 1e-2, 0.3, 2.0], np.logspace(-10, 0, 8), [T_ROOM, 900.0], indexing="ij"))
    dt = f64(np.full(ep.size, 1e6))  # keeps the rate below eps_dot0 (rate factor 1)
    for name in M.list_materials():
        if M.load_material(name)["model"] != "johnson_cook":
            continue
        prm = params(name)
        G = float(prm.shear_modulus)
        # pure shear trial from zero stress with q_tr = sigma_y(eps_p, rate 0) + 3 G delta
        gam = (np.asarray(fs(prm, ep, f64(np.zeros(ep.size)), T)) + 3 * G * delta) / (np.sqrt(3.0) * G)
        d_eps = np.zeros((ep.size, 3, 3))
        d_eps[:, 0, 1] = d_eps[:, 1, 0] = gam / 2
        s, ep_new, _, dg = jc(prm, NEWTON, f64(np.zeros_like(d_eps)), ep, T, f64(d_eps), dt)
        assert np.all(np.asarray(dg) > 0)
        assert rel(vm(s), fs(prm, ep_new, rate_of(f64(d_eps), dt), T)) < 1e-10, name


def test_linearized_is_exact_for_linear_hardening_only():
    prm = params("copper_taylor_bilinear")
    states = random_states(prm, 128, seed=2, T_max=T_ROOM)
    s_n, ep_n, _, dg_n = jc(prm, NEWTON, *states)
    s_l, ep_l, _, dg_l = jc(prm, LINEARIZED, *states)
    assert np.sum(np.asarray(dg_n) > 0) > 64
    np.testing.assert_allclose(dg_l, dg_n, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(s_l, s_n, rtol=1e-12, atol=1e-4)  # atol: 1e-4 Pa vs ~1e8 Pa stresses
    # for a power law the single linearized step (LS-DYNA IT=0) is not on the yield surface,
    # and it is exactly dg = (q_tr - sigma_y)/(3G + H) with H = n B eps_p^(n-1) (here eps_p > 0)
    d, prm = M.load_material("aisi304_m2"), params("aisi304_m2")
    sigma, eps_p, T, d_eps, dt = random_states(prm, 128, seed=3)
    eps_p = eps_p + 0.01
    s_l, ep_l, _, dg_l = jc(prm, LINEARIZED, sigma, eps_p, T, d_eps, dt)
    plastic = np.asarray(dg_l) > 0
    assert plastic.sum() > 64
    rate = rate_of(d_eps, dt)
    assert rel(np.asarray(vm(s_l))[plastic], np.asarray(fs(prm, ep_l, rate, T))[plastic]) > 1e-4
    sy0 = np.asarray(fs(prm, eps_p, rate, T))
    ep0 = np.asarray(eps_p)
    H = d["n"] * d["B"] * ep0 ** (d["n"] - 1) * sy0 / (d["A"] + d["B"] * ep0 ** d["n"])
    q_tr = np.sqrt(1.5 * np.sum(np.asarray(trial_deviator(prm, sigma, d_eps)) ** 2, axis=(1, 2)))
    expected = (q_tr - sy0) / (3 * float(prm.shear_modulus) + H)
    np.testing.assert_allclose(np.asarray(dg_l)[plastic], expected[plastic], rtol=1e-12)


def test_adiabatic_heating():
    d, prm = M.load_material("aisi304_m2"), params("aisi304_m2")
    sigma, eps_p, T, d_eps, dt = random_states(prm, 128, seed=4)
    s, ep, T_new, dg = jc(prm, HEATING, sigma, eps_p, T, d_eps, dt)
    plastic = np.asarray(dg) > 0
    assert plastic.sum() > 64
    sy = np.asarray(fs(prm, ep, rate_of(d_eps, dt), T))
    expected = np.asarray(T) + d["taylor_quinney"] * sy * np.asarray(dg) / (d["density"] * d["cp"])
    np.testing.assert_allclose(T_new, expected, rtol=1e-12)
    assert np.all(np.asarray(T_new - T)[plastic] > 0)
    np.testing.assert_array_equal(np.asarray(T_new)[~plastic], np.asarray(T)[~plastic])
    # heating off: the same mechanics, T bit-identical
    s_off, _, T_off, _ = jc(prm, NEWTON, sigma, eps_p, T, d_eps, dt)
    np.testing.assert_array_equal(T_off, T)
    np.testing.assert_array_equal(s_off, s)
    # along a shear path the heated material is softer, by the thermal factor at the start-of-
    # step temperature of the last step
    path = constant_rate_path(0.5, 1.0e3)
    _, q, _, ep_path, T_path = map(np.asarray, shear_driver(prm, HEATING, *path, T_ROOM))
    assert T_path[-1] - T_ROOM > 30.0  # ~0.9 * int sigma_y d eps_p / (rho cp) = 43 K
    assert rel(q[-1], jc_reference(d, ep_path[-1], 1.0e3 / np.sqrt(3.0), T_path[-2])) < 1e-9


# ------------------------------------------------------------------ gradients

GRAD_FIELDS = ("A", "B", "n", "C", "m", "E")
GRAD_NEWTON = HEATING  # Newton with heating, so that T_new is differentiated as well


def _value_and_jacobians(prm, options, *state):
    """f = (weighted stress sum / 1e8, eps_p_new, T_new) and its Jacobians w.r.t. the params
    (a JohnsonCookParams of [3] arrays) and w.r.t. (sigma, eps_p, T, d_eps, dt)."""

    def f(p, *st):
        s, ep, T_new, _ = M.jc_update(p, options, *st)
        w = jnp.arange(1.0, 10.0).reshape(3, 3)
        return jnp.stack([jnp.sum((w + w.T) * s) / 1e8, ep, T_new])

    value, pullback = jax.vjp(f, prm, *state)
    jacobians = jax.vmap(pullback)(jnp.eye(3, dtype=value.dtype))
    return value, jacobians[0], jacobians[1:]


value_and_jacobians = jax.jit(_value_and_jacobians, static_argnums=1)


def point_state(sigma, eps_p, T, d_eps, dt):
    """(sigma, eps_p, T, d_eps, dt) of one material point as strong float64 arrays."""
    return tuple(f64(x) for x in (sigma, eps_p, T, d_eps, dt))


def check_gradients(prm, options, state, smooth):
    """AD Jacobians finite for every parameter and state input; for the parameters in
    ``smooth`` equal to central differences with relative step 1e-6."""
    f0, jac, jac_state = value_and_jacobians(prm, options, *state)
    for field in M.johnson_cook.JC_FIELDS:
        assert np.all(np.isfinite(np.asarray(getattr(jac, field)))), field
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jac_state)
    for field in smooth:
        v = float(getattr(prm, field))
        h = 1e-6 * v
        fp = value_and_jacobians(dataclasses.replace(prm, **{field: f64(v + h)}), options, *state)[0]
        fm = value_and_jacobians(dataclasses.replace(prm, **{field: f64(v - h)}), options, *state)[0]
        fd = (np.asarray(fp) - np.asarray(fm)) / (2 * h)
        # compare the scaled sensitivities v df/dv: FD truncation ~h^2 ~ 1e-12 relative, FD
        # round-off ~ 1e-16/1e-6 |f| = 1e-10 |f|, hence rtol 1e-5 plus atol 1e-8 |f|
        ad = np.asarray(getattr(jac, field))
        bound = 1e-5 * np.abs(v * fd) + 1e-8 * np.abs(np.asarray(f0))
        assert np.all(np.abs(v * ad - v * fd) <= bound), (field, ad, fd)
    return jac


def test_gradients_at_zero_plastic_strain():
    prm = params("aisi304_m2")
    d_eps = np.asarray([[3e-3, 1e-3, 0.0], [1e-3, -1e-3, 5e-4], [0.0, 5e-4, -1.5e-3]])
    state = point_state(np.zeros((3, 3)), 0.0, 600.0, d_eps, 1e-5)
    dg = jc(prm, GRAD_NEWTON, *state)[3]
    assert float(dg) > 1e-4  # plastic, and far above eps_p_floor (smooth in the parameters)
    jac = check_gradients(prm, GRAD_NEWTON, state, smooth=GRAD_FIELDS)
    assert float(jac.A[1]) < 0 and float(jac.E[1]) > 0  # stronger: less flow; stiffer: more
    # elastic step from eps_p = 0: stress independent of A..m, gradients exactly zero, not NaN
    state = point_state(np.zeros((3, 3)), 0.0, T_ROOM, 1e-2 * d_eps, 1e-5)
    assert float(jc(prm, GRAD_NEWTON, *state)[3]) == 0.0
    jac = check_gradients(prm, GRAD_NEWTON, state, smooth=("E",))
    for field in ("A", "B", "n", "C", "m"):
        np.testing.assert_array_equal(getattr(jac, field), 0.0)


def test_gradients_at_zero_deviatoric_stress():
    prm = params("aisi304_m2")
    # hydrostatic stress and a pure volumetric increment: q_tr = 0 and rate = 0 exactly
    state = point_state(-1e8 * np.eye(3), 0.1, T_ROOM, 1e-4 * np.eye(3), 1e-6)
    s, _, _, dg = jc(prm, GRAD_NEWTON, *state)
    assert float(dg) == 0.0 and np.all(deviator_np(np.asarray(s)) == 0.0)
    jac = check_gradients(prm, GRAD_NEWTON, state, smooth=("E",))
    # sigma_new = sigma + K tr(d_eps) I, dK/dE = 1/(3(1 - 2 nu)); the weight (w + w^T) has trace 30
    expected = 30.0 * 3e-4 / (3.0 * (1.0 - 2.0 * float(prm.nu))) / 1e8
    np.testing.assert_allclose(jac.E[0], expected, rtol=1e-12)


def test_gradients_at_zero_rate():
    prm = params("aisi304_m2")
    # no deformation (rate exactly 0) but an over-stressed start state (q = 1.3 sigma_y, e.g.
    # after a temperature rise): a plastic correction at rate factor 1
    eps_p = 0.05
    sy = float(jc_reference(M.load_material("aisi304_m2"), eps_p, 0.0, T_ROOM))
    sigma = 1.3 * sy * np.diag([2.0, -1.0, -1.0]) / 3.0 - 5e7 * np.eye(3)
    state = point_state(sigma, eps_p, T_ROOM, np.zeros((3, 3)), 1e-6)
    assert float(jc(prm, GRAD_NEWTON, *state)[3]) > 0
    jac = check_gradients(prm, GRAD_NEWTON, state, smooth=GRAD_FIELDS)
    # the rate factor is 1 + C ln(1 + w softplus(-1/w)) = 1 to round-off: no sensitivity to C
    assert np.all(np.abs(np.asarray(jac.C)) < 1e-20)


grad_flow_stress = jax.jit(jax.grad(M.flow_stress, argnums=(0, 1, 2, 3)))


def test_flow_stress_guards_at_zero():
    prm = params("aisi304_m2")
    # at eps_p = 0, rate 0, T = T_room: value A, and all derivatives finite
    assert float(fs(prm, 0.0, 0.0, T_ROOM)) == float(prm.A)
    g = grad_flow_stress(prm, 0.0, 0.0, T_ROOM)
    assert all(np.isfinite(float(x)) for x in jax.tree_util.tree_leaves(g))
    # d/d eps_p at 0 is the chord slope B floor^(n-1), finite
    np.testing.assert_allclose(g[1], float(prm.B) * 1e-6 ** (float(prm.n) - 1), rtol=1e-12)
    # thermal term at and below T_room with m = 0.8 < 1, where d(T*^m)/dT* is infinite at 0
    ti = params("ti6al4v")
    for T in (250.0, T_ROOM):
        assert float(fs(ti, 0.1, 10.0, T)) == float(fs(dataclasses.replace(ti, m=f64(1.0)), 0.1, 10.0, T))
        assert all(np.isfinite(float(x)) for x in jax.tree_util.tree_leaves(grad_flow_stress(ti, 0.1, 10.0, T)))
    # linear hardening: the slope is exactly B, at 0, inside the floor and beyond it
    lin = params("copper_taylor_bilinear")
    for e in (0.0, 1e-7, 0.3):
        assert float(grad_flow_stress(lin, e, 0.0, T_ROOM)[1]) == float(lin.B)
    # rate smoothing: ln r* within w exp(-|r-1|/w) of ln max(r, 1)
    r = np.asarray([0.0, 0.5, 0.9, 1.1, 1.2, 10.0, 1e6])
    err = np.log(np.asarray(M.smooth_rate_ratio(f64(r), 1.0))) - np.log(np.maximum(r, 1.0))
    w = M.RATE_SMOOTHING_WIDTH
    assert np.all(err >= 0) and np.all(err <= w * np.exp(-np.abs(r - 1) / w) + 1e-15)
    assert float(M.smooth_rate_ratio(1.0, 1.0)) == pytest.approx(1.0 + w * np.log(2.0), rel=1e-14)


def test_float32_and_per_particle_params():
    sigma, eps_p, T, d_eps, dt = random_states(params("aisi304_m2"), 128, seed=5)
    p64, p32 = params("aisi304_m2"), params("aisi304_m2", jnp.float32)
    out32 = jc(p32, NEWTON, *(x.astype(jnp.float32) for x in (sigma, eps_p, T, d_eps, dt)))
    out64 = jc(p64, NEWTON, sigma, eps_p, T, d_eps, dt)
    assert all(x.dtype == jnp.float32 for x in out32)
    # float32 round-off ~6e-8 amplified by the return mapping; 1e-4 of the stress scale
    np.testing.assert_allclose(out32[0], out64[0], atol=1e-4 * float(jnp.max(jnp.abs(out64[0]))))
    np.testing.assert_allclose(out32[1], out64[1], rtol=1e-4, atol=1e-7)
    # leaves of shape [N]: two materials side by side equal the separate updates
    p_cu = params("ofhc_copper")
    stacked = jax.tree_util.tree_map(lambda a, b: jnp.where(jnp.arange(128) % 2 == 0, a, b), p64, p_cu)
    out_mix = jc(stacked, NEWTON, sigma, eps_p, T, d_eps, dt)
    out_cu = jc(p_cu, NEWTON, sigma, eps_p, T, d_eps, dt)
    np.testing.assert_allclose(out_mix[0][::2], out64[0][::2], rtol=1e-13, atol=1e-5)  # round-off
    np.testing.assert_allclose(out_mix[0][1::2], out_cu[0][1::2], rtol=1e-13, atol=1e-5)
    assert len(jax.tree_util.tree_leaves(p64)) == 14  # 3 elastic + 10 Johnson–Cook + conductivity


def test_elastic_update_and_moduli():
    prm = params("aisi304_elastic")
    E, nu = 193e9, 0.29
    assert float(prm.shear_modulus) == pytest.approx(E / (2 * (1 + nu)), rel=1e-15)
    assert float(prm.bulk_modulus) == pytest.approx(E / (3 * (1 - 2 * nu)), rel=1e-15)
    assert float(prm.p_wave_modulus) == pytest.approx(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu)), rel=1e-14)
    # uniaxial strain gives sigma11 = (lambda + 2 mu) eps, sigma22 = lambda eps
    d_eps = np.zeros((2, 3, 3))
    d_eps[:, 0, 0] = 1e-3
    s = np.asarray(jax.jit(M.elastic_update)(prm, f64(np.zeros((2, 3, 3))), f64(d_eps)))
    np.testing.assert_allclose(s[:, 0, 0], float(prm.p_wave_modulus) * 1e-3, rtol=1e-14)
    np.testing.assert_allclose(s[:, 1, 1], float(prm.lame_lambda) * 1e-3, rtol=1e-14)
    assert len(jax.tree_util.tree_leaves(prm)) == 3


# ------------------------------------------------------------------ objective rotation

rot = jax.jit(M.rotation_matrix)
hw = jax.jit(M.hughes_winget)


def random_skew(n, scale, seed):
    a = np.random.default_rng(seed).normal(size=(n, 3, 3)) * scale
    return a - np.swapaxes(a, 1, 2)


def test_hughes_winget_rotation():
    w = random_skew(64, 0.5, seed=6)
    R = np.asarray(rot(f64(w)))
    eye = np.eye(3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(eye, R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    # same as the general 3x3 solve (I - w/2)^-1 (I + w/2)
    np.testing.assert_allclose(R, np.linalg.solve(eye - w / 2, eye + w / 2), atol=1e-14)
    # rotation angle 2 atan(|w_axial|/2), from tr R = 1 + 2 cos(angle)
    axial = np.stack([w[:, 2, 1], w[:, 0, 2], w[:, 1, 0]], axis=1)
    angle = np.arccos((np.trace(R, axis1=1, axis2=2) - 1) / 2)
    np.testing.assert_allclose(angle, 2 * np.arctan(np.linalg.norm(axial, axis=1) / 2), rtol=1e-10)
    # a non-skew input is reduced to its skew part, so R stays orthogonal
    sym = np.random.default_rng(7).normal(size=(64, 3, 3))
    np.testing.assert_allclose(rot(f64(w + sym + np.swapaxes(sym, 1, 2))), R, atol=1e-14)
    # first order: R = I + w, so the rotation follows the Jaumann rate w sigma - sigma w; the
    # second-order remainder is ~|w|^2 |sigma| = (3e-6)^2 * 3 = 3e-11 against a 1e-6 signal
    small = 1e-6 * random_skew(64, 1.0, seed=8)
    sigma = np.broadcast_to(np.diag([3.0, 1.0, -2.0]), small.shape)
    rotated = np.asarray(hw(f64(sigma), f64(small)))
    np.testing.assert_allclose(rotated - sigma, small @ sigma - sigma @ small, atol=2e-10)


def test_hughes_winget_preserves_invariants():
    w = random_skew(64, 1.0, seed=9)
    a = np.random.default_rng(10).normal(size=(64, 3, 3))
    sigma = 1e8 * (a + np.swapaxes(a, 1, 2))
    out = np.asarray(hw(f64(sigma), f64(w)))
    np.testing.assert_allclose(out, np.swapaxes(out, 1, 2), atol=1e-6)  # 1e-6 Pa of ~1e8 Pa
    for inv in (lambda s: np.trace(s, axis1=1, axis2=2),
                lambda s: np.trace(s @ s, axis1=1, axis2=2),
                np.linalg.det):
        np.testing.assert_allclose(inv(out), inv(sigma), rtol=1e-11, atol=1e-11 * np.max(np.abs(inv(sigma))))
    # gradients through the rotation are finite at zero spin, and there d(R s R^T)/d omega_01
    # = -(e01 - e10) s + s (e01 - e10) for the skew part
    g = jax.jit(jax.grad(lambda om: jnp.sum(M.hughes_winget(f64(sigma[0]), om) ** 2)))(f64(np.zeros((3, 3))))
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(g, 0.0, atol=1e-6 * np.sum(sigma[0] ** 2))  # |R s R^T|^2 is rotation invariant


# ------------------------------------------------------------------ library

def test_library_sets():
    names = M.list_materials()
    for required in ("aisi304_m1", "aisi304_m2", "ofhc_copper", "steel_4340", "al6061_t6",
                     "ti6al4v", "copper_taylor_bilinear"):
        assert required in names
    m1, m2 = M.load_material("aisi304_m1"), M.load_material("aisi304_m2")
    assert (m1["E"], m1["A"], m2["E"], m2["A"]) == (207.8e9, 280e6, 193e9, 205e6)
    for d in (m1, m2):
        assert (d["B"], d["n"], d["C"], d["m"], d["T_melt"]) == (1000e6, 0.65, 0.07, 1.0, 1673.0)
        assert (d["density"], d["nu"], d["cp"]) == (8000.0, 0.29, 500.0)
        assert "verify" in d["source"] or "unverified" in d["source"]
    cu = M.load_material("copper_taylor_bilinear")
    assert (cu["density"], cu["E"], cu["nu"], cu["A"], cu["B"], cu["n"], cu["C"]) == (
        8930.0, 117e9, 0.35, 400e6, 100e6, 1.0, 0.0)
    for name in names:
        d = M.load_material(name)
        assert d["model"] in ("elastic", "johnson_cook") and len(d["source"]) > 20
        assert all(isinstance(v, float) for k, v in d.items() if k not in ("model", "source"))
        prm = M.make_params(d, jnp.float32)
        assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(prm))
        if d["model"] == "johnson_cook":
            assert d["T_room"] == 293.15 and d["eps_dot0"] == 1.0
    # every numeric parameter line in the TOML states its unit in a comment
    text = (importlib.resources.files("spg_jax") / "data" / "materials.toml").read_text()
    numeric = [ln for ln in text.splitlines() if re.match(r"^\w+\s*=\s*[-\d.]", ln)]
    assert len(numeric) > 80 and all("#" in ln for ln in numeric)


def test_library_overrides_and_errors():
    d = M.load_material("aisi304_m2", {"A": 250e6, "cp": 480})
    assert d["A"] == 250e6 and d["cp"] == 480.0 and d["E"] == 193e9
    assert M.load_material("aisi304_m2")["A"] == 205e6  # the cached table is not modified
    with pytest.raises(ValueError, match="available: .*aisi304_m1.*copper_taylor_bilinear"):
        M.load_material("aisi305")
    with pytest.raises(ValueError, match="'yield_stress'"):
        M.load_material("aisi304_m2", {"yield_stress": 1.0})
    with pytest.raises(ValueError, match="'model'"):
        M.load_material("aisi304_m2", {"model": "elastic"})
    bad = {"density": 0.0, "E": -1.0, "nu": 0.5, "A": 0.0, "B": -1.0, "n": 0.0, "C": -0.1,
           "m": 0.0, "eps_dot0": 0.0, "cp": 0.0, "taylor_quinney": 1.5}
    for field, value in bad.items():
        with pytest.raises(ValueError, match=rf"^{field} = {re.escape(repr(value))} out of range; allowed: "):
            M.make_params(M.load_material("aisi304_m2", {field: value}))
    with pytest.raises(ValueError, match=r"T_melt = 200.0 .*T_room = 293.15"):
        M.make_params(M.load_material("aisi304_m2", {"T_melt": 200.0}))
    with pytest.raises(ValueError, match=r"nu = nan"):
        M.make_params(M.load_material("aisi304_m2", {"nu": float("nan")}))
    with pytest.raises(ValueError, match="model"):
        M.make_params({"model": "mooney", "density": 1.0})
    with pytest.raises(ValueError, match="missing.*B"):
        d = M.load_material("aisi304_m2")
        del d["B"]
        M.make_params(d)
    with pytest.raises(ValueError, match="'Young'|Young"):
        M.make_params({**M.load_material("aisi304_elastic"), "Young": 1.0})
    # a Johnson–Cook set may be used as elastic
    assert isinstance(M.make_params({**M.load_material("aisi304_m2"), "model": "elastic"}), M.ElasticParams)
    with pytest.raises(ValueError, match="return_mapping"):
        M.JohnsonCookOptions(return_mapping="secant")
    with pytest.raises(ValueError, match="newton_iterations"):
        M.JohnsonCookOptions(newton_iterations=0)
