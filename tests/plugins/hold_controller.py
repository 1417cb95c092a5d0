"""A third-party controller as a plug-in author would write it (used by test_plugins).

One file: the parameters, the controller and its registration. The test copies it
next to a ``*.dist-info`` whose ``entry_points.txt`` registers ``REGISTRATION`` in the
group ``necrotherm.controllers``, so it arrives through the real entry-point path.
"""

from __future__ import annotations

from dataclasses import dataclass

from control import NO_STOP, OFF_C, ControlContext
from plant.errors import ConfigError
from plant.registry import Registration


@dataclass(frozen=True, slots=True, kw_only=True)
class HoldParams:
    """Hold ``level_C`` until ``off_at_s``, then switch off."""

    level_C: float = 60.0
    off_at_s: float = 20.0

    def __post_init__(self) -> None:
        if not 37.0 <= self.level_C <= 70.0:
            raise ConfigError(f"level_C must lie in [37, 70] C, got {self.level_C}")


class Hold:
    """Holds a level, then switches off at a set time whatever the belief."""

    def __init__(self, context: ControlContext, params: HoldParams) -> None:
        self.params = params
        self.stop_reason = NO_STOP

    def act(self, t_s, belief, y) -> float:
        if t_s >= self.params.off_at_s:
            self.stop_reason = "timer"
        return OFF_C if self.stop_reason != NO_STOP else self.params.level_C


REGISTRATION = Registration("hold", Hold, HoldParams, "hold a level, then off at a set time")
