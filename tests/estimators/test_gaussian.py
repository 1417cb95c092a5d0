"""Gaussian and Trajectory records against scipy, and their immutability."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats

from estimators import EstimatorError, Gaussian, Trajectory


@st.composite
def gaussians(draw):
    n = draw(st.integers(1, 4))
    A = draw(arrays(np.float64, (n, n), elements=st.floats(-2, 2)))
    mean = draw(arrays(np.float64, (n,), elements=st.floats(-50, 50)))
    return Gaussian(mean, A @ A.T + 0.1 * np.eye(n))


@settings(max_examples=40, deadline=None)
@given(gaussians(), st.floats(0.05, 0.995))
def test_interval_matches_scipy_norm(g, p):
    lo, hi = g.interval(p)
    ref_lo, ref_hi = stats.norm.interval(p, loc=g.mean, scale=np.sqrt(np.diag(g.cov)))
    np.testing.assert_allclose(lo, ref_lo, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(hi, ref_hi, rtol=1e-12, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(gaussians())
def test_logpdf_matches_scipy(g):
    x = np.stack([g.mean + 0.3, g.mean - 1.0, g.mean])
    ref = stats.multivariate_normal(g.mean, g.cov).logpdf(x)
    np.testing.assert_allclose(g.logpdf(x), ref, rtol=1e-10)
    assert g.logpdf(x[0]) == pytest.approx(float(ref[0]), rel=1e-10)


def test_std_marginal_and_readonly_copies():
    mean = np.array([37.0, 1.0])
    cov = np.array([[4.0, 0.3], [0.3, 0.25]])
    g = Gaussian(mean, cov)
    mean[0] = 0.0
    cov[0, 0] = 9.0
    assert g.mean[0] == 37.0 and g.cov[0, 0] == 4.0  # copies
    np.testing.assert_array_equal(g.std, [2.0, 0.5])
    with pytest.raises(ValueError):
        g.mean[0] = 1.0
    with pytest.raises(ValueError):
        g.cov[1, 1] = 1.0
    with pytest.raises(AttributeError):
        g.mean = np.zeros(2)  # type: ignore[misc]
    m = g.marginal(1)
    assert m.dim == 1 and m.mean[0] == 1.0 and m.cov[0, 0] == 0.25
    assert g.mean.dtype == np.float64


@pytest.mark.parametrize(
    ("mean", "cov"),
    [
        ([0.0, 1.0], [[1.0]]),  # wrong shape
        ([[0.0]], [[1.0]]),  # mean not 1-D
        ([0.0], [[np.nan]]),
        ([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]]),  # not symmetric
        ([0.0], [[-1.0]]),
    ],
)
def test_invalid_gaussians_raise(mean, cov):
    with pytest.raises(EstimatorError):
        Gaussian(mean, cov)


def test_interval_rejects_bad_probability():
    with pytest.raises(EstimatorError):
        Gaussian([0.0], [[1.0]]).interval(1.0)


def test_trajectory_shapes_and_readonly():
    means = np.zeros((3, 2))
    covs = np.broadcast_to(np.eye(2), (3, 2, 2))
    tr = Trajectory(means, covs, ("a", "b"), nis=[np.nan, 1.0, 2.0])
    assert len(tr) == 3 and tr[1].dim == 2
    np.testing.assert_array_equal(tr.stds, np.ones((3, 2)))
    assert not tr.means.flags.writeable and not tr.nis.flags.writeable
    with pytest.raises(EstimatorError):
        Trajectory(means, covs, ("a",))
    with pytest.raises(EstimatorError):
        Trajectory(means, covs[:2], ("a", "b"))
