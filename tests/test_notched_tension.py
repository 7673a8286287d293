"""The built-in fracture scene ``notched_tension``: the bar separates into two
pieces and the pulling force falls to ~0; the separation strain moves with FS; plastic strain
grows past FS where the bonds stay in compression; mass, finiteness and energy balance.

One run per FS value, shared by all tests (``notched_run``); the runs of one process share the
compiled step (FS is a runtime parameter). The shipped scene (FS = 0.3) and FS = 0.4 are in the
default suite; FS = 0.2 (the three-point trend) and the chunk-by-chunk crack front are slow.
"""
from functools import lru_cache
from types import SimpleNamespace

import numpy as np
import pytest

from spg_jax.analysis import ANALYSES
from spg_jax.fracture import (SEPARATION_FRACTION, bond_graph, notched_tension_summary, piece_labels, piece_sizes,
                              pieces)
from spg_jax.particles import read_mesh
from spg_jax.integrate import run_chunk
from spg_jax.problem import initial_state, make_static, run_params, setup
from spg_jax.runner import run


@lru_cache(maxsize=None)
def notched_run(fs: float | None = None):
    """(problem, RunResult) of the shipped scene, with spg.FS overridden when given."""
    problem = setup("notched_tension", overrides={} if fs is None else {"spg.FS": fs})
    return problem, run(problem, progress=False, write_frames=False)


@pytest.fixture(scope="module")
def scene_run():
    return notched_run()


@pytest.fixture(scope="module")
def fs04_run():
    return notched_run(0.4)


def summary_of(problem, result) -> dict:
    return notched_tension_summary(problem.scene, result.history)


def check_interval_strain(problem, gauge_length: float) -> float:
    """Nominal strain (-) the grips add during one bond-check interval: a bond dies up to SMSTEP
    steps after it qualifies, while the grips separate at 2 v: 2 v SMSTEP dt / L0 (dt the initial,
    largest step of the adaptive run)."""
    v = max(abs(bc["velocity"][0]) for bc in problem.scene["bc"])
    return 2.0 * v * problem.model.kernel.smstep * problem.dt / gauge_length


# ----------------------------------------------------------------------------- geometry

