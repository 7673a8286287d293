"""Differentiable signal processing for force histories (JAX): resampling, moving average and a
zero-phase Butterworth low-pass.

Curves are sampled along an abscissa ``x`` (time in s, tool travel in m, ...), values ``y`` are
``[T]`` or ``[T, ...]`` (filtered along axis 0). Filters act on *uniformly* sampled curves
(resample first); their frequency arguments are in cycles per abscissa unit (Hz for time in s,
1/m for travel in m) and their windows in abscissa units or samples.

Every function is pure and differentiable in ``y`` (and ``resample`` also in ``x`` and
``x_new``); filter settings (window, cutoff, spacing) are static host numbers.
"""
from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "resample", "check_increasing", "uniform_spacing", "moving_average", "window_samples", "moving_average_gain",
    "butterworth_coefficients", "butterworth_lowpass", "butterworth_gain", "lfilter2", "travel_average",
]


def check_increasing(x, what: str = "curve") -> None:
    """Raise ValueError naming ``what`` unless the host array x [T] is finite and strictly increasing."""
    xh = np.asarray(x)
    d = np.diff(xh)
    if not np.all(np.isfinite(xh)):
        raise ValueError(f"{what}: non-finite abscissa value at index {int(np.argmin(np.isfinite(xh)))}")
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise ValueError(
            f"{what}: the abscissa must be strictly increasing, but x[{i}] = {xh[i]:.6g} >= x[{i + 1}] = {xh[i + 1]:.6g} "
            f"(a curve that turns back is not a function of its abscissa; reverse or negate a decreasing one)"
        )


def resample(x, y, x_new):
    """Linear interpolation of the curve (x [T], y [T, ...]) at x_new [M] -> [M, ...].

    x must be strictly increasing (need not be uniform); T >= 2. Outside [x[0], x[-1]] the end
    values are held (like ``jnp.interp``). Concrete non-monotone x raises ValueError; under a
    trace (x depending on traced values) the check cannot raise and the result is NaN instead.
    Differentiable in x, y and x_new (piecewise linear).
    """
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    x_new = jnp.asarray(x_new)
    if x.ndim != 1 or x.shape[0] < 2:
        raise ValueError(f"resample: x must be 1-D with at least 2 samples, got shape {x.shape}")
    if y.shape[:1] != x.shape:
        raise ValueError(f"resample: y has shape {y.shape}, its first axis must match x {x.shape}")
    traced = isinstance(x, jax.core.Tracer)
    if not traced:
        check_increasing(x, "resample")
    return _interp(x, y, x_new, traced)


@partial(jax.jit, static_argnums=3)
def _interp(x, y, x_new, poison: bool):
    idx = jnp.clip(jnp.searchsorted(x, x_new, side="right") - 1, 0, x.shape[0] - 2)
    x0, x1 = x[idx], x[idx + 1]
    w = jnp.clip((x_new - x0) / (x1 - x0), 0.0, 1.0)
    w = w.reshape(w.shape + (1,) * (y.ndim - 1))
    out = y[idx] * (1.0 - w) + y[idx + 1] * w
    if poison:
        out = jnp.where(jnp.all(jnp.diff(x) > 0), out, jnp.nan)
    return out


def uniform_spacing(x, rtol: float = 1e-6) -> float:
    """Sample spacing of a uniformly sampled, increasing abscissa x [T] (host check).

    Raises ValueError when the spacing varies by more than ``rtol`` of its mean (resample first).
    """
    xh = np.asarray(x, float)
    if xh.ndim != 1 or xh.size < 2:
        raise ValueError(f"uniform_spacing: need a 1-D abscissa with >= 2 samples, got shape {xh.shape}")
    check_increasing(xh, "uniform_spacing")
    d = np.diff(xh)
    h = float(d.mean())
    if np.max(np.abs(d - h)) > rtol * h:
        raise ValueError(f"the abscissa is not uniform (spacing {d.min():.6g} to {d.max():.6g}): resample it first")
    return h


def window_samples(width: float, spacing: float) -> int:
    """Odd sample count of a centred window ``width`` abscissa units wide at ``spacing``:
    round(width / spacing), plus one when even (so the window is centred); at least 1."""
    if not (width > 0 and spacing > 0 and math.isfinite(width / spacing)):
        raise ValueError(f"window width {width!r} and spacing {spacing!r} must be positive and finite")
    n = max(1, round(width / spacing))
    return n + 1 if n % 2 == 0 else n


