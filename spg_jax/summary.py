"""What a run reports: its history in physical time (``physical_time``), the energy balance
(``energy_error``), the filtered tool reactions, ``summary.json`` (``summarize``) and the warnings
a completed run can carry (scaling, separated particles).
"""
from __future__ import annotations

import numpy as np

from .integrate import State
from .problem import Problem, time_scale
from .output import device_description

# The energy balance of central difference has an O(1) error on the step of an impulsive start
# (a velocity jump does its work before the internal forces respond; the offset is the strain
# energy of one step and stays constant, so its relative size decays as 1/n). The host check and
# the reported maximum skip this many initial steps.
ENERGY_CHECK_START = 20


def energy_error(history: dict, initial_energy: float, scale_before: float = 0.0):
    """Relative energy-balance error per step: (E^n - W^n - E_0) / scale, with E^n - W^n the
    column ``energy_balance_J`` (leapfrog's conserved energy less the work done, at t^n:
    ``integrate.leapfrog_balance``).

    scale: the largest of |E_0|, the total energy and |W_ext| reached so far (J), including
    ``scale_before`` from earlier steps (so a run can be checked chunk by chunk).
    Returns (errors [T], scale reached at the last step).
    """
    bal = history["energy_balance_J"] - initial_energy
    scale = energy_scale(history, initial_energy, scale_before)
    return bal / np.where(scale > 0, scale, 1.0), float(scale[-1]) if scale.size else scale_before


def energy_scale(history: dict, initial_energy: float, scale_before: float = 0.0):
    """[T] energy scale of ``energy_error`` (J) after each step."""
    e = history["kinetic_energy_J"] + history["internal_energy_J"] + history["stabilization_energy_J"]
    return np.maximum.accumulate(np.maximum.reduce([
        np.abs(e), np.abs(history["external_work_J"]), np.full(e.shape, max(abs(initial_energy), scale_before)),
    ]))



def separated_particles(x, idx, mask, support):
    """Particles that have moved out of reach of every neighbour of their kernel: [M] indices.

    x: [N, 3] current positions (m); idx, mask: [N, K] the kernel's neighbour lists (the self
    slot included); support: [N, 3] reference support half-widths (m). A particle is separated
    when its nearest listed neighbour is farther than the widest reference half-width: in a
    total-Lagrangian kernel without bond failure the material around a particle cannot open
    that far (it would take a volume growth of DX^3 in every direction), so such a particle is a
    spurious fragment. Host side (numpy)."""
    n = x.shape[0]
    other = mask & (idx != np.arange(n)[:, None])
    d = np.linalg.norm(x[np.minimum(idx, n - 1)] - x[:, None, :], axis=-1)
    nearest = np.min(np.where(other, d, np.inf), axis=1)
    return np.flatnonzero(np.isfinite(nearest) & (nearest > support.max(axis=1)))


def separation_report(problem: Problem, state: State, t_phys: float) -> dict | None:
    """The particles of a fixed total-Lagrangian run that have left every kernel neighbour
    (``separated_particles``) at this state: None, or {count, first particle, t (s), X, x (m),
    speed (m/s)}."""
    kb = problem.kernel_build
    if kb is None:  # no SPG particles
        return None
    x = np.asarray(state.x, float)[:kb.idx.shape[0]]  # the SPG particles come first
    far = separated_particles(x, np.asarray(kb.idx), np.asarray(kb.mask), np.asarray(kb.support, float))
    if not far.size:
        return None
    p = int(far[0])
    return {"count": int(far.size), "particle": p, "t": t_phys, "X": np.round(problem.particles.X[p], 6).tolist(),
            "x": np.round(x[p], 6).tolist(), "speed": float(np.linalg.norm(np.asarray(state.v[p], float)))}


def separation_warning(sep: dict, most: int) -> str:
    """The summary's warning for particles separated from their total-Lagrangian kernel."""
    return (f"particles separated from their total-Lagrangian kernel: up to {most} particle(s) out of reach of every kernel neighbour "
            f"(first by t = {sep['t']:.4g} s: particle {sep['particle']} from X = {sep['X']} m, then at {sep['x']} m, "
            f"|v| = {sep['speed']:.4g} m/s). The material cannot open that far without bond failure: the "
            f"particle has slid through its neighbours or flown off (a spurious mode), so local fields there "
            f"are wrong and extreme-position outputs may be too (check spg.DX, typically 1.4-1.8, and the "
            f"resolution)")




