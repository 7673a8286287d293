"""Running a problem: ``simulate`` (pure and differentiable) and ``run`` / ``run_batch`` (the host
loop around the one chunk function ``integrate.run_chunk``: checks after every chunk, capacity
regrowth by ``grow_capacity``, frames, history and summary).
"""
from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import output, partition, run_folder
from .d3plot import D3plotWriter
from .devices import any_process, batch_devices, fetch, padded, place
from .integrate import (State, end_reached, masses, node_plastic_strain, node_stress, node_temperature, run_chunk,
                        voigt_stress)
from .kernel_update import damage as kernel_damage, pad_kernel
from .neighbors import GridSpec
from .contact import swept_candidates
from .parameters import RunParams
from .problem import (Problem, contact_capacity, initial_state, kernel_geometry, make_static, round_capacity, run_params,
                      time_scale, tool_fields)
from .scene import scene_digest
from .status import (BROKEN_OVERFLOW, CAPACITY, CONTACT_OVERFLOW, HALO_OVERFLOW, NEIGHBOR_OVERFLOW, NONFINITE,
                     SEARCH_OVERFLOW, TRANSPOSE_OVERFLOW, describe)
from .output import device_description
from .summary import (ENERGY_CHECK_START, SeparationWarning, energy_error, energy_scale, filtered_tool_reactions,
                      physical_time, run_warnings, running_summary, separation_report, separation_warning,
                      summarize)

class SimulationError(RuntimeError):
    """A run stopped by a host check (non-finite values, energy growth, overflow)."""



def simulate(problem: Problem, params: RunParams | None = None, v0=None, n_steps: int | None = None, dt=None):
    """Pure, differentiable run of ``n_steps`` steps (one chunk): returns (final State, records).

    params: the run's parameters (``parameters.RunParams``, differentiable; default the scene's,
    ``problem.run_params``); v0: [N, 3] initial velocity field (m/s, model time; default the
    uniform one of params); dt: the base step (s, default the problem's).
    """
    params = run_params(problem) if params is None else params
    state = initial_state(problem, params, v0)
    return run_chunk(problem.model, make_static(problem, dt), params, state,
                     problem.n_steps if n_steps is None else n_steps)


@dataclasses.dataclass
class RunResult:
    """Outputs of ``run``: summary dict, history columns, final state, output folder."""

    summary: dict
    history: dict
    state: State
    out_dir: Path | None


