"""Protocol playback: the open-loop controller, which plays the condition's protocol."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.interfaces import NO_STOP, ControlContext
from estimators import Gaussian
from plant.errors import ConfigError

__all__ = ["PlaybackParams", "ProtocolPlayback"]


@dataclass(frozen=True, slots=True)
class PlaybackParams:
    """Playback has no settings: the protocol is the condition's."""


class ProtocolPlayback:
    """Plays the planned inputs whatever the belief (open loop); never stops."""

    def __init__(self, context: ControlContext, params: PlaybackParams | None = None) -> None:
        if context.plan_C is None:
            raise ConfigError("protocol playback needs a protocol (ControlContext.plan_C)")
        self.context = context
        self.stop_reason = NO_STOP

    def act(self, t_s: float, belief: Gaussian | None, y: np.ndarray) -> float:
        """The protocol's input at ``t_s``."""
        return float(self.context.plan_C[round(t_s / self.context.dt_s)])
