"""spg_jax.filters: resampling, moving average and zero-phase Butterworth on force-like curves.

Tolerances: operations that are exact in exact arithmetic (interpolating linear data, a constant
through a normalized filter, the discrete moving-average gain identity) are checked to 1e-12,
i.e. float64 rounding over a few hundred operations. The Butterworth gain is checked in the
interior, where the start-up transients have decayed by the pole radius to the power of the
distance from the ends (asserted below 1e-12); the remaining error is the finite-length
least-squares amplitude fit, so 1e-6 relative.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from spg_jax import filters


def test_resample_is_exact_on_linear_data_with_nonuniform_abscissa():
    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0.0, 2.0, 40))
    y = np.stack([3.0 * x - 1.0, -0.5 * x + 4.0], axis=1)  # [T, 2]: trailing axes carried along
    x_new = np.linspace(x[0], x[-1], 17)
    out = np.asarray(filters.resample(x, y, x_new))
    np.testing.assert_allclose(out, np.stack([3.0 * x_new - 1.0, -0.5 * x_new + 4.0], axis=1), rtol=0, atol=1e-12)
    held = np.asarray(filters.resample(x, y[:, 0], np.array([x[0] - 1.0, x[-1] + 1.0])))
    np.testing.assert_allclose(held, [y[0, 0], y[-1, 0]], rtol=0, atol=1e-15)  # end values held outside


def test_resample_rejects_a_non_monotone_abscissa():
    x = np.array([0.0, 1.0, 0.5, 2.0])
    with pytest.raises(ValueError, match=r"strictly increasing.*x\[1\] = 1 >= x\[2\] = 0.5"):
        filters.resample(x, np.zeros(4), np.array([0.2]))
    # under a trace the check cannot raise: the result is NaN instead of silently wrong
    traced = jax.jit(lambda x: filters.resample(x, jnp.zeros(4), jnp.array([0.2])))(jnp.asarray(x))
    assert np.isnan(np.asarray(traced)).all()


def test_resample_is_differentiable_in_values_and_abscissa():
    x = jnp.array([0.0, 1.0, 3.0])
    y = jnp.array([0.0, 2.0, 3.0])
    # d y(0.5) / d y = interpolation weights; d y(2) / d x_new = slope of the second segment
    np.testing.assert_allclose(jax.grad(lambda y: filters.resample(x, y, jnp.array([0.5]))[0])(y), [0.5, 0.5, 0.0])
    np.testing.assert_allclose(jax.grad(lambda q: filters.resample(x, y, q[None])[0])(2.0), 0.5)


def test_moving_average_preserves_a_constant_and_matches_the_analytic_gain():
    assert np.allclose(filters.moving_average(np.full(50, 7.5), 9), 7.5, rtol=0, atol=1e-12)  # edges included
    n, f = 9, 0.23  # window samples; cycles per sample
    k = np.arange(400)
    y = np.sin(2 * np.pi * f * k + 0.3)
    out = np.asarray(filters.moving_average(y, n))
    gain = filters.moving_average_gain(f, n)
    interior = slice(n, -n)
    # the centred sum of a sampled sine is exactly gain x the sine (sign included): identity to rounding
    sign = np.sign(np.sin(np.pi * f * n) / np.sin(np.pi * f))
    np.testing.assert_allclose(out[interior], sign * gain * y[interior], rtol=0, atol=1e-12)
    assert gain < 0.15  # a genuinely attenuated high frequency


def test_moving_average_window_in_abscissa_units():
    h = 1e-4  # m per sample
    assert filters.window_samples(5.0e-4, h) == 5
    assert filters.window_samples(4.0e-4, h) == 5  # even counts grow by one to stay centred
    y = np.random.default_rng(1).standard_normal(60)
    np.testing.assert_array_equal(filters.moving_average(y, 5.0e-4, spacing=h), filters.moving_average(y, 5))
    with pytest.raises(ValueError, match="odd integer"):
        filters.moving_average(y, 4)


def test_butterworth_coefficients_and_filtfilt_match_scipy():
    h, fc = 1e-3, 40.0
    b, a = filters.butterworth_coefficients(fc, h)
    bs, as_ = scipy.signal.butter(2, fc, fs=1 / h)
    np.testing.assert_allclose(b, bs, rtol=1e-12)
    np.testing.assert_allclose(a, as_, rtol=1e-12, atol=1e-15)
    y = np.random.default_rng(2).standard_normal((300, 2))
    np.testing.assert_allclose(filters.butterworth_lowpass(y, fc, h), scipy.signal.filtfilt(bs, as_, y, axis=0),
                               rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="Nyquist"):
        filters.butterworth_coefficients(600.0, h)


def test_butterworth_preserves_a_constant_and_attenuates_by_the_squared_magnitude():
    h, fc = 1e-3, 50.0  # 1 ms samples, 50 Hz cutoff
    assert np.allclose(filters.butterworth_lowpass(np.full(200, -3.25), fc, h), -3.25, rtol=0, atol=1e-12)
    t = np.arange(2000) * h
    interior = slice(500, 1500)
    b, a = filters.butterworth_coefficients(fc, h)
    radius = np.abs(np.roots(a)).max()
    assert radius ** 500 < 1e-12  # start-up transients are gone in the interior
    for f in (20.0, 120.0):  # pass band and stop band
        y = np.sin(2 * np.pi * f * t)
        out = np.asarray(filters.butterworth_lowpass(y, fc, h))[interior]
        basis = np.stack([np.sin(2 * np.pi * f * t[interior]), np.cos(2 * np.pi * f * t[interior])], axis=1)
        coef = np.linalg.lstsq(basis, out, rcond=None)[0]
        expected = filters.butterworth_gain(f, fc, h)  # |H|^2: the filter runs forward and backward
        assert np.hypot(*coef) == pytest.approx(expected, rel=1e-6)
        assert abs(coef[1]) < 1e-6 * max(expected, 1e-3)  # zero phase: no cosine part
    assert filters.butterworth_gain(120.0, fc, h) < 0.05


def test_filters_are_differentiable_linear_maps():
    """Dot-product test <w, J v> = <Jᵀ w, v> with J from jvp and Jᵀ from grad: both modes work
    and agree to rounding for these linear filters."""
    rng = np.random.default_rng(3)
    y, v, w = (jnp.asarray(rng.standard_normal(128)) for _ in range(3))
    for filt in (lambda y: filters.butterworth_lowpass(y, 40.0, 1e-3), lambda y: filters.moving_average(y, 7)):
        jv = jax.jvp(filt, (y,), (v,))[1]
        jtw = jax.grad(lambda y: jnp.vdot(w, filt(y)))(y)
        assert float(jnp.vdot(w, jv)) == pytest.approx(float(jnp.vdot(jtw, v)), rel=1e-12)
        assert np.all(np.isfinite(jtw))


def test_uniform_spacing_refuses_a_nonuniform_abscissa():
    assert filters.uniform_spacing(np.linspace(0, 1, 11)) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="not uniform"):
        filters.uniform_spacing(np.array([0.0, 0.1, 0.3]))


def test_travel_average_on_a_non_uniform_abscissa():
    from spg_jax.filters import travel_average

    rng = np.random.default_rng(3)
    x = np.cumsum(rng.uniform(0.01, 0.05, 4000))  # non-uniform, increasing (an adaptive run)
    w = 5.0
    # a constant and a straight line pass unchanged (trapezoids are exact for linear data);
    # the line only away from the ends, where the cut window is no longer centred
    np.testing.assert_allclose(travel_average(x, np.full_like(x, 3.0), w), 3.0, rtol=1e-12)
    line = 2.0 * x + 1.0
    inner = (x > x[0] + w) & (x < x[-1] - w)
    np.testing.assert_allclose(travel_average(x, line, w)[inner], line[inner], rtol=1e-12)
    # a sine of period << window is damped by the box filter's gain |sinc(w / period)|
    period = 1.3
    y = np.sin(2 * np.pi * x / period)
    gain = abs(np.sinc(w / period))
    # + the piecewise-linear representation of the sine: (h omega)^2 / 8 < 0.01 at h <= 0.05
    assert np.max(np.abs(travel_average(x, y, w)[inner])) < gain + 0.01
    # x that has not moved yet (a tool before it starts): the samples themselves
    np.testing.assert_array_equal(travel_average(np.zeros(5), np.arange(5.0), w), np.arange(5.0))
    with pytest.raises(ValueError, match="non-decreasing"):
        travel_average(x[::-1], y, w)
