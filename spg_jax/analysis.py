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
    behind the front to the end of the run, compared with -rho c_P v (compression). A pressure
    probe, averaged over the same window, is compared with the uniaxial-strain pressure
    rho c_P v (1 + nu) / (3 (1 - nu)) (lateral stresses nu / (1 - nu) sigma_xx).
    """
    m = scene["material"]
    lam = m["E"] * m["nu"] / ((1 + m["nu"]) * (1 - 2 * m["nu"]))
    mu = m["E"] / (2 * (1 + m["nu"]))
    c_p = float(np.sqrt((lam + 2 * mu) / m["density"]))
    piston = next(bc for bc in scene["bc"] if bc["velocity"][0] != "free")
    v0 = float(piston["velocity"][0])
    t = history["time_s"]
    stations, arrivals = [], []
    stress = pressure = None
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
        elif p["quantity"] == "pressure":
            pressure = (x, history[p["name"]])
    ok = np.isfinite(arrivals)
    speed = float(np.polyfit(np.asarray(arrivals)[ok], np.asarray(stations)[ok], 1)[0]) if ok.sum() >= 2 else float("nan")
    out = {
        "wave_speed_m_s": speed,
        "wave_speed_analytic_m_s": c_p,
        "wave_speed_error": speed / c_p - 1.0,
        "arrival_times_s": arrivals,
        "stations_m": stations,
    }
    spacing = scene["geometry"]["spacing"]
    behind = lambda x: t >= x / c_p + 2.0 * spacing / c_p  # from two spacings behind the front
    mean_behind = lambda x, y: float(np.mean(y[behind(x)])) if behind(x).any() else float("nan")
    sigma_ref = -m["density"] * c_p * v0
    if stress is not None:
        jump = mean_behind(*stress)
        out.update({"stress_jump_Pa": jump, "stress_jump_analytic_Pa": sigma_ref, "stress_jump_error": jump / sigma_ref - 1.0})
    if pressure is not None:
        jump = mean_behind(*pressure)
        ref = -sigma_ref * (1 + m["nu"]) / (3 * (1 - m["nu"]))
        out.update({"pressure_jump_Pa": jump, "pressure_jump_analytic_Pa": ref, "pressure_jump_error": jump / ref - 1.0})
    return out


# docs/references.md: composite-tet FE history (h = 0.19 mm) and the acceptance band
TAYLOR_REFERENCE = {
    "time_us": [0, 10, 20, 30, 40, 50, 60, 70, 80],
    "radius_mm": [3.200, 5.233, 6.205, 6.820, 7.147, 7.237, 7.234, 7.234, 7.233],
    "length_mm": [32.400, 30.139, 28.065, 26.189, 24.562, 23.221, 22.213, 21.593, 21.430],
}
TAYLOR_BAND = {"final_radius_mm": (7.0, 7.35), "final_length_mm": (21.2, 21.7)}
# docs/references.md at 12 us: impact-face radius and impact-end peak pressure (FE ranges)
TAYLOR_AT_12US = {"radius_mm": (5.44, 5.46), "impact_end_peak_pressure_GPa": (1.54, 1.67)}


def taylor_bar(scene: dict, history: dict) -> dict:
    """Final length and impact-face radius of the Taylor bar, against docs/references.md.

    Length = highest minus lowest particle (z); radius = largest distance from the axis among the
    particles of the initial impact face. When the run reaches 12 us it also reports the radius
    and (with the scene's ``impact_end_pressure_Pa`` probe) the impact-end peak pressure there,
    with the references' FE ranges (``TAYLOR_AT_12US``), interpolated in time between records.
    """
    length = (history["top_z_m"] - history["bottom_z_m"]) * 1e3
    radius = history["face_radius_m"] * 1e3
    out = {
        "final_length_mm": float(length[-1]),
        "final_radius_mm": float(radius[-1]),
        "max_eps_p": float(history["max_eps_p"][-1]) if "max_eps_p" in history else 0.0,
        "reference_final_length_mm": TAYLOR_REFERENCE["length_mm"][-1],
        "reference_final_radius_mm": TAYLOR_REFERENCE["radius_mm"][-1],
        "in_band": bool(
            TAYLOR_BAND["final_radius_mm"][0] <= radius[-1] <= TAYLOR_BAND["final_radius_mm"][1]
            and TAYLOR_BAND["final_length_mm"][0] <= length[-1] <= TAYLOR_BAND["final_length_mm"][1]
        ),
    }
    if "max_temperature_K" in history:
        out["max_temperature_K"] = float(history["max_temperature_K"][-1])
    t = np.asarray(history["time_s"], float)
    if t[-1] >= 12e-6:
        out["radius_at_12us_mm"] = float(np.interp(12e-6, t, radius))
        out["reference_radius_at_12us_mm"] = list(TAYLOR_AT_12US["radius_mm"])
        if "impact_end_pressure_Pa" in history:
            out["impact_end_peak_pressure_at_12us_GPa"] = float(np.interp(12e-6, t, history["impact_end_pressure_Pa"])) / 1e9
            out["reference_impact_end_peak_pressure_at_12us_GPa"] = list(TAYLOR_AT_12US["impact_end_peak_pressure_GPa"])
    return out


def taylor_bar_plot(path, scene: dict, history: dict):
    """Length and impact-face radius against time with the reference points (PNG)."""
    from .output import plot_panels

    t_us = history["time_s"] * 1e6
    ref_t = TAYLOR_REFERENCE["time_us"]
    panels = [
        {"series": {"spg-jax": (history["top_z_m"] - history["bottom_z_m"]) * 1e3}, "ylabel": "length [mm]",
         "reference": {"FE reference (h = 0.19 mm)": (ref_t, TAYLOR_REFERENCE["length_mm"])}},
        {"series": {"spg-jax": history["face_radius_m"] * 1e3}, "ylabel": "impact-face radius [mm]",
         "reference": {"FE reference (h = 0.19 mm)": (ref_t, TAYLOR_REFERENCE["radius_mm"])}},
    ]
    return plot_panels(path, t_us, panels, xlabel="time [us]", title=f"Taylor bar, spacing {scene['geometry']['spacing'] * 1e3:.3g} mm")


def drilling(scene: dict, history: dict) -> dict:
    """Peak thrust and torque of a drilling run (raw and filtered), where they occur in tool
    travel, and the peak effective plastic strain (docs/drilling.md, finding 6)."""
    travel_mm = history["tool_travel_m"] * 1e3
    out = {}
    for name, unit in (("thrust", "N"), ("torque", "Nm")):
        raw = history[f"{name}_{unit}"]
        k = int(np.argmax(raw))
        out[f"peak_{name}_{unit}"] = float(raw[k])
        out[f"peak_{name}_travel_mm"] = float(travel_mm[k])
        filt = history.get(f"{name}_filtered_{unit}")
        if filt is not None:
            kf = int(np.argmax(filt))
            out[f"peak_{name}_filtered_{unit}"] = float(filt[kf])
            out[f"peak_{name}_filtered_travel_mm"] = float(travel_mm[kf])
            out[f"mean_{name}_filtered_{unit}"] = float(np.mean(filt))
    out["final_travel_mm"] = float(travel_mm[-1])
    if "max_eps_p" in history:
        out["max_eps_p"] = float(np.max(history["max_eps_p"]))
    if "friction_work_J" in history:
        out["friction_work_J"] = float(history["friction_work_J"][-1])
        out["tool_work_J"] = float(history["tool_work_J"][-1])
    return out


def conduction(scene: dict, history: dict) -> dict:
    """Temperature probes of the ``conduction`` scene against the semi-infinite solid whose face
    (the first [[thermal_bc]], a plane) is held at T_s from T_0: T = T_s + (T_0 - T_s)
    erf(d / (2 sqrt(alpha t))), d the probe plane's distance from the face, alpha = k / (rho cp),
    at the end of the run. Errors are fractions of T_s - T_0; ``in_tolerance``: all within 2 %."""
    from math import erf, sqrt

    m = scene["material"]
    face = scene["thermal_bc"][0]
    t_s = face["temperature"] or m["T_room"]
    t_0 = scene["thermal"]["initial_temperature"] or m["T_room"]
    alpha = m["conductivity"] / (m["density"] * m["cp"])
    t = float(history["time_s"][-1])
    out, worst = {"diffusion_length_mm": 2e3 * sqrt(alpha * t)}, 0.0
    for p in scene["probe"]:
        if p["quantity"] != "temperature" or "plane" not in p["set"]:
            continue
        depth = abs(float(p["set"]["plane"]["value"]) - float(face["set"]["plane"]["value"]))
        exact = t_s + (t_0 - t_s) * erf(depth / (2.0 * sqrt(alpha * t)))
        error = (float(history[p["name"]][-1]) - exact) / (t_s - t_0)
        out[f"{p['name']}_exact_K"] = exact
        out[f"{p['name']}_error"] = error
        worst = max(worst, abs(error))
    out["max_error"] = worst
    out["in_tolerance"] = bool(worst <= 0.02)
    return out


def notched_tension(scene: dict, history: dict) -> dict:
    """Separation of the ``notched_tension`` scene (``spg_jax.fracture``)."""
    from .fracture import notched_tension_summary

    return notched_tension_summary(scene, history)


# the results the end-of-run report prints, per analysis (all in summary.json with the rest)
HEADLINE = {
    "bar_wave": ("wave_speed_m_s", "wave_speed_error", "stress_jump_error", "pressure_jump_error"),
    "taylor_bar": ("final_length_mm", "final_radius_mm", "in_band", "radius_at_12us_mm"),
    "drilling": ("peak_thrust_filtered_N", "mean_thrust_filtered_N", "peak_torque_filtered_Nm",
                 "mean_torque_filtered_Nm", "peak_thrust_N", "peak_torque_Nm", "final_travel_mm", "max_eps_p"),
    "notched_tension": ("peak_force_N", "strain_at_peak", "separation_strain", "residual_force_fraction"),
    "conduction": ("diffusion_length_mm", "max_error", "in_tolerance"),
}
ANALYSES = {"bar_wave": bar_wave, "taylor_bar": taylor_bar, "drilling": drilling, "notched_tension": notched_tension,
            "conduction": conduction}
PLOTS = {"taylor_bar": taylor_bar_plot}
