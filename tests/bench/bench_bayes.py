"""What a Monte Carlo run spends on the Bayes reference and on the predictive stop's forecasts.

Run with ``make bench`` (or ``pytest -s -m bench tests/bench/bench_bayes.py``).

- The continuous posterior (:func:`studies.bayes.condition_posterior`) of one 300-step
  open-loop run of the presets' 2D plant, per run: the median over runs of four
  conditions (nominal, alpha +20 %, R -20 % and Table II), with its count of grids and
  peak memory, under a uniform +-20 % sensor error and under a noise-free sensor (the
  Gaussian law at the noise floor, as in most of fig6-fig8).
- One forecast of the peak after a stop (:func:`control.forecast.forecast_peak`) on the
  shipped ``default`` model, as the predictive rule asks it at every step.
- The closed-loop ``bayes`` stop's row (:mod:`studies.bayes_stop`) over fig9's 200-step
  runs: 0.18 s a run (2026-12-24, the other core busy with the slow tests).

Measured on the 2-core machine (idle; two runs of this file, each beside the same file
run on commit ``cf5cbc5``, before the grids' loops were compiled and the forecast rolled
its sigma points out in compiled pieces)::

    bayes posterior, 300 steps: median 0.22-0.23 s a run (0.18-0.28), 12-16 grids, 25 MB peak
        (cf5cbc5, numpy: 0.84-0.85 s (0.57-1.24), the same grids, 51 MB)
    forecast_peak: median 1.41-1.55 ms a decision (cf5cbc5: 2.51-2.70 ms)

The noise-free sensor's posterior, two runs each interleaved with commit ``9d2c3e3``
(before the Gaussian law's shift integral was compiled, 2026-12-24)::

    bayes posterior, noise-free: median 0.22-0.25 s a run, 14-18 grids, 14 MB peak
        (9d2c3e3, numpy's log_ndtr: 0.45-0.49 s, the same grids, 27 MB)

The forecasts here start from 40-100 s of heating at 70 C, whose peaks come late (two
pieces of rollout each). In the fig9 study, under cProfile, a forecast took 1.9 ms on
average (4.5 ms before).
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

pytestmark = pytest.mark.bench

CONDITIONS = {
    "nominal": {},
    "alpha+20pct": {"d_alpha": 0.2},
    "R-20pct": {"d_R": -0.2},
    "table2": {"d_alpha": 0.2, "d_R": -0.2},
}
RUNS_PER_CONDITION = 3


@pytest.mark.parametrize("halfwidth", [0.2, 0.0], ids=["uniform20pct", "noise-free"])
def test_bench_bayes_posterior_per_run(halfwidth: float) -> None:
    from plant.target import TargetPlant
    from studies.bayes import condition_posterior
    from studies.config import Condition, load_study
    from studies.runs import study_truth

    study = load_study("fig6")[0]
    u = np.full(study.steps + 1, 70.0)
    u[100:] = 37.0
    times, grids, peaks = [], [], []
    rng = np.random.default_rng(11)
    for name, errors in CONDITIONS.items():
        cond = Condition(name=name, random_halfwidth=halfwidth, **errors)
        config, law = study_truth(study, cond)
        for run in range(RUNS_PER_CONDITION):
            plant = TargetPlant(config, study.steps, study.plant.depth_m, (), rng.normal(0, 0.5))
            plant.reset()
            cem = np.array([0.0] + [plant.step(v).CEM_min for v in u[:-1]])
            noise = rng.uniform(-halfwidth, halfwidth, cem.size)
            y = cem * (1.0 + law.shift + noise)
            if run == 0 and name == "nominal":
                condition_posterior(study, cond, u, y)  # the FEM knots, memoised
            t0 = time.perf_counter()
            post = condition_posterior(study, cond, u, y)
            times.append(time.perf_counter() - t0)
            grids.append(int(post.grid_index.max()) + 1)
            if run == 0:  # the memory, apart: tracing slows every allocation
                tracemalloc.start()
                condition_posterior(study, cond, u, y)
                peaks.append(tracemalloc.get_traced_memory()[1] / 1e6)
                tracemalloc.stop()
    sensor = "uniform +-20 %" if halfwidth else "noise-free (the Gaussian law at the floor)"
    print(
        f"\nbayes posterior, {study.steps} steps, {sensor}: median {np.median(times):.2f} s "
        f"a run ({min(times):.2f}-{max(times):.2f}), {min(grids)}-{max(grids)} grids, "
        f"{max(peaks):.0f} MB peak"
    )


def test_bench_forecast_per_decision() -> None:
    from control.forecast import forecast_peak
    from estimators import Gaussian
    from nss import load_dynamics

    dyn = load_dynamics("default")
    x = dyn.rest_state()
    rng = np.random.default_rng(3)
    times = []
    for i in range(60):
        mean = dyn.rollout(x, np.full(40 + i, 70.0))[-1]  # heating, before the stop
        cov = np.diag(rng.uniform(0.01, 0.1, dyn.dim) * np.r_[1.0, 0.01, np.ones(dyn.dim - 2)])
        t0 = time.perf_counter()
        forecast_peak(dyn, Gaussian(mean, cov), u_now_C=70.0)
        times.append(time.perf_counter() - t0)
    print(f"\nforecast_peak: median {np.median(times) * 1e3:.2f} ms a decision")


def test_bench_bayes_stop_per_run() -> None:
    """The ``bayes`` stop (:mod:`studies.bayes_stop`) over fig9's 200-step Table II runs:
    its conditioning, posterior and forecasts at every step, beside the oracle's row."""
    import dataclasses

    from studies.config import ControllerSpec, load_study
    from studies.runs import RunSpec, execute_run

    (fig9,) = load_study("fig9")
    alone = dataclasses.replace(fig9, controllers=(), estimators=fig9.estimators[:1])
    with_stop = dataclasses.replace(alone, controllers=(ControllerSpec(name="bayes"),))
    execute_run(RunSpec(with_stop, 0, 0))  # the family's FEM solves, memoised per process
    times = {"oracle": [], "oracle + bayes": []}
    for run in range(1, 6):  # interleaved
        for name, study in (("oracle", alone), ("oracle + bayes", with_stop)):
            t0 = time.perf_counter()
            execute_run(RunSpec(study, 0, run))
            times[name].append(time.perf_counter() - t0)
    stop_s = np.median(times["oracle + bayes"]) - np.median(times["oracle"])
    print(f"\nbayes stop: {stop_s:.2f} s a 200-step run (median of 5, the oracle's row subtracted)")
