"""Shared builders for the SPG core tests: lattices, kernel operators, dense assembly.

Operators are cached by their arguments so that tests reuse compiled functions and results.
"""
import copy
import os
import signal
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from spg_jax.particles import box_mesh, jitter, particles_from_mesh
from spg_jax.problem import kernel_operators, _build_operators_jit
from spg_jax.smoothing import interior_second_moment


def lam_mu(E, nu):
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


@lru_cache(maxsize=None)
def block(n=6, h=1.0, jitter_fraction=0.0, dil=1.6, ispline=0, seed=0):
    """Free block of n^3 nodes: (particles, ops, K) with operators at the (jittered) nodes."""
    pts, cells = box_mesh([0.0, 0.0, 0.0], [(n - 1) * h] * 3, h)
    ps = particles_from_mesh(pts, cells)
    X = ps.X
    if jitter_fraction:
        X = jitter(ps.X, ps.spacing, jitter_fraction, seed=seed)
    spg = dict(DX=dil, DY=dil, DZ=dil, ISPLINE=ispline)
    ops, K = kernel_operators(X, ps.spacing, ps.volume, spg, jnp.float64)
    return X, ps, ops


@lru_cache(maxsize=None)
def periodic_lattice(n=8, dil=1.6, ispline=0):
    """Operators on an n^3 periodic unit lattice (minimum-image offsets), brute-force lists."""
    L = float(n)
    g = np.arange(n, dtype=float)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    N = len(X)
    d = X[:, None] - X[None]
    d = (d + L / 2) % L - L / 2
    inside = np.all(np.abs(d) < dil, -1)
    K = int(inside.sum(1).max())
    idx = np.argsort(~inside, 1, kind="stable")[:, :K]
    mask = np.take_along_axis(inside, idx, 1)
    KT = K  # symmetric relation on a uniform lattice
    slot = np.zeros((N, KT), np.int32)
    fill = np.zeros(N, int)
    for r in range(N):
        for k in range(K):
            if mask[r, k]:
                j = idx[r, k]
                slot[j, fill[j]] = r * K + k
                fill[j] += 1
    smask = np.arange(KT)[None] < fill[:, None]
    dd = np.take_along_axis(d, idx[..., None], 1)
    ops = _build_operators_jit(
        jnp.asarray(dd), jnp.full((N, 3), dil), jnp.ones(N), jnp.ones((N, 3)), jnp.asarray(idx, jnp.int32),
        jnp.asarray(mask), jnp.asarray(slot), jnp.asarray(smask), ispline=ispline,
        m_interior=jnp.asarray(interior_second_moment((dil,) * 3, ispline)),
    )
    return X, ops


def dense(ell, n_cols):
    """Dense [R, n_cols(, C)] array of an ELL matrix (test-side assembly)."""
    cols = np.asarray(ell.cols)
    vals = np.asarray(ell.vals)
    out = np.zeros((cols.shape[0], n_cols) + vals.shape[2:])
    rows = np.repeat(np.arange(cols.shape[0]), cols.shape[1])
    np.add.at(out, (rows, cols.reshape(-1)), vals.reshape((-1,) + vals.shape[2:]))
    return out


def strain_operator(grad):
    """B [N, 6, 3N] (engineering Voigt strain) from dense shape-function gradients [N, N, 3]."""
    N = grad.shape[0]
    B = np.zeros((N, 6, 3 * N))
    gx, gy, gz = grad[..., 0], grad[..., 1], grad[..., 2]
    B[:, 0, 0::3] = gx
    B[:, 1, 1::3] = gy
    B[:, 2, 2::3] = gz
    B[:, 3, 0::3] = gy
    B[:, 3, 1::3] = gx
    B[:, 4, 1::3] = gz
    B[:, 4, 2::3] = gy
    B[:, 5, 0::3] = gz
    B[:, 5, 2::3] = gx
    return B


def elasticity_voigt(lam, mu):
    C = np.zeros((6, 6))
    C[:3, :3] = lam
    C[[0, 1, 2], [0, 1, 2]] += 2 * mu
    C[[3, 4, 5], [3, 4, 5]] = mu
    return C


def assembled_stiffness(ops, lam, mu, volume, stabilized=True, smoothed=True):
    """Dense 3N x 3N stiffness of DNI with Phi (smoothed=False) or Psi, +- stabilization."""
    N = volume.shape[0]
    P = dense(ops.P, N)
    D = dense(ops.D, N)
    grad = np.einsum("nic,ij->njc", D, P) if smoothed else D
    B = strain_operator(grad)  # [N, 6, 3N]
    CB = np.einsum("ab,nbq->naq", elasticity_voigt(lam, mu), B) * volume[:, None, None]
    K = B.reshape(-1, B.shape[2]).T @ CB.reshape(-1, B.shape[2])
    if stabilized:
        kappa = np.asarray(ops.kappa_geo) * mu
        IA = np.eye(N) - P @ P
        Ks = IA.T @ (kappa[:, None] * IA)  # same for each displacement component
        K = K + np.kron(Ks, np.eye(3))
    return 0.5 * (K + K.T)


def zero_modes(K, rel=1e-9):
    w = np.linalg.eigvalsh(K)
    return int((w < rel * w.max()).sum()), w


def with_sections(base: dict, **sections) -> dict:
    """A deep copy of the raw scene ``base`` with sections updated (tables) or replaced."""
    s = copy.deepcopy(base)
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(s.get(key), dict):
            s[key].update(value)
        else:
            s[key] = value
    return s


def signal_at_chunk(monkeypatch, chunk: int, signum=signal.SIGINT):
    """Send ``signum`` to this process (the test is the sender) when the run reports ``chunk``:
    a user's Ctrl-C (SIGINT) or a scheduler's SIGTERM at a chunk boundary. ``monkeypatch.undo()``
    ends it."""
    from spg_jax import runner

    original = runner.running_summary

    def reporting(problem, state, rows, chunks):
        if chunks == chunk:
            os.kill(os.getpid(), signum)
        return original(problem, state, rows, chunks)

    monkeypatch.setattr(runner, "running_summary", reporting)


def assert_relative_jvps_match_central_differences(f, x0, names, step=1e-5, rtol=1e-5):
    """For each parameter i of x0 [P]: the jvp of f (x [P] -> outputs [K]) along x0_i e_i against
    the central difference of relative step ``step``, within rtol, and non-zero (the output
    does depend on it)."""
    x0 = np.asarray(x0, float)
    for i, name in enumerate(names):
        e = np.zeros(x0.size)
        e[i] = x0[i]
        _, tangent = jax.jvp(f, (jnp.asarray(x0),), (jnp.asarray(e),))
        fd = (f(jnp.asarray(x0 + step * e)) - f(jnp.asarray(x0 - step * e))) / (2 * step)
        np.testing.assert_allclose(np.asarray(tangent), np.asarray(fd), rtol=rtol, err_msg=name)
        assert np.all(np.abs(np.asarray(tangent)) > 0), name


def free_port() -> int:
    """A TCP port free on localhost (for a coordinator of several processes)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def interrupt_when_written(procs: list, path, target: int = 1, wait_s: float = 300.0) -> list:
    """Once ``path`` exists (process 0 wrote its first chunk), SIGINT to ``procs[target]``; returns
    every process's (stdout, stderr). A process left waiting is killed."""
    import time

    try:
        deadline = time.monotonic() + wait_s
        while not path.is_file() and time.monotonic() < deadline and procs[0].poll() is None:
            time.sleep(0.2)
        assert path.is_file(), "process 0 wrote no chunk"
        procs[target].send_signal(signal.SIGINT)
        return [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
