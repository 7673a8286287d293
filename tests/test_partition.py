"""One run split over devices (``partition``): the halo plan, and split runs against one device.

A split run needs several devices, which the host is split into before JAX starts
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``): those tests run in a subprocess."""
import csv
import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from spg_jax.integrate import Model
from spg_jax.kernel_update import EULERIAN, PSEUDO_LAGRANGIAN, TOTAL_LAGRANGIAN, UPDATED_LAGRANGIAN, KernelConfig
from spg_jax.partition import spatial_order, supported
from spg_jax.problem import setup
from spg_fixtures import free_port, interrupt_when_written

REPO = Path(__file__).resolve().parents[1]


LOCALIZE = """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh
    from spg_jax.partition import PARTICLE_AXIS, Partition, like, localize
    from spg_jax.shape import Ell, SlotTranspose
    from spg_jax.smoothing import SPGOperators

    def need(targets, block, devices, span):
        # per device pair the distinct entries one device's rows read of another (NumPy)
        counts = [[len(set(targets[d * block:(d + 1) * block].ravel()) & set(range(s * span, (s + 1) * span)))
                   if s != d else 0 for s in range(devices)] for d in range(devices)]
        return max(map(max, counts)), sum(map(sum, counts))

    gathers = jax.jit(lambda ops, f, w: (ops.P.apply(f), ops.D.apply(f), ops.T.sum(w)))
    out = []
    rng = np.random.default_rng(7)
    for devices, block, k, kt in ((2, 9, 5, 6), (4, 7, 4, 5)):
        mesh = Mesh(np.array(jax.devices()[:devices]), (PARTICLE_AXIS,))
        layout = Partition(np.arange(devices * block), block, mesh, 0, (0, 0))
        n = devices * block
        cases = []
        for case in range(20):
            # lists naming any row, most of them near the own row (a slab's neighbours)
            near = np.arange(n)[:, None] + rng.integers(-2 * block, 2 * block, (n, k))
            cols = np.where(rng.random((n, k)) < 0.3, rng.integers(0, n, (n, k)), np.clip(near, 0, n - 1))
            slot = rng.integers(0, n * k, (n, kt))
            mask = rng.random((n, kt)) < 0.7
            targets = np.where(mask, slot, np.arange(n)[:, None] * k)
            cases.append((cols, slot, mask, need(cols, block, devices, block), need(targets, block, devices, block * k)))
        # one pair of widths for all cases (one compilation): the median needs, so that about
        # half the cases fit and half overflow
        widths = tuple(int(np.median([c[3 + i][0] for c in cases])) for i in range(2))
        for cols, slot, mask, (w_rows, e_rows), (w_slots, e_slots) in cases:
            ops = SPGOperators(Ell(cols.astype(np.int32), rng.normal(size=(n, k))),
                               Ell(cols.astype(np.int32), rng.normal(size=(n, k, 3))),
                               SlotTranspose(slot.astype(np.int32), mask), *(np.ones(n),) * 2, np.zeros(n, bool), np.ones(n))
            halo, got_need, got_entries = localize(layout.place(ops), mesh, widths)
            _, flagged = like(layout.place(ops), halo)  # what a rebuild in the loop flags
            f, w = rng.normal(size=(n, 3)), rng.normal(size=(n, k, 3))
            split, whole = gathers(halo, layout.place(f), layout.place(w)), gathers(ops, f, w)
            out.append({"devices": devices, "need": np.asarray(got_need).tolist(), "expected_need": [w_rows, w_slots],
                        "entries": np.asarray(got_entries).tolist(), "expected_entries": [e_rows, e_slots],
                        "widths": list(widths), "flagged": bool(flagged),
                        "equal": [bool(np.array_equal(a, b)) for a, b in zip(split, whole)]})
    print(json.dumps(out))
"""


