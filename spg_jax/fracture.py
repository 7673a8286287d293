"""Fracture post-processing (host side, NumPy): separation of the ``notched_tension`` scene from
its force-elongation history, and the connected pieces of the alive-bond graph of a state.

Two particles are connected when a bond between them is alive in the kernel (slot k of row K,
``KernelState.idx[K, k] = J`` with ``alive[K, k]``): J then contributes to the shape functions of
K (and K to those of J; bond failure is symmetric), so two pieces of this graph exchange no
force (a broken pair never reconnects). Particles never disappear (no erosion): a particle that
lost every bond is a piece of its own. The union-find is a host loop over the bonds (2-3 s per
million bonds on this 2-core CPU under load).
"""
from __future__ import annotations

import numpy as np

# separation: the first point after the peak where the (filtered) pulling force is below this
# fraction of its peak. A ligament still carrying 5 % of the peak load holds about 5 % of the
# peak section at the flow stress: on the scene's 0.5 mm lattice that is about one of the 18
# particles (6 across x 3 through the thickness) of the initial 2.5 x 1 mm ligament, its last bonds.
SEPARATION_FRACTION = 0.05


def _pull_axis_probes(scene: dict):
    """(force probe, [the two displacement probes along its axis, lower end plane first])."""
    force = [p for p in scene["probe"] if p["quantity"] == "reaction_force"]
    if not force:
        raise ValueError("notched_tension analysis: the scene needs a reaction_force probe on a pulled set")
    f = force[0]
    disp = [p for p in scene["probe"] if p["quantity"] == "displacement" and p["component"] == f["component"]]
    if len(disp) != 2 or not all("plane" in p["set"] and p["set"]["plane"]["axis"] == f["component"] for p in disp):
        raise ValueError(
            "notched_tension analysis: the scene needs two displacement probes along the pull axis "
            f"({f['component']!r}), each on an end plane {{plane = {{axis = {f['component']!r}, value = ...}}}}"
        )
    return f, sorted(disp, key=lambda p: p["set"]["plane"]["value"])


def elongation(scene: dict, history: dict):
    """(elongation [T] in m, gauge length L0 in m): the difference of the mean displacements of
    the two end planes along the pull axis, and the distance between those planes."""
    _, (lo, hi) = _pull_axis_probes(scene)
    L0 = float(hi["set"]["plane"]["value"] - lo["set"]["plane"]["value"])
    return np.asarray(history[hi["name"]], float) - np.asarray(history[lo["name"]], float), L0


def ringing_period(scene: dict, gauge_length: float) -> float:
    """Fundamental longitudinal period (s) of the bar between its grips, 2 L0 / c_bar with
    c_bar = sqrt(E / rho): the intact bar clamped at both ends (period 2 L0 / c) and each half after
    separation, clamped at its grip and free at the crack (quarter-wave period 4 (L0 / 2) / c),
    ring at the same period, and the overtones of the halves are at odd multiples of its
    frequency. A centred mean over this window cancels all of them (zeros of its gain at every
    multiple of 1 / window), so what is left is the quasi-static load."""
    m = scene["material"]
    return 2.0 * gauge_length / float(np.sqrt(m["E"] / m["density"]))


def filtered_force(scene: dict, history: dict):
    """(time [T] s, raw force [T] N, filtered force [T] N): the pulling force and its centred
    moving average over ``ringing_period`` (``filters.travel_average`` on the time axis, exact on a
    non-uniform adaptive step; the window is cut at the ends of the run)."""
    from .filters import travel_average

    f_probe, _ = _pull_axis_probes(scene)
    _, L0 = elongation(scene, history)
    t = np.asarray(history["time_s"], float)
    force = np.asarray(history[f_probe["name"]], float)
    return t, force, travel_average(t, force, ringing_period(scene, L0))


def separation_index(force, fraction: float = SEPARATION_FRACTION) -> int | None:
    """Index of the first record after the peak of ``force`` [T] (N) below ``fraction`` x peak,
    or None if the force never falls that far."""
    force = np.asarray(force, float)
    k = int(np.argmax(force))
    below = np.flatnonzero(force[k:] < fraction * force[k])
    return None if below.size == 0 else k + int(below[0])


