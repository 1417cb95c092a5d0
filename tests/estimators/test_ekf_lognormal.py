"""The EKF's compensation of an exponential increment (``lognormal_increments``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import EKFConfig, ExtendedKalmanFilter, Gaussian
from estimators.ekf import MAX_LOG_INCREMENT_VARIANCE, lognormal_remainder_variance
from estimators.errors import EstimatorConfigError
from estimators.linear import LinearMeasurement

A, B = 0.7, -3.0  # the log rate l = A T + B
Q_T, Q_C = 1e-4, 1e-6


class _ExpDose:
    """``T' = T``, ``C' = C + exp(A T + B)``: a dose whose rate is exponential in T."""

    state_names = ("T_C", "CEM_min")
    dt_s = 1.0
    dim = 2

    def f(self, x, u):
        x = np.asarray(x, dtype=float)
        out = x.copy()
        out[..., 1] = x[..., 1] + np.exp(A * x[..., 0] + B)
        return out

    def jacobian(self, x, u):
        x = np.asarray(x, dtype=float)
        F = np.zeros((*x.shape[:-1], 2, 2))
        F[..., 0, 0] = 1.0
        F[..., 1, 1] = 1.0
        F[..., 1, 0] = A * np.exp(A * x[..., 0] + B)
        return F, np.zeros((*x.shape[:-1], 2, 1))

    def process_noise(self, x, u):
        return np.broadcast_to(np.diag([Q_T, Q_C]), (*np.shape(x)[:-1], 2, 2)).copy()


def _gauss_hermite_variance(g, s2: float) -> float:
    """``Var g(X)``, ``X ~ N(0, s2)``, by 120-node Gauss-Hermite quadrature."""
    t, w = np.polynomial.hermite_e.hermegauss(120)
    w = w / w.sum()
    v = g(math.sqrt(s2) * t)
    m = w @ v
    return float(w @ (v - m) ** 2)


@pytest.mark.parametrize("s2", [1e-6, 1e-3, 0.05, 0.5, 1.5])
def test_the_remainder_variance_is_that_of_the_linearisation_error(s2: float) -> None:
    inc = 0.37
    P = np.array([[s2 / A**2, 0.01], [0.01, 0.3]])
    F_dose = np.array([A * inc, 1.0])
    exact = _gauss_hermite_variance(lambda X: inc * (np.exp(X) - 1.0 - X), s2)
    got = lognormal_remainder_variance(inc, F_dose, 1, P)
    assert got == pytest.approx(exact, rel=1e-7, abs=1e-300)
    if s2 <= 1e-3:  # the leading term, inc^2 s^4 / 2
        assert got == pytest.approx(0.5 * inc**2 * s2**2, rel=2e-3)
    assert lognormal_remainder_variance(0.0, F_dose, 1, P) == 0.0  # no increment, no term


def test_the_predict_adds_the_remainder_to_the_dose_variance_only() -> None:
    dyn, meas = _ExpDose(), LinearMeasurement([[0.0, 1.0]], [[1e-4]])
    prior = Gaussian([40.0 / 7.0, 0.2], [[0.4, 0.0], [0.0, 1e-4]])
    plain = ExtendedKalmanFilter(dyn, meas)
    comp = ExtendedKalmanFilter(dyn, meas, EKFConfig(lognormal_increments=("CEM_min",)))
    for est in (plain, comp):
        est.reset(prior)
        est.predict(0.0)
    inc = math.exp(A * prior.mean[0] + B)
    s2 = A**2 * prior.cov[0, 0]
    extra = inc**2 * (math.exp(s2) * math.expm1(s2) - 2 * s2 * math.exp(s2 / 2) + s2)
    dP = comp.estimate.cov - plain.estimate.cov
    np.testing.assert_allclose(dP, [[0.0, 0.0], [0.0, extra]], rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(comp.estimate.mean, plain.estimate.mean)
    # The dose's predicted variance now lies between the first-order one and the exact
    # variance of the lognormal increment (the remainder's correlation is left out).
    exact = inc**2 * math.exp(s2) * math.expm1(s2) + 1e-4 + Q_C
    assert plain.estimate.cov[1, 1] < comp.estimate.cov[1, 1] < exact


def test_step_is_predict_then_update_bit_for_bit_with_the_compensation() -> None:
    dyn, meas = _ExpDose(), LinearMeasurement([[0.0, 1.0]], [[1e-3]])
    prior = Gaussian([40.0 / 7.0, 0.0], [[0.3, 0.0], [0.0, 1e-4]])
    cfg = EKFConfig(lognormal_increments=("CEM_min",))
    one, two = ExtendedKalmanFilter(dyn, meas, cfg), ExtendedKalmanFilter(dyn, meas, cfg)
    for est in (one, two):
        est.reset(prior)
    for y in (0.4, 0.9, 1.2, float("nan"), 2.0):
        g = one.step(0.0, y)
        two.predict(0.0)
        two.update(y)
        np.testing.assert_array_equal(g.mean, two.estimate.mean)
        np.testing.assert_array_equal(g.cov, two.estimate.cov)


def test_the_option_names_states() -> None:
    dyn, meas = _ExpDose(), LinearMeasurement([[0.0, 1.0]], [[1e-3]])
    assert EKFConfig(lognormal_increments="CEM_min").lognormal_increments == ("CEM_min",)
    with pytest.raises(EstimatorConfigError) as info:
        ExtendedKalmanFilter(dyn, meas, EKFConfig(lognormal_increments=("dose",)))
    assert str(info.value) == (
        "ekf: lognormal_increments: no state named 'dose'; states: T_C, CEM_min"
    )


BAD_ROW = (
    'name = "b"\nruns = 1\nsteps = 10\nmodel = "paper"\n[plant]\ndim = 1\ncells_x = 20\n'
    '[[estimators]]\nname = "ekf"\nsettings = { lognormal_increments = ["%s"] }\n'
)


def test_a_study_row_naming_a_state_the_model_lacks_fails_before_writing(tmp_path, capsys) -> None:
    from studies.cli import main
    from studies.config import load_study
    from studies.executors import make_executor
    from studies.montecarlo import run_study

    toml = tmp_path / "bad.toml"
    toml.write_text(BAD_ROW % "dose")
    out = tmp_path / "out"
    assert main(["study", str(toml), "--executor", "local", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [
        "necrotherm study: error: ekf: lognormal_increments: no state named 'dose'; "
        "states: T_C, CEM_min, z1, z2, z3"
    ]
    assert not out.exists()
    (study,) = load_study(str(toml))
    with pytest.raises(EstimatorConfigError, match="no state named 'dose'"):
        run_study(study, out, executor=make_executor("local"))  # from a script
    assert not out.exists()
    toml.write_text(BAD_ROW % "CEM_min")  # the state the shipped models have
    assert (
        main(["study", str(toml), "--executor", "local", "--no-recording", "--out", str(out)]) == 0
    )


def test_a_batch_of_beliefs_gets_each_ones_variance() -> None:
    rng = np.random.default_rng(5)
    B, n = 6, 3
    L = rng.normal(size=(B, n, n)) * 0.4
    P = L @ np.swapaxes(L, 1, 2)
    F_i = rng.normal(size=(B, n))
    inc = np.array([0.5, 2.0, 0.0, -1.0, 1e-3, 0.8])  # none where the dose does not grow
    got = lognormal_remainder_variance(inc, F_i, 1, P)
    one = [
        lognormal_remainder_variance(float(c), f, 1, p) for c, f, p in zip(inc, F_i, P, strict=True)
    ]
    assert got.shape == (B,) and got[2] == got[3] == 0.0
    np.testing.assert_allclose(got, np.array(one), rtol=1e-12, atol=0.0)
    # a belief far wider than the increment (s^2 ~ 1e5 here) is capped, not an overflow
    s2_cap = MAX_LOG_INCREMENT_VARIANCE
    e = math.exp(s2_cap)
    capped = 1e-3**2 * (e * (e - 1) - 2 * s2_cap * math.sqrt(e) + s2_cap)
    assert np.isfinite(got).all() and got[4] == pytest.approx(capped, rel=1e-12)
