"""Public conformance suite for estimators: :func:`check_estimator`, and for
models' optional one-pass methods: :func:`check_models`.

Every registered estimator passes it, and plug-in authors run it in their own
tests::

    import pytest
    from estimators.testing import check_estimator
    from mypkg.estimator import make

    @pytest.mark.parametrize("check", check_estimator(make))
    def test_conformance(check):
        check()

Each returned check is a callable without arguments whose ``__name__`` (used by
pytest as the test id) says what it checks; it raises ``AssertionError`` on failure.

Which exactness applies is stated by the caller:

- ``kind="filter", exact=True`` (default; EKF, UKF): on a linear-Gaussian system the
  estimates equal the exact Kalman filter to a relative 1e-9.
- ``exact=False`` (Monte Carlo estimators such as particle filters): ``replicas``
  independent runs; the replica-average mean and covariance must match the Kalman
  filter within a Student-t bound on the replica spread (family-wise false-alarm
  rate 1e-3 over all compared numbers), and the spread itself must be no worse than
  ``mc_variance_factor`` times the i.i.d. Monte Carlo variance ``P / N``.
- ``kind="openloop"``: the estimator ignores measurements, so it must equal the
  Kalman *predictor* (every measurement missing).
- ``kind="smoother"``: the newest estimate must equal the Kalman filter; with
  ``smoother_config`` (a lag covering the horizon) the window returned by
  ``smoothed()`` must equal the Rauch-Tung-Striebel smoother.

The references (a textbook Kalman filter and RTS smoother, below) are written
independently of :mod:`estimators.kalman`: plain ``solve`` and the short covariance
form, so they do not share code with the kernels under test.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy import stats

from estimators.base import Estimator
from estimators.errors import EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import linearized_rollout, rollout_by_steps
from estimators.interfaces import rollout as estimator_rollout
from estimators.linear import LinearDynamics, LinearMeasurement
from estimators.numeric import PSD_RTOL, TINY

__all__ = [
    "Check",
    "LinearProblem",
    "check_estimator",
    "check_models",
    "kalman_reference",
    "linear_problem",
    "rts_reference",
]

EXACT_RTOL = 1e-9
Factory = Callable[[Any, Any, Any, "np.random.Generator | None"], Estimator]


@dataclass(frozen=True)
class LinearProblem:
    """A linear-Gaussian test problem with a sampled trajectory.

    ``u[k]`` drives ``x[k] -> x[k+1]``; ``y[k]`` measures ``x[k+1]`` (NaN = missing).
    """

    dynamics: LinearDynamics
    measurement: LinearMeasurement
    prior: Gaussian
    u: np.ndarray  # (K,)
    y: np.ndarray  # (K, p)
    x: np.ndarray  # (K + 1, n) true states


def linear_problem(
    rng: np.random.Generator, steps: int = 25, missing: tuple[int, ...] = (4, 11, 12)
) -> LinearProblem:
    """The suite's 2-state, 1-input, 1-output linear system, sampled with true noise."""
    dyn = LinearDynamics(
        [[0.95, 0.10], [0.0, 0.90]],
        [[0.05], [0.10]],
        [[0.010, 0.002], [0.002, 0.004]],
        c=[0.01, -0.02],
        state_names=("a", "b"),
    )
    meas = LinearMeasurement([[1.0, 0.5]], [[0.04]], output_names=("y",))
    prior = Gaussian([1.0, 0.0], [[0.5, 0.1], [0.1, 0.3]])
    u = np.sin(0.3 * np.arange(steps)) + 1.0
    x = np.empty((steps + 1, 2))
    x[0] = rng.multivariate_normal(prior.mean, prior.cov)
    y = np.empty((steps, 1))
    for k in range(steps):
        x[k + 1] = dyn.f(x[k], u[k]) + rng.multivariate_normal(np.zeros(2), dyn.Q)
        y[k] = meas.h(x[k + 1]) + rng.normal(0.0, np.sqrt(meas.R[0, 0]), 1)
    for k in missing:
        if k < steps:
            y[k] = np.nan
    return LinearProblem(dyn, meas, prior, u, y, x)