def frame_fields(problem: Problem, state: State) -> dict:
    """Per-node fields for a ParaView frame (SI units); at a node only hexahedra use, stress,
    plastic strain and an adiabatic temperature are the mean of its elements'
    (``integrate.node_stress``; with heat conduction the temperature is a nodal field)."""
    static = make_static(problem) if problem.model.fem else None
    sigma = node_stress(static, state) if static is not None else state.sigma
    s = voigt_stress(sigma)
    sig = np.asarray(sigma, float)
    dev = sig - np.trace(sig, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
    fields = {
        "displacement_m": np.asarray(state.x, float) - problem.particles.X,
        "velocity_m_s": np.asarray(state.v, float),
        "stress_Pa": sig,
        "von_mises_Pa": np.sqrt(1.5 * np.sum(dev * dev, axis=(1, 2))),
        "pressure_Pa": -np.asarray(s[:, :3], float).mean(axis=1),
        "effective_plastic_strain": np.asarray(
            node_plastic_strain(static, state) if static is not None else state.history.get("eps_p", jnp.zeros(problem.n)),
            float),
        "part": np.asarray(problem.particles.part),
        "shepard_fallback": node_values((problem.ops if state.kernel is None else state.kernel.ops).degenerate, problem.n,
                                        np.uint8),
    }
    if problem.model.kernel is not None and problem.model.kernel.idam:
        fields["damage"] = node_values(kernel_damage(kernel_geometry(problem), state.kernel), problem.n, float)
    if "T" in state.history:
        fields["temperature_K"] = np.asarray(node_temperature(static, state) if static is not None
                                             else state.history["T"], float)
    return fields


def node_values(particle_values, n_nodes: int, dtype) -> np.ndarray:
    """A field of the SPG particles [n] as a node field [n_nodes] (0 at the nodes beyond, which
    only finite elements use)."""
    out = np.zeros(n_nodes, dtype)
    values = np.asarray(particle_values, dtype)
    out[:values.shape[0]] = values
    return out


def check_status(state: State, problem: Problem) -> None:
    """SimulationError naming the cause of every bit of ``state.status`` that stops a run: all but
    the capacity bits, which the runner repairs (``regrow``)."""
    code = int(state.status)
    if code & NONFINITE:
        what = " and ".join(c.removeprefix("non-finite ") for c in describe(code & NONFINITE))
        raise SimulationError(
            f"non-finite {what} at step {int(state.error_step)} "
            f"(t = {int(state.error_step) * problem.dt:.4g} s), particle {int(state.error_particle)} "
            f"at X = {np.round(problem.particles.X[int(state.error_particle)], 6).tolist()} m: "
            f"the run is unstable (time step too large for the stiffness, or a material/contact blow-up)"
        )
    stop = code & ~CAPACITY
    if stop:
        raise SimulationError(f"stopped by step {int(state.step)} (t = {float(state.time):.4g} s of model time): "
                              + "; ".join(describe(stop)))


def regrow(problem: Problem, before: State, attempt, on_overflow=None):
    """Repeat ``attempt(problem, before) -> (after, out)`` with larger capacities until
    ``after.status`` has no capacity bit (``grow_capacity`` in between, at most MAX_REGROW times).

    The one reallocation loop of the package: ``run`` drives it per chunk, the calibration
    forward per run. on_overflow(after, out): called before each regrowth (``run`` reports an
    instability there first: an unstable run overflows the neighbour grid too).
    Returns (problem, before, after, out) at the capacities that fit.
    """
    for tries in range(MAX_REGROW + 1):
        after, out = attempt(problem, before)
        flags = int(after.status) & CAPACITY
        if not flags:
            return problem, before, after, out
        if on_overflow is not None:
            on_overflow(after, out)
        if tries == MAX_REGROW:
            raise SimulationError(f"capacity still overflows after {MAX_REGROW} reallocations "
                                  f"({'; '.join(describe(flags))}; {_describe_capacity(problem)})")
        problem, before = grow_capacity(problem, flags, before, after)



class RunMonitor:
    """Host side of one run: checks each chunk (non-finite values, energy balance), turns its
    records into history rows (physical time, energy error, tool work integrals), and builds the
    history and summary (``finish``). ``snapshot`` / ``restore`` carry it through a checkpoint.

    e0: initial kinetic energy (J). The energy check covers the steps from ENERGY_CHECK_START
    steps after loading starts (t = 0, or the first contact of a run from rest).
    """

    def __init__(self, problem: Problem, mass, state: State):
        v = np.asarray(state.v, float)
        self.problem = problem
        self.e0 = 0.5 * float(np.sum(np.asarray(mass, float) * np.sum(v * v, axis=1)))
        self.tol = problem.scene["output"]["energy_tolerance"]
        self.rows, self.checked_rows = [], []  # history rows and energy-check masks, per chunk
        self.checked, self.scale, self.loaded = 0, 0.0, 0
        self.work = {"time_s": 0.0, "tool_work_J": 0.0, "friction_work_J": 0.0}  # integrals so far
        self.separation, self.separated_max = None, 0  # first separation seen (``_separation``), most at once
        self.widest = [0, 0]  # widest neighbour row and transposed column at the chunk ends (``_track_widths``)
        self.warnings = []  # (category, text) of the summary's warnings, set by ``finish``

    def check(self, rec, state: State, keep: bool = True) -> dict | None:
        """Check one chunk's records; raises SimulationError. With ``keep`` they become history
        rows (returned, and kept for ``finish``)."""
        problem = self.problem
        rec = jax.tree_util.tree_map(np.asarray, rec)
        if problem.model.adaptive_dt:  # drop the frozen steps past the end time
            moved = np.concatenate([[True], np.diff(rec["time_s"]) > 0])
            rec = {k: v[moved] for k, v in rec.items()}
        check_status(state, problem)
        if keep:
            self._track_widths(state)
        if keep and problem.model.kernel is None and problem.kernel_build is not None:  # fixed TL kernel
            sep = separation_report(problem, state, float(state.time) * time_scale(problem.scene))
            if sep is not None:
                self.separation = self.separation or sep
                self.separated_max = max(self.separated_max, sep["count"])
        # only this chunk's rows, carrying the energy scale (no quadratic re-check)
        err, new_scale = energy_error(rec, self.e0, self.scale)
        loaded = self.loaded + np.cumsum(energy_scale(rec, self.e0, self.scale) > 0)
        checked = loaded > ENERGY_CHECK_START
        worst = int(np.argmax(np.where(checked, np.abs(err), 0.0))) if err.size else 0
        if err.size and checked[worst] and abs(err[worst]) > self.tol:
            v = np.linalg.norm(np.asarray(state.v, float), axis=1)
            p = int(np.argmax(v))
            raise SimulationError(
                f"energy balance error {err[worst]:+.1%} at step {self.checked + worst} (t = {rec['time_s'][worst]:.4g} s) "
                f"exceeds output.energy_tolerance = {self.tol:g}; fastest particle {p} at |v| = {v[p]:.4g} m/s: "
                f"the run is unstable (reduce time.dt / time.safety) or energy is lost"
            )
        if not keep:
            return None
        rows = self._rows(rec, err)
        self.rows.append(rows)
        self.checked_rows.append(checked)
        self.checked += err.size
        self.scale = new_scale
        self.loaded = int(loaded[-1]) if loaded.size else self.loaded
        return rows

    def _track_widths(self, state: State) -> None:
        """The widest neighbour row (of K slots) and transposed column (of KT) of the state's
        kernel, kept as the largest seen: how much of the capacity a rebuilt kernel uses
        (``spg.capacity_headroom``)."""
        if self.problem.model.kernel is None or not self.problem.model.kernel.rebases:
            return
        ks = state.kernel
        widths = (int(jnp.max(jnp.sum(ks.valid, axis=1))), int(jnp.max(jnp.sum(ks.ops.T.mask, axis=1))))
        self.widest = [max(a, b) for a, b in zip(self.widest, widths)]

    def _rows(self, rec: dict, err) -> dict:
        """History rows of one chunk's records: physical time, energy error, tool work (J)."""
        rows = {"step": np.arange(self.checked, self.checked + err.size, dtype=float), **rec, "energy_error": err}
        rows = physical_time(rows, time_scale(self.problem.scene))
        if "friction_power_W" in rows and rows["time_s"].size:  # work integrals of the tool (J), per step dt
            dts = np.diff(np.concatenate([[self.work["time_s"]], rows["time_s"]]))
            rows["tool_work_J"] = self.work["tool_work_J"] + np.cumsum(rows["tool_power_W"] * dts)
            rows["friction_work_J"] = self.work["friction_work_J"] + np.cumsum(rows["friction_power_W"] * dts)
            self.work = {"time_s": float(rows["time_s"][-1]), "tool_work_J": float(rows["tool_work_J"][-1]),
                         "friction_work_J": float(rows["friction_work_J"][-1])}
        return rows

    def history(self) -> dict:
        """The history rows so far, one array per column ({} before the first chunk)."""
        rows = [r for r in self.rows if r["step"].size]
        return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]} if rows else {}

    def finish(self, state: State, wall: float, compile_s: float, status: str, error_msg) -> tuple[dict, dict]:
        """(summary, history) of the run: the history in physical time with the filtered thrust
        and torque, the summary with the scene's analysis and the warnings."""
        problem = self.problem
        hist = self.history()
        checked_mask = np.concatenate(self.checked_rows) if hist else None
        if "thrust_N" in hist and problem.scene["tool"]["filter_window"] > 0:
            hist.update(filtered_tool_reactions(hist, problem.scene["tool"]["filter_window"]))
        summary = summarize(problem, hist, int(state.step), wall, compile_s, status, error_msg, checked_mask, state)
        summary["separated_particles"] = self.separated_max
        if problem.model.kernel is not None and problem.model.kernel.rebases:
            summary["neighbor_row_max"], summary["transpose_row_max"] = self.widest
        self.warnings = run_warnings(problem, hist, summary)
        if self.separation is not None:
            self.warnings.append((SeparationWarning, separation_warning(self.separation, self.separated_max)))
        summary["warnings"] = [w for _, w in self.warnings]
        return summary, hist

    def snapshot(self) -> tuple[dict, dict]:
        """(arrays, meta) that ``restore`` turns back into this monitor."""
        hist = self.history()
        arrays = {f"history/{k}": v for k, v in hist.items()}
        arrays["history_checked"] = np.concatenate(self.checked_rows) if hist else np.zeros(0, bool)
        meta = {"e0": self.e0, "checked": self.checked, "scale": self.scale, "loaded": self.loaded,
                "work": self.work, "separation": self.separation, "separated_max": self.separated_max, "widest": self.widest}
        return arrays, meta

    def restore(self, arrays: dict, meta: dict) -> None:
        """Continue from a ``snapshot``."""
        hist = {k.removeprefix("history/"): v for k, v in arrays.items() if k.startswith("history/")}
        self.rows, self.checked_rows = ([hist], [arrays["history_checked"]]) if hist else ([], [])
        self.e0, self.checked, self.scale, self.loaded = meta["e0"], meta["checked"], meta["scale"], meta["loaded"]
        self.work, self.separation, self.separated_max = meta["work"], meta["separation"], meta["separated_max"]
        self.widest = list(meta.get("widest", [0, 0]))  # a checkpoint written before it was kept: 0


