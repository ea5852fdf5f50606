"""Hamming predictor-corrector (method.md §4.1): coefficients, orders, and the AB3/AM4 limit."""

import numpy as np
import pytest

from instar_dask.core.integrator import (
    MSL_HAMMING,
    check_coefficients,
    hamming_coefficients,
    integrate,
    rk4_step,
)


def f_exp_sin(t, y):
    """y' = y cos t, exact y = exp(sin t): smooth, non-autonomous, nonlinear in t."""
    return y * np.cos(t)


def f_pendulum(t, y):
    """A nonlinear 2-D system (pendulum); reference by a fine RK4 integration."""
    return np.array([y[1], -np.sin(y[0])])


def test_msl_coefficients_match_the_spec():
    c = hamming_coefficients(*MSL_HAMMING)
    np.testing.assert_array_equal(c[0:3], [1.0, -0.5, 0.5])
    np.testing.assert_array_equal(c[3:6], [1.875, -1.0, 0.625])
    np.testing.assert_array_equal(c[6:9], [1.0, -0.5, 0.5])
    np.testing.assert_array_equal(c[9:13], [9.5, 16.5, 4.5, 5.5])


def test_msl_scheme_is_zero_stable_with_roots_1_and_pm_i_over_sqrt2():
    A0, A1, A2 = hamming_coefficients(*MSL_HAMMING)[0:3]
    roots = np.roots([1.0, -A0, -A1, -A2])
    expected = np.array([1.0, 1j / np.sqrt(2), -1j / np.sqrt(2)])
    for r in expected:
        assert np.min(np.abs(roots - r)) < 1e-12
    assert np.all(np.abs(roots) <= 1.0 + 1e-12)


def test_adams_coefficients_in_the_zero_limit():
    c = hamming_coefficients(0.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(c, [1, 0, 0, 23 / 12, -16 / 12, 5 / 12, 1, 0, 0, 9, 19, -5, 1], rtol=0, atol=1e-15)


def test_consistency_order_conditions_hold_for_any_free_parameters():
    """Predictor exact for polynomials of degree <= 3 in t, corrector for degree <= 4 (h = 1)."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        A1, A2, a1, a2 = rng.uniform(-1, 1, 4)
        c = hamming_coefficients(A1, A2, a1, a2)
        for p in range(5):
            def y(t, p=p):
                return float(t) ** p

            def f(t, p=p):
                return p * float(t) ** (p - 1) if p else 0.0

            pred = c[0] * y(0) + c[1] * y(-1) + c[2] * y(-2) + c[3] * f(0) + c[4] * f(-1) + c[5] * f(-2)
            corr = (c[6] * y(0) + c[7] * y(-1) + c[8] * y(-2)
                    + (c[9] * f(1) + c[10] * f(0) + c[11] * f(-1) + c[12] * f(-2)) / 24.0)
            if p <= 3:
                assert abs(pred - 1.0) < 1e-12, (p, A1, A2)
            assert abs(corr - 1.0) < 1e-12, (p, a1, a2)


def _errors(corrector, steps=(0.1, 0.05, 0.025, 0.0125, 0.00625), T=10.0):
    """Max |error| over [0, T] (the global error; an endpoint error can cross zero)."""
    errs = []
    for h in steps:
        n = int(round(T / h))
        t, y = integrate(f_exp_sin, 0.0, 1.0, h, n, hamming_coefficients(*MSL_HAMMING), corrector=corrector)
        errs.append(np.max(np.abs(y[:, 0] - np.exp(np.sin(t)))))
    slope = np.polyfit(np.log(steps), np.log(errs), 1)[0]
    return slope, errs


def test_predictor_alone_converges_at_third_order():
    slope, errs = _errors(corrector=False)
    assert 2.85 <= slope <= 3.15, (slope, errs)


def test_predictor_corrector_converges_at_fourth_order():
    slope, errs = _errors(corrector=True)
    assert 3.85 <= slope <= 4.15, (slope, errs)


def test_zero_parameters_give_adams_bashforth_3_and_adams_moulton_4():
    """Independent AB3 predictor + AM4 corrector (P-E-C-E), same start values."""
    h, n = 0.05, 200
    y0 = np.array([1.0, 0.3])
    y1 = rk4_step(f_pendulum, 0.0, y0, h)
    y2 = rk4_step(f_pendulum, h, y1, h)
    ys = [y0, y1, y2]
    fs = [f_pendulum(k * h, ys[k]) for k in range(3)]
    for k in range(2, n):
        t1 = (k + 1) * h
        yp = ys[k] + h / 12.0 * (23 * fs[k] - 16 * fs[k - 1] + 5 * fs[k - 2])
        yc = ys[k] + h / 24.0 * (9 * f_pendulum(t1, yp) + 19 * fs[k] - 5 * fs[k - 1] + fs[k - 2])
        ys.append(yc)
        fs.append(f_pendulum(t1, yc))
    _, y = integrate(f_pendulum, 0.0, y0, h, n, hamming_coefficients(0, 0, 0, 0))
    np.testing.assert_allclose(y, np.array(ys), rtol=1e-13, atol=1e-13)


def test_predictor_only_limit_is_adams_bashforth_3():
    h, n = 0.05, 100
    y0 = np.array([0.4, -0.1])
    y1 = rk4_step(f_pendulum, 0.0, y0, h)
    y2 = rk4_step(f_pendulum, h, y1, h)
    ys = [y0, y1, y2]
    fs = [f_pendulum(k * h, ys[k]) for k in range(3)]
    for k in range(2, n):
        ys.append(ys[k] + h / 12.0 * (23 * fs[k] - 16 * fs[k - 1] + 5 * fs[k - 2]))
        fs.append(f_pendulum((k + 1) * h, ys[-1]))
    _, y = integrate(f_pendulum, 0.0, y0, h, n, hamming_coefficients(0, 0, 0, 0), corrector=False)
    np.testing.assert_allclose(y, np.array(ys), rtol=1e-13, atol=1e-13)


def test_bad_coefficients_are_refused():
    with pytest.raises(ValueError, match="13 finite"):
        check_coefficients(np.zeros(12))
    c = hamming_coefficients()
    c[0] += 0.1
    with pytest.raises(ValueError, match="must be 1"):
        check_coefficients(c)