# history columns that are rates (per second): divided by time_scale for physical time
RATE_COLUMNS = ("tool_power_W", "friction_power_W")


def physical_time(hist: dict, ts: float) -> dict:
    """History in physical time for a run sped up by ``ts`` (time.time_scale): ``time_s`` x ts
    (the model's own clock kept as ``model_time_s``), power columns / ts. Forces, torques,
    travel and energies are the same in both clocks."""
    if ts == 1.0:
        return hist
    out = {**hist, "model_time_s": hist["time_s"], "time_s": hist["time_s"] * ts}
    for k in RATE_COLUMNS:
        if k in out:
            out[k] = out[k] / ts
    return out


def filtered_tool_reactions(hist: dict, window: float) -> dict:
    """Thrust and torque averaged over a centred window of tool travel (m): columns
    ``thrust_filtered_N`` and ``torque_filtered_Nm`` (``filters.travel_average``)."""
    from .filters import travel_average

    x = hist["tool_travel_m"]
    return {"thrust_filtered_N": travel_average(x, hist["thrust_N"], window),
            "torque_filtered_Nm": travel_average(x, hist["torque_Nm"], window)}



def _smallest_step(hist: dict, dt: float) -> float:
    """Smallest step of a run (s), not counting the final one cut to land on the end time."""
    if not hist or hist["time_s"].size < 2:
        return dt
    t = hist.get("model_time_s", hist["time_s"])  # the model's clock (time scaling)
    return float(np.diff(np.concatenate([[0.0], t]))[:-1].min())


def summarize(problem: Problem, hist: dict, steps_done: int, wall: float, compile_s: float, status: str, error_msg,
              checked_mask=None, state: State | None = None) -> dict:
    """summary.json of a run, with the scene's analysis (its warnings: ``run_warnings``);
    checked_mask [T] bool: the steps the energy check covers (the first ENERGY_CHECK_START steps
    after loading starts are not); state: the final state."""
    parts = problem.particles.part
    added = {
        f"part_{int(p)}": float(problem.added_mass[parts == p].sum() / problem.base_mass[parts == p].sum())
        for p in np.unique(parts)
    }
    e_err = float(np.max(np.abs(hist["energy_error"][checked_mask]), initial=0.0)) if hist else float("nan")
    base, added_total = float(problem.base_mass.sum()), float(problem.added_mass.sum())
    summary = {
        "scene": problem.scene["name"],
        "status": status,
        "error": error_msg,
        "n_particles": problem.n,  # nodes: with fem parts the SPG particles and the element-only nodes
        "spg_particles": int(problem.ops.volume.shape[0]),
        "elements": problem.n_elements,
        "n_steps": steps_done,
        # clocks: a run sped up by time.time_scale S runs on a model clock S times faster than
        # the physical one; model_* quantities are on the model clock, physical_* on the real one
        "time_scale": time_scale(problem.scene),
        "model_dt_s": problem.dt,  # the initial (maximal) step of an adaptive run
        "model_dt_min_s": _smallest_step(hist, problem.dt),
        "model_dt_critical_s": problem.dt_critical,
        "model_end_time_s": float(hist.get("model_time_s", hist["time_s"])[-1]) if hist else 0.0,
        "physical_end_time_s": float(hist["time_s"][-1]) if hist else 0.0,
        "wall_s": wall,
        "compile_s": compile_s,
        "particle_steps_per_s": problem.n * steps_done / wall if wall > 0 else float("nan"),
        "precision": problem.scene["output"]["precision"],
        "device": device_description(),
        "energy_error": e_err,
        **energy_report(hist),
        "mass_kg": base + added_total,
        # no particle is ever removed: the mass carried at the end is the mass at the start
        "mass_error": _mass_error(problem, state),
        "rate_physical": bool(problem.scene["time"]["rate_physical"]),
        "mass_scale": (base + added_total) / base,
        "added_mass_fraction": added_total / base,
        "added_mass_fraction_by_part": added,
        "kinetic_to_internal_max": kinetic_to_internal_max(hist),
        "neighbor_capacity": problem.neighbor_capacity,
        **({"contact_capacity": problem.model.contact_capacity} if problem.model.tool else {}),
        "shepard_fallback_particles": problem.degenerate,
        "material": problem.scene["material"]["model"],
        **_kernel_summary(problem, hist),
        **_thermal_summary(problem, hist),
    }
    kind = problem.scene["analysis"]
    if kind and hist:
        from .analysis import ANALYSES

        try:
            summary.update(ANALYSES[kind](problem.scene, hist))
        except (ValueError, IndexError, KeyError, np.linalg.LinAlgError) as e:
            if status == "completed":
                raise
            summary["analysis_error"] = f"the {kind} analysis needs a whole run ({type(e).__name__}: {e})"
    return summary


