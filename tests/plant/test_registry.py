"""The plug-in registry on its own: built-ins on first use, in-process registrations."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from plant.errors import ConfigError
from plant.registry import Registration, Registry


@dataclass(frozen=True, slots=True)
class _Params:
    gain: float = 1.0

    def __post_init__(self) -> None:
        if self.gain <= 0:
            raise ConfigError(f"gain must be > 0, got {self.gain}")


THING = Registration("thing", lambda p: ("thing", p.gain), _Params, "a built-in thing")


def _registry() -> Registry:
    return Registry("necrotherm.test-things", "thing", {"thing": f"{__name__}:THING"})


def test_builtins_come_first_and_settings_are_checked() -> None:
    reg = _registry()
    assert reg.available() == {"thing": "a built-in thing"}
    assert reg.get("thing").factory(reg.params("thing", {"gain": 2.0})) == ("thing", 2.0)
    with pytest.raises(ConfigError, match=r"unknown setting 'gian'.*allowed: gain"):
        reg.params("thing", {"gian": 2.0})
    with pytest.raises(ConfigError, match="gain must be > 0"):
        reg.params("thing", {"gain": -1.0})
    with pytest.raises(ConfigError, match="unknown thing 'thin' \\(available: thing\\)"):
        reg.get("thin")


def test_in_process_registrations_survive_a_reload_of_the_entry_points() -> None:
    reg = _registry()
    other = Registration("other", lambda p: p, _Params, "registered here")
    reg.register(other)
    with pytest.raises(ConfigError, match="already registered"):
        reg.register(other)
    reg.register(other, replace=True)
    reg.reload_entry_points()
    assert reg.get("other") is other
    assert list(reg.available()) == ["thing", "other"]
