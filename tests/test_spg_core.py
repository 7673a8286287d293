"""SPG core: RK exactness, zero-energy modes, patch test, transposes, conservation (float64)."""
import jax.numpy as jnp
import numpy as np
import pytest

from spg_jax.integrate import internal_force
from spg_jax.smoothing import (
    interior_second_moment, smooth, smooth_T, smoothed_gradient, smoothed_gradient_T,
)
from spg_fixtures import assembled_stiffness, block, dense, lam_mu, periodic_lattice, zero_modes

# Round-off bound for the reproducing identities: a 4x4 solve of an O(1) moment matrix per
# particle, sums of ~30-60 terms of O(1): errors are ~1e-14; 1e-10 is the acceptance.
RK_TOL = 1e-10


@pytest.mark.parametrize("ispline", [0, 1, 2])
def test_rk_exactness_on_jittered_particles(ispline):
    X, ps, ops = block(n=6, jitter_fraction=0.2, ispline=ispline)
    N = X.shape[0]
    P = dense(ops.P, N)
    D = dense(ops.D, N)
    assert not np.asarray(ops.degenerate).any()
    # interior and boundary rows alike (the block's faces, edges and corners are included)
    np.testing.assert_allclose(P.sum(1), 1.0, atol=RK_TOL)
    np.testing.assert_allclose(P @ X, X, atol=RK_TOL)
    np.testing.assert_allclose(D.sum(1), 0.0, atol=RK_TOL)
    np.testing.assert_allclose(np.einsum("nic,ia->nac", D, X), np.broadcast_to(np.eye(3), (N, 3, 3)), atol=RK_TOL)
    # the smoothed function Psi keeps the same identities
    A = P @ P
    np.testing.assert_allclose(A @ X, X, atol=RK_TOL)
    G = np.einsum("nic,ij->njc", D, P)
    np.testing.assert_allclose(np.einsum("njc,ja->nac", G, X), np.broadcast_to(np.eye(3), (N, 3, 3)), atol=RK_TOL)


@pytest.mark.parametrize("ispline", [0, 1, 2])
def test_rk_gradient_matches_finite_differences(ispline):
    """The analytic dPhi (and its own derivative, which gradients through kernel rebuilds use)
    equals central differences in the evaluation point: RK rows, Shepard rows (neighbours
    removed until the moment matrix is singular), guarded rows and graded bond weights."""
    import jax

    from spg_jax.shape import shape_functions

    X, ps, ops = block(n=6, jitter_fraction=0.2, ispline=ispline)
    n = X.shape[0]
    idx = np.asarray(ops.P.cols)
    mask = np.asarray(ops.P.vals) != 0
    mask[:4, 3:] = False  # three neighbours left: Shepard
    mask[4:12, ::2] = False  # lopsided rows: RK or the guard's Shepard fallback
    a = jnp.asarray((1.6 * ps.spacing)[idx])
    d = X[:, None, :] - X[idx]
    bond = jnp.asarray(np.random.default_rng(3).uniform(0.5, 1.0, mask.shape))
    f = jax.jit(lambda d: shape_functions(d, a, jnp.asarray(mask), ispline, guard=jnp.arange(n) < 12, bond=bond))
    _, dphi, degenerate, _ = f(jnp.asarray(d))
    assert 4 <= int(np.sum(degenerate)) < 12  # both kinds of rows are checked
    h = 1e-6
    for c in range(3):
        e = np.zeros(3)
        e[c] = h
        fp = f(jnp.asarray(d + e))[0]
        fm = f(jnp.asarray(d - e))[0]
        # central-difference truncation O(h^2 |Phi'''|) ~ 1e-12, round-off ~1e-16/h = 1e-10
        np.testing.assert_allclose(np.asarray(dphi)[..., c], (fp - fm) / (2 * h), atol=1e-8)
    # second derivative along a random direction of all offsets, the window's curvature at
    # d = 0 (the particle's own slot) included: truncation O(h^2) ~ 1e-11 and round-off
    # 1e-16 |dPhi| / h ~ 1e-10 against O(1-10) values. The spline curvature jumps at |z| = 1/2
    # (cubic) and 1/3 (quadratic, only C1): an offset within h of a kink would differ by O(1);
    # none of these jittered offsets is, so 1e-6 of the largest value is a tight bound.
    t = jnp.asarray(np.random.default_rng(4).standard_normal(d.shape))
    g = lambda d: f(d)[1]
    jvp = jax.jvp(g, (jnp.asarray(d),), (t,))[1]
    fd = (g(jnp.asarray(d) + h * t) - g(jnp.asarray(d) - h * t)) / (2 * h)
    np.testing.assert_allclose(np.asarray(jvp), np.asarray(fd), atol=1e-6 * float(jnp.max(jnp.abs(jvp))))


