"""Error model ``perfusion``: blood perfusion the learned model never saw.

The paper's tissue (Table I) has no Pennes term, and neither has any dataset the
models were trained on. Real tissue is perfused: blood at the body's temperature
carries heat away at ``w_b c_b (T - T_b)`` per volume. This error puts that term in
the truth plant only, so every estimator's model over-predicts the heating (brain
grey matter is about 8-10 kg/m3/s, white matter 3-4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from plant.dataset import PlantConfig
from plant.error_models import ErrorModel
from plant.errors import ConfigError
from plant.registry import Registration
from plant.tissue import MAX_PERFUSION_KG_PER_M3_S
from plant.validation import check_nonnegative

__all__ = ["MAX_PERFUSION_KG_PER_M3_S", "PERFUSION", "Perfusion"]


@dataclass(frozen=True, slots=True)
class Perfusion(ErrorModel):
    """The plant's blood perfusion is ``perfusion_kg_per_m3_s`` (the model's: none).

    Parameters
    ----------
    perfusion_kg_per_m3_s
        Perfusion rate w_b of the truth (kg/m3/s), in [0, 100]; 0 is the paper's
        unperfused tissue.
    """

    perfusion_kg_per_m3_s: float = 0.0

    def __post_init__(self) -> None:
        w = check_nonnegative("perfusion_kg_per_m3_s", self.perfusion_kg_per_m3_s)
        if w > MAX_PERFUSION_KG_PER_M3_S:
            raise ConfigError(
                f"perfusion_kg_per_m3_s must be at most {MAX_PERFUSION_KG_PER_M3_S:g} "
                f"kg/m3/s (renal cortex is about 70), got {w:g}"
            )

    def plant(self, config: PlantConfig) -> PlantConfig:
        w = self.perfusion_kg_per_m3_s
        tissue = dataclasses.replace(config.tissue, perfusion_kg_per_m3_s=w)
        return dataclasses.replace(config, tissue=tissue)


def _itself(params: Perfusion) -> Perfusion:
    return params


PERFUSION = Registration(
    "perfusion",
    _itself,
    Perfusion,
    "blood perfusion in the plant only (Pennes term, kg/m3/s; the model has none)",
)
