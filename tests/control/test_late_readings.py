"""Late readings in the simulation loop: applied at their own time (exact) or on arrival."""

from __future__ import annotations

import numpy as np
import pytest

from control import ControlContext, make_controller, simulate
from estimators import Gaussian
from estimators.ekf import ExtendedKalmanFilter
from estimators.linear import LinearDynamics, LinearMeasurement
from plant.sensor_timing import TimedSensor, at_capture_time
from plant.target import Truth

A = np.array([[0.9, 0.0], [0.1, 1.0]])
B = np.array([[0.1], [0.0]])
K = 30
FRAME, LATENCY = 3, 2
DYN = LinearDynamics(A, B, np.diag([0.01, 0.001]), state_names=("T_C", "CEM_min"))
MEAS = LinearMeasurement([[0.0, 1.0]], [[0.04]], output_names=("CEM_min",))
PRIOR = Gaussian(np.array([1.0, 0.0]), np.diag([0.5, 0.1]))


class _LinearPlant:
    """The truth: the estimators' linear model without noise."""

    dt_s = 1.0

    def reset(self) -> Truth:
        self.x = np.array([0.0, 0.0])
        return Truth(float(self.x[0]), float(self.x[1]))

    def step(self, u_C: float) -> Truth:
        self.x = A @ self.x + B[:, 0] * u_C
        return Truth(float(self.x[0]), float(self.x[1]))


class _NoisyDose:
    """Reads the dose with unit-free Gaussian noise, one draw per step."""

    def observe(self, truth: Truth, k: int, rng: np.random.Generator) -> np.ndarray:
        return np.array([truth.CEM_min + rng.normal(0.0, 0.2)])


class _FrozenEKF(ExtendedKalmanFilter):
    """An EKF that says it cannot be copied (as the gtsam smoother)."""

    replayable = False


def _run(late: str, estimator=None):
    plan = np.linspace(0.0, 5.0, K + 1)
    context = ControlContext(dt_s=1.0, steps=K, dynamics=DYN, plan_C=plan, plant=None)
    sensor = TimedSensor(_NoisyDose(), FRAME, LATENCY)
    return simulate(
        _LinearPlant(),
        sensor,
        estimator or ExtendedKalmanFilter(DYN, MEAS),
        make_controller("protocol", context, {}),
        K,
        np.random.default_rng(7),
        prior=PRIOR,
        late=late,
    )


def _offline(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ekf = ExtendedKalmanFilter(DYN, MEAS)
    ekf.reset(PRIOR)
    means, covs = [PRIOR.mean], [PRIOR.cov]
    for k in range(K):
        b = ekf.step(u[k : k + 1], y[k + 1])
        means.append(b.mean)
        covs.append(b.cov)
    return np.array(means), np.array(covs)


def test_the_timed_sensor_delivers_each_frame_late_and_nothing_between() -> None:
    class _Step:
        def observe(self, truth, k, rng):
            return np.array([float(k)])

    sensor = TimedSensor(_Step(), frame_steps=3, latency_steps=2)
    got = [sensor.observe(Truth(0.0, 0.0), k, np.random.default_rng(0))[0] for k in range(10)]
    # frames taken at 0, 3, 6 arrive at 2, 5, 8
    assert np.array_equal(
        np.isnan(got), [True, True, False, True, True, False, True, True, False, True]
    )
    assert [got[2], got[5], got[8]] == [0.0, 3.0, 6.0]
    y = np.array([[v] for v in got])
    taken = at_capture_time(y, 2)
    assert taken[0, 0] == 0.0 and taken[3, 0] == 3.0 and np.isnan(taken[-2:]).all()


def test_own_time_equals_the_filter_given_each_reading_when_it_was_taken() -> None:
    rec = _run("own_time")
    taken = at_capture_time(rec.y, LATENCY)
    arrivals = np.flatnonzero(np.isfinite(rec.y[:, 0]))
    assert list(arrivals) == [c + LATENCY for c in range(0, K - LATENCY + 1, FRAME)]
    for a in range(1, K + 1):
        # what is known at a: the readings taken up to a - LATENCY, at their own steps
        known = taken.copy()
        known[a - LATENCY + 1 :] = np.nan
        means, covs = _offline(rec.u_C, known)
        np.testing.assert_allclose(rec.mean[a], means[a], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rec.cov[a], covs[a], rtol=1e-12, atol=1e-14)
    # the NIS is that of each late update, reported when it arrives (the frame at 0 is unused)
    assert np.isfinite(rec.nis[arrivals[1:]]).all()
    assert np.isnan(np.delete(rec.nis, arrivals[1:])).all()


def test_on_arrival_takes_the_reading_as_one_of_the_present() -> None:
    late, own = _run("on_arrival"), _run("own_time")
    np.testing.assert_array_equal(late.y, own.y)  # the same readings, the same truth
    means, _ = _offline(late.u_C, late.y)
    np.testing.assert_allclose(late.mean, means, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(late.mean[:, 1] - own.mean[:, 1])) > 1e-3


def test_an_estimator_that_cannot_be_copied_takes_late_readings_on_arrival() -> None:
    frozen = _run("own_time", _FrozenEKF(DYN, MEAS))
    np.testing.assert_allclose(frozen.mean, _run("on_arrival").mean, rtol=0, atol=0)


def test_late_mode_is_checked() -> None:
    with pytest.raises(ValueError, match="late must be one of own_time, on_arrival"):
        _run("later")