def test_window_gradient_matches_autodiff():
    """kernels.window_and_gradient equals forward-mode autodiff of kernels.window for every
    ISPLINE, inside and outside the support."""
    import jax

    from spg_jax.window import window, window_and_gradient

    d = jnp.asarray(np.random.default_rng(5).uniform(-2.0, 2.0, (500, 3)))
    a = jnp.asarray([1.6, 1.5, 1.7])
    for ispline in (0, 1, 2):
        w, dw = window_and_gradient(d, a, ispline)
        ref = jax.vmap(jax.jacfwd(lambda y: window(y, a, ispline)))(d)
        # round-off of a few O(1) products
        np.testing.assert_allclose(np.asarray(w), np.asarray(window(d, a, ispline)), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(dw), np.asarray(ref), rtol=0, atol=1e-14)


def test_interior_second_moment_matches_reference_check():
    """m/h^2 of Psi on a regular lattice, DX = 1.6, cubic spline, against its closed form.

    At an interior node of a symmetric lattice the first moments vanish, so the linear RK
    function is the normalized window: per axis Phi = w(k / DX) / sum_k w(k / DX), k = -1, 0, 1
    (|k| < DX), w the cubic spline (2/3 at 0, 4/3 (1 - s)^3 for 1/2 < s <= 1). Psi = Phi * Phi is
    a convolution, so its second moment is twice Phi's: m = 2 (2 w(1/DX)) / (w(0) + 2 w(1/DX)),
    54/155 = 0.3484 at DX = 1.6."""
    w0, w1 = 2.0 / 3.0, 4.0 / 3.0 * (1.0 - 1.0 / 1.6) ** 3
    m = interior_second_moment((1.6, 1.6, 1.6), 0)
    np.testing.assert_allclose(m, 2.0 * 2.0 * w1 / (w0 + 2.0 * w1), rtol=1e-12)
    assert 2.0 * 2.0 * w1 / (w0 + 2.0 * w1) == pytest.approx(54.0 / 155.0, rel=1e-14)


def test_zero_energy_modes_periodic_lattice():
    """Core claim of SPG: smoothing alone leaves the checkerboard modes; the stabilization removes them.

    8^3 periodic lattice, DX = 1.6: plain nodal integration (Phi) and smoothing alone (Psi)
    have 24 zero eigenvalues (3 translations + 21 spurious), stabilized SPG exactly 3.
    """
    X, ops = periodic_lattice(8, 1.6)
    lam, mu = lam_mu(1.0, 0.3)
    V = np.ones(X.shape[0])
    n_phi, _ = zero_modes(assembled_stiffness(ops, lam, mu, V, stabilized=False, smoothed=False))
    n_psi, _ = zero_modes(assembled_stiffness(ops, lam, mu, V, stabilized=False))
    n_spg, w = zero_modes(assembled_stiffness(ops, lam, mu, V, stabilized=True))
    assert (n_phi, n_psi, n_spg) == (24, 24, 3)
    # G-based stabilization barely changes the top eigenvalue (1.20 -> 1.27, reference t3d_dt.py)
    np.testing.assert_allclose(w.max(), 1.273, rtol=2e-3)