def separation_strain(strain, force, fraction: float = SEPARATION_FRACTION) -> float:
    """Nominal strain (-) at the first point after the force peak where the force is below
    ``fraction`` x peak (linear interpolation between the two records around the crossing);
    NaN if the force never falls that far. strain, force: [T] arrays (-, N)."""
    strain = np.asarray(strain, float)
    force = np.asarray(force, float)
    j = separation_index(force, fraction)
    if j is None:
        return float("nan")
    level = fraction * float(np.max(force))
    f0, f1 = force[j - 1], force[j]
    w = (f0 - level) / (f0 - f1) if f0 != f1 else 1.0
    return float(strain[j - 1] + w * (strain[j] - strain[j - 1]))


def notched_tension_summary(scene: dict, history: dict) -> dict:
    """Separation of a notched-tension run from its history columns.

    The force is the first reaction_force probe (N, along the pull axis), the nominal strain the
    elongation of the two end planes over their initial distance L0 (``elongation``). The raw
    force rings at the bar's longitudinal period (bond failures and the separation release
    elastic waves; 25 % of the peak after separation in the shipped scene), so peak and
    separation are taken on the force filtered over that period (``filtered_force``).

    Returns peak_force_N (largest filtered force, N), peak_force_raw_N, strain_at_peak (-),
    separation_strain (nominal strain where the filtered force first falls below
    ``separation_fraction`` of its peak after the peak, NaN if never), separation_fraction,
    residual_force_fraction (largest |filtered force| / peak from one window after the separation,
    when the window no longer reaches back into the loaded state, to half a window before the
    end, where the window is cut; NaN if not separated or no such records), max_eps_p
    (largest effective plastic strain of the run, -), broken_fraction (broken / initial bonds at
    the end, -), gauge_length_m and filter_window_s.
    """
    t, raw, force = filtered_force(scene, history)
    u, L0 = elongation(scene, history)
    strain = u / L0
    window = ringing_period(scene, L0)
    k = int(np.argmax(force))
    j = separation_index(force)
    residual = float("nan")
    if j is not None:
        after = (t >= t[j] + window) & (t <= t[-1] - 0.5 * window)
        if after.any():
            residual = float(np.max(np.abs(force[after])) / force[k])
    return {
        "peak_force_N": float(force[k]),
        "peak_force_raw_N": float(np.max(raw)),
        "strain_at_peak": float(strain[k]),
        "separation_strain": separation_strain(strain, force),
        "separation_fraction": SEPARATION_FRACTION,
        "residual_force_fraction": residual,
        "max_eps_p": float(np.max(history["max_eps_p"])) if "max_eps_p" in history else 0.0,
        "broken_fraction": float(history["broken_fraction"][-1]) if "broken_fraction" in history else 0.0,
        "gauge_length_m": L0,
        "filter_window_s": window,
    }


def bond_graph(kernel_state):
    """(rows [M], cols [M]) int arrays: the alive off-diagonal bonds K-J of a ``KernelState``
    (idx [N, K], alive [N, K]), each slot once."""
    idx = np.asarray(kernel_state.idx)
    alive = np.asarray(kernel_state.alive)
    rows = np.broadcast_to(np.arange(idx.shape[0])[:, None], idx.shape)
    keep = alive & (idx != rows)
    return rows[keep].astype(np.int64), idx[keep].astype(np.int64)


def piece_labels(n: int, rows, cols) -> np.ndarray:
    """[n] int label of the connected piece of each node of the undirected graph with edges
    rows[m]-cols[m] (union-find with path halving; labels 0..pieces-1 in order of the smallest
    node of each piece)."""
    parent = np.arange(n)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in zip(rows.tolist(), cols.tolist()):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(a) for a in range(n)])
    _, labels = np.unique(roots, return_inverse=True)
    return labels


def piece_sizes(problem, state) -> np.ndarray:
    """Particle counts of the connected pieces of the alive-bond graph of ``state`` (largest
    first). A run without bond failure (no kernel state) is one piece."""
    if state.kernel is None:
        return np.array([problem.n])
    labels = piece_labels(problem.n, *bond_graph(state.kernel))
    return np.sort(np.bincount(labels))[::-1]


def pieces(problem, state) -> int:
    """Number of connected pieces of the alive-bond graph of the final ``state`` (isolated
    particles, which lost every bond, count as pieces of their own)."""
    return int(piece_sizes(problem, state).size)