def test_the_halo_plan_reads_every_entry_a_gather_names(tmp_path):
    """Property, over 40 random neighbour lists and transposed lists on 2 and 4 forced host
    devices (``partition.localize``, the plan made inside the compiled loop): the need it reports
    is the largest number of distinct entries one device reads of another (counted here in
    NumPy), and the entries received in all; wherever the need fits the width, every device reads
    through the halo exactly the entries the global gather names, from any device, so the split
    P, D and transposed sums equal the one-device ones bit for bit (same values, same slot
    order). A need above the width is the overflow the host repairs (``status.HALO_OVERFLOW``)."""
    cases = run_split(LOCALIZE, tmp_path, devices=4)
    assert len(cases) == 40
    fits = [[need <= width for need, width in zip(c["need"], c["widths"])] for c in cases]
    assert 0 < sum(map(all, fits)) < len(cases)  # both kinds occur
    for case, fit in zip(cases, fits):
        assert case["need"] == case["expected_need"] and case["entries"] == case["expected_entries"], case
        assert case["flagged"] == (not all(fit)), case
        # rows (P, D) read through the row halo, the transposed sums through the slot halo
        for fitting, equal in zip([fit[0], fit[0], fit[1]], case["equal"]):
            if fitting:
                assert equal, case


def test_a_split_run_refuses_what_it_does_not_handle():
    with pytest.raises(ValueError, match="hexahedron parts, heat conduction"):
        supported(Model(tool=True, fem=True, thermal_substeps=2, thermal_interval=1))
    kernel = KernelConfig(PSEUDO_LAGRANGIAN, 30, 0, "cubical", 0, 32, 32, 1, 8, (4, 4, 4))
    with pytest.raises(ValueError, match="pseudo-Lagrangian"):
        supported(Model(kernel=kernel))
    with pytest.raises(ValueError, match="failure on a total-Lagrangian kernel"):
        supported(Model(kernel=dataclasses.replace(kernel, scheme=TOTAL_LAGRANGIAN, idam=1)))
    supported(setup("taylor_bar").model)  # a fixed kernel, the wall, the roller, probes
    for scheme in (UPDATED_LAGRANGIAN, EULERIAN):  # kernel updates, with bond failure, and a tool
        supported(Model(tool=True, kernel=dataclasses.replace(kernel, scheme=scheme, idam=1)))


def run_split(code: str, tmp_path: Path, timeout: int = 600, devices: int = 2):
    """Run ``code`` (which prints one JSON line last) with the host split into ``devices`` devices."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu",
           "SPG_JAX_CACHE_DIR": "off"}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


COMPARE = """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from spg_jax.problem import setup
    from spg_jax.runner import run

    def compare(scene, overrides):
        one = run(setup(scene, overrides), progress=False)
        two = run(setup(scene, overrides), progress=False, devices=2)
        # energies against the largest energy, lengths the largest length (their balance and a
        # position near the wall are round-off), the others their own largest value
        largest = lambda unit: max((float(np.max(np.abs(v))) for k, v in one.history.items() if k.endswith(unit)),
                                   default=1.0)
        energy, length = largest("_J"), largest("_m")
        worst = {}
        for key, a in one.history.items():
            a, b = np.asarray(a, float), np.asarray(two.history[key], float)
            scale = (energy if key.endswith("_J") else length if key.endswith("_m") else 1.0 if key == "energy_error"
                     else np.max(np.abs(a)))
            worst[key] = float(np.max(np.abs(a - b)) / max(scale, 1e-300))
        x1, x2 = np.asarray(one.state.x), np.asarray(two.state.x)
        x0 = np.asarray(setup(scene, overrides).particles.X)
        return {"history": worst, "x": float(np.max(np.abs(x1 - x2)) / np.max(np.abs(x1))),
                "steps": [len(one.history["time_s"]), len(two.history["time_s"])],
                "status": [one.summary["status"], two.summary["status"]],
                "broken": float(np.max(one.history.get("broken_bonds", [0]))),
                "x0": x0.tolist(), "x_end": x2.tolist()}