def test_zero_energy_modes_free_block():
    """A free 6^3 block: exactly the 6 rigid-body modes, and stabilization stiffens the softest mode."""
    X, ps, ops = block(n=6)
    lam, mu = lam_mu(1.0, 0.3)
    V = ps.volume
    n0, w0 = zero_modes(assembled_stiffness(ops, lam, mu, V, stabilized=False))
    n1, w1 = zero_modes(assembled_stiffness(ops, lam, mu, V, stabilized=True))
    assert n0 == 6 and n1 == 6
    # lowest non-rigid eigenvalue: 0.0104 lambda_max without, ~0.03 with (reference t3d_free.py)
    assert w0[6] / w0.max() < 0.011
    assert w1[6] / w1.max() > 2.5 * w0[6] / w0.max()


def test_matrix_free_stiffness_equals_assembled():
    """The solver's stiffness product (timestep.stiffness_product) is the assembled K."""
    from spg_jax.timestep import stiffness_product

    X, ps, ops = block(n=6, jitter_fraction=0.2)
    lam, mu = lam_mu(2.0, 0.25)
    K = assembled_stiffness(ops, lam, mu, ps.volume)
    u = np.random.default_rng(1).standard_normal(X.shape)
    Ku = stiffness_product(ops, lam, mu, ops.kappa_geo * mu, jnp.asarray(u))
    np.testing.assert_allclose(np.asarray(Ku).reshape(-1), K @ u.reshape(-1), rtol=1e-10, atol=1e-12 * np.abs(K).max())


def test_lanczos_finds_a_local_stiff_mode_that_power_iteration_misses():
    """The rebuild's critical-step estimate (timestep.lanczos_max) against dense eigenvalues.

    The drilling case: the estimate starts warm from the previous top mode, then one particle
    stiffens locally (here its mass drops to 1/5; in drilling a particle lost most of its
    bonds) and carries a new top mode that the old one barely touches. The largest Ritz value
    must stay a lower bound of the exact omega_max^2 (to round-off) and after 10 steps be within
    1 % of it (the step is then within 0.5 % of the stable one, inside the 1.1 margin on
    omega^2). 10 power iterations from the same start are shown to stop short (0.55 of it), so
    the test fails for a Lanczos that degenerated into a power iteration. Constrained dofs are
    left out of the operator, as in the dense eigenvalues of the free submatrix.
    """
    from spg_jax.timestep import lanczos_max, power_iteration

    X, ps, ops = block(n=6, jitter_fraction=0.2)
    lam, mu = lam_mu(2.0, 0.25)
    K = assembled_stiffness(ops, lam, mu, ps.volume)
    fixed = np.zeros(X.shape, bool)
    fixed[:36] = True  # the z = 0 face
    free = ~fixed.reshape(-1)

    def top_mode(mass):
        m3 = np.repeat(mass, 3)
        w, V = np.linalg.eigh((K / np.sqrt(np.outer(m3, m3)))[np.ix_(free, free)])
        mode = np.zeros(X.size)
        mode[free] = V[:, -1]
        return w[-1], mode.reshape(X.shape)

    _, warm = top_mode(np.ones(X.shape[0]))
    mass = np.ones(X.shape[0])
    mass[100] /= 5.0
    exact, local = top_mode(mass)
    assert np.argmax(np.sum(local**2, axis=1)) == 100  # the new top mode sits on that particle
    args = (ops, jnp.asarray(mass), lam, mu, ops.kappa_geo * mu, jnp.asarray(fixed), jnp.asarray(warm), 10)
    ritz, vector = lanczos_max(*args)
    power, _ = power_iteration(*args)
    assert float(ritz) <= exact * (1 + 1e-10)
    assert float(ritz) > 0.99 * exact
    assert float(power) < 0.9 * exact
    vector = np.asarray(vector)
    assert np.abs(vector[fixed]).max() == 0.0 and abs(np.linalg.norm(vector) - 1.0) < 1e-12
    assert abs(np.sum(vector * local)) > 0.99  # the Ritz vector is the local mode (the next warm start)


