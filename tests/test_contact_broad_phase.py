"""The tool contact's broad phase: only the particles inside the tool's bounding cylinders are
evaluated, in a fixed number of slots, with the result of evaluating every particle; too few
slots set a status bit, and the runner regrows them (also across a resume)."""
import dataclasses
import json
import os
import signal
import warnings
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spg_jax import runner
from spg_jax.contact import ContactParams, FrictionDrill, ToolMotion, TriangleSurface, swept_candidates, tool_contact
from spg_jax.problem import contact_capacity, setup, tool_fields
from spg_jax.run_folder import load_checkpoint
from spg_jax.runner import capacity_record, restore_capacity, run, with_contact_capacity
from spg_jax.status import CAPACITY, CONTACT_OVERFLOW
from spg_jax.summary import RunWarning

from test_tool_step import plate

N = 256  # particles of the random clouds (also the slots: every candidate fits)
contact = jax.jit(tool_contact, static_argnums=7)
pose_at = jax.jit(lambda motion, t: motion.pose(t))


@lru_cache(maxsize=None)
def drill_mesh():
    """The default drill as a closed triangle surface (24 facets around)."""
    return TriangleSurface.from_arrays(*FrictionDrill().surface_mesh(24), margin=5e-4)


@st.composite
def drills(draw):
    mm = 1e-3
    tip = draw(st.floats(1.0, 3.0)) * mm
    cylinder = tip + draw(st.floats(0.5, 4.0)) * mm
    return FrictionDrill(
        tip_angle=np.radians(draw(st.floats(30.0, 150.0))), tip_diameter=tip,
        forming_length=draw(st.floats(1.0, 8.0)) * mm, cylinder_diameter=cylinder,
        cylinder_length=draw(st.floats(1.0, 8.0)) * mm,
        shoulder_diameter=cylinder + draw(st.floats(0.5, 6.0)) * mm,
        shoulder_length=draw(st.floats(1.0, 8.0)) * mm).validated()


@st.composite
def motions(draw):
    axis = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1))
    origin = draw(st.tuples(*[st.floats(-5e-3, 5e-3)] * 3))
    return ToolMotion.create(draw(st.floats(-6000.0, 6000.0)), draw(st.floats(-2.0, 2.0)), origin=origin, axis=axis)