def _write_chunk(out: Path, problem: Problem, state: State, rows: dict, chunks: int) -> None:
    """After a chunk: its history rows appended to history.csv and the running summary.json."""
    if rows["step"].size:
        output.write_history_csv(out / "history.csv", rows, append=True)
    output.write_summary(out / "summary.json", running_summary(problem, state, rows, chunks))


def _write_outputs(out: Path | None, summary: dict, hist: dict) -> None:
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    output.write_summary(out / "summary.json", summary)
    if hist:
        output.write_history_csv(out / "history.csv", hist)


def _max_chunks(problem: Problem) -> int:
    # adaptive runs: chunks until the end time; a step that collapses below 1/50 of the
    # initial one (extreme compression, inverted particles) stops the run
    return math.ceil(problem.n_steps / problem.chunk_steps) * (50 if problem.model.adaptive_dt else 1)


def _collapsed(problem: Problem, state: State) -> SimulationError:
    return SimulationError(
        f"time step collapsed: t = {float(state.time):.4g} s of {problem.end_time:.4g} s after "
        f"{int(state.step)} steps (the current configuration is compressed or inverted)"
    )


def _reached(problem: Problem, t: float) -> bool:
    """Whether the model clock t (s) has reached ``problem.end_time`` (``integrate.end_reached``)."""
    return bool(end_reached(t, problem.end_time, problem.dtype))


