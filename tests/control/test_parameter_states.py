"""A model with two parameter states, placed before its physical states, through everything.

``WithParameters`` prepends two constant states (``d_alpha``, ``d_R``) to the shipped
``paper`` NSS model, so ``T_C`` and ``CEM_min`` are states 2 and 3, not 0 and 1. Every
estimator runs with every controller over it through :func:`studies.runs.execute_run`.
The parameters are decoupled from the rest (constant, unobserved, uncorrelated in the
prior), so the linearising estimators must give the same temperature and dose as over
the bare model: anything that reads a state by position instead of by name breaks that.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators import PARAMETERS, StateLayout
from studies import runs
from studies.config import study_from_dict
from studies.runs import RunSpec, execute_run
from studies.wiring import build_dynamics

PARAMETER_NAMES = ("d_alpha", "d_R")
_Q_PARAMETER = 1e-6


class WithParameters:
    """``base`` with constant parameter states in front: ``x = [p_1, p_2, x_base]``."""

    def __init__(self, base) -> None:
        self.base = base
        self.dt_s = base.dt_s
        self._p = len(PARAMETER_NAMES)
        rest = {g: names for g, names in StateLayout.of(base).groups if g != PARAMETERS}
        self.state_groups = {PARAMETERS: PARAMETER_NAMES, **rest}
        self.state_names = PARAMETER_NAMES + tuple(base.state_names)

    @property
    def dim(self) -> int:
        return self._p + self.base.dim

    def f(self, x, u):
        x = np.asarray(x, dtype=float)
        return np.concatenate([x[..., : self._p], self.base.f(x[..., self._p :], u)], axis=-1)

    def jacobian(self, x, u):
        x = np.asarray(x, dtype=float)
        Fb, Gb = self.base.jacobian(x[..., self._p :], u)
        lead = Fb.shape[:-2]
        F = np.zeros((*lead, self.dim, self.dim))
        F[..., : self._p, : self._p] = np.eye(self._p)
        F[..., self._p :, self._p :] = Fb
        G = np.zeros((*lead, self.dim, Gb.shape[-1]))
        G[..., self._p :, :] = Gb
        return F, G

    def process_noise(self, x, u):
        x = np.asarray(x, dtype=float)
        Qb = np.asarray(self.base.process_noise(x[..., self._p :], u))
        Q = np.zeros((*Qb.shape[:-2], self.dim, self.dim))
        Q[..., : self._p, : self._p] = _Q_PARAMETER * np.eye(self._p)
        Q[..., self._p :, self._p :] = Qb
        return Q


ESTIMATORS = [
    {"name": "openloop"},
    {"name": "ekf"},
    {"name": "ukf"},
    {"name": "pf", "settings": {"n_particles": 200}},
    {"name": "fls", "settings": {"lag_steps": 5}},
]
#: Estimators whose T and CEM cannot see decoupled extra states (they linearise).
EXACT = ("openloop", "ekf", "fls")


def _study(kind: str):
    raw = {
        "name": f"params-{kind}",
        "kind": kind,
        "runs": 1,
        "steps": 60,
        "seed": 3,
        "model": "paper",
        "latent_std": 0.01,
        "plant": {"dim": 1, "cells_x": 40},
        # d_alpha and d_R are known by name: uniform within +- 0.2 sqrt 3 is sd 0.2
        "prior": {"d_alpha_halfwidth": 0.2 * 3**0.5, "d_R_halfwidth": 0.2 * 3**0.5},
        "conditions": [{"random_halfwidth": 0.2, "d_alpha": 0.2, "protocol": "step-off:40"}],
        "estimators": ESTIMATORS,
        "bayes": False,  # the rows under test are the estimators'
    }
    if kind == "closed_loop":
        raw["controllers"] = [
            {"name": "paper"},
            {"name": "predictive", "settings": {"horizon_s": 20.0}},
            {"name": "necrosis"},
            {"name": "oracle"},
        ]
        raw["stop"] = {"T_limit_C": 44.0, "buffer_C": 1.0, "cem_target_min": 0.5}
    return study_from_dict(raw)


def _run(study, monkeypatch, extended: bool):
    base = build_dynamics(study.model, study.q_scale, study.latent_std)
    dynamics = WithParameters(base) if extended else base
    monkeypatch.setattr(runs, "assumed_dynamics", lambda *args: dynamics)
    return execute_run(RunSpec(study, 0, 0))


@pytest.mark.parametrize("kind", ["open_loop", "closed_loop"])
def test_every_estimator_and_controller_runs_over_parameter_states(kind, monkeypatch) -> None:
    study = _study(kind)
    bare = _run(study, monkeypatch, extended=False)
    got = _run(study, monkeypatch, extended=True)
    assert list(got.series) == list(bare.series)
    assert got.state_names[:2] == PARAMETER_NAMES and got.state_names[2:4] == ("T_C", "CEM_min")
    n = len(bare.state_names) + 2
    for label, s in got.series.items():
        estimator = got.pairs[label][0]
        b = bare.series[label]
        if not estimator:  # the oracle: no estimator, the truth
            assert s["x_mean"].shape == (61, 0)
            np.testing.assert_array_equal(s["T_mean_C"], b["T_mean_C"])
            continue
        assert s["x_mean"].shape == (61, n), label
        assert np.all(np.isfinite(s["T_mean_C"])) and np.all(np.isfinite(s["cov"])), label
        # The parameters start at 0 with sd 0.2 and nothing informs them.
        np.testing.assert_allclose(s["x_std"][0, :2], [0.2, 0.2], rtol=0.1)
        if estimator in EXACT:
            np.testing.assert_allclose(s["x_std"][0, :2], [0.2, 0.2], rtol=1e-9)
            np.testing.assert_allclose(s["x_mean"][:, :2], 0.0, atol=1e-9, err_msg=label)
            np.testing.assert_allclose(s["T_mean_C"], b["T_mean_C"], rtol=0, atol=1e-8)
            np.testing.assert_allclose(s["cem_mean_min"], b["cem_mean_min"], rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(s["cov"], b["cov"], rtol=1e-6, atol=1e-12)
            np.testing.assert_array_equal(s["u_C"], b["u_C"])
            assert got.metrics[label]["stop_reason"] == bare.metrics[label]["stop_reason"]
        else:
            # Sigma points and particles spread over the extra states too: close, not equal.
            err = np.abs(s["T_mean_C"] - b["T_mean_C"])
            assert err.max() < 0.5, (label, err.max())


def test_closed_loop_has_every_controller() -> None:
    study = _study("closed_loop")
    labels = [row.label for row in study.rows()]
    assert labels[0] == "oracle"
    for e in ("openloop", "ekf", "ukf", "pf", "fls"):
        for c in ("paper", "predictive", "necrosis"):
            assert f"{e}/{c}" in labels
    assert len(labels) == 1 + 5 * 3
