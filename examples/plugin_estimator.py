"""An estimator of your own, defined in the script and compared with the built-ins.

A fading-memory EKF: the predicted covariance is inflated by ``1 / fade**2`` each
step, so old measurements count less and the filter keeps adapting to a model that
is wrong. It is registered under the name ``fading`` and from then on is one more
estimator a study can name, with its settings, beside ``ekf`` and ``ukf``.

    python examples/plugin_estimator.py --runs 20 --out results/plugin

Registration happens at import, outside ``main()``, so the worker processes of
``--executor process`` (which import this file) know the name too.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from estimators.base import Estimator, StepInfo, step_info
from estimators.gaussian import Gaussian
from estimators.interfaces import linearize_dynamics, linearize_measurement
from estimators.kalman import condition_on, symmetrize
from estimators.registry import Registration, available, register
from studies import Condition, EstimatorSpec, Study, run_study


@dataclass(frozen=True, slots=True, kw_only=True)
class FadingConfig:
    """Settings of :class:`FadingEKF`: ``fade`` in (0, 1], 1 being the plain EKF."""

    fade: float = 0.99

    def __post_init__(self) -> None:
        if not 0.0 < self.fade <= 1.0:
            raise ValueError(f"fade must be in (0, 1], got {self.fade}")


class FadingEKF(Estimator):
    """EKF whose prediction inflates the covariance by ``1 / fade**2``."""

    name: ClassVar[str] = "fading"
    config_type: ClassVar[type] = FadingConfig

    def _reset(self, prior: Gaussian) -> None:
        self._x, self._P = np.array(prior.mean), np.array(prior.cov)

    def _predict(self, u: np.ndarray) -> StepInfo | None:
        fx, F, Q = linearize_dynamics(self.dynamics, self._x, u)
        self._x = fx
        self._P = symmetrize(F @ self._P @ F.T / self.config.fade**2 + Q)
        return None

    def _update(self, y: np.ndarray, measurement) -> StepInfo:
        y_pred, H, R = linearize_measurement(measurement, self._x)
        post = condition_on(self._x, self._P, y, y_pred, H, R)
        self._x, self._P = post.x, post.P
        return step_info(
            updated=True, innovation=post.innovation, innovation_cov=post.S, nis=float(post.nis)
        )

    def _estimate(self) -> Gaussian:
        return Gaussian(self._x, self._P)


if "fading" not in available():
    register(Registration("fading", FadingEKF, FadingConfig, "EKF with fading memory"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", default="results/plugin")
    parser.add_argument("--executor", default="process")
    args = parser.parse_args()

    study = Study(
        name="plugin",
        runs=args.runs,
        steps=args.steps,
        conditions=[
            Condition(d_alpha=0.2, d_R=-0.2, random_halfwidth=0.2, name="table2"),
            Condition(shift=-0.2, random_halfwidth=0.2),
        ],
        estimators=[
            "ekf",
            "ukf",
            EstimatorSpec(name="fading", settings={"fade": 0.99}),
            EstimatorSpec(name="fading", settings={"fade": 0.95}, label="fading-0.95"),
        ],
    )
    results = run_study(study, args.out, executor=args.executor, figures=False)
    summary = results.summary_frame()
    wanted = ["max_err_before_stop_C", "max_err_after_stop_C", "coverage95"]
    table = summary[summary.metric.isin(wanted)].pivot_table(
        index=["condition", "estimator"], columns="metric", values="mean"
    )
    print(table.reindex(columns=wanted).round(3).to_string())


if __name__ == "__main__":
    main()