class StopRequest:
    """SIGINT / SIGTERM turned into a request to stop at the next chunk boundary (while active,
    in the main thread). A second SIGINT aborts at once (KeyboardInterrupt)."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self, announce=None):
        self.signal_name = None
        self.announce = announce
        self._previous = {}

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.signal_name is not None and name == "SIGINT":
            raise KeyboardInterrupt
        self.signal_name = name
        if self.announce is not None:
            self.announce(f"{name} received: stopping at the next chunk boundary (Ctrl-C again aborts at once)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc_info):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def _announce(text: str) -> None:
    print(f"spg-jax: {text}", file=sys.stderr, flush=True)


def capacity_record(problem: Problem) -> dict | None:
    """The kernel capacities, search grid and contact slots of ``problem`` (JSON), which a resumed
    run restores (None when it has none)."""
    cfg, kb = problem.model.kernel, problem.kernel_build
    record = {"contact_capacity": problem.model.contact_capacity} if problem.model.tool else {}
    if cfg is not None:
        g = kb.grid
        record.update(capacity=cfg.capacity, transpose_capacity=cfg.transpose_capacity,
                      broken_capacity=cfg.broken_capacity, cell_capacity=cfg.cell_capacity,
                      grid={"origin": list(g.origin), "cell_size": list(g.cell_size), "dims": list(g.dims)})
    return record or None


def restore_capacity(problem: Problem, record: dict | None) -> Problem:
    """``problem`` at the capacities of ``capacity_record`` (a run's regrowths, for a resume)."""
    if record is None:
        return problem
    if "contact_capacity" in record:
        problem = with_contact_capacity(problem, record["contact_capacity"])
    if "grid" not in record:
        return problem
    cell = record["grid"]["cell_size"]  # [3] m; a single edge (cubic cells) in checkpoints before box cells
    grid = GridSpec(tuple(record["grid"]["origin"]), tuple(cell) if isinstance(cell, list) else (cell,) * 3,
                    tuple(record["grid"]["dims"]))
    cfg = dataclasses.replace(problem.model.kernel, capacity=record["capacity"], transpose_capacity=record["transpose_capacity"],
                              broken_capacity=record["broken_capacity"], cell_capacity=record["cell_capacity"],
                              grid_dims=grid.dims)
    return with_capacity(problem, cfg, grid)


def with_capacity(problem: Problem, cfg, grid: GridSpec) -> Problem:
    """``problem`` with the KernelConfig ``cfg`` and the search grid ``grid`` (its capacities)."""
    return dataclasses.replace(problem, model=dataclasses.replace(problem.model, kernel=cfg),
                               kernel_build=dataclasses.replace(problem.kernel_build, grid=grid,
                                                                cell_capacity=cfg.cell_capacity))


def with_contact_capacity(problem: Problem, slots: int) -> Problem:
    """``problem`` with ``slots`` tool-contact candidate slots (0: every particle is evaluated)."""
    return dataclasses.replace(problem, model=dataclasses.replace(problem.model, contact_capacity=int(slots)))


def _state_arrays(state: State) -> dict:
    return {f"state/{jax.tree_util.keystr(path)}": np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]}


