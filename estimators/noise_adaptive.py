"""Any estimator with the sensor's noise level estimated online (variational Bayes).

A sensor whose random error is larger than the estimator assumes makes every filter
overconfident: it takes noisy readings for information. :class:`NoiseAdaptive` wraps
an estimator and learns one scale ``lambda`` of the sensor's share of the assumed
measurement noise from the readings themselves, after the variational-Bayes adaptive
Kalman filter of Sarkka & Nummenmaa (2009).

The assumed noise splits into the sensor's share ``w(x) R(x)`` (the measurement's
optional ``sensor_share(x)``; all of it when the measurement has none) and the rest
(a floor that stands for the model's own error, say), so that the noise is

    R_lambda(x) = (1 + (lambda - 1) w(x)) R(x).

``lambda`` has an inverse-gamma belief ``IG(a, b)``; the wrapped estimator runs each
step with ``lambda = b / a`` (``1 / E[1 / lambda]``), and after the step

    a += w p / 2,    b += (tr(R^-1 (r r^T + H P H^T)) - (1 - w) p) / 2  (at least 0),

with ``R, H, w`` at the wrapped estimator's posterior mean ``m``, ``P`` its
covariance and ``r = y - h(m)``: the expected squared residual of the readings under
the posterior, in units of the assumed noise, less the floor's expected part. For a
linear-Gaussian model its expectation at the true scale is ``p lambda`` whatever the
filter's gain (``w = 1``), so ``b / a`` settles on ``lambda``; a reading the floor
dominates (``w`` near 0) adds nothing to ``a`` and to ``b`` only what its residual
exceeds the floor by. The prior ``IG(nu / 2, nu / 2)``
(``nu``: ``prior_readings``) weighs the assumed noise like ``nu`` readings. One pass
per step (the scale of the step before in the update), not the iterated fixed point.

What it also absorbs: readings that the estimator predicts worse than it claims (a
model error) raise ``lambda`` too, so the estimator then trusts them less. The scale
is constant over a run (no forgetting), so the steps at the prior's scale stay in
the sums: a sensor better than assumed is learned slowly (a Kalman filter on a random
walk, true scale 0.25: 0.33 after 400 steps, 0.29 after 1500; true scale 4: 3.8 and
3.9), on the wide side. Its own uncertainty is not carried into the state's
covariance.

The wrapper needs nothing of the estimator but the :class:`Estimator` interface; it
drives the wrapped estimator's hooks with a scaled view of the measurement
(:class:`ScaledNoise`). It reads the estimator's posterior as a Gaussian, which suits
those whose covariance is their belief: the EKF, UKF, FLS and PF. An estimator whose
belief is a mixture says so with a ``posterior_components()`` method, ``(weights (M,),
means (M, n), covs (M, n, n))``, and the sums above are then the weighted sums of the
components' (the expectation under the mixture). ``mm`` has one: its reported
covariance adds its grid cells' widths, which the single-Gaussian sums read as sensor
noise (over the nominal tissue and sensor, 20 runs: a scale of about 2.3, coverage of
T 0.78-0.84). From its members the scale ends at 0.94-1.01 where the sensor is the
assumed one (the ``joint`` conditions, 40 runs each). But under a sensor twice as noisy
(random +-40 %) it ends at 1.9, not 4: the weights favour the members whose residuals
are smallest, and its coverage there rises only from 0.72 to 0.74; over the 15
conditions its coverage is in [0.90, 0.995] in 12 instead of 13, the mean NEES of T in
its band in 7 instead of 5. The ``joint`` preset's ``mm`` learns the level by
its own members instead (``MMConfig.noise_scales``).

Measured on the ``joint`` conditions (20 runs each, ``necrotherm study`` with
``[measurement] estimate_noise = true``): under a sensor with twice the random error
the estimators assume (+-40 % against +-20 %), the coverage of T of the EKF, UKF,
PF and FLS goes from 0.86, 0.92, 0.77 and 0.76 to 0.98, 0.94, 0.91 and 0.92, about
that of the same filters told the true noise. Tried and not kept: the scale's update
from the innovation of the prediction (``e ~ N(0, H P H^T + lambda R)``, score and
Fisher information matched), which reads a prediction wider than its error as a
sensor better than assumed (the PF's scale fell to 0.9 under the +-40 % sensor); and
the posterior's expected log-likelihood matched in the same way (a reading counts
``(lambda w / (1 - w + lambda w))^2`` of one), which equals the update above where
``w = 1`` but ignores the readings the floor dominates even when their residual exceeds
the floor (20 runs per condition: the EKF and FLS alike, the PF in range in 7
conditions instead of 11, 0.81 under the +-40 % sensor instead of 0.91). Those
readings do move the scale here: the PF's particles spread wider than the floor while
the dose is near zero, and its scale starts at about 1.7 before the dose rises.

References
----------
Sarkka, S. & Nummenmaa, A. (2009), "Recursive noise adaptive Kalman filtering by
variational Bayesian approximations", IEEE Trans. Automatic Control 54(3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from estimators.base import Estimator, StepInfo
from estimators.errors import EstimatorConfigError
from estimators.gaussian import Gaussian
from estimators.interfaces import FloatArray, Measurement, linearize_measurement

__all__ = ["NoiseAdaptive", "NoiseScaleConfig", "ScaledNoise", "sensor_share"]


def sensor_share(measurement: Any, x: FloatArray) -> FloatArray:
    """``measurement.sensor_share(x)`` (shape ``x.shape[:-1]``), or ones without it."""
    share = getattr(measurement, "sensor_share", None)
    if share is None:
        return np.ones(np.shape(x)[:-1])
    return np.asarray(share(x), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class ScaledNoise:
    """``base`` with the sensor's share of its noise scaled by ``scale`` (a ``Measurement``).

    ``R(x) (1 + (scale - 1) w(x))`` with ``w`` the base's :func:`sensor_share`;
    ``h`` and ``jacobian`` are the base's.
    """

    base: Any
    scale: float

    @property
    def output_names(self) -> tuple[str, ...]:
        """The base's output names."""
        return tuple(self.base.output_names)

    def h(self, x: FloatArray) -> FloatArray:
        """The base's predicted measurement."""
        return self.base.h(x)  # type: ignore[no-any-return]

    def jacobian(self, x: FloatArray) -> FloatArray:
        """The base's Jacobian."""
        return self.base.jacobian(x)  # type: ignore[no-any-return]

    def noise(self, x: FloatArray) -> FloatArray:
        """The base's ``R(x)`` with the sensor's share scaled."""
        return self._scaled(x, np.asarray(self.base.noise(x), dtype=np.float64))

    def linearize(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``h(x)``, ``dh/dx`` and the scaled ``R(x)`` (see ``Measurement.linearize``)."""
        y, H, R = linearize_measurement(self.base, x)
        return y, H, self._scaled(x, R)

    def _scaled(self, x: FloatArray, R: FloatArray) -> FloatArray:
        share = sensor_share(self.base, x)
        if share.ndim == 0:  # one state (a filter's step): a float factor
            return R * (1.0 + (self.scale - 1.0) * float(share))
        return R * (1.0 + (self.scale - 1.0) * share)[..., None, None]


@dataclass(frozen=True, slots=True, kw_only=True)
class NoiseScaleConfig:
    """Configuration of :class:`NoiseAdaptive`.

    Parameters
    ----------
    prior_readings : float
        Weight of the assumed noise level (scale 1) in readings: the prior is
        ``IG(prior_readings / 2, prior_readings / 2)``. Larger: slower to move.
    """

    prior_readings: float = 10.0

    def __post_init__(self) -> None:
        v = self.prior_readings
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or not (math.isfinite(v) and v > 0)
        ):
            raise EstimatorConfigError(
                f"prior_readings must be a positive number, got {self.prior_readings!r}"
            )
        object.__setattr__(self, "prior_readings", float(v))


class NoiseAdaptive(Estimator):
    """``inner`` with the scale of its measurement noise estimated online.

    Parameters
    ----------
    inner
        The estimator to wrap (built over the measurement with the assumed noise).
    config
        A :class:`NoiseScaleConfig` (None: its defaults).

    Attributes
    ----------
    noise_scale : float
        The scale the next update uses, ``b / a`` (1 at a reset).
    inner : Estimator
        The wrapped estimator.

    Examples
    --------
    >>> from estimators.ekf import ExtendedKalmanFilter
    >>> from estimators.linear import LinearDynamics, LinearMeasurement
    >>> kf = ExtendedKalmanFilter(
    ...     LinearDynamics([[1.0]], [[0.0]], [[0.0]]), LinearMeasurement([[1.0]], [[1.0]])
    ... )
    >>> est = NoiseAdaptive(kf, NoiseScaleConfig(prior_readings=2.0))
    >>> est.reset(Gaussian([0.0], [[1e-6]]))
    >>> _ = est.step(0.0, 3.0)  # a reading 3 sd away from a known state
    >>> round(est.noise_scale, 3)  # (1 + 9 / 2) / (1 + 1 / 2)
    3.667
    """

    name: ClassVar[str] = "noise_adaptive"
    config_type: ClassVar[type] = NoiseScaleConfig

    def __init__(self, inner: Estimator, config: NoiseScaleConfig | None = None) -> None:
        if not isinstance(inner, Estimator):
            raise EstimatorConfigError("noise_adaptive: inner must be an Estimator")
        if not inner.uses_measurements:
            raise EstimatorConfigError(
                f"noise_adaptive: {inner.name} uses no measurements, there is no noise to learn"
            )
        super().__init__(inner.dynamics, inner.measurement, config, None)
        self.inner = inner
        # resolved once: the lookup would otherwise run at every reading
        self._components = getattr(inner, "posterior_components", None)
        nu = self.config.prior_readings
        self._a0 = self._b0 = 0.5 * nu
        self._a, self._b = self._a0, self._b0

    def __getattr__(self, name: str) -> Any:
        """Anything else is the wrapped estimator's (a smoother's ``smoothed``, say)."""
        if name.startswith("_") or name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def replayable(self) -> bool:  # type: ignore[override]
        """Whether the wrapped estimator can be replayed from a copy."""
        return self.inner.replayable

    @property
    def noise_scale(self) -> float:
        """The scale of the assumed noise the next update uses (``b / a``)."""
        return self._b / self._a

    def reset(self, prior: Gaussian, *, rng: np.random.Generator | None = None) -> None:
        """Start (again) from ``prior`` at scale 1 (``rng``: the wrapped estimator's)."""
        self.inner.reset(prior, rng=rng)
        super().reset(prior)

    def _reset(self, prior: Gaussian) -> None:
        self._a, self._b = self._a0, self._b0

    def _predict(self, u: FloatArray) -> StepInfo | None:
        return self.inner._predict(u)

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        info = self.inner._update(y, ScaledNoise(measurement, self.noise_scale))
        self._learn(y, measurement)
        return info

    def _step(self, u: FloatArray, y: FloatArray, measurement: Measurement) -> StepInfo:
        info = self.inner._step(u, y, ScaledNoise(measurement, self.noise_scale))
        self._learn(y, measurement)
        return info

    def _learn(self, y: FloatArray, measurement: Measurement) -> None:
        """The inverse-gamma update from the wrapped estimator's new posterior."""
        if self._components is not None:
            self._learn_mixture(y, measurement, *self._components())
            return
        g = self.inner._estimate()
        y_hat, H, R = linearize_measurement(measurement, g.mean)
        p = y.shape[0]
        if R.shape == (1, 1):  # one reading (the usual case): in floats
            h = H[0]
            r0 = float(y[0]) - float(y_hat[0])
            q = (r0 * r0 + float(g.cov.dot(h).dot(h))) / float(R[0, 0])
        else:
            r = y - y_hat
            E = np.outer(r, r) + H @ g.cov @ H.T
            q = float(np.trace(np.linalg.solve(R, E)))
        w = float(sensor_share(measurement, g.mean))
        if math.isfinite(q) and math.isfinite(w):
            self._a += 0.5 * w * p
            self._b += 0.5 * max(q - (1.0 - w) * p, 0.0)

    def _learn_mixture(
        self,
        y: FloatArray,
        measurement: Measurement,
        weights: FloatArray,
        means: FloatArray,
        covs: FloatArray,
    ) -> None:
        """The same update with the posterior a mixture of Gaussians: each sum is the
        weighted sum of the components' (the expectation under the mixture)."""
        y_hat, H, R = linearize_measurement(measurement, means)  # (M, p), (M, p, n), (M, p, p)
        p = y.shape[0]
        r = y - y_hat
        E = r[:, :, None] * r[:, None, :] + H @ covs @ np.swapaxes(H, -1, -2)
        q = np.trace(np.linalg.solve(R, E), axis1=-2, axis2=-1)
        w = sensor_share(measurement, means)
        ok = np.isfinite(q) & np.isfinite(w)
        if ok.any():
            wk = weights[ok] / weights[ok].sum()
            self._a += 0.5 * p * float(wk @ w[ok])
            self._b += 0.5 * float(wk @ np.maximum(q[ok] - (1.0 - w[ok]) * p, 0.0))

    def _estimate(self) -> Gaussian:
        return self.inner._estimate()