"""


def test_a_bar_wave_split_over_two_devices_gives_the_one_device_history(tmp_path):
    """The elastic bar wave (360 particles, slabs along the bar): every history column equals
    the one-device run to 1e-10 of its largest value (float64; the sums over particles add in
    another order, round-off 1e-16 per step), and so do the final positions."""
    got = run_split(COMPARE + """
    print(json.dumps(compare("bar_wave", [])))
    """, tmp_path)
    assert got["status"] == ["completed", "completed"] and got["steps"][0] == got["steps"][1]
    assert max(got["history"].values()) < 1e-10, got["history"]
    assert got["x"] < 1e-10


@pytest.mark.slow  # about 30 s; the bar wave and the kernel-update Taylor bar below cover split runs by default
def test_a_taylor_bar_split_over_two_devices_gives_the_one_device_history(tmp_path):
    """The Taylor bar's first 20 us (Johnson-Cook plasticity, the kinematic wall, the roller,
    the adaptive step): the one-device history to 1e-10, as the bar wave. In that time the bar
    moves 4.5 mm (5.6 spacings) towards the wall: particles of the upper device end below the
    lowest initial position of its slab, in the lower device's, and still read and are read
    through the halo of their neighbour lists (a fixed kernel: the lists do not move)."""
    got = run_split(COMPARE + """
    print(json.dumps(compare("taylor_bar", ["time.end_time=2e-5"])))
    """, tmp_path)
    assert got["status"] == ["completed", "completed"] and got["steps"][0] == got["steps"][1]
    assert max(got["history"].values()) < 1e-10, got["history"]
    assert got["x"] < 1e-10
    assert crossed_slabs(got) > 0.1


def crossed_slabs(got: dict) -> float:
    """The fraction of the upper slab's particles (initial partition of two) that end below
    its lowest initial position."""
    x0, x_end = np.asarray(got["x0"]), np.asarray(got["x_end"])
    upper = spatial_order(x0)[-(-len(x0) // 2):]
    return float(np.mean(x_end[upper, 2] < x0[upper, 2].min()))


NARROW_HALO = """
    import dataclasses
    from spg_jax import partition

    # the set-up's halo eight entries short of its need and never refitted to the redrawn slabs:
    # the first chunk overflows it and is repeated with a wider halo, and so may later ones
    partition.HALO_HEADROOM, partition.HALO_ROUND = 1.0, 1
    fitted, widened, widenings = partition.fitted, partition.widened, []

    def narrow(layout, state, static):
        if layout.halo_width != (0, 0):  # later chunks: no refitting, the chunk's overflow widens
            return dataclasses.replace(layout, order=partition.spatial_order(np.asarray(state.x)))
        layout = fitted(layout, state, static)
        return dataclasses.replace(layout, halo_width=tuple(w - 8 for w in layout.halo_width))

    def counted(layout):
        widenings.append(layout.halo_width)
        return widened(layout)

    partition.fitted, partition.widened = narrow, counted
"""


def test_a_taylor_bar_with_kernel_updates_and_bond_failure_split_over_two_devices(tmp_path):
    """The Taylor bar's first 10 us at 1 mm with the Eulerian kernel (KERNEL 1, a neighbour search and
    rebuild every 5 steps) and bond failure (IDAM 1, FS 0.05: thousands of bonds break), split
    over two devices: the rebuilt lists are planned into the halo inside the compiled loop, the
    partition is redrawn from the positions before every chunk, and the halo is kept too narrow
    (``NARROW_HALO``) so that chunks overflow it and are repeated wider. Every history column
    equals the one-device run to 1e-10 (broken bonds exactly), and so do the positions; more than
    5 % of the upper initial slab ends in the lower one."""
    got = run_split(COMPARE + NARROW_HALO + """
    got = compare("taylor_bar", ["geometry.spacing=1e-3", "time.end_time=1e-5", "spg.total_lagrangian=false",
                                 "spg.KERNEL=1", "spg.IDAM=1", "spg.FS=0.05"])
    print(json.dumps({**got, "widenings": widenings}))
    """, tmp_path)
    assert got["status"] == ["completed", "completed"] and got["steps"][0] == got["steps"][1]
    assert max(got["history"].values()) < 1e-10, got["history"]
    assert got["history"]["broken_bonds"] == 0.0 and got["broken"] > 1000
    assert got["x"] < 1e-10
    assert got["widenings"], "the narrow halo never overflowed"
    assert crossed_slabs(got) > 0.05


GRADIENT = """
    import dataclasses, json
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from spg_jax import partition
    from spg_jax.integrate import run_chunk
    from spg_jax.problem import initial_state, make_static, material_params, run_params, setup

    problem = setup("taylor_bar", ["geometry.spacing=1e-3"])
    problem = dataclasses.replace(problem, model=dataclasses.replace(problem.model, adaptive_dt=False))
    base = material_params(problem.scene, problem.dtype)
    state, static = initial_state(problem, run_params(problem)), make_static(problem)
    layout, split_static = partition.build(static, state, problem.model, jax.devices()[:2])
    split_state = partition.split_state(layout, state)

    def kinetic_energy(static, state):
        @jax.jit
        def tangent(A):
            def run(A):
                s, _ = run_chunk(problem.model, static, run_params(problem, dataclasses.replace(base, A=A)), state, 30)
                return jnp.sum(jnp.sum(s.v * s.v, axis=1))
            return jax.jvp(run, (A,), (jnp.ones_like(A),))
        return tangent

    A0 = jnp.asarray(float(base.A))
    h = 1e-4 * A0
    out = {}
    for name, f in (("one", kinetic_energy(static, state)), ("two", kinetic_energy(split_static, split_state))):
        value, derivative = f(A0)
        out[name] = [float(value), float(derivative), float((f(A0 + h)[0] - f(A0 - h)[0]) / (2 * h))]
    print(json.dumps(out))