def _restored_state(template: State, arrays: dict, where: Path) -> State:
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    restored = []
    for path, leaf in leaves:
        key = f"state/{jax.tree_util.keystr(path)}"
        saved = arrays.get(key)
        if saved is None or saved.shape != np.shape(leaf) or saved.dtype != np.asarray(leaf).dtype:
            raise run_folder.RunFolderError(
                f"{where}: the checkpoint's {key} does not fit this problem "
                f"({'missing' if saved is None else f'{saved.shape} {saved.dtype}'} against {np.shape(leaf)} "
                f"{np.asarray(leaf).dtype}): it was written by another version of spg-jax or another scene")
        restored.append(jnp.asarray(saved))
    return jax.tree_util.tree_unflatten(treedef, restored)


def run(problem: Problem, out_dir: str | Path | None = None, progress: bool = True, write_frames: bool = True,
        mode: str = "new", command: list | None = None, devices: int | None = None) -> RunResult:
    """Chunked run with host checks between chunks; writes outputs when ``out_dir`` is given.

    mode: what to do with ``out_dir`` (``run_folder.claim``): ``new`` (refuses a non-empty
    folder), ``overwrite`` (clears an earlier run's folder) or ``resume`` (continues the run
    checkpointed there; ``problem`` must be set up from its ``scene.toml``). The history and a
    running summary are written after every chunk, a checkpoint every ``output.checkpoint_chunks``
    chunks. SIGINT / SIGTERM stop the run at the next chunk boundary with status ``interrupted``
    (a checkpoint is written; ``mode="resume"`` continues it to the uninterrupted result).
    command: the command line recorded in ``run.json`` (default ``sys.argv``).
    devices: split the particles over this many of the visible devices (``partition``; None or
    1: one device); the records and states are those of one device, to round-off. With several
    processes (``devices.initialize_processes``) every process calls ``run`` alike, the run
    spans the devices of all of them and process 0 alone writes ``out_dir``.
    Returns a RunResult; raises SimulationError when a host check stops the run.
    """
    if out_dir is None and mode == "resume":
        raise ValueError("mode = 'resume' needs the out_dir of the run to resume")
    split_devices = partition.run_devices(problem.model, devices)  # checked before the output folder is claimed
    if jax.process_count() > 1:  # one run shared by processes: process 0 writes, every process computes
        if mode == "resume":
            raise ValueError("a run of several processes does not resume: resume it in one process (the "
                             "checkpoint holds the whole state)")
        if jax.process_index() != 0:
            out_dir, progress = None, False
    out = run_folder.claim(out_dir, mode) if out_dir is not None else None
    resume = out is not None and mode == "resume"
    params = run_params(problem)
    state = initial_state(problem, params)
    monitor = RunMonitor(problem, masses(make_static(problem), params), state)
    ts = time_scale(problem.scene)
    frame_interval = problem.end_time / max(1, problem.scene["output"]["frames"])  # model time (s)
    next_frame, chunks_done, wall_before, frames, d3plot = frame_interval, 0, 0.0, None, None
    if resume:
        arrays, meta = run_folder.load_checkpoint(out)
        if meta["scene_sha256"] != scene_digest(problem.scene):
            raise run_folder.RunFolderError(f"cannot resume {str(out)!r}: the problem is not set up from its "
                                            f"{run_folder.SCENE_NAME} (the scene differs)")
        cfg0 = problem.model.kernel
        problem = restore_capacity(problem, meta["capacity"])
        if cfg0 is not None:
            state = dataclasses.replace(state, kernel=pad_kernel(state.kernel, cfg0, problem.model.kernel))
        state = _restored_state(state, arrays, out)
        monitor.problem = problem
        monitor.restore(arrays, meta["monitor"])
        next_frame, chunks_done, wall_before = meta["next_frame"], meta["chunks"], meta["wall_s"]
    if out is not None:
        if not resume:
            run_folder.write_scene(out, problem.scene)
        provenance = run_folder.start_provenance(out, device_description(), command, resumed=resume)
        if write_frames:
            frames = output.FrameWriter(out, "particles", previous=meta["frames"] if resume else ())
            if not resume:
                frames.write(0.0, np.asarray(state.x, float), frame_fields(problem, state))
            if problem.scene["output"]["d3plot"]:  # drawn from the frames (on resume: those written so far)
                d3plot = D3plotWriter(out, problem.particles)
                for t_frame, path in frames.frames:
                    d3plot.add(t_frame, path)
        if resume:  # the history as checkpointed: rows past it (a hard kill) are computed again
            hist = monitor.history()
            (out / "history.csv").unlink(missing_ok=True)
            if hist:
                output.write_history_csv(out / "history.csv", hist)
    chunks = {}  # the compiled chunk function per capacity set-up (and halo widths of a split run)
    layout = None  # the partition of a run split over devices
    split_statics = {}  # a split run's Static per capacity set-up and halo widths, while the slabs stay

    def compile_chunk(problem, static, before):
        return run_chunk.lower(problem.model, static, params, before, n_steps=problem.chunk_steps).compile()

    def attempt(problem, before):
        nonlocal layout
        if layout is None:
            if problem.model not in chunks:
                static = make_static(problem)
                chunks[problem.model] = compile_chunk(problem, static, before), static
            compiled, static = chunks[problem.model]
            return compiled(static, params, before)
        if layout.moves:  # kernel updates: the slabs redrawn from the positions now
            static = make_static(problem)
            layout = partition.repartition(layout, before, static)
            static = partition.split_static(layout, static)
        else:
            key = (problem.model, layout.halo_width)
            if key not in split_statics:
                split_statics[key] = partition.split_static(layout, make_static(problem))
            static = split_statics[key]
        for _ in range(MAX_REGROW + 1):
            split_before = partition.split_state(layout, before)
            if not int(fetch(split_before.status)) & HALO_OVERFLOW:  # (else the lists now need a wider halo)
                key = (problem.model, layout.halo_width)
                if key not in chunks:
                    chunks[key] = compile_chunk(problem, static, split_before)
                after, rec = chunks[key](static, params, split_before)
                if not int(fetch(after.status)) & HALO_OVERFLOW:
                    return partition.gather_state(layout, after, before), fetch(rec)
            layout = partition.widened(layout)  # a rebuilt list read more of another slab: repeat the chunk
            static = partition.split_static(layout, make_static(problem))
        raise SimulationError(f"the halo still overflows after {MAX_REGROW} widenings (widths {layout.halo_width})")

    def checkpoint():
        arrays, meta = monitor.snapshot()
        meta = {"scene_sha256": scene_digest(problem.scene), "capacity": capacity_record(problem),
                "monitor": meta, "next_frame": next_frame, "chunks": chunks_done,
                "wall_s": wall_before + time.perf_counter() - t_run,
                "frames": [(t, str(p.relative_to(out))) for t, p in frames.frames] if frames is not None else []}
        run_folder.save_checkpoint(out, {**arrays, **_state_arrays(state)}, meta)

    t0 = time.perf_counter()
    static = make_static(problem)
    if split_devices is None:
        chunks[problem.model] = compile_chunk(problem, static, state), static
    else:
        layout, static = partition.build(static, state, problem.model, split_devices)
        split_statics[(problem.model, layout.halo_width)] = static
        params = layout.place(params)  # on every device (with several processes, a global array)
        chunks[(problem.model, layout.halo_width)] = compile_chunk(problem, static, partition.split_state(layout, state))
    compile_s = time.perf_counter() - t0
    bar = output.Progress(problem.end_time * ts, disable=not progress, start_time_s=float(state.time) * ts)
    every = problem.scene["output"]["checkpoint_chunks"]
    status, error_msg = "completed", None
    t_run = time.perf_counter()
    try:
        with StopRequest(announce=_announce if progress else None) as stop:
            for _ in range(_max_chunks(problem) - chunks_done):
                problem, _, state, rec = regrow(problem, state, attempt,
                                                on_overflow=lambda after, rec: monitor.check(rec, after, keep=False))
                monitor.problem = problem
                rows = monitor.check(rec, state)
                chunks_done += 1
                t = float(state.time)
                bar.update(t * ts, int(state.step))
                if out is not None:
                    _write_chunk(out, problem, state, rows, chunks_done)
                if _reached(problem, t) or t >= next_frame * (1 - 1e-9):
                    if frames is not None:
                        path = frames.write(t * ts, np.asarray(state.x, float), frame_fields(problem, state))
                        if d3plot is not None:
                            d3plot.add(t * ts, path)
                    next_frame = (math.floor(t / frame_interval * (1 + 1e-9)) + 1) * frame_interval
                if _reached(problem, t):
                    break
                if any_process(stop.signal_name is not None):  # with several processes: a signal to any
                    by = stop.signal_name or "a signal to another process of the run"
                    status, error_msg = "interrupted", f"stopped by {by} at t = {t * ts:.4g} s (physical)"
                    break
                if out is not None and every and chunks_done % every == 0:
                    checkpoint()
            else:
                if problem.model.adaptive_dt:
                    raise _collapsed(problem, state)
    except SimulationError as e:
        status, error_msg = "failed", str(e)
    except (MemoryError, jax.errors.JaxRuntimeError) as e:  # the device gave up: stop with the cause
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        status, error_msg = "failed", (f"the device failed at t = {float(state.time) * ts:.4g} s (physical), step "
                                       f"{int(state.step)}: {type(e).__name__}: {first[:300]} (out of memory: "
                                       f"raise geometry.spacing or lower spg.DX)")
    finally:
        bar.close()
        if frames is not None:
            frames.close()
    if out is not None and status == "interrupted":
        checkpoint()
    summary, hist = monitor.finish(state, wall_before + time.perf_counter() - t_run, compile_s, status, error_msg)
    if layout is not None:
        summary["split"] = {"devices": layout.devices, "rows_per_device": layout.n_local,
                            "halo_width": list(layout.halo_width)}
    for category, text in monitor.warnings:
        warnings.warn(text, category, stacklevel=2)
    _write_outputs(out, summary, hist)
    if out is not None:
        if status != "interrupted":
            run_folder.remove_checkpoint(out)
        run_folder.finish_provenance(out, provenance, status)
    if status == "failed":
        raise SimulationError(error_msg)
    return RunResult(summary, hist, state, out)


