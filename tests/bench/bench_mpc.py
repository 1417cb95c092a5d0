"""Solve time of the model-predictive controller, per decision, in a closed loop.

Run with ``make bench`` (or ``pytest -s -m bench tests/bench/bench_mpc.py``). The
model is both the truth and the controller's (no error, exact belief, no noise):
the shipped ``default`` NSS, and the joint model the ``mpc-parametric`` preset plans
over (n = 11). From rest until the target dose, with the default settings (a 30 s plan in
blocks of 5 s, a 90 s coast, a solve every 5 s). Prints the median and the worst
solve, the solves per second of treatment, the time to the target dose and the
peak; the first solve of the process (the kernels' first call) is excluded. The
issue's targets: median <= 10 ms, worst <= 100 ms.

Measured (idle, this project's 2-core machine, three runs): median 5.0-6.7 ms (default
model) and 4.3-6.7 ms (joint model), worst 8.4-13.3 and 10.7-13.9 ms; before the trial
plans were rolled out for their values alone (the chord method of :mod:`control.mpc`),
10.3 and 10.5 ms.

For comparison, IPOPT on the same plan over the exact symbolic model
(:mod:`control.symbolic`, single shooting, exact Hessian) took 1.4 s per plan on the
same machine under load; with a limited-memory Hessian it did not converge in 100
iterations.
"""

from __future__ import annotations

import numpy as np
import pytest

from control.interfaces import NO_STOP, ControlContext
from control.mpc import MPCController, MPCParams
from estimators import Gaussian
from nss import load_dynamics

pytestmark = pytest.mark.bench


def _closed_loop(dyn, params: MPCParams, x0: np.ndarray) -> tuple[MPCController, int, float]:
    c = MPCController(ControlContext(dt_s=1.0, steps=1500, dynamics=dyn), params)
    x = x0.copy()
    P = np.zeros((dyn.dim, dyn.dim))
    peak = -np.inf
    for k in range(1500):
        u = c.act(float(k), Gaussian(x, P), np.array([x[1]]))
        x = dyn.f(x, np.array([u]))
        peak = max(peak, float(x[0]))
        if c.stop_reason != NO_STOP:
            break
    return c, k, peak


def _joint_model():
    """What the ``mpc-parametric`` preset's estimators assume: the parametric model with
    the body offset, the sensor's shift and the preset's latent noise (n = 11)."""
    from studies.config import load_study
    from studies.runs import run_dynamics

    study = load_study("mpc-parametric")[0]
    dyn = run_dynamics(study)
    x0 = np.zeros(dyn.dim)
    x0[0] = 37.0
    return dyn, x0


@pytest.mark.parametrize("model", ["default", "mpc-parametric"])
def test_mpc_solve_time(model: str) -> None:
    if model == "default":
        dyn = load_dynamics("default")
        x0 = dyn.rest_state()
    else:
        dyn, x0 = _joint_model()
    _closed_loop(dyn, MPCParams(plan_s=5.0, coast_s=5.0), x0)  # first calls of the kernels
    c, k, peak = _closed_loop(dyn, MPCParams(), x0)
    ms = 1e3 * np.array([p[5] for p in c.plans])
    print(
        f"\nMPC ({model} model, n = {dyn.dim}, no error): {ms.size} solves in {k + 1} s of "
        f"treatment, median {np.median(ms):.1f} ms, 90th percentile "
        f"{np.percentile(ms, 90):.1f} ms, worst {ms.max():.1f} ms (targets 10 and 100); "
        f"failures {c.failures}; target dose at {k + 1} s, peak {peak:.2f} C"
    )
    assert c.failures == 0
    assert peak <= 45.9