def test_mesh_file_has_the_notch_and_the_notch_is_a_free_surface(scene_run):
    """The mesh next to the scene is the one the generator writes, and its notch flanks are
    farther apart than the support: no particle has a neighbour across the notch."""
    problem, _ = scene_run
    import importlib.util
    from pathlib import Path

    gen = Path(__file__).resolve().parents[1] / "benchmarks" / "make_notched_mesh.py"
    spec = importlib.util.spec_from_file_location("make_notched_mesh", gen)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    points, hexes = mod.notched_bar()
    file_points, file_cells = read_mesh(problem.scene["geometry"]["path"])
    # the ASCII VTU keeps 12 significant digits: |error| <= 5e-12 x 10.5 mm = 5e-14 m
    np.testing.assert_allclose(file_points, points, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(file_cells["hexahedron"], hexes)
    X = problem.particles.X
    x0, x1 = 0.5 * (mod.LENGTH - mod.NOTCH_WIDTH), 0.5 * (mod.LENGTH + mod.NOTCH_WIDTH)
    # nothing inside the notch (lattice round-off: 1e-9 m)
    inside = (X[:, 0] > x0 + 1e-9) & (X[:, 0] < x1 - 1e-9) & (X[:, 1] < mod.NOTCH_DEPTH - 1e-9)
    assert not inside.any()
    idx, mask = np.asarray(problem.kernel_build.idx), np.asarray(problem.kernel_build.mask)
    below = X[:, 1] < mod.NOTCH_DEPTH - 1e-9  # the rows beside the notch
    left, right = X[:, 0] <= x0 + 1e-9, X[:, 0] >= x1 - 1e-9
    rows, slots = np.nonzero(mask)
    across = below[rows] & below[idx[rows, slots]] & ((left[rows] & right[idx[rows, slots]]) | (right[rows] & left[idx[rows, slots]]))
    assert not across.any()


def test_piece_labels_of_a_small_graph():
    """Union-find on a hand-made graph: 0-1-2 chain, 3-4 pair, 5 alone."""
    labels = piece_labels(6, np.array([0, 1, 4, 2]), np.array([1, 2, 3, 1]))
    assert labels.tolist() == [0, 0, 0, 1, 1, 2]
    # the same through a KernelState-like object: rows of idx with alive slots (self slots ignored)
    idx = np.array([[0, 1], [1, 0], [2, 3], [3, 2]])
    alive = np.array([[True, True], [True, True], [True, False], [True, False]])
    state = SimpleNamespace(kernel=SimpleNamespace(idx=idx, alive=alive))
    problem = SimpleNamespace(n=4)
    assert pieces(problem, state) == 3 and piece_sizes(problem, state).tolist() == [2, 1, 1]


# ----------------------------------------------------------------------------- the shipped scene

def test_scene_separates_into_two_pieces_and_the_force_falls_to_zero(scene_run):
    problem, result = scene_run
    s = summary_of(problem, result)
    assert pieces(problem, result.state) == 2
    # the crack runs through the mid-plane of the symmetric bar (x = 5.25 mm, between two
    # lattice planes): the two pieces are its halves, particle for particle
    sizes = piece_sizes(problem, result.state)
    assert sizes.tolist() == [problem.n // 2, problem.n // 2]
    labels = piece_labels(problem.n, *bond_graph(result.state.kernel))
    X = problem.particles.X
    mid = 0.5 * (X[:, 0].min() + X[:, 0].max())
    assert len(set(labels[X[:, 0] < mid])) == 1 and len(set(labels[X[:, 0] > mid])) == 1
    # the crack is that plane and nothing else: every broken bond crosses it
    ks = result.state.kernel
    idx, valid, alive = (np.asarray(a) for a in (ks.idx, ks.valid, ks.alive))
    rows, slots = np.nonzero(valid & ~alive)
    assert rows.size > 0 and np.all((X[rows, 0] < mid) != (X[idx[rows, slots], 0] < mid))
    assert np.isfinite(s["separation_strain"]) and s["separation_strain"] > s["strain_at_peak"]
    # after separation the two halves carry no load: the filtered force stays below the level
    # that defines separation (5 % of the peak; a piece still bonded across the crack by even one
    # particle column of the 18-particle ligament section would carry more)
    assert s["residual_force_fraction"] < SEPARATION_FRACTION
    # the scene's analysis is this summary
    assert ANALYSES[problem.scene["analysis"]](problem.scene, result.history) == s


def test_plastic_strain_grows_past_fs_where_bonds_stay_in_compression(scene_run):
    """Bonds fail only in tension (STRETCH = 1): in the neck the bonds across the pull direction
    shorten (lateral contraction) and must survive while the plastic strain of their particles
    grows past FS; every bond past FS that survives is one in compression.

    The final state is the state right after a bond check (the run ends on a kernel update), so
    the rule holds exactly there: a bond with pair-mean eps_p >= FS is alive only if it is not
    stretched. Would fail if bonds broke on eps_p alone (no survivors past FS), if stretched
    bonds past FS were spared (survivors in tension) or if failure stopped the plastic flow.
    """
    problem, result = scene_run
    ks, state = result.state.kernel, result.state
    fs = problem.scene["spg"]["FS"]
    eps = np.asarray(state.history["eps_p"])
    idx, valid, alive, rest = (np.asarray(a) for a in (ks.idx, ks.valid, ks.alive, ks.rest))
    x = np.asarray(state.x)
    rows = np.arange(problem.n)[:, None]
    bond = valid & (idx != rows)
    pair = 0.5 * (eps[:, None] + eps[idx])
    stretch = np.linalg.norm(x[:, None, :] - x[idx], axis=-1) / np.where(bond, rest, 1.0)
    past = bond & (pair >= fs)
    held = past & alive
    assert held.sum() > 0, "no bond survived past FS: failure acted on eps_p alone"
    # every survivor past FS is shortened (compressed), not only 'not stretched beyond STRETCH'
    assert stretch[held].max() < 1.0
    assert (past & ~alive).sum() > 0  # and the stretched ones past FS did break
    # plastic strain past FS in the particles held together by these compressed bonds ...
    held_particles = np.unique(np.concatenate([np.nonzero(held)[0], idx[held]]))
    assert eps[held_particles].max() > fs
    # ... and those particles stay attached to one of the two halves (not loose fragments)
    labels = piece_labels(problem.n, *bond_graph(ks))
    big = np.argsort(np.bincount(labels))[::-1][:2]
    assert np.isin(labels[held_particles], big).all()
    # the plastic strain kept growing after the first bonds broke: the largest eps_p at the end
    # exceeds the largest eps_p at the first failure
    h = result.history
    first = int(np.flatnonzero(h["broken_bonds"] > 0)[0])
    assert h["max_eps_p"][-1] > h["max_eps_p"][first]


def test_mass_is_kept_and_the_run_is_finite_and_balanced(scene_run):
    """No particle is removed by failure: the mass at the end is the mass at the start, which is
    density x the volume of the notched bar (10.5 x 4 x 1 mm minus the 1.5 x 1.5 x 1 mm notch)."""
    problem, result = scene_run
    s = result.summary
    rho = problem.scene["material"]["density"]
    volume = (10.5e-3 * 4.0e-3 - 1.5e-3 * 1.5e-3) * 1.0e-3  # m^3
    # nodal volumes are exact hexahedron volumes shared out; their sum is exact up to round-off
    # of ~600 additions (1e-13 relative)
    assert problem.base_mass.sum() == pytest.approx(rho * volume, rel=1e-12)
    assert problem.added_mass.sum() == 0.0  # no mass scaling
    assert s["mass_error"] == 0.0 and s["mass_kg"] == problem.base_mass.sum()
    st = result.state
    assert st.x.shape[0] == problem.n
    for a in (st.x, st.v, st.sigma, st.history["eps_p"]):
        assert np.all(np.isfinite(np.asarray(a)))
    assert all(np.all(np.isfinite(v)) for v in result.history.values())
    # the run would have raised SimulationError past output.energy_tolerance; it also completed
    # the whole end time
    assert s["status"] == "completed"
    assert abs(s["energy_error"]) < problem.scene["output"]["energy_tolerance"]
    assert s["physical_end_time_s"] == pytest.approx(problem.scene["time"]["end_time"], rel=1e-12)


# ----------------------------------------------------------------------------- FS moves separation

def separation_strain_floor(problem, fs_low: float, fs_high: float, s_low: dict, s_high: dict) -> float:
    """Smallest physical difference of the separation strains of two FS values plus the
    resolution of the two measurements (-).

    Physics: the last bonds to break cross the crack plane between two lattice planes one
    spacing h apart, and break when the plastic strain there reaches FS; with a larger FS that
    band must stretch by at least (FS_high - FS_low) h more before the bar separates (the rest of
    the bar strains no less: it is loaded for longer), so the nominal separation strain grows by
    >= dFS h / L0.
    Resolution of each measurement: the bond-check interval (``check_interval_strain``) and the
    leak of the ringing through the filter: after separation the filtered force of the run stays
    within ``residual_force_fraction`` of the peak (measured on the run itself; below the 5 %
    separation level, asserted), and it falls from the peak to 0 over (strain_at_peak,
    separation_strain), so a leak of that size moves the crossing by about that fraction of the
    interval.
    """
    h = float(problem.particles.spacing.min())  # m: the lattice spacing (0.5 mm)
    L0 = s_low["gauge_length_m"]
    leak = sum(s["residual_force_fraction"] * (s["separation_strain"] - s["strain_at_peak"]) for s in (s_low, s_high))
    return (fs_high - fs_low) * h / L0 + 2 * check_interval_strain(problem, L0) + leak


def test_separation_strain_moves_with_fs(scene_run, fs04_run):
    (p3, r3), (p4, r4) = scene_run, fs04_run
    fs3, fs4 = p3.scene["spg"]["FS"], 0.4
    s3, s4 = summary_of(p3, r3), summary_of(p4, r4)
    assert pieces(p4, r4.state) == 2
    assert s4["residual_force_fraction"] < SEPARATION_FRACTION  # separated, force ~0 (as above)
    # the larger FS separates later, by more than the physical minimum plus the resolution
    assert s4["separation_strain"] - s3["separation_strain"] > separation_strain_floor(p3, fs3, fs4, s3, s4)
    # a bond fails only once its pair-mean eps_p reaches FS, so a run that separated has reached
    # eps_p >= FS somewhere
    assert s3["max_eps_p"] >= fs3 and s4["max_eps_p"] >= fs4
    # FS is nothing but the failure threshold: up to the first failure of the lower FS the two
    # runs are the same computation, record for record (the same compiled step; FS only enters
    # the bond check, where no bond qualifies at either value)
    first = int(np.flatnonzero(r3.history["broken_bonds"] > 0)[0])
    assert first > 0 and r4.history["broken_bonds"][first - 1] == 0
    for key in ("time_s", "force_N", "u_right_m", "max_eps_p", "internal_energy_J"):
        np.testing.assert_array_equal(r4.history[key][:first], r3.history[key][:first])


@pytest.mark.slow
def test_separation_strain_increases_with_fs_three_values(scene_run, fs04_run):
    """FS = 0.2, 0.3 (the scene), 0.4: every run separates into two pieces and the separation
    strain increases with FS, each step by more than the physical minimum and the resolution."""
    runs = {0.2: notched_run(0.2), 0.3: scene_run, 0.4: fs04_run}
    summaries = {fs: summary_of(*r) for fs, r in runs.items()}
    for fs, (p, r) in runs.items():
        assert pieces(p, r.state) == 2, fs
        assert summaries[fs]["residual_force_fraction"] < SEPARATION_FRACTION
    p = runs[0.2][0]
    for lo, hi in ((0.2, 0.3), (0.3, 0.4)):
        gap = summaries[hi]["separation_strain"] - summaries[lo]["separation_strain"]
        assert gap > separation_strain_floor(p, lo, hi, summaries[lo], summaries[hi]), (lo, hi, gap)


@pytest.mark.slow
def test_crack_grows_from_the_notch_root_to_the_back_face(scene_run):
    """The shipped scene, stepped chunk by chunk: the first bonds to break are at the notch root
    (the row y = 1.5 mm), and the crack front (the largest y of a particle that lost bonds) then
    only advances, across the ligament to the back face y = 4 mm."""
    problem, _ = scene_run
    static, params = make_static(problem), run_params(problem)
    state = initial_state(problem, params)
    y = problem.particles.X[:, 1]
    root, back = 1.5e-3, y.max()  # m: notch depth, back face
    fronts = []
    while float(state.time) < problem.end_time * (1 - 1e-9):
        state, _ = run_chunk(problem.model, static, params, state, problem.chunk_steps)
        lost = np.asarray(state.kernel.n_broken) > 0
        if lost.any():
            if not fronts:  # the first failures: at the notch root only (lattice round-off 1e-9 m)
                assert np.all(np.abs(y[lost] - root) < 1e-9)
            fronts.append(y[lost].max())
    assert len(fronts) > 2  # the crack grows over several chunks, it does not appear at once
    assert np.all(np.diff(fronts) >= 0) and fronts[-1] == pytest.approx(back, abs=1e-9)
