"""The per-step fast paths give exactly what the general code gives."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints

from estimators import Gaussian, StepInfo
from estimators.base import step_info
from estimators.kalman import _T, chol_solve, joseph_update, symmetrize
from estimators.particle import _batched_chol, _noise
from estimators.ukf import UKFConfig, UnscentedKalmanFilter, _sqrt_psd
from tests.estimators.conftest import DoseToy, RelativeCem


def _spd(rng, n, batch=()):
    A = rng.normal(size=(*batch, n, n))
    return A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(n)


def test_owned_gaussian_is_read_only_and_copies_views():
    mean, cov = np.array([1.0, 2.0]), np.eye(2)
    g = Gaussian.handed_over(mean, cov)
    assert g.mean is mean and g.cov is cov
    assert not mean.flags.writeable and not cov.flags.writeable
    base = np.zeros((2, 2))
    view = Gaussian.handed_over(base[0], base)
    assert view.mean.base is None
    base_w = np.zeros((3, 2))
    Gaussian.handed_over(base_w[1], np.eye(2))
    assert base_w.flags.writeable  # the view was copied, its base left alone


def test_step_info_fast_constructor_equals_dataclass():
    e, S = np.ones(1), np.ones((1, 1))
    kw = dict(updated=True, innovation=e, innovation_cov=S, nis=2.0, ess=0.5, resampled=True)
    fast, slow = step_info(**kw, repairs=3), StepInfo(**kw, repairs=3)
    assert fast == slow and type(fast) is StepInfo
    for name, value in {**kw, "repairs": 3}.items():
        assert getattr(fast, name) is value  # each slot set by its own name
    with pytest.raises(AttributeError):
        fast.nis = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        step_info(True)  # type: ignore[misc]  # keyword only
    with pytest.raises(TypeError):
        StepInfo(True)  # type: ignore[misc]  # keyword only


def test_step_info_fast_constructor_has_the_dataclass_fields_and_defaults():
    params = inspect.signature(step_info).parameters
    fields = dataclasses.fields(StepInfo)
    assert list(params) == [f.name for f in fields]
    for f in fields:
        assert params[f.name].kind is inspect.Parameter.KEYWORD_ONLY
        d = params[f.name].default
        assert d is f.default or (d != d and f.default != f.default), f.name
    empty = step_info()
    for f in fields:  # every slot set, to the dataclass default
        v = getattr(empty, f.name)
        assert v is f.default or (v != v and f.default != f.default), f.name


@pytest.mark.parametrize("batch", [(), (6,)])
def test_scalar_conditioning_equals_general_formulas_bitwise(rng, batch):
    from estimators.kalman import condition_on

    n = 4
    x, P = rng.normal(size=(*batch, n)), _spd(rng, n, batch)
    H, R = rng.normal(size=(*batch, 1, n)), 0.3 + rng.random(size=(*batch, 1, 1))
    y = rng.normal(size=(*batch, 1))
    y_pred = (H @ x[..., None])[..., 0]
    res = condition_on(x, P, y, y_pred, H, R)
    # the general (p x p) path, written out
    HP = H @ P
    S = symmetrize(HP @ _T(H) + R)
    K = _T(chol_solve(S, HP))
    e = y - y_pred
    np.testing.assert_array_equal(res.x, x + (K @ e[..., :, None])[..., 0])
    np.testing.assert_array_equal(res.P, joseph_update(P, K, H, R))
    np.testing.assert_array_equal(res.S, S)
    nis = (e[..., None, :] @ chol_solve(S, e[..., :, None]))[..., 0, 0]
    np.testing.assert_array_equal(res.nis, nis)


def test_diagonal_process_noise_draws_equal_cholesky_draws(rng):
    N, n = 50, 4
    d = rng.random((N, n)) + 1e-3
    Q = np.zeros((N, n, n))
    Q[:, np.arange(n), np.arange(n)] = d
    z = rng.standard_normal((N, n))
    L, single = _batched_chol(Q)
    assert not single
    np.testing.assert_array_equal(_noise(Q, z), (L @ z[..., None])[..., 0])
    full = _spd(rng, n, (N,))  # not diagonal: the general route
    L, _ = _batched_chol(full)
    np.testing.assert_array_equal(_noise(full, z), (L @ z[..., None])[..., 0])
    # one non-diagonal matrix, the last, sends the whole batch the general way
    last = Q.copy()
    last[-1] = full[-1]
    L, _ = _batched_chol(last)
    np.testing.assert_array_equal(_noise(last, z), (L @ z[..., None])[..., 0])
    zero = Q.copy()
    zero[-1, 2, 2] = 0.0  # a zero variance: PSD, not PD; Cholesky's repair decides
    L, _ = _batched_chol(zero)
    np.testing.assert_allclose(_noise(zero, z), (L @ z[..., None])[..., 0], rtol=1e-12)


def test_ukf_sigma_points_and_root_equal_filterpy_and_scipy(rng):
    n = 3
    P, x = _spd(rng, n), rng.normal(size=n)
    np.testing.assert_array_equal(
        _sqrt_psd(P), scipy.linalg.cholesky(P, lower=False, check_finite=False)
    )
    ukf = UnscentedKalmanFilter(DoseToy(), RelativeCem(), UKFConfig(alpha=0.7, kappa=1.0))
    kf = ukf._kf
    ref = MerweScaledSigmaPoints(2, alpha=0.7, beta=2.0, kappa=1.0, sqrt_method=_sqrt_psd)
    P2, x2 = P[:2, :2], x[:2]
    np.testing.assert_array_equal(kf._sigma_points(x2, P2), ref.sigma_points(x2, P2))