def kalman_reference(
    problem: LinearProblem, *, use_measurements: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Textbook Kalman filter: ``(means (K+1, n), covs, pred_means (K, n), pred_covs)``."""
    d, m = problem.dynamics, problem.measurement
    A, B, c, Q, H, R = d.A, d.B, d.c, d.Q, m.H, m.R
    x, P = problem.prior.mean.copy(), problem.prior.cov.copy()
    means, covs, pm, pc = [x], [P], [], []
    for k in range(len(problem.u)):
        x = A @ x + B[:, 0] * problem.u[k] + c
        P = A @ P @ A.T + Q
        pm.append(x)
        pc.append(P)
        yk = problem.y[k]
        if use_measurements and not np.any(np.isnan(yk)):
            S = H @ P @ H.T + R
            K = np.linalg.solve(S, H @ P).T
            x = x + K @ (yk - H @ x)
            P = (np.eye(len(x)) - K @ H) @ P
        means.append(x)
        covs.append(P)
    return np.array(means), np.array(covs), np.array(pm), np.array(pc)


def rts_reference(problem: LinearProblem) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother over ``x[0..K]``: ``(means (K+1, n), covs)``."""
    means, covs, pm, pc = kalman_reference(problem)
    A = problem.dynamics.A
    ms, Ps = means.copy(), covs.copy()
    for k in range(len(problem.u) - 1, -1, -1):
        G = np.linalg.solve(pc[k], A @ covs[k]).T  # G = P_k A^T Ppred^-1
        ms[k] = means[k] + G @ (ms[k + 1] - pm[k])
        Ps[k] = covs[k] + G @ (Ps[k + 1] - pc[k]) @ G.T
    return ms, Ps


class Check:
    """One named conformance check; call it to run it."""

    def __init__(self, name: str, fn: Callable[[], None]) -> None:
        self.__name__ = name
        self._fn = fn

    def __call__(self) -> None:
        self._fn()

    def __repr__(self) -> str:
        return self.__name__


def _close(actual: np.ndarray, expected: np.ndarray, rtol: float, what: str) -> None:
    err = np.abs(np.asarray(actual) - np.asarray(expected))
    bound = rtol * (1.0 + np.abs(expected))
    if not np.all(err <= bound):
        i = np.unravel_index(np.argmax(err / bound), err.shape)
        raise AssertionError(
            f"{what} differs from the reference at index {tuple(int(j) for j in i)}: "
            f"{np.asarray(actual)[i]!r} vs {np.asarray(expected)[i]!r} (rtol {rtol:g})"
        )


def _run(est: Estimator, problem: LinearProblem) -> tuple[np.ndarray, np.ndarray]:
    est.reset(problem.prior)
    traj = est.run(problem.u, problem.y)
    return np.array(traj.means), np.array(traj.covs)


def check_models(
    dynamics: Any,
    measurement: Any,
    x: np.ndarray,
    u: Any,
    *,
    rtol: float = 1e-12,
) -> list[str]:
    """Check a model's optional one-pass methods against its plain methods.

    The Gaussian filters call ``Dynamics.f_and_jacobian``, ``Dynamics.linearize``
    and ``Measurement.linearize``, the particle filter ``Dynamics.process_noise_diagonal``
    (see :mod:`estimators.interfaces`) instead of the
    plain methods when a model has them, without converting what they return;
    this checks that each present one returns float64 arrays equal to what the
    plain methods give, for one state ``x (n,)`` and, with ``x (N, n)``, a batch.
    For one state, ``Dynamics.linearized_rollout`` and ``Dynamics.rollout`` (what a
    planner calls) are checked over four steps of ``u`` against the one-step methods.

    Parameters
    ----------
    dynamics, measurement
        The models.
    x : ndarray, shape (n,) or (N, n)
        State(s) to evaluate at.
    u
        Input accepted by ``dynamics`` with ``x``.
    rtol : float
        Relative tolerance (with an absolute floor of ``rtol``).

    Returns
    -------
    list of str
        The names of the optional methods that were found and checked.

    Raises
    ------
    AssertionError
        If one returns something else than the plain methods.
    """
    checked: list[str] = []
    F_plain, _ = dynamics.jacobian(x, u)
    plain = {
        "f": dynamics.f(x, u),
        "F": F_plain,
        "Q": dynamics.process_noise(x, u),
        "h": measurement.h(x),
        "H": measurement.jacobian(x),
        "R": measurement.noise(x),
    }

    def same(got: Any, key: str, method: str) -> None:
        if not (isinstance(got, np.ndarray) and got.dtype == np.float64):
            raise AssertionError(f"{method}: {key} is not a float64 ndarray ({type(got).__name__})")
        ref = np.asarray(plain[key], dtype=np.float64)
        if got.shape != ref.shape:
            raise AssertionError(f"{method}: {key} has shape {got.shape}, plain {ref.shape}")
        _close(got, ref, rtol, f"{method}: {key}")

    if hasattr(dynamics, "f_and_jacobian"):
        fx, F, _ = dynamics.f_and_jacobian(x, u)
        same(fx, "f", "f_and_jacobian")
        same(F, "F", "f_and_jacobian")
        checked.append("Dynamics.f_and_jacobian")
    if hasattr(dynamics, "linearize"):
        for got, key in zip(dynamics.linearize(x, u), "fFQ", strict=True):
            same(got, key, "Dynamics.linearize")
        checked.append("Dynamics.linearize")
    if hasattr(measurement, "linearize"):
        for got, key in zip(measurement.linearize(x), "hHR", strict=True):
            same(got, key, "Measurement.linearize")
        checked.append("Measurement.linearize")
    if hasattr(dynamics, "process_noise_diagonal"):
        diag = dynamics.process_noise_diagonal(x, u)
        if diag is not None:  # None: a Q that is not diagonal
            Q = np.asarray(plain["Q"], dtype=np.float64)
            if np.any(Q != np.diagonal(Q, axis1=-2, axis2=-1)[..., None] * np.eye(Q.shape[-1])):
                raise AssertionError("Dynamics.process_noise_diagonal: Q is not diagonal")
            plain["Qdiag"] = np.diagonal(Q, axis1=-2, axis2=-1)
            same(np.asarray(diag), "Qdiag", "Dynamics.process_noise_diagonal")
        checked.append("Dynamics.process_noise_diagonal")
    if hasattr(dynamics, "linearized_rollout") and np.ndim(x) == 1:
        u_seq = np.repeat(np.atleast_1d(np.asarray(u, dtype=np.float64))[None], 4, axis=0)
        got_path = linearized_rollout(dynamics, x, u_seq)
        ref_path = rollout_by_steps(dynamics, x, u_seq)
        for key, got, ref in zip("XFGQ", got_path, ref_path, strict=True):
            what = f"Dynamics.linearized_rollout: {key}"
            if not (isinstance(got, np.ndarray) and got.dtype == np.float64):
                raise AssertionError(f"{what} is not a float64 ndarray ({type(got).__name__})")
            if got.shape != ref.shape:
                raise AssertionError(f"{what} has shape {got.shape}, step by step {ref.shape}")
            _close(got, ref, rtol, what)
        checked.append("Dynamics.linearized_rollout")
    if hasattr(dynamics, "rollout") and np.ndim(x) == 1:
        u_seq = np.repeat(np.atleast_1d(np.asarray(u, dtype=np.float64))[None], 4, axis=0)
        got = estimator_rollout(dynamics, x, u_seq)
        ref = rollout_by_steps(dynamics, x, u_seq).X
        what = "Dynamics.rollout"
        if got.shape != ref.shape:
            raise AssertionError(f"{what} has shape {got.shape}, step by step {ref.shape}")
        _close(got, ref, rtol, what)
        checked.append(what)
    return checked


def check_estimator(
    factory: Factory,
    *,
    kind: Literal["filter", "openloop", "smoother"] = "filter",
    exact: bool = True,
    config: Any = None,
    smoother_config: Any = None,
    replicas: int = 8,
    mc_variance_factor: float = 10.0,
    nees_runs: int = 100,
    seed: int = 20240611,
    name: str | None = None,
) -> list[Check]:
    """Build the conformance checks for estimators made by ``factory``.

    Parameters
    ----------
    factory : callable
        ``factory(dynamics, measurement, config, rng) -> Estimator``.
    kind : {"filter", "openloop", "smoother"}
        What the estimates should reduce to on a linear-Gaussian system (see the
        module docstring).
    exact : bool
        Whether the reduction is exact (Gaussian filters) or Monte Carlo.
    config : optional
        Passed to ``factory`` for every check (e.g. more particles).
    smoother_config : optional
        For ``kind="smoother"``: a config whose lag covers the 25-step horizon; adds
        the RTS check.
    replicas : int
        Independent runs for the Monte Carlo reduction (``exact=False``).
    mc_variance_factor : float
        Allowed ratio of the replica variance of the mean to ``P / N`` (N read from
        the estimator's ``config.n_particles``, if any; else no such bound).
    nees_runs : int
        Independent runs for the NEES band.
    seed : int
        Seed of every random draw in the suite.
    name : str, optional
        Prefix of the check names (default: the estimator's ``name``).

    Returns
    -------
    list of Check
    """
    ss = np.random.SeedSequence(seed)
    prob_seq, est_seq, nees_seq, rep_seq = ss.spawn(4)
    problem = linear_problem(np.random.default_rng(prob_seq))

    def build(cfg: Any = config, rng_seq: np.random.SeedSequence = est_seq) -> Estimator:
        return factory(problem.dynamics, problem.measurement, cfg, np.random.default_rng(rng_seq))

    label = name or getattr(build(), "name", "estimator")
    uses_y = kind != "openloop"
    kf_means, kf_covs, _, _ = kalman_reference(problem, use_measurements=uses_y)

    def linear_reduction() -> None:
        if exact:
            means, covs = _run(build(), problem)
            _close(means, kf_means, EXACT_RTOL, "mean")
            _close(covs, kf_covs, EXACT_RTOL, "covariance")
            return
        runs = [_run(build(rng_seq=s), problem) for s in rep_seq.spawn(replicas)]
        M = np.array([r[0] for r in runs])[:, 1:]
        C = np.array([r[1] for r in runs])[:, 1:]
        for what, est, ref in (("mean", M, kf_means[1:]), ("covariance", C, kf_covs[1:])):
            avg = est.mean(axis=0)
            se = est.std(axis=0, ddof=1) / np.sqrt(replicas)
            # Bonferroni over every compared number: family-wise false alarms 1e-3
            t = stats.t.ppf(1.0 - 1e-3 / (2 * ref.size), replicas - 1)
            bad = np.abs(avg - ref) > t * se + 1e-12
            if bad.any():
                i = np.unravel_index(np.argmax(np.abs(avg - ref) / (se + TINY)), ref.shape)
                raise AssertionError(
                    f"Monte Carlo {what} at {tuple(int(j) for j in i)}: {avg[i]:.6g} vs exact "
                    f"{ref[i]:.6g}, beyond {t:.2f} standard errors ({se[i]:.3g})"
                )
        n_particles = getattr(getattr(build(), "config", None), "n_particles", None)
        if n_particles:
            iid_var = np.diagonal(kf_covs[1:], axis1=1, axis2=2) / n_particles
            ratio = M.var(axis=0, ddof=1) / iid_var
            # chi-square upper quantile of the variance ratio, for R - 1 dof
            q = stats.chi2.ppf(1.0 - 1e-3 / ratio.size, replicas - 1) / (replicas - 1)
            if np.max(ratio) > mc_variance_factor * q:
                raise AssertionError(
                    f"Monte Carlo variance of the mean is {np.max(ratio):.1f} x P/N "
                    f"(allowed {mc_variance_factor:g} x {q:.2f})"
                )

    def smoother_newest_is_filter() -> None:
        est = build()
        est.reset(problem.prior)
        for k in range(len(problem.u)):
            g = est.step(problem.u[k], problem.y[k])
            _close(g.mean, kf_means[k + 1], EXACT_RTOL, f"newest mean at step {k + 1}")
            _close(g.cov, kf_covs[k + 1], EXACT_RTOL, f"newest covariance at step {k + 1}")

    def smoother_equals_rts() -> None:
        est = build(smoother_config)
        _run(est, problem)
        steps, traj = est.smoothed()  # type: ignore[attr-defined]
        rts_m, rts_P = rts_reference(problem)
        if list(steps) != list(range(len(problem.u) + 1)):
            raise AssertionError(f"smoothed window covers steps {list(steps)}, not 0..K")
        _close(traj.means, rts_m, 1e-8, "smoothed mean")
        _close(traj.covs, rts_P, 1e-8, "smoothed covariance")

    def missing_is_predict_only() -> None:
        a, b = build(), build()
        a.reset(problem.prior)
        b.reset(problem.prior)
        for k in range(3):
            a.step(problem.u[k], problem.y[k] if k != 1 else np.nan)
            b.predict(problem.u[k])
            if k != 1:
                b.update(problem.y[k])
            if k == 1 and a.last_step.updated:
                raise AssertionError("last_step.updated is True after a missing measurement")
            _same(a.estimate, b.estimate, f"step {k}")

    def step_equals_predict_update() -> None:
        a, b = build(), build()
        a.reset(problem.prior)
        b.reset(problem.prior)
        for k in range(6):
            ga = a.step(problem.u[k], problem.y[k])
            b.predict(problem.u[k])
            b.update(problem.y[k])
            _same(ga, b.estimate, f"step {k}")
            ia, ib = a.last_step, b.last_step
            for field in ("updated", "nis", "ess", "resampled", "repairs"):
                va, vb = getattr(ia, field), getattr(ib, field)
                if not (va == vb or (va != va and vb != vb)):  # NaN equals NaN here
                    raise AssertionError(f"last_step.{field} at step {k}: {va} vs {vb}")

    def reset_reruns_identically() -> None:
        est = build()
        m1, c1 = _run(est, problem)
        m2, c2 = _run(est, problem)
        if not (np.array_equal(m1, m2) and np.array_equal(c1, c2)):
            raise AssertionError("a rerun after reset differs from the first run")

    def same_seed_same_output() -> None:
        m1, c1 = _run(build(), problem)
        m2, c2 = _run(build(), problem)
        if not (np.array_equal(m1, m2) and np.array_equal(c1, c2)):
            raise AssertionError("two estimators built with the same seed disagree")

    def covariances_symmetric_psd() -> None:
        _, covs = _run(build(), problem)
        if not np.array_equal(covs, np.swapaxes(covs, 1, 2)):
            raise AssertionError("a covariance is not exactly symmetric")
        lam = np.linalg.eigvalsh(covs)
        tr = np.trace(covs, axis1=1, axis2=2)
        if np.any(lam[:, 0] < -PSD_RTOL * tr):  # what psd_repair tolerates
            raise AssertionError(f"a covariance is not PSD (eigenvalue {lam[:, 0].min():.3g})")

    def inputs_not_mutated() -> None:
        u, y = problem.u.copy(), problem.y.copy()
        prior = problem.prior
        pm, pc = prior.mean.copy(), prior.cov.copy()
        mats = [problem.dynamics.A.copy(), problem.dynamics.Q.copy(), problem.measurement.R.copy()]
        est = build()
        est.reset(prior)
        uu, yy = u.copy(), y.copy()
        est.run(uu, yy)
        for k in range(3):
            uk, yk = np.array([u[k]]), y[k].copy()
            est.step(uk, yk)
            if uk[0] != u[k] or not np.array_equal(yk, y[k], equal_nan=True):
                raise AssertionError("step() changed its input arrays")
        if not (np.array_equal(uu, u) and np.array_equal(yy, y, equal_nan=True)):
            raise AssertionError("run() changed its input arrays")
        if not (np.array_equal(prior.mean, pm) and np.array_equal(prior.cov, pc)):
            raise AssertionError("the prior was changed")
        d, m = problem.dynamics, problem.measurement
        for a, b in zip(mats, [d.A, d.Q, m.R], strict=True):
            if not np.array_equal(a, b):
                raise AssertionError("a model matrix was changed")
        g = est.estimate
        if g.mean.flags.writeable or g.cov.flags.writeable:
            raise AssertionError("the estimate's arrays are writeable")
        before = g.mean.copy()
        est.step(u[3], y[3])
        if not np.array_equal(g.mean, before):
            raise AssertionError("a returned estimate changed after a later step")

    def diagnostics_and_errors() -> None:
        est = build()
        try:
            est.predict(1.0)
        except EstimatorError:
            pass
        else:
            raise AssertionError("predict before reset did not raise EstimatorError")
        est.reset(problem.prior)
        for bad_call in (
            lambda: est.predict(np.nan),
            lambda: est.update(np.array([1.0, 2.0])),
            lambda: est.reset(Gaussian([0.0], [[1.0]])),
        ):
            try:
                bad_call()
            except EstimatorError:
                pass
            else:
                raise AssertionError("a malformed input did not raise EstimatorError")
        est.reset(problem.prior)
        est.step(problem.u[0], problem.y[0])
        info = est.last_step
        if uses_y and not info.updated:
            raise AssertionError("last_step.updated is False after a measurement")
        if info.innovation is None or np.shape(info.innovation) != (1,):
            raise AssertionError("last_step.innovation missing or of the wrong shape")
        if info.innovation_cov is None or np.shape(info.innovation_cov) != (1, 1):
            raise AssertionError("last_step.innovation_cov missing or of the wrong shape")
        if not (np.isfinite(info.nis) and info.nis >= 0.0):
            raise AssertionError(f"last_step.nis is {info.nis}")
        if exact and kind != "smoother":
            # exact Gaussian filters: the innovation statistics are the KF's
            _, _, pm, pc = kalman_reference(problem, use_measurements=uses_y)
            H, R = problem.measurement.H, problem.measurement.R
            e = problem.y[0] - H @ pm[0]
            S = H @ pc[0] @ H.T + R
            _close(info.innovation, e, EXACT_RTOL, "innovation")
            _close(info.innovation_cov, S, EXACT_RTOL, "innovation covariance")

    def nees_inside_chi2_band() -> None:
        # NEES_r = e^T P^-1 e at a fixed step over independent runs is chi2(n) for an
        # exact filter, so the sum over R runs is chi2(R n); two such steps are tested,
        # each with a two-sided 99.9 % band. With R n = 200 the band is about
        # [141, 272]: a covariance 1.5x too large (sum near 133) or too small (300)
        # fails.
        steps = 10
        n = problem.dynamics.dim
        picks = (steps // 2, steps)
        totals = np.zeros(len(picks))
        for r, s in enumerate(nees_seq.spawn(nees_runs)):
            prob = linear_problem(np.random.default_rng(s), steps=steps, missing=(3,))
            est = factory(prob.dynamics, prob.measurement, config, np.random.default_rng(r))
            est.reset(prob.prior)
            traj = est.run(prob.u, prob.y)
            for j, k in enumerate(picks):
                e = prob.x[k] - traj.means[k]
                totals[j] += float(e @ np.linalg.solve(traj.covs[k], e))
        lo = stats.chi2.ppf(5e-4, nees_runs * n)
        hi = stats.chi2.ppf(1.0 - 5e-4, nees_runs * n)
        for j, k in enumerate(picks):
            if not lo <= totals[j] <= hi:
                raise AssertionError(
                    f"summed NEES at step {k} over {nees_runs} runs is {totals[j]:.1f}, "
                    f"outside the chi2({nees_runs * n}) 99.9 % band [{lo:.1f}, {hi:.1f}]"
                )

    fns: list[Callable[[], None]] = [linear_reduction]
    if kind == "smoother":
        fns = [smoother_newest_is_filter]
        if smoother_config is not None:
            fns.append(smoother_equals_rts)
    fns += [
        missing_is_predict_only,
        step_equals_predict_update,
        reset_reruns_identically,
        same_seed_same_output,
        covariances_symmetric_psd,
        inputs_not_mutated,
        diagnostics_and_errors,
        nees_inside_chi2_band,
    ]
    return [Check(f"{label}-{fn.__name__}", fn) for fn in fns]


def _same(a: Gaussian, b: Gaussian, where: str) -> None:
    if not (np.array_equal(a.mean, b.mean) and np.array_equal(a.cov, b.cov)):
        raise AssertionError(f"estimates differ at {where}: {a.mean} vs {b.mean}")
