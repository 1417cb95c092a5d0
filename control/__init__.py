"""Control: what decides the ablation input, and the loop that runs it.

``control`` sits between ``estimators`` and ``studies``: it may import ``plant``,
``nss`` and ``estimators`` (it uses ``plant`` and ``estimators``; a model-based
controller gets its model through :class:`ControlContext`) and is imported by
``studies``. A controller
(:class:`Controller`) decides each step's surface temperature from the
estimator's belief and the measurement; :func:`simulate` runs plant, sensor,
estimator and controller together, open and closed loop alike. Controllers are
built by name (:func:`make_controller`); plug-ins register in the entry-point
group ``necrotherm.controllers``.
"""

from __future__ import annotations

from control.forecast import PeakForecast, forecast_peak, paper_rule, predictive_rule
from control.interfaces import NO_STOP, OFF_C, ControlContext, Controller
from control.oracle import ORACLE, OracleStop
from control.playback import ProtocolPlayback
from control.registry import CONTROLLERS, ENTRY_POINT_GROUP, make_controller, needs_estimator
from control.simulation import RecordedPlant, SimulationRecord, simulate
from control.stop import NECROSIS, TEMPERATURE, NecrosisStop, PaperStop, PredictiveStop, SafetyStop

__all__ = [
    "CONTROLLERS",
    "ENTRY_POINT_GROUP",
    "NECROSIS",
    "NO_STOP",
    "OFF_C",
    "ORACLE",
    "TEMPERATURE",
    "ControlContext",
    "Controller",
    "NecrosisStop",
    "OracleStop",
    "PaperStop",
    "PeakForecast",
    "PredictiveStop",
    "ProtocolPlayback",
    "RecordedPlant",
    "SafetyStop",
    "SimulationRecord",
    "forecast_peak",
    "make_controller",
    "needs_estimator",
    "paper_rule",
    "predictive_rule",
    "simulate",
]
