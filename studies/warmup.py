"""Compile (and cache on disk) the numba kernels the estimators and the presets run.

numba compiles a kernel on its first call and caches the machine code next to the
sources; without this step the first study or demo after an install spends about
twenty seconds compiling. ``make`` runs it once after installing:

    python -m studies.warmup

Every call below runs the argument types the estimators pass (one state, a batch
serially and over threads, the Kalman kernels with the NSS's Jacobian views), and one
run of every preset's study, a few steps long, covers the models, stop rules and
controllers the presets combine (``tests/studies/test_warmup.py`` checks that a run of
another condition then calls nothing new).
"""

from __future__ import annotations

import time

import numpy as np

from plant.protocols import DEVICE_MAX_C

__all__ = ["warm_up"]


def warm_up() -> float:
    """Compile every kernel the built-in estimators use on the shipped model; seconds taken."""
    from estimators import Gaussian, create
    from nss import load_dynamics
    from nss.dynamics import PARALLEL_MIN_STATES
    from plant.sensors import CemMeasurement

    t0 = time.perf_counter()
    dyn = load_dynamics("default")
    meas = CemMeasurement.for_sensor(0.2)
    x0 = dyn.rest_state()
    prior = Gaussian(x0, np.diag([0.25, 1e-6] + [1e-4] * (dyn.dim - 2)))
    rng = np.random.default_rng(0)
    for name in ("openloop", "ekf", "ukf", "pf", "fls"):
        est = create(name, dyn, meas, None, rng if name == "pf" else None)
        est.reset(prior)
        # later steps see read-only arrays (the estimates handed out), a type of their
        # own to numba; a missing measurement and predict/update apart take other kernels
        for y in (0.1, 0.1, float("nan"), 0.1):
            est.step(DEVICE_MAX_C, y)
        est.predict(DEVICE_MAX_C)
        est.update(0.1)
    # mm's own kernels run only over parameter states: the sensor's shift, say
    from estimators.augment import ConstantStates

    shifted = ConstantStates(dyn, ("sensor_shift",), 1e-4)
    mm = create("mm", shifted, CemMeasurement.for_sensor(0.2, shift_index=dyn.dim), None, None)
    mm.reset(Gaussian(np.append(x0, 0.0), np.diag(np.append(np.diag(prior.cov), 0.1))))
    for y in (0.1, float("nan"), 0.1):
        mm.step(DEVICE_MAX_C, y)
    # read-only arrays (an estimate's mean is one) are a type of their own to numba
    x_ro = x0.copy()
    x_ro.flags.writeable = False
    dyn.f(x_ro, DEVICE_MAX_C)
    dyn.f_and_jacobian(x_ro, DEVICE_MAX_C)
    dyn.linearize(x_ro, DEVICE_MAX_C)
    X = np.tile(x0, (PARALLEL_MIN_STATES, 1))
    X_ro = X.copy()
    X_ro.flags.writeable = False
    for threads in (1, 2):
        dyn.threads = threads
        for states in (X, X_ro):
            dyn.f_and_jacobian(states, DEVICE_MAX_C)
            dyn.f(states, DEVICE_MAX_C)
    from estimators import BatchEKF
    from estimators.compiled import PARALLEL_MIN_BATCH

    batch = BatchEKF(dyn, meas)
    for size in (3, PARALLEL_MIN_BATCH):  # serial and parallel Kalman kernels
        batch.reset(prior, batch=size)
        for _ in range(2):  # the second step sees the first one's kernel outputs
            batch.step(np.full(size, DEVICE_MAX_C), np.full(size, 0.1))
    _warm_up_presets()
    return time.perf_counter() - t0


def _warm_up_presets() -> None:
    """One run of every study of the presets, shortened to a few steps: each one's
    estimators over its own dynamics (the parametric model with the sensor's shift and
    the body offset, say), its stop rules' forecasts and its controllers' plans.
    Without it the first run of a preset compiles them (measured: 20 s for ``mpc``)."""
    import dataclasses

    from studies.config import load_study, preset_names
    from studies.runs import RunSpec, execute_run

    seen: set[str] = set()  # a study included by several presets runs once
    for preset in preset_names():
        for study in load_study(preset):
            short = dataclasses.replace(study.with_runs(1), steps=_PRESET_STEPS)
            if short.fingerprint() not in seen:
                seen.add(short.fingerprint())
                execute_run(RunSpec(short, 0, 0))


#: Steps of each preset's warm-up run: past the first solve of a planning controller.
_PRESET_STEPS = 12


def main() -> None:
    """Entry point of ``python -m studies.warmup``."""
    print(f"compiled the estimators' kernels in {warm_up():.0f} s (cached for later runs)")


if __name__ == "__main__":
    main()
