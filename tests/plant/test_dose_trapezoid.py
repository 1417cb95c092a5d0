"""CEM43 of a linear temperature ramp: the step's mean temperature, and second-order accuracy.

For ``T(t) = T0 + a t`` inside one regime of the Sapareto-Dewey base ``R``, the dose
rate ``r(t) = R^(43 - T(t))`` (per minute) has the antiderivative
``r(t) / (a ln(1/R))``, so

    CEM43(t) = (r(t) - r(0)) / (60 a ln(1/R))        (t in s, a in C/s).

A ramp across 43 C is the sum of a piece below (``R_low``) and one above (``R_high``),
joined where ``r = 1``. ``cumulative_cem43`` takes each step's mean temperature as the
average of its end samples; on a ramp that is exactly ``T`` at the step's midpoint,
so the result is the midpoint rule on the exact rate, whose error is
``h^2 / 24 * sum over smooth pieces of [r'(end) - r'(start)] / 60``, plus O(h^4).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.dose import CemParameters, cem43_rate_per_min, cumulative_cem43

P = CemParameters()


def _exact(T0: float, a: float, t: np.ndarray, params: CemParameters = P) -> np.ndarray:
    """Closed-form CEM43 (min) of ``T0 + a t`` at times ``t`` (s); ``a != 0``."""
    T = T0 + a * t
    bp = params.breakpoint_C

    def piece(T_from: np.ndarray, T_to: np.ndarray, R: float) -> np.ndarray:
        return (R ** (bp - T_to) - R ** (bp - T_from)) / (60.0 * a * math.log(1.0 / R))

    lo_from, lo_to = np.minimum(T0, bp), np.minimum(T, bp)
    hi_from, hi_to = np.maximum(T0, bp), np.maximum(T, bp)
    # for a rising ramp the low piece comes first; for a falling one, the high piece
    return piece(lo_from, lo_to, params.R_low) + piece(hi_from, hi_to, params.R_high)


def _midpoint_error(T0: float, a: float, t_end: float, h: float) -> float:
    """Leading error term ``exact - midpoint`` of the midpoint rule on each smooth piece."""
    bp = P.breakpoint_C

    def slope(T: float, R: float) -> float:  # d/dt of r / 60 at temperature T
        return a * math.log(1.0 / R) * R ** (bp - T) / 60.0

    T1 = T0 + a * t_end
    lo, hi = sorted((T0, T1))
    total = 0.0
    if lo < bp:  # the piece below the breakpoint, from lo to min(hi, bp)
        total += slope(min(hi, bp), P.R_low) - slope(lo, P.R_low)
    if hi > bp:
        total += slope(hi, P.R_high) - slope(max(lo, bp), P.R_high)
    # the pieces run backwards in time on a falling ramp
    return math.copysign(1.0, a) * h**2 / 24.0 * total


@pytest.mark.parametrize(("T0", "a"), [(40.0, 0.05), (44.0, 0.1), (41.0, 0.1), (46.0, -0.1)])
def test_step_mean_is_the_average_of_its_end_samples(T0: float, a: float) -> None:
    """Guards the trapezoid mean (T[k] + T[k+1]) / 2 being replaced by an end sample."""
    dt = 1.5
    t = np.arange(41) * dt
    cem = cumulative_cem43(T0 + a * t, dt)
    mid = T0 + a * (t[:-1] + 0.5 * dt)  # exact mean temperature of each step
    expected = np.concatenate([[0.0], np.cumsum(cem43_rate_per_min(mid) * dt / 60.0)])
    np.testing.assert_allclose(cem, expected, rtol=1e-12, atol=0.0)
    # and the whole series is close to the closed form (the midpoint rule's small error)
    np.testing.assert_allclose(cem, _exact(T0, a, t), rtol=2e-3)


@pytest.mark.parametrize(
    ("T0", "a"),
    [
        (40.0, 0.05),  # below 43 C throughout
        (44.0, 0.05),  # above 43 C throughout
        (40.0, 0.1),  # crossing 43 C at t = 30 s (a grid point at every dt below)
        (46.0, -0.1),  # cooling through 43 C at t = 30 s
    ],
)
def test_converges_at_second_order_to_the_closed_form(T0: float, a: float) -> None:
    """Guards cumulative_cem43 losing its second order (an end-sample or one-sided rule)."""
    t_end = 60.0
    errors = []
    for dt in (2.0, 1.0, 0.5, 0.25):
        t = np.linspace(0.0, t_end, round(t_end / dt) + 1)
        cem = cumulative_cem43(T0 + a * t, dt)
        exact = _exact(T0, a, t)
        err = exact[-1] - cem[-1]
        # the error is the midpoint rule's leading term (to 0.2 %) ...
        assert err == pytest.approx(_midpoint_error(T0, a, t_end, dt), rel=2e-3)
        errors.append(abs(err))
        # ... and stays small relative to the dose everywhere along the series
        assert np.max(np.abs(exact - cem)) <= 3e-5 * (dt / 0.25) ** 2 * exact[-1]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    np.testing.assert_allclose(ratios, 4.0, rtol=0.02)  # halving dt quarters the error


def test_crossing_43_has_both_pieces() -> None:
    """Guards the regime split: the dose of a ramp across 43 C is the sum of both closed forms."""
    # 41 -> 45 C over 4 min: below, (1 - 0.25^2) / ln 4 min; above, (0.5^-2 - 1) / ln 2 min
    expected = (1.0 - 0.25**2) / math.log(4.0) + (0.5**-2 - 1.0) / math.log(2.0)
    assert _exact(41.0, 1.0 / 60.0, np.array([240.0]))[0] == pytest.approx(expected, rel=1e-12)
    t = np.linspace(0.0, 240.0, 2401)
    cem = cumulative_cem43(41.0 + t / 60.0, 0.1)
    assert cem[-1] == pytest.approx(expected, rel=1e-6)
    assert cem[1200] == pytest.approx((1.0 - 0.25**2) / math.log(4.0), rel=1e-6)  # at 43 C


def test_the_scalar_increment_is_the_array_increment_bit_for_bit() -> None:
    import numpy as np

    from plant.dose import CemParameters, cem43_increment, cem43_increment_scalar

    params = CemParameters().with_errors(0.2)
    T = np.concatenate([np.random.default_rng(3).uniform(30.0, 60.0, 5000), [43.0, 42.5, 43.5]])
    for t in T:
        assert cem43_increment_scalar(float(t), 1.0, params) == float(
            cem43_increment(t, 1.0, params)
        ), t
