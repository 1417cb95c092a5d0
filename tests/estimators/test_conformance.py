"""The conformance suite (estimators.testing) for every registered estimator."""

from __future__ import annotations

from functools import partial

import pytest

from estimators import registry
from estimators.testing import check_estimator

BUILTINS = ("openloop", "ekf", "ukf", "pf", "fls", "mm")


def _checks():
    out = []
    for name in BUILTINS:
        reg = registry.get(name)
        for check in check_estimator(partial(registry.create, name), **reg.conformance):
            out.append(pytest.param(check, id=check.__name__))
    return out


@pytest.mark.parametrize("check", _checks())
def test_builtin_conformance(check):
    check()


def test_builtins_are_registered():
    assert set(BUILTINS) <= set(registry.available())