def cloud(rng, cylinders, pose, near_faces=True):
    """N world points around the tool (tool frame of pose): uniform over the cylinders' box, or
    half of them within 1e-12 to 1e-5 m of the cylinders' faces (where the slack decides; where
    they lie on the profile too, the closest segment is a tie)."""
    cylinders = np.asarray(cylinders, float)
    r_max, z_lo, z_hi = cylinders[:, 0].max(), cylinders[:, 1].min(), cylinders[:, 2].max()
    box = rng.uniform([-1.1 * r_max, -1.1 * r_max, z_lo - 0.1 * r_max], [1.1 * r_max, 1.1 * r_max, z_hi + 0.1 * r_max],
                      (N // 2 if near_faces else N, 3))
    if not near_faces:
        return pose.to_world(jnp.asarray(box))
    band = cylinders[rng.integers(len(cylinders), size=N - N // 2)]
    delta = rng.choice([-1.0, 1.0], len(band)) * 10.0 ** rng.uniform(-12, -5, len(band))
    on_side = rng.random(len(band)) < 0.5
    r = np.where(on_side, band[:, 0] + delta, rng.uniform(0.0, band[:, 0]))
    z = np.where(on_side, rng.uniform(band[:, 1], band[:, 2]), np.where(delta > 0, band[:, 2], band[:, 1]) + delta)
    phi = rng.uniform(0.0, 2.0 * np.pi, len(band))
    local = np.concatenate([box, np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)])
    return pose.to_world(jnp.asarray(local))


def assert_same_contact(full, near, scale):
    """The broad phase's result near equals the result full of every particle, to round-off."""
    inside = np.asarray(full.gap) < 0.0
    candidate = np.isfinite(np.asarray(near.gap))
    assert np.all(candidate[inside]), "a particle inside the tool is no candidate"
    assert int(near.candidates) == candidate.sum() <= N
    np.testing.assert_array_equal(near.in_contact, full.in_contact)
    np.testing.assert_allclose(np.asarray(near.gap)[candidate], np.asarray(full.gap)[candidate], rtol=1e-12, atol=1e-18)
    f = np.asarray(full.force)
    np.testing.assert_allclose(near.force, f, rtol=0.0, atol=1e-12 * max(np.abs(f).max(), 1e-300))
    for name, unit in (("thrust", 1.0), ("torque", scale), ("tool_power", 100.0), ("friction_dissipation", 100.0),
                       ("damping_dissipation", 100.0)):
        bound = 1e-12 * unit * max(np.abs(f).sum(), 1e-300)
        assert abs(float(getattr(near, name)) - float(getattr(full, name))) <= bound, name
    np.testing.assert_allclose(near.tool_force, full.tool_force, rtol=0.0, atol=1e-12 * max(np.abs(f).sum(), 1e-300))
    assert bool(near.overflow) == bool(full.overflow)


def random_contact(geom, motion, seed, near_faces=True):
    """(result of every particle, result of the broad phase, arguments) on a random ``cloud``
    around the tool at a random time of motion."""
    rng = np.random.default_rng(seed)
    pose = pose_at(motion, rng.uniform(0.0, 1e-3))
    x = cloud(rng, geom.bounding_cylinders(), pose, near_faces)
    v = jnp.asarray(rng.normal(0.0, 1.0, (N, 3)))
    mass = jnp.asarray(rng.uniform(0.5e-6, 2e-6, N))
    params = ContactParams(alpha=0.1, damping=0.2, fs=0.3, fd=0.2, dc=5.0, v_eps=1e-3)
    args = (x, v, mass, 1e-7, geom, pose, params)
    return contact(*args, 0), contact(*args, N), args


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(drill=drills(), motion=motions(), seed=st.integers(0, 2**32 - 1))
def test_drill_broad_phase_equals_every_particle(drill, motion, seed):
    geom = jax.tree_util.tree_map(jnp.asarray, drill)
    full, near, (x, v, mass, dt, _, _, params) = random_contact(geom, motion, seed)
    assert_same_contact(full, near, float(drill.shoulder_diameter))
    # the host's count over a stretch of motion holds the count at every instant of it
    swept = swept_candidates(x, geom, motion, 0.0, 1e-3)
    for t in np.linspace(0.0, 1e-3, 7):
        assert int(contact(x, v, mass, dt, geom, pose_at(motion, t), params, N).candidates) <= swept


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(motion=motions(), seed=st.integers(0, 2**32 - 1))
def test_mesh_broad_phase_equals_every_particle(motion, seed):
    full, near, _ = random_contact(drill_mesh(), motion, seed)
    assert_same_contact(full, near, 10e-3)


def test_gradients_through_the_candidates_are_those_of_every_particle():
    """d(thrust + torque / 1 cm) with respect to the positions, the friction coefficient and a
    drill dimension: the same with the broad phase as over every particle (on a cloud without
    ties of the closest profile segment, where the derivative in the dimension jumps)."""
    geom = jax.tree_util.tree_map(jnp.asarray, FrictionDrill())
    motion = ToolMotion.create(3000.0, 0.5, origin=(1e-4, -2e-4, 1e-3), axis=(0.1, 0.0, 1.0))
    _, near, (x, v, mass, dt, _, pose, params) = random_contact(geom, motion, 7, near_faces=False)
    assert 0 < int(jnp.sum(near.in_contact)) and int(near.candidates) < N

    def loss(x, fs, cylinder, capacity):
        g = dataclasses.replace(geom, cylinder_diameter=cylinder)
        res = tool_contact(x, v, mass, dt, g, pose, dataclasses.replace(params, fs=fs, fd=fs), capacity)
        return res.thrust + res.torque / 1e-2

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)), static_argnums=3)
    full = grad(x, 0.2, geom.cylinder_diameter, 0)
    near = grad(x, 0.2, geom.cylinder_diameter, int(near.candidates) + 3)  # with 3 empty slots
    for a, b in zip(near, full):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(b))))
    assert float(jnp.abs(full[1])) > 0 and float(jnp.abs(full[2])) > 0


def test_too_few_slots_are_reported_and_hold_the_first_candidates():
    geom = jax.tree_util.tree_map(jnp.asarray, FrictionDrill())
    full, near, args = random_contact(geom, ToolMotion.create(3000.0, 0.0), 3)
    m = int(near.candidates) // 2
    short = contact(*args, m)
    assert int(short.candidates) == int(near.candidates) > m  # the caller sees the overflow
    first = np.flatnonzero(np.isfinite(np.asarray(near.gap)))[:m]  # slots in ascending particle order
    kept = np.zeros(N, bool)
    kept[first] = True
    np.testing.assert_array_equal(np.isfinite(np.asarray(short.gap)), kept)
    np.testing.assert_allclose(np.asarray(short.force)[kept], np.asarray(full.force)[kept], rtol=1e-12, atol=0.0)
    assert not np.any(np.asarray(short.force)[~kept])


def test_bounding_cylinders_hold_the_tools():
    # the drill's profile segments: tip cone, forming cone, cylinder, shoulder face, collar, top
    np.testing.assert_allclose(FrictionDrill().bounding_cylinders(),
                               [[1e-3, 0, 1e-3], [2.65e-3, 1e-3, 5e-3], [2.65e-3, 5e-3, 11e-3], [5e-3, 11e-3, 11e-3],
                                [5e-3, 11e-3, 15e-3], [5e-3, 15e-3, 15e-3]], rtol=1e-12, atol=1e-18)
    # the mesh's slabs hold its vertices, and its facets' widths: the collar's slabs are 5 mm wide
    c = np.asarray(drill_mesh().bounding_cylinders())
    v = np.asarray(drill_mesh().vertices).reshape(-1, 3)
    assert c[0, 1] == v[:, 2].min() and c[-1, 2] == v[:, 2].max()
    slab = np.clip(np.searchsorted(c[:, 2], v[:, 2]), 0, len(c) - 1)
    assert np.all(np.hypot(v[:, 0], v[:, 1]) <= c[slab, 0] * (1 + 1e-12))
    np.testing.assert_allclose(c[c[:, 1] >= 11e-3, 0], 5e-3, rtol=1e-12)


