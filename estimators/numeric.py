"""Numeric constants shared by the estimators (each defined once, here)."""

from __future__ import annotations

import numpy as np

__all__ = ["F64", "NAN", "PSD_RTOL", "TINY"]

#: Not a number: a diagnostic that does not apply (e.g. the NIS of a step without an update).
NAN = float("nan")

#: The dtype every estimator computes in.
F64 = np.dtype(np.float64)

#: A positive floor for scales that divide or set a tolerance (a zero trace, say).
TINY = 1e-300

#: Smallest eigenvalue, relative to the trace, below which a covariance is not PSD
#: (:func:`estimators.kalman.psd_repair` repairs it; the conformance suite rejects it).
PSD_RTOL = 1e-12
