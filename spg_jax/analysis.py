"""Built-in post-processing of scene results against their analytic references (host side)."""
from __future__ import annotations

import numpy as np


def crossing_time(t, y, level):
    """First time the series y(t) reaches ``level`` (linear interpolation), NaN if never."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    above = np.flatnonzero(y >= level)
    if above.size == 0:
        return float("nan")
    k = int(above[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) * (t[k] - t[k - 1]) / (y[k] - y[k - 1]))


def bar_wave(scene: dict, history: dict) -> dict:
    """Wave speed and stress jump of the ``bar_wave`` scene against the uniaxial-strain solution.

    The front's arrival at each velocity probe is its centroid t_a = t_end - (1/v) int_0^t_end v_x dt
    (the intercept of the displacement's asymptote u = v (t - t_a)); unlike a threshold crossing
    it is not biased by the dispersive spreading of the front (the Airy-type front of a
    discrete lattice has zero first moment about x = c t). Only stations whose front has passed
    (threshold crossing at least a quarter of the run before its end) are used. The speed is the
    least-squares slope of station position against arrival time. The stress jump is the mean sigma_xx at the stress probe from two spacings
    behind the front to the end of the run, compared with -rho c_P v (compression).
    """
    m = scene["material"]
    lam = m["E"] * m["nu"] / ((1 + m["nu"]) * (1 - 2 * m["nu"]))
    mu = m["E"] / (2 * (1 + m["nu"]))
    c_p = float(np.sqrt((lam + 2 * mu) / m["density"]))
    piston = next(bc for bc in scene["bc"] if bc["velocity"][0] != "free")
    v0 = float(piston["velocity"][0])
    t = history["time_s"]
    stations, arrivals = [], []
    stress = None
    for p in scene["probe"]:
        x = float(p["set"]["plane"]["value"])
        if p["quantity"] == "velocity":
            v = np.sign(v0) * history[p["name"]]
            crossed = crossing_time(t, v, 0.5 * abs(v0))
            if np.isfinite(crossed) and crossed < t[-1] - 0.25 * (t[-1] - t[0]):
                tt = np.concatenate([[0.0], t])
                vv = np.concatenate([[0.0], v])
                area = float(np.sum(0.5 * (vv[1:] + vv[:-1]) * np.diff(tt)))
                stations.append(x)
                arrivals.append(float(t[-1] - area / abs(v0)))
        elif p["quantity"] == "stress":
            stress = (x, history[p["name"]])
    ok = np.isfinite(arrivals)
    speed = float(np.polyfit(np.asarray(arrivals)[ok], np.asarray(stations)[ok], 1)[0]) if ok.sum() >= 2 else float("nan")
    out = {
        "wave_speed_m_s": speed,
        "wave_speed_analytic_m_s": c_p,
        "wave_speed_error": speed / c_p - 1.0,
        "arrival_times_s": arrivals,
        "stations_m": stations,
    }
    if stress is not None:
        x, sxx = stress
        spacing = scene["geometry"]["spacing"]
        t_behind = x / c_p + 2.0 * spacing / c_p
        window = t >= t_behind
        jump = float(np.mean(sxx[window])) if window.any() else float("nan")
        ref = -m["density"] * c_p * v0
        out.update({"stress_jump_Pa": jump, "stress_jump_analytic_Pa": ref, "stress_jump_error": jump / ref - 1.0})
    return out


ANALYSES = {"bar_wave": bar_wave}
