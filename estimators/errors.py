"""Errors raised by the estimators package.

``estimators`` imports nothing from the rest of the project, so it defines its own
small hierarchy. Both classes derive from :class:`ValueError`, which lets callers
(the CLI, studies) map them to one-line messages.
"""

from __future__ import annotations

__all__ = ["EstimatorConfigError", "EstimatorError"]


class EstimatorError(ValueError):
    """An estimator was given an input of the wrong shape, value or order of calls."""


class EstimatorConfigError(EstimatorError):
    """An estimator name or configuration value is invalid."""