def _thermal_summary(problem: Problem, hist: dict) -> dict:
    """The heat conduction's figures: the highest temperature of the run (K) anywhere and on the
    tool's entry face, the heat the workpiece holds at the end and the heat booked by source (J),
    the conduction's sub-steps, interval (steps) and stable step (s of physical time)."""
    if not problem.model.thermal_substeps:
        return {}
    out = {"thermal_substeps": problem.model.thermal_substeps, "thermal_interval": problem.model.thermal_interval,
           "physical_dt_thermal_critical_s": problem.dt_thermal_critical}
    for name in ("max_temperature_K", "surface_max_temperature_K"):
        if name in hist and hist[name].size:
            out[name] = float(np.max(hist[name]))
    for name in ("heat_J", "plastic_heat_J", "friction_heat_J", "boundary_heat_J"):
        if name in hist and hist[name].size:
            out[name] = float(hist[name][-1])
    return out


def running_summary(problem: Problem, state: State, rows: dict, chunks: int) -> dict:
    """summary.json while a run goes on: status ``running`` and how far it has come."""
    ts = time_scale(problem.scene)
    t = float(state.time)
    return {"scene": problem.scene["name"], "status": "running", "n_particles": problem.n,
            "n_steps": int(state.step), "chunks": chunks, "time_scale": ts, "model_time_s": t,
            "physical_time_s": t * ts, "physical_end_time_s": problem.end_time * ts,
            "fraction_done": min(1.0, t / problem.end_time) if problem.end_time > 0 else 1.0,
            "energy_error_last": float(np.abs(rows["energy_error"][-1])) if rows["energy_error"].size else 0.0}


# work and energy columns of a run's energy report: name -> history column (J)
ENERGY_COLUMNS = {"kinetic_energy_J": "kinetic_energy_J", "internal_energy_J": "internal_energy_J",
                  "stabilization_energy_J": "stabilization_energy_J", "work_on_material_J": "external_work_J",
                  "tool_work_J": "tool_work_J", "friction_work_J": "friction_work_J"}


def energy_report(hist: dict) -> dict:
    """``energy``: the final energies and works of the run (J): kinetic, internal, stabilization,
    the work of all applied forces on the material (boundary conditions, wall, tool contact) and,
    with a tool, the work the spindle and the feed drive deliver and the part of it friction
    dissipates at the contact (tool work = work on the material + friction work + the contact's
    damping); ``stabilization_share_max``: the largest ratio of stabilization to internal energy
    (once the internal energy exceeds 5 % of its maximum)."""
    if not hist:
        return {"energy": {}, "stabilization_share_max": float("nan")}
    energy = {name: float(hist[col][-1]) for name, col in ENERGY_COLUMNS.items() if col in hist}
    return {"energy": energy, "stabilization_share_max": _share_max(hist["stabilization_energy_J"], hist["internal_energy_J"])}


def _share_max(part, whole) -> float:
    """max part / whole over the records where whole >= KINETIC_CHECK_FROM x its maximum (NaN if none)."""
    top = float(np.max(whole, initial=0.0))
    big = whole >= KINETIC_CHECK_FROM * top
    return float(np.max(part[big] / whole[big])) if top > 0 and big.any() else float("nan")


def kinetic_to_internal_max(hist: dict) -> float:
    """max E_kin / E_int once E_int exceeds 5 % of its maximum (NaN before)."""
    return _share_max(hist["kinetic_energy_J"], hist["internal_energy_J"]) if hist else float("nan")


def _mass_error(problem: Problem, state: State | None) -> float:
    """Fraction of the model mass not carried by the final state: particles are never removed,
    so only a particle whose position is no longer finite could lose its mass (0 exactly when
    all N particles are there)."""
    if state is None:
        return 0.0
    mass = problem.base_mass + problem.added_mass
    carried = np.all(np.isfinite(np.asarray(state.x, float)), axis=1)
    return float(1.0 - mass[carried].sum() / mass.sum())