# ------------------------------------------------------------------ slots in the runner

def pressed_plate():
    """test_tool_step's plate, 0.4 mm lattice, with the tip off the axis by (0.15, 0.05) mm and
    0.5 mm into it at the end: 7 particles in contact, up to ~40 in the cylinders."""
    scene = plate(FS=0.2, FD=0.2, origin=[1.5e-4, 0.5e-4, 1e-4])
    scene["geometry"].update(lo=[-0.002, -0.002, -0.0012], spacing=0.4e-3)
    scene["bc"][0]["set"] = {"plane": {"axis": "z", "value": -0.0012}}
    scene["probe"] = []
    scene["time"]["end_time"] = 1.2e-4
    scene["output"]["frames"] = 4
    return scene


@lru_cache(maxsize=None)
def plate_problem():
    return setup(pressed_plate())


def same_history(a: dict, b: dict):
    """The same columns, to the round-off of sums over other slot counts (the motion is the same)."""
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-12 * np.abs(b[k]).max(), err_msg=k)


def quiet_run(*args, **kwargs):
    """``runner.run`` without progress, frames and run warnings (the plate is coarse)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RunWarning)
        return run(*args, progress=False, write_frames=False, **kwargs)


def logged_growth(monkeypatch):
    """[(status flags, slots before, slots after)] of every regrowth of the runs that follow."""
    grown, original = [], runner.grow_capacity

    def grow(problem, flags, before, after):
        out = original(problem, flags, before, after)
        grown.append((flags, problem.model.contact_capacity, out[0].model.contact_capacity))
        return out

    monkeypatch.setattr(runner, "grow_capacity", grow)
    return grown


@pytest.fixture(scope="module")
def ample_and_tiny():
    """The plate's runs at the set-up's slots and from 8 slots, with the regrowths of the latter."""
    problem = plate_problem()
    ample = quiet_run(problem)
    mp = pytest.MonkeyPatch()
    grown = logged_growth(mp)
    try:
        tiny = quiet_run(with_contact_capacity(problem, 8))
    finally:
        mp.undo()
    return ample, tiny, grown


def test_setup_sizes_the_slots_and_too_few_regrow_to_the_same_history(ample_and_tiny):
    problem = plate_problem()
    ample, tiny, grown = ample_and_tiny
    assert 0 < problem.model.contact_capacity < problem.n  # sized from the planned travel
    tool = tool_fields(problem.scene, problem.dtype)
    assert problem.model.contact_capacity == contact_capacity(problem.n, swept_candidates(
        problem.particles.X, tool["tool_geometry"], tool["tool_motion"], 0.0, problem.end_time))
    # 8 slots overflowed (the status bit) in the first chunk, 32 in the last: regrown, the chunk repeated
    assert [g[1:] for g in grown] == [(8, 32), (32, 64)] and all(f & CAPACITY == CONTACT_OVERFLOW for f, *_ in grown)
    assert tiny.summary["status"] == ample.summary["status"] == "completed"
    assert tiny.summary["contact_capacity"] == 64  # the summary reports the slots the run ended with
    assert ample.history["contact_particles"].max() >= 5
    same_history(tiny.history, ample.history)


def test_a_resume_restores_the_regrown_slots(ample_and_tiny, tmp_path, monkeypatch):
    _, tiny, _ = ample_and_tiny
    out = tmp_path / "run"
    original = runner.running_summary

    def interrupt(problem, state, rows, chunks):  # after the second chunk, at 32 slots
        if chunks == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return original(problem, state, rows, chunks)

    monkeypatch.setattr(runner, "running_summary", interrupt)
    stopped = quiet_run(with_contact_capacity(plate_problem(), 8), out)
    monkeypatch.undo()
    assert stopped.summary["status"] == "interrupted"
    assert load_checkpoint(out)[1]["capacity"] == {"contact_capacity": 32}
    restored = restore_capacity(plate_problem(), {"contact_capacity": 32})
    assert restored.model.contact_capacity == 32 and capacity_record(restored) == {"contact_capacity": 32}
    grown = logged_growth(monkeypatch)
    resumed = quiet_run(setup(out / "scene.toml"), out, mode="resume")
    assert [g[1:] for g in grown] == [(32, 64)]  # it went on at 32 slots, not the set-up's 64
    same_history(resumed.history, tiny.history)
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
