"""Shared fixtures and test settings."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

#: How long a test waits for a subprocess, a thread or a file before calling it hung. A
#: bound for a stuck process, never a timing assumption: generous enough for a machine
#: whose cores are busy with other work (a 300 s bound was once exceeded there).
HANG_TIMEOUT_S = 3600.0

# Property tests draw the same examples on every run and machine: no unseeded randomness.
settings.register_profile("necrotherm", derandomize=True, deadline=None)
settings.load_profile("necrotherm")


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, fresh for each test."""
    return np.random.default_rng(20261213)