class BatchUnavailable(ValueError):
    """Problems that cannot run as one vmapped batch (different shapes or static settings), or a
    batch member whose capacity overflowed: run them one by one."""


def slotless_model(model):
    """``model`` without its contact slots: what must match for problems to batch (``batch_model``
    gives the batch the slots that serve every member)."""
    return dataclasses.replace(model, contact_capacity=0)


def batch_model(problems):
    """The static model of a batch of ``problems``: the first one's with the contact slots that
    serve every member (the most; 0, every particle, when a member evaluates every particle)."""
    slots = [p.model.contact_capacity for p in problems]
    return dataclasses.replace(problems[0].model, contact_capacity=0 if 0 in slots else max(slots))


def batchable(problems) -> str | None:
    """None if ``problems`` can run as one vmapped batch, else the reason they cannot (their
    contact slots may differ: ``batch_model``)."""
    p0 = problems[0]
    for p in problems[1:]:
        if slotless_model(p.model) != slotless_model(p0.model):
            return "the static model differs (material model, kernel settings or capacities, tool, probes)"
        if p.n != p0.n or p.dtype != p0.dtype or p.chunk_steps != p0.chunk_steps:
            return "the particle count, precision or chunk length differs"
        if not p0.model.adaptive_dt and p.n_steps != p0.n_steps:
            return "the number of (fixed) steps differs"
        shapes = lambda q: [a.shape for a in jax.tree_util.tree_leaves(q.ops)]
        if shapes(p) != shapes(p0):
            return "the kernel arrays differ in shape"
    return None