"""


DRILLING = """
    drilled = {}
    for devices in (None, 2):
        problem = setup("drilling", ["time.end_time=0.6"], preset="quick")
        drilled[devices] = run(problem, progress=False, write_frames=False, devices=devices)
    one, two = drilled[None], drilled[2]
    worst = {key: float(np.max(np.abs(np.asarray(a, float) - np.asarray(two.history[key], float)))
                        / max(float(np.max(np.abs(np.asarray(a, float)))), 1e-300))
             for key, a in one.history.items()}
    x0, x1, x2 = (np.asarray(a) for a in (problem.particles.X, one.state.x, two.state.x))
    print(json.dumps({"history": worst, "x": float(np.max(np.abs(x1 - x2)) / np.max(np.abs(x1))),
                      "steps": [len(one.history["time_s"]), len(two.history["time_s"])],
                      "status": [one.summary["status"], two.summary["status"]], "widenings": widenings,
                      "broken": float(np.max(one.history["broken_bonds"])),
                      "peak_thrust_N": float(np.max(one.history["thrust_N"])), "x0": x0.tolist(), "x_end": x2.tolist()}))
"""


# slow: about 55 s alone, 85 s in the suite (the default suite's time budget); the Taylor bar
# above covers kernel updates, failure and a narrow halo by default
@pytest.mark.slow
def test_drilling_with_contact_kernel_updates_and_failure_split_over_two_devices(tmp_path):
    """The quick drilling preset's first 0.6 s (1 mm of travel: the tool in contact, the
    Eulerian kernel rebuilt every 30 steps, bonds breaking at FS 0.4) split over two devices, the
    slabs across the disk's diameter so that the tool's axis lies on their boundary and the
    spinning tool carries material from one slab into the other; the set-up's halo too narrow
    (``NARROW_HALO``), so that a chunk overflows it and is repeated. Every history column (thrust,
    torque, energies, broken bonds) equals the one-device run to 1e-10 of its largest value, and
    so do the positions."""
    got = run_split(COMPARE + NARROW_HALO + DRILLING, tmp_path)
    assert got["status"] == ["completed", "completed"] and got["steps"][0] == got["steps"][1]
    assert max(got["history"].values()) < 1e-10, got["history"]
    assert got["x"] < 1e-10
    assert got["broken"] > 0 and got["peak_thrust_N"] > 1000  # failure and contact are in play
    assert got["widenings"], "the narrow halo never overflowed"
    x0, x_end = np.asarray(got["x0"]), np.asarray(got["x_end"])
    axis = int(np.argmax(np.ptp(x0, axis=0)))
    upper = spatial_order(x0)[-(-len(x0) // 2):]
    assert np.sum(x_end[upper, axis] < x0[upper, axis].min()) > 20  # particles carried across the slabs' boundary


@pytest.mark.slow  # about 15 s alone, 25 s in the suite: the default suite's time budget
def test_the_gradient_through_a_split_run_matches_central_differences_and_one_device(tmp_path):
    """d(sum of |v|^2 after 30 fixed steps of the Taylor bar, 1 mm)/d(yield A), split over two
    devices (forward mode through the halo exchanges): the split run's jvp against its own
    central difference (relative step 1e-4: truncation O(h^2) ~ 1e-8, round-off ~ 1e-12 / 1e-4)
    within 1e-5, and against the one-device jvp within 1e-10 (the same derivative, summed in
    another order)."""
    got = run_split(GRADIENT, tmp_path)
    (v1, d1, fd1), (v2, d2, fd2) = got["one"], got["two"]
    assert d2 != 0.0
    assert abs(d2 - fd2) <= 1e-5 * abs(fd2) and abs(d1 - fd1) <= 1e-5 * abs(fd1), got
    assert abs(d2 - d1) <= 1e-10 * abs(d1) and abs(v2 - v1) <= 1e-10 * abs(v1), got


def test_the_command_refuses_more_devices_than_it_sees_or_a_scene_it_cannot_split(tmp_path, capsys):
    from spg_jax.cli import main

    assert main(["run", "bar_wave", "--devices", "3", "--out", str(tmp_path / "a"), "--quiet"]) == 2
    assert "--devices 3: devices = 3: this process sees 1" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def history_columns(path: Path) -> dict:
    rows = list(csv.DictReader(open(path)))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def same_history(got: dict, reference: dict) -> None:
    """Every column to 1e-10 of the reference's largest value (energies: of the largest energy;
    the energy error, itself round-off, to 1e-10)."""
    energy = max(np.abs(v).max() for k, v in reference.items() if k.endswith("_J"))
    for key, a in reference.items():
        scale = energy if key.endswith("_J") else 1.0 if key == "energy_error" else max(np.abs(a).max(), 1e-300)
        assert np.abs(got[key] - a).max() <= 1e-10 * scale, key


@pytest.mark.slow  # 40 s (bar wave) and 70 s (drilling): two processes start JAX, set up and compile, one run to compare
@pytest.mark.parametrize("scene", [["bar_wave"], ["drilling", "--preset", "quick", "--set", "time.end_time=0.6"]],
                         ids=["bar_wave", "drilling"])
def test_a_run_shared_by_two_processes_gives_the_one_process_history(tmp_path, scene):
    """Two processes on this machine (``spg-jax --coordinator ... run``, localhost, one host
    device each: one slab per process) run the bar wave, and the quick drilling preset's first
    1 mm (the tool, kernel updates, bond failure: each process redraws the slabs alike before
    every chunk); process 0 alone writes the folder, whose history equals a one-process run's to
    1e-10 (energies against the largest energy)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu",
           "SPG_JAX_CACHE_DIR": "off"}
    port = free_port()
    cmd = lambda i: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", str(i), "run", *scene, "--out", str(tmp_path / "shared"), "--quiet", "--no-frames"]
    procs = [subprocess.Popen(cmd(i), env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    one = subprocess.run([sys.executable, "-m", "spg_jax", "run", *scene, "--out", str(tmp_path / "one"), "--quiet",
                          "--no-frames"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    shared, single = (history_columns(tmp_path / d / "history.csv") for d in ("shared", "one"))
    assert shared.keys() == single.keys() and len(shared["time_s"]) == len(single["time_s"])
    same_history(shared, single)
    summary = json.loads((tmp_path / "shared" / "summary.json").read_text())
    assert summary["status"] == "completed"


@pytest.mark.slow  # about 1 min: two processes start, are stopped, the run resumes, and one run to compare
def test_a_signal_to_one_process_of_a_shared_run_stops_both_and_one_process_resumes_it(tmp_path):
    """SIGINT to process 1 of a two-process run stops both at the same chunk (exit 130, process 0
    writes the checkpoint); ``spg-jax run --resume`` in one process continues it to the history
    of an uninterrupted one-process run (1e-10: the chunks before the stop were split)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu",
           "SPG_JAX_CACHE_DIR": "off"}
    port = free_port()
    long_run = ["--set", "time.end_time=1.6e-3", "--quiet", "--no-frames"]
    cmd = lambda i: [sys.executable, "-m", "spg_jax", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", str(i), "run", "bar_wave", "--out", str(tmp_path / "shared"), *long_run]
    procs = [subprocess.Popen(cmd(i), env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in (0, 1)]
    outs = interrupt_when_written(procs, tmp_path / "shared" / "history.csv")  # process 0 writes it per chunk
    assert [p.returncode for p in procs] == [130, 130], [o[1][-2000:] for o in outs]
    stopped = json.loads((tmp_path / "shared" / "summary.json").read_text())
    assert stopped["status"] == "interrupted" and "another process" in stopped["error"]
    resumed = subprocess.run([sys.executable, "-m", "spg_jax", "run", "--resume", str(tmp_path / "shared"), "--quiet",
                              "--no-frames"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    one = subprocess.run([sys.executable, "-m", "spg_jax", "run", "bar_wave", "--out", str(tmp_path / "one"), *long_run],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    shared, single = (history_columns(tmp_path / d / "history.csv") for d in ("shared", "one"))
    assert len(shared["time_s"]) == len(single["time_s"])
    same_history(shared, single)