def moving_average(y, window: float, spacing: float | None = None):
    """Centred moving average of y [T, ...] along axis 0 (zero phase).

    window: odd number of samples when ``spacing`` is None, else a width in abscissa units turned
    into samples by ``window_samples`` (e.g. one revolution: feed per revolution in m, or the
    period in s). Near the ends the window is truncated to the samples that exist and the mean
    taken over those, so a constant is preserved exactly everywhere. Interior gain for a sine of
    f cycles per sample: ``moving_average_gain``.
    """
    if spacing is None:
        if not (isinstance(window, (int, np.integer)) and window >= 1 and window % 2 == 1):
            raise ValueError(f"moving_average: window = {window!r} samples must be an odd integer >= 1 "
                             f"(or give spacing to state it in abscissa units)")
        n = int(window)
    else:
        n = window_samples(float(window), float(spacing))
    return _centred_mean(jnp.asarray(y), n)


@partial(jax.jit, static_argnums=1)
def _centred_mean(y, n: int):
    half = n // 2
    c = jnp.cumsum(y, axis=0)
    c = jnp.concatenate([jnp.zeros((1,) + y.shape[1:], y.dtype), c], axis=0)  # c[k] = sum y[:k]
    t = y.shape[0]
    lo = np.clip(np.arange(t) - half, 0, t)
    hi = np.clip(np.arange(t) + half + 1, 0, t)
    count = (hi - lo).astype(float).reshape((t,) + (1,) * (y.ndim - 1))
    return (c[hi] - c[lo]) / jnp.asarray(count, y.dtype)