def run_batch(problems, out_dirs=None, devices: int | None = None) -> list:
    """Run problems that differ only in values (their run parameters, ``parameters.RunParams``,
    and the values of their static arrays) as one ``vmap``-ed batch: one compile, every chunk advances all members. Each
    member is checked as in ``run``; a member that fails is reported (its result is the
    SimulationError) while the others go on. Returns [RunResult | SimulationError].

    Raises BatchUnavailable when the problems cannot be batched (``batchable``) or when a
    member's capacity overflows (the caller then runs them one by one with ``run``,
    which regrows capacities). out_dirs: each member's folder (new or empty; it gets the
    history and a running summary after every chunk, and a run.json). SIGINT / SIGTERM stop the
    batch at the next chunk boundary; the members not done end ``interrupted`` (a batch is not
    resumable: run it again). devices: how many of the visible devices share the batch (None:
    all; ``devices.batch_devices``): the batch axis is split over them, padded with copies of
    the first member; each member's summary records ``batch_devices``.
    """
    reason = batchable(problems)
    if reason:
        raise BatchUnavailable(reason)
    devs = batch_devices(len(problems), devices)
    provenance = {}
    for i, d in enumerate(out_dirs or ()):
        if d is not None:
            provenance[i] = run_folder.start_provenance(run_folder.claim(d), device_description(), None, resumed=False)
    p0 = problems[0]
    params = [run_params(p) for p in problems]
    statics = [make_static(p) for p in problems]
    states = [initial_state(p, prm) for p, prm in zip(problems, params)]
    monitors = [RunMonitor(p, masses(c, prm), s) for p, c, prm, s in zip(problems, statics, params, states)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *padded(xs, devs))
    static, param, state = place((stack(statics), stack(params), stack(states)), devs)
    t0 = time.perf_counter()
    model = batch_model(problems)
    step = jax.jit(jax.vmap(lambda c, prm, s: run_chunk(model, c, prm, s, n_steps=p0.chunk_steps)))
    compiled = step.lower(static, param, state).compile()
    compile_s = time.perf_counter() - t0
    t_run = time.perf_counter()
    failed = [None] * len(problems)
    done = [False] * len(problems)
    outs = [Path(d) if d is not None else None for d in (out_dirs or [None] * len(problems))]
    member = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
    stopping = False
    with StopRequest() as stop:
        for chunk in range(max(_max_chunks(p) for p in problems)):
            state, rec = compiled(static, param, state)
            seen, rec = fetch((state, rec))  # every member on this host (from every process)
            for i, p in enumerate(problems):
                if failed[i] is not None or done[i]:
                    continue
                s_i = member(seen, i)
                if int(s_i.status) & CAPACITY:
                    raise BatchUnavailable(f"member {i}: capacity overflow (run it alone to regrow)")
                try:
                    rows = monitors[i].check(member(rec, i), s_i)
                except SimulationError as e:
                    failed[i] = e
                    continue
                if outs[i] is not None:  # each member's history and running summary, as ``run`` writes them
                    _write_chunk(outs[i], p, s_i, rows, chunk + 1)
                done[i] = _reached(p, float(s_i.time))
            # with several processes every one takes this branch alike: a signal to one stops all
            stopping = any_process(stop.signal_name is not None)
            if all(d or f is not None for d, f in zip(done, failed)) or stopping:
                break
    wall = time.perf_counter() - t_run
    results = []
    for i, p in enumerate(problems):
        s_i = member(seen, i)
        status, msg = "completed", None
        if failed[i] is None and not done[i]:
            if stopping:
                by = stop.signal_name or "a signal to another process of the study"
                status, msg = "interrupted", f"stopped by {by} (a batch is not resumable: run it again)"
            else:
                failed[i] = _collapsed(p, s_i)
        if failed[i] is not None:
            status, msg = "failed", str(failed[i])
        # the batch's wall time is shared: each member is charged its share
        summary, hist = monitors[i].finish(s_i, wall / len(problems), compile_s, status, msg)
        summary["batch_size"] = len(problems)
        summary["batch_devices"] = len(devs)
        _write_outputs(outs[i], summary, hist)
        if outs[i] is not None:
            run_folder.finish_provenance(outs[i], provenance[i], status)
        results.append(failed[i] if failed[i] is not None else RunResult(summary, hist, s_i, None))
    return results


