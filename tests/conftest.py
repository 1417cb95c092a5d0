"""Shared fixtures and test settings."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

# Property tests draw the same examples on every run and machine: no unseeded randomness.
settings.register_profile("necrotherm", derandomize=True, deadline=None)
settings.load_profile("necrotherm")


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, fresh for each test."""
    return np.random.default_rng(20261213)
