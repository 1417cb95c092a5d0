"""The truth: FEM bioheat plant, thermal dose, necrosis sensors, protocols and datasets.

``plant`` imports nothing from the rest of the project.
"""

from plant.bioheat import (
    BioheatOperator,
    BioheatStepper,
    Boundaries,
    ResponseStepper,
    TimeScheme,
    simulate,
    simulate_superposition,
    step_response,
)
from plant.dataset import (
    Dataset,
    PlantConfig,
    load_dataset,
    make_extended_dataset,
    make_paper_dataset,
    save_dataset,
    simulate_at_depth,
)
from plant.dose import (
    ABLATION_THRESHOLD_MIN,
    CemParameters,
    ablated,
    arrhenius_damage,
    cem43_increment,
    cumulative_cem43,
)
from plant.errors import ConfigError, DataError, NecrothermError
from plant.geometry import Domain
from plant.protocols import parse as parse_protocol
from plant.sensors import CemMeasurement, CemSensor
from plant.tissue import BRAIN, TissueProperties

__all__ = [
    "ABLATION_THRESHOLD_MIN",
    "BRAIN",
    "BioheatOperator",
    "BioheatStepper",
    "Boundaries",
    "CemMeasurement",
    "CemParameters",
    "CemSensor",
    "ConfigError",
    "DataError",
    "Dataset",
    "Domain",
    "NecrothermError",
    "PlantConfig",
    "ResponseStepper",
    "TimeScheme",
    "TissueProperties",
    "ablated",
    "arrhenius_damage",
    "cem43_increment",
    "cumulative_cem43",
    "load_dataset",
    "make_extended_dataset",
    "make_paper_dataset",
    "parse_protocol",
    "save_dataset",
    "simulate",
    "simulate_at_depth",
    "simulate_superposition",
    "step_response",
]