MAX_REGROW = 4

def _describe_capacity(problem: Problem) -> str:
    c, parts = problem.model.kernel, []
    if c is not None:
        parts.append(f"K = {c.capacity}, KT = {c.transpose_capacity}, broken capacity = {c.broken_capacity}, "
                     f"cell capacity = {c.cell_capacity}, grid {c.grid_dims}")
    if problem.model.tool:
        parts.append(f"contact slots = {problem.model.contact_capacity or 'every particle'}")
    return ", ".join(parts)


def grow_capacity(problem: Problem, flags: int, before: State, after: State):
    """Larger capacities after an overflow in a chunk (host side): returns the problem with the
    new KernelConfig / search grid / contact slots and the pre-chunk state re-padded to them."""
    if flags & CONTACT_OVERFLOW:  # the headroom over the slots, or over the chunk's swept count when larger
        tool = tool_fields(problem.scene, problem.dtype)
        seen = max(swept_candidates(s.x, tool["tool_geometry"], tool["tool_motion"], float(before.time),
                                    float(after.time)) for s in (before, after))
        problem = with_contact_capacity(problem, contact_capacity(problem.n, max(seen, problem.model.contact_capacity)))
    if not flags & (NEIGHBOR_OVERFLOW | SEARCH_OVERFLOW | TRANSPOSE_OVERFLOW | BROKEN_OVERFLOW):
        return problem, before
    cfg, kb = problem.model.kernel, problem.kernel_build
    new, grid = cfg, kb.grid
    if flags & NEIGHBOR_OVERFLOW:  # a row longer than K
        new = dataclasses.replace(new, capacity=round_capacity(1.5 * cfg.capacity))
    if flags & SEARCH_OVERFLOW:  # a centre outside the grid, a support wider than a cell, a cell too full
        n = kb.support.shape[0]  # the SPG particles (the nodes beyond are finite elements')
        x = np.concatenate([np.asarray(before.x, float)[:n], np.asarray(after.x, float)[:n]])
        a = kb.support * (1.25 if cfg.scheme == 1 else 1.0)
        x = x[np.all(np.isfinite(x), axis=1)]
        grid = GridSpec.for_points(x, a, margin=0.5, cell_slack=0.25)
        new = dataclasses.replace(new, grid_dims=grid.dims, cell_capacity=int(math.ceil(1.5 * cfg.cell_capacity)) + 1)
    if flags & TRANSPOSE_OVERFLOW:
        new = dataclasses.replace(new, transpose_capacity=round_capacity(1.5 * cfg.transpose_capacity))
    if flags & BROKEN_OVERFLOW:
        new = dataclasses.replace(new, broken_capacity=round_capacity(2 * cfg.broken_capacity))
    return with_capacity(problem, new, grid), dataclasses.replace(before, kernel=pad_kernel(before.kernel, cfg, new))
