"""The install-time warm-up runs every built-in estimator on the shipped model."""

from __future__ import annotations

from studies.warmup import warm_up


def test_warm_up_runs() -> None:
    assert warm_up() > 0.0
