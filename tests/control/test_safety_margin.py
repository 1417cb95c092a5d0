"""The predictive stop's margin: it moves the threshold below the limit, by exactly the margin.

On a first-order linear model the forecast is known in closed form: after one more
step at ``u = 70`` from ``T = 40`` the peak is the very next value, ``0.9 * 40 + 0.1 * 70
= 43``, with variance ``0.81 * 0.04 + 0.01`` (the estimate's, propagated, plus one
step of process noise). The rule stops iff ``43 + z sd >= T_limit - margin``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.forecast import predictive_rule
from estimators import Gaussian
from tests.studies.lag_model import FirstOrderLag


def _Linear() -> FirstOrderLag:
    return FirstOrderLag(q=0.01)


EST = Gaussian(np.array([40.0, 0.0]), np.diag([0.04, 1e-6]))
SD = math.sqrt(0.81 * 0.04 + 0.01)


def _stop(T_limit_C: float, margin_C: float, z: float = 2.0) -> bool:
    stop, fc = predictive_rule(
        _Linear(), EST, u_now_C=70.0, T_limit_C=T_limit_C, margin_C=margin_C, z=z, horizon_steps=10
    )
    assert fc.mean_C == pytest.approx(43.0)
    assert fc.std_C == pytest.approx(SD, rel=1e-6)
    return stop


@pytest.mark.parametrize("margin", [0.25, 1.0, 3.0])
@pytest.mark.parametrize("z", [0.0, 2.0])
def test_margin_lowers_the_threshold_by_exactly_the_margin(margin: float, z: float) -> None:
    """Guards the predictive rule's margin sign (T_limit - margin, not T_limit + margin)."""
    upper = 43.0 + z * SD
    # the decision flips where T_limit - margin = upper, i.e. at T_limit = upper + margin
    assert _stop(upper + margin - 0.01, margin, z)
    assert not _stop(upper + margin + 0.01, margin, z)
    # a limit above the forecast peak, but within the margin of it: stop
    assert _stop(upper + 0.5 * margin, margin, z)
    assert not _stop(upper + 0.5 * margin, 0.0, z)


def test_a_larger_margin_never_stops_later() -> None:
    """Guards the margin acting in the unsafe direction (a margin must only stop earlier)."""
    limits = np.linspace(42.0, 47.0, 51)
    for margin in (0.0, 0.5, 1.5):
        stops = np.array([_stop(T, margin) for T in limits])
        threshold = 43.0 + 2.0 * SD + margin  # stop iff T_limit <= threshold
        np.testing.assert_array_equal(stops, limits <= threshold)