def test_transposes_are_exact():
    X, ps, ops = block(n=6, jitter_fraction=0.2)
    rng = np.random.default_rng(2)
    f = jnp.asarray(rng.standard_normal(X.shape))
    g = jnp.asarray(rng.standard_normal(X.shape))
    T = jnp.asarray(rng.standard_normal(X.shape + (3,)))
    lhs = jnp.sum(smoothed_gradient(ops, f) * T)
    rhs = jnp.sum(f * smoothed_gradient_T(ops, T))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12)
    np.testing.assert_allclose(jnp.sum(smooth(ops, f) * g), jnp.sum(f * smooth_T(ops, g)), rtol=1e-12)


def test_patch_test_linear_field():
    """A linear displacement field: uniform gradient (hence uniform stress) and zero stabilization force."""
    X, ps, ops = block(n=6, jitter_fraction=0.2)
    H = np.array([[1e-3, 2e-4, -3e-4], [5e-4, -2e-3, 1e-4], [0.0, 3e-4, 1.5e-3]])
    u = X @ H.T + np.array([1.0, -2.0, 0.5])
    grad = np.asarray(smoothed_gradient(ops, jnp.asarray(u)))
    np.testing.assert_allclose(grad, np.broadcast_to(H, grad.shape), atol=1e-13)
    r = u - np.asarray(smooth(ops, jnp.asarray(u)))
    q = np.asarray(ops.kappa_geo)[:, None] * r
    f_stab = q - np.asarray(smooth_T(ops, jnp.asarray(q)))
    assert np.abs(r).max() < 1e-13
    assert np.abs(f_stab).max() < 1e-13 * np.abs(np.asarray(ops.kappa_geo)).max()


def test_internal_forces_conserve_momentum():
    """sum f = 0 and sum x x f = 0 for random displacements and any symmetric stress."""
    X, ps, ops = block(n=6, jitter_fraction=0.2)
    rng = np.random.default_rng(3)
    x = X + 0.05 * rng.standard_normal(X.shape)
    F = smoothed_gradient(ops, jnp.asarray(x))
    S = rng.standard_normal((X.shape[0], 3, 3))
    sigma = jnp.asarray(S + np.swapaxes(S, 1, 2))
    q = jnp.asarray(rng.standard_normal(X.shape))
    f = np.asarray(internal_force(ops, F, sigma, q))
    scale = np.abs(f).sum()
    assert np.abs(f.sum(0)).max() < 1e-12 * scale
    # the stabilization moment vanishes for q = kappa (x - A x) (the solver's q), not for any q
    q_solver = ops.kappa_geo[:, None] * (jnp.asarray(x) - smooth(ops, jnp.asarray(x)))
    f = np.asarray(internal_force(ops, F, sigma, q_solver))
    assert np.abs(np.cross(x, f).sum(0)).max() < 1e-12 * np.abs(np.cross(x, f)).sum()


def test_coplanar_neighbours_fall_back_to_shepard_and_stay_finite():
    """A one-layer sheet: every moment matrix is singular (no out-of-plane neighbour).

    The guarded inverse flags every particle, uses Shepard functions (partition of unity kept),
    and values and gradients stay finite.
    """
    import jax.numpy as jnp

    from spg_jax.problem import kernel_operators

    g = np.arange(5, dtype=float)
    X = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    spacing = np.ones_like(X)
    ops, _ = kernel_operators(X, spacing, np.ones(len(X)), dict(DX=1.6, DY=1.6, DZ=1.6, ISPLINE=0), jnp.float64)
    assert np.asarray(ops.degenerate).all()
    P = dense(ops.P, len(X))
    assert np.isfinite(P).all() and np.isfinite(np.asarray(ops.D.vals)).all()
    np.testing.assert_allclose(P.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(dense(ops.D, len(X)).sum(1), 0.0, atol=1e-12)