def travel_average(x, y, width: float):
    """Centred moving average of y [T] over a window of ``width`` abscissa units on a possibly
    non-uniform, non-decreasing abscissa x [T] (host numpy; e.g. tool travel of an adaptive run).

    Value at x_i: (1 / (b - a)) int_a^b y dx with [a, b] = [x_i - width/2, x_i + width/2] cut to
    the sampled range, y linear between samples (trapezoids), so a constant and a straight line
    (away from the ends) pass unchanged. Where the cut window has no length (x not yet moving)
    the sample itself is returned.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"travel_average: x {x.shape} and y {y.shape} must be matching 1-D arrays")
    if not (width >= 0 and math.isfinite(width)):
        raise ValueError(f"travel_average: width = {width!r} must be a finite number >= 0")
    if x.size < 2 or width == 0:
        return y.copy()
    if np.any(np.diff(x) < 0):
        raise ValueError("travel_average: the abscissa must be non-decreasing (a tool that retracts: average over time instead)")
    dx = np.diff(x)
    area = np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * dx)])
    slope = np.where(dx > 0, np.diff(y) / np.where(dx > 0, dx, 1.0), 0.0)

    def integral(q):  # int_{x0}^{q} y dx of the piecewise-linear y (exact: quadratic in q)
        k = np.clip(np.searchsorted(x, q, side="right") - 1, 0, x.size - 2)
        h = q - x[k]
        return area[k] + y[k] * h + 0.5 * slope[k] * h * h

    a = np.clip(x - 0.5 * width, x[0], x[-1])
    b = np.clip(x + 0.5 * width, x[0], x[-1])
    length = b - a
    mean = (integral(b) - integral(a)) / np.where(length > 0, length, 1.0)
    return np.where(length > 0, mean, y)


def moving_average_gain(f, n: int):
    """Amplitude gain of the centred n-sample moving average (n odd) at f cycles per sample:
    |sin(pi f n) / (n sin(pi f))|."""
    f = np.asarray(f, float)
    return np.abs(np.sin(np.pi * f * n) / (n * np.sin(np.pi * f)))


def butterworth_coefficients(cutoff: float, spacing: float):
    """2nd-order Butterworth low-pass (bilinear transform, pre-warped cutoff): (b [3], a [3]),
    a[0] = 1. cutoff: -3 dB frequency in cycles per abscissa unit; spacing: sample spacing in the
    same unit; needs 0 < cutoff < Nyquist = 1 / (2 spacing). Same as scipy.signal.butter(2, ...)."""
    nyquist = 0.5 / spacing
    if not (0 < cutoff < nyquist):
        raise ValueError(f"butterworth: cutoff = {cutoff:.6g} must lie in (0, Nyquist = {nyquist:.6g}) "
                         f"for the sample spacing {spacing:.6g} (cycles per abscissa unit)")
    k = math.tan(math.pi * cutoff * spacing)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    b = np.array([b0, 2 * b0, b0])
    a = np.array([1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm])
    return b, a


def butterworth_gain(f, cutoff: float, spacing: float, zero_phase: bool = True):
    """Amplitude gain of the digital 2nd-order Butterworth at frequency f (cycles per abscissa
    unit): |H|^2 = 1 / (1 + (tan(pi f h) / tan(pi fc h))^4); forward-backward applies |H| twice,
    so its gain is |H|^2 (``zero_phase``), a single pass |H|."""
    f = np.asarray(f, float)
    h2 = 1.0 / (1.0 + (np.tan(np.pi * f * spacing) / math.tan(math.pi * cutoff * spacing)) ** 4)
    return h2 if zero_phase else np.sqrt(h2)


def lfilter2(b, a, y, zi):
    """Second-order IIR filter along axis 0 (direct form II transposed, as scipy.signal.lfilter),
    as a ``lax.scan``. b, a: [3] with a[0] = 1; y: [T, ...]; zi: initial state [2, ...]."""
    b = jnp.asarray(b, y.dtype)
    a = jnp.asarray(a, y.dtype)

    def step(z, x):
        out = b[0] * x + z[0]
        z0 = b[1] * x - a[1] * out + z[1]
        z1 = b[2] * x - a[2] * out
        return jnp.stack([z0, z1]), out

    return jax.lax.scan(step, zi, y)[1]


def _steady_state(b, a):
    """DF2T state [2] in which a constant input 1 gives the constant output (DC gain) at once."""
    g = (b[0] + b[1] + b[2]) / (a[0] + a[1] + a[2])
    return np.array([b[1] + b[2] - (a[1] + a[2]) * g, b[2] - a[2] * g])


def butterworth_lowpass(y, cutoff: float, spacing: float, pad: int = 9):
    """Zero-phase 2nd-order Butterworth low-pass of uniformly sampled y [T, ...] along axis 0.

    Forward-backward (filtfilt): the signal is extended at both ends by ``pad`` samples of its
    odd reflection (2 y[0] - y[k]: continuous in value and slope), filtered forward starting
    from the steady state for its first sample, reversed, filtered again starting from the
    steady state for the first pass's last sample, reversed and trimmed. Constants pass
    unchanged; a trend leaves an edge transient decaying over ~1 / (cutoff spacing) samples
    (kept small by the slope-continuous extension). Away from the ends the amplitude gain is
    ``butterworth_gain`` (|H|^2) and the phase zero.
    With the default pad = 9 this equals ``scipy.signal.filtfilt(b, a, y)``.
    cutoff in cycles per abscissa unit (Hz for time in s), spacing in the abscissa unit.
    """
    y = jnp.asarray(y)
    t = y.shape[0]
    if not (isinstance(pad, int) and 0 <= pad < t):
        raise ValueError(f"butterworth_lowpass: pad = {pad!r} must be an integer in [0, {t - 1}] for {t} samples")
    b, a = butterworth_coefficients(float(cutoff), float(spacing))
    return _filtfilt(jnp.asarray(b, y.dtype), jnp.asarray(a, y.dtype), jnp.asarray(_steady_state(b, a), y.dtype), y, pad)


@partial(jax.jit, static_argnums=4)
def _filtfilt(b, a, zi, y, pad: int):
    t = y.shape[0]
    zi = zi.reshape((2,) + (1,) * (y.ndim - 1))
    if pad:
        y = jnp.concatenate([2 * y[:1] - y[pad:0:-1], y, 2 * y[-1:] - y[-2:-pad - 2:-1]], axis=0)
    fwd = lfilter2(b, a, y, zi * y[0])
    back = lfilter2(b, a, fwd[::-1], zi * fwd[-1])[::-1]
    return back[pad:pad + t]