class RunWarning(UserWarning):
    """A run completed, but part of its result is unreliable (the summary's ``warnings``)."""


class ScalingWarning(RunWarning):
    """Time or mass scaling too aggressive for a quasi-static process."""


class SeparationWarning(RunWarning):
    """Particles of a total-Lagrangian run left every neighbour of their kernel (a spurious mode)."""


class EnergyWarning(RunWarning):
    """A large share of the energy went into a numerical term (stabilization, hourglass)."""


class OutputWarning(RunWarning):
    """An output that the run may not have resolved (a peak at the edge of its window)."""


# the kinetic-to-internal energy ratio is taken where the internal energy has reached this
# fraction of its maximum (before, both are round-off and their ratio means nothing)
KINETIC_CHECK_FROM = 0.05
# stabilization energy above this fraction of the internal energy: the stabilization carries a
# visible part of the response (LS-DYNA's rule of thumb for hourglass energy, 10 %)
STABILIZATION_WARNING = 0.10
# added mass above this fraction of the physical mass changes the dynamics of a run that is not
# declared quasi-static by a time scale
ADDED_MASS_WARNING = 0.05


def run_warnings(problem: Problem, hist: dict, summary: dict) -> list:
    """(category, text) of every warning a run's results carry: scaling too aggressive for a
    quasi-static process, added mass in a dynamic run, a large stabilization energy, a peak at
    the edge of its window."""
    out = []
    if not hist:
        return out
    ts, added = time_scale(problem.scene), summary["added_mass_fraction"]
    ratio, limit = summary["kinetic_to_internal_max"], problem.scene["output"]["kinetic_warning"]
    if (ts > 1.0 or added > 0.0) and ratio > limit:
        out.append((ScalingWarning,
            f"kinetic energy reached {ratio:.3g} of the internal energy (output.kinetic_warning = {limit:g}) with "
            f"time_scale = {ts:g} and {added:.3g} added mass: the scaling is too aggressive for a quasi-static "
            f"process (lower time.time_scale or time.mass_scaling_dt)"))
    if ts == 1.0 and added > ADDED_MASS_WARNING:
        out.append((ScalingWarning,
            f"mass scaling added {added:.3g} of the physical mass (more than {ADDED_MASS_WARNING:g}) in a run without "
            f"time scaling: its inertia, wave speeds and impact response are not those of the material (lower "
            f"time.mass_scaling_dt, or declare a quasi-static process with time.time_scale)"))
    share = summary["stabilization_share_max"]
    if share > STABILIZATION_WARNING:
        out.append((EnergyWarning,
            f"stabilization energy reached {share:.3g} of the internal energy (more than {STABILIZATION_WARNING:g}): "
            f"the stabilization carries a visible part of the response (check spg.plastic_stabilization and the resolution)"))
    if summary["status"] == "completed":
        for name, unit in (("thrust", "N"), ("torque", "Nm")):
            col = f"{name}_filtered_{unit}" if f"{name}_filtered_{unit}" in hist else f"{name}_{unit}"
            y = hist.get(col)
            if y is not None and y.size > 2 and int(np.argmax(y)) == y.size - 1 and y[-1] > 0:
                out.append((OutputWarning,
                    f"the peak of {col} lies at the end of the run ({hist['tool_travel_m'][-1] * 1e3:.3g} mm of "
                    f"travel): the maximum may lie beyond it (lengthen time.end_time)"))
    return out


KERNEL_NAMES = {-1: "total Lagrangian", 0: "updated Lagrangian", 1: "Eulerian", 2: "pseudo-Lagrangian"}


def _kernel_summary(problem: Problem, hist: dict) -> dict:
    cfg = problem.model.kernel
    if cfg is None:
        return {"kernel": KERNEL_NAMES[-1], "kernel_updates": False, "bond_failure": False}
    out = {"kernel": KERNEL_NAMES[cfg.scheme], "kernel_updates": cfg.rebases, "smstep": cfg.smstep,
           "neighbor_capacity": cfg.capacity, "transpose_capacity": cfg.transpose_capacity,
           "bond_failure": bool(cfg.idam)}
    if cfg.idam and hist:
        out.update(idam=cfg.idam, broken_bonds=int(hist["broken_bonds"][-1]),
                   broken_fraction=float(hist["broken_fraction"][-1]))
    return out
