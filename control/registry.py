"""Controllers by name: built-ins and plug-ins of the entry-point group ``necrotherm.controllers``.

A plug-in is one file holding a factory ``factory(context, params) -> Controller``,
its frozen parameter dataclass and a :class:`plant.registry.Registration`, plus an
entry point::

    [project.entry-points."necrotherm.controllers"]
    hold = "my_package.hold:REGISTRATION"

``traits={"needs_estimator": False}`` marks a controller that runs without an
estimator (it is given the true plant instead, as the oracle is); with
``"needs_family": True`` too it is given the plant family instead of the truth
(``ControlContext.family``, as the ``bayes`` stop is), and ``"own_belief": True``
marks one whose row shows the belief it holds (``belief_series()``) instead of the truth.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from control import oracle
from control.governor import GOVERNOR as GOVERNOR_NAME
from control.governor import GovernorParams, OracleGovernor
from control.interfaces import ControlContext, Controller
from control.mpc import MPCController, MPCParams
from control.oracle import OracleParams, OracleStop
from control.playback import PlaybackParams, ProtocolPlayback
from control.stop import (
    NecrosisStop,
    PaperParams,
    PaperStop,
    PredictiveParams,
    PredictiveStop,
    SafetyStop,
    StopParams,
)
from plant.errors import ConfigError
from plant.registry import Registration, Registry

__all__ = [
    "CONTROLLERS",
    "ENTRY_POINT_GROUP",
    "has_own_belief",
    "make_controller",
    "needs_estimator",
    "needs_family",
    "only_stops",
]

ENTRY_POINT_GROUP = "necrotherm.controllers"

PROTOCOL = Registration(
    "protocol", ProtocolPlayback, PlaybackParams, "plays the condition's protocol (open loop)"
)
PAPER = Registration(
    "paper", PaperStop, PaperParams, "stop when the estimate reaches T_limit - buffer (eq. 6)"
)
PREDICTIVE = Registration(
    "predictive",
    PredictiveStop,
    PredictiveParams,
    "stop when the forecast peak after a stop (mean + z sd) reaches T_limit - margin",
)
NECROSIS = Registration(
    "necrosis", NecrosisStop, StopParams, "stop when the measured dose reaches the target"
)
MPC = Registration(
    "mpc",
    MPCController,
    MPCParams,
    "model-predictive control: the most dose with predicted T + z sd under the limit, coast too",
)
ORACLE = Registration(
    oracle.ORACLE,
    OracleStop,
    OracleParams,
    "stop on the true plant's forecast peak (the bound; needs no estimator)",
    {"needs_estimator": False},
)

GOVERNOR = Registration(
    GOVERNOR_NAME,
    OracleGovernor,
    GovernorParams,
    "each step the largest input whose switch-off keeps the true peak safe (the control bound)",
    {"needs_estimator": False},
)

#: Every controller by name.
CONTROLLERS = Registry(
    ENTRY_POINT_GROUP,
    "controller",
    {
        name: f"control.registry:{name.upper()}"
        for name in (
            "protocol",
            "paper",
            "predictive",
            "necrosis",
            "mpc",
            oracle.ORACLE,
            GOVERNOR_NAME,
        )
    }
    # The predictive rule on the exact posterior lives beside that posterior (studies.bayes).
    | {"bayes": "studies.bayes_stop:REGISTRATION"},
)


def needs_family(name: str) -> bool:
    """Whether the controller ``name`` is built from the plant family
    (``ControlContext.family``) instead of the truth or an estimator's belief."""
    return bool(CONTROLLERS.get(name).traits.get("needs_family", False))


def has_own_belief(name: str) -> bool:
    """Whether the controller ``name`` holds a belief of its own without an estimator
    (``belief_series()``, as the ``bayes`` stop does): its row shows that belief, not the
    truth. False for a name not registered here (a plug-in no longer installed)."""
    try:
        return bool(CONTROLLERS.get(name).traits.get("own_belief", False))
    except ConfigError:
        return False


def needs_estimator(name: str) -> bool:
    """Whether the controller ``name`` acts on an estimator's belief."""
    return bool(CONTROLLERS.get(name).traits.get("needs_estimator", True))


def only_stops(name: str) -> bool:
    """Whether the controller ``name`` only ever switches the device off (a stop rule).

    True for the :class:`~control.stop.SafetyStop` family (``paper``, ``predictive``,
    ``necrosis``, the ``oracle``), False for controllers that set the input (``mpc``,
    ``governor``, ``protocol``) and for plug-ins whose factory is not such a class.
    """
    factory = CONTROLLERS.get(name).factory
    return isinstance(factory, type) and issubclass(factory, SafetyStop)


def make_controller(
    name: str, context: ControlContext, settings: Mapping[str, Any] | None = None
) -> Controller:
    """A fresh controller ``name`` for one run, with validated ``settings``."""
    params = CONTROLLERS.params(name, settings)
    return CONTROLLERS.get(name).factory(context, params)  # type: ignore[no-any-return]
