"""Gaussian beliefs and trajectories of them.

Both records are frozen and hold read-only float64 copies of their arrays, so an
estimate handed to a caller can never be changed behind the estimator's back (and
vice versa).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtri

from estimators.errors import EstimatorError
from estimators.interfaces import ArrayLike, FloatArray
from estimators.numeric import F64, TINY

try:  # the owner of an array a compiled kernel returned (numba internals: guarded)
    from numba.core.runtime.nrt import MemInfo as _NumbaMemInfo
except ImportError:  # pragma: no cover - then such arrays are copied, as any foreign buffer

    class _NumbaMemInfo:  # type: ignore[no-redef]
        """Stand-in that no array's base is an instance of."""


__all__ = ["Gaussian", "Trajectory"]

_SYM_RTOL = 1e-8


def _frozen(a: ArrayLike, name: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64, copy=True)
    if not np.all(np.isfinite(arr)):
        raise EstimatorError(f"{name} contains NaN or inf")
    arr.setflags(write=False)
    return arr


def _readonly(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class Gaussian:
    """A multivariate normal belief ``N(mean, cov)``.

    Parameters
    ----------
    mean : array_like, shape (n,)
        Mean vector.
    cov : array_like, shape (n, n)
        Covariance, symmetric positive semi-definite (symmetry to a relative 1e-8
        is checked; the stored matrix is symmetrised exactly).

    Notes
    -----
    Both arrays are float64 copies with the write flag cleared.

    Examples
    --------
    >>> g = Gaussian([37.0, 0.0], [[1.0, 0.0], [0.0, 0.01]])
    >>> g.std
    array([1. , 0.1])
    """

    mean: FloatArray
    cov: FloatArray

    def __post_init__(self) -> None:
        mean = _frozen(self.mean, "mean")
        cov = np.array(self.cov, dtype=np.float64, copy=True)
        if mean.ndim != 1:
            raise EstimatorError(f"mean must be 1-D, got shape {mean.shape}")
        n = mean.shape[0]
        if cov.shape != (n, n):
            raise EstimatorError(f"cov must have shape {(n, n)}, got {cov.shape}")
        if not np.all(np.isfinite(cov)):
            raise EstimatorError("cov contains NaN or inf")
        scale = float(np.max(np.abs(cov))) if cov.size else 0.0
        if np.max(np.abs(cov - cov.T), initial=0.0) > _SYM_RTOL * max(scale, TINY):
            raise EstimatorError("cov is not symmetric")
        if np.any(np.diag(cov) < 0.0):
            raise EstimatorError("cov has a negative variance")
        cov = 0.5 * (cov + cov.T)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", _readonly(cov))

    @classmethod
    def _trusted(cls, mean: FloatArray, cov: FloatArray) -> Gaussian:
        """Build without validation from arrays the caller owns (estimator internals)."""
        g = object.__new__(cls)
        object.__setattr__(g, "mean", _readonly(np.array(mean, dtype=np.float64)))
        object.__setattr__(g, "cov", _readonly(np.array(cov, dtype=np.float64)))
        return g

    @classmethod
    def handed_over(cls, mean: FloatArray, cov: FloatArray) -> Gaussian:
        """Build without validation or copies from float64 arrays handed over for good.

        For estimator internals on the per-step path: the caller must not write to
        ``mean`` or ``cov`` afterwards (their write flags are cleared, so an attempt
        raises). Arrays that are views of another array, or not float64, are copied
        so the result cannot change behind the caller's back; an array returned by a
        compiled kernel owns its buffer through numba's ``MemInfo`` and is not copied.
        """
        b = mean.base
        if (b is not None and type(b) is not _NumbaMemInfo) or mean.dtype != F64:
            mean = np.array(mean, dtype=np.float64)
        b = cov.base
        if (b is not None and type(b) is not _NumbaMemInfo) or cov.dtype != F64:
            cov = np.array(cov, dtype=np.float64)
        mean.setflags(write=False)
        cov.setflags(write=False)
        g = object.__new__(cls)
        _set = object.__setattr__
        _set(g, "mean", mean)
        _set(g, "cov", cov)
        return g

    @property
    def dim(self) -> int:
        """Dimension ``n``."""
        return int(self.mean.shape[0])

    @property
    def std(self) -> FloatArray:
        """Marginal standard deviations, shape (n,)."""
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    def interval(self, p: float = 0.95) -> tuple[FloatArray, FloatArray]:
        """Central marginal interval holding probability ``p`` per component.

        Parameters
        ----------
        p : float
            Coverage in (0, 1).

        Returns
        -------
        lo, hi : ndarray, shape (n,)
            ``mean -/+ z std`` with ``z = Phi^-1((1 + p) / 2)``.
        """
        if not 0.0 < p < 1.0:
            raise EstimatorError(f"interval probability must be in (0, 1), got {p}")
        z = float(ndtri(0.5 + 0.5 * p))
        s = self.std
        return self.mean - z * s, self.mean + z * s

    def logpdf(self, x: ArrayLike) -> FloatArray | float:
        """Log density at ``x`` of shape ``(..., n)``; returns shape ``(...)``.

        Uses a Cholesky factor of ``cov``; raises for a singular covariance.
        """
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape[-1:] != (self.dim,):
            raise EstimatorError(f"x must have trailing dimension {self.dim}, got {xa.shape}")
        try:
            L = np.linalg.cholesky(self.cov)
        except np.linalg.LinAlgError:
            raise EstimatorError("logpdf needs a positive-definite covariance") from None
        d = (xa - self.mean)[..., None]
        z = np.linalg.solve(np.broadcast_to(L, (*d.shape[:-2], *L.shape)), d)[..., 0]
        maha = np.sum(z * z, axis=-1)
        logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
        out = -0.5 * (maha + logdet + self.dim * math.log(2.0 * math.pi))
        return float(out) if np.ndim(out) == 0 else out

    def marginal(self, index: int | slice | list[int] | tuple[int, ...]) -> Gaussian:
        """Marginal over the selected components (an int gives a 1-D Gaussian)."""
        idx = np.atleast_1d(np.arange(self.dim)[index])
        return Gaussian(self.mean[idx], self.cov[np.ix_(idx, idx)])


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A sequence of Gaussian estimates ``x[0..K-1]`` with optional diagnostics.

    Parameters
    ----------
    means : array_like, shape (K, n)
    covs : array_like, shape (K, n, n)
    state_names : tuple of str
        Length ``n``, units in the names.
    nis : array_like, shape (K,), optional
        Normalised innovation squared of the update that produced each entry
        (NaN where there was none, e.g. the prior or a missing measurement).
    ess : array_like, shape (K,), optional
        Effective sample size after each step (particle filters; NaN otherwise).
    repairs : array_like of int, shape (K,), optional
        Covariance repairs made during each step.
    """

    means: FloatArray
    covs: FloatArray
    state_names: tuple[str, ...]
    nis: FloatArray | None = None
    ess: FloatArray | None = None
    repairs: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        means = _frozen(self.means, "means")
        covs = _frozen(self.covs, "covs")
        if means.ndim != 2:
            raise EstimatorError(f"means must have shape (K, n), got {means.shape}")
        K, n = means.shape
        if covs.shape != (K, n, n):
            raise EstimatorError(f"covs must have shape {(K, n, n)}, got {covs.shape}")
        names = tuple(str(s) for s in self.state_names)
        if len(names) != n:
            raise EstimatorError(f"need {n} state names, got {len(names)}")
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "covs", covs)
        object.__setattr__(self, "state_names", names)
        for name in ("nis", "ess"):
            v = getattr(self, name)
            if v is not None:
                arr = _readonly(np.array(v, dtype=np.float64))
                if arr.shape != (K,):
                    raise EstimatorError(f"{name} must have shape {(K,)}, got {arr.shape}")
                object.__setattr__(self, name, arr)
        if self.repairs is not None:
            r = _readonly(np.array(self.repairs, dtype=np.int64))
            if r.shape != (K,):
                raise EstimatorError(f"repairs must have shape {(K,)}, got {r.shape}")
            object.__setattr__(self, "repairs", r)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def __getitem__(self, k: int) -> Gaussian:
        return Gaussian._trusted(self.means[k], self.covs[k])

    @property
    def stds(self) -> FloatArray:
        """Marginal standard deviations, shape (K, n)."""
        return np.sqrt(np.maximum(np.diagonal(self.covs, axis1=1, axis2=2), 0.0))
