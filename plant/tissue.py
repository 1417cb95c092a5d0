"""Tissue properties for the Pennes bioheat equation.

    rho c dT/dt = div(k grad T) - w_b c_b (T - T_b) + Q

The paper (Table I) drops perfusion and Q; both are kept here as options that
default to zero.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from plant.errors import ConfigError
from plant.validation import check_finite, check_relative_error

__all__ = ["BRAIN", "CONDUCTIVITY_RANGE_W_PER_M_C", "MAX_PERFUSION_KG_PER_M3_S", "TissueProperties"]


#: The largest blood perfusion a tissue takes (kg/m^3/s): above the renal cortex's (about
#: 70), far above the brain's.
MAX_PERFUSION_KG_PER_M3_S = 100.0

#: Conductivities a tissue may have (W/m/C): far around the soft tissues' 0.2-0.6.
CONDUCTIVITY_RANGE_W_PER_M_C = (1e-3, 100.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class TissueProperties:
    """Thermal properties of a homogeneous tissue.

    Parameters
    ----------
    k_W_per_m_C
        Thermal conductivity k (W/m/C).
    rho_kg_per_m3
        Density rho (kg/m^3).
    c_J_per_kg_C
        Specific heat capacity c (J/kg/C).
    T_blood_C
        Arterial blood temperature T_b (C); also the initial body temperature.
    perfusion_kg_per_m3_s
        Blood perfusion rate w_b (kg/m^3/s); 0 disables the Pennes term.
    c_blood_J_per_kg_C
        Specific heat capacity of blood c_b (J/kg/C).
    Q_W_per_m3
        Uniform volumetric heat source Q (W/m^3).
    """

    k_W_per_m_C: float
    rho_kg_per_m3: float
    c_J_per_kg_C: float
    T_blood_C: float = 37.0
    perfusion_kg_per_m3_s: float = 0.0
    c_blood_J_per_kg_C: float = 3617.0
    Q_W_per_m3: float = 0.0

    def __post_init__(self) -> None:
        for name in ("T_blood_C", "perfusion_kg_per_m3_s", "Q_W_per_m3"):
            check_finite(f"tissue {name}", getattr(self, name))
        for name in ("k_W_per_m_C", "rho_kg_per_m3", "c_J_per_kg_C", "c_blood_J_per_kg_C"):
            value = check_finite(f"tissue {name}", getattr(self, name))
            if not value > 0:
                raise ConfigError(f"tissue {name} must be positive, got {value}")
        if not 0 <= self.perfusion_kg_per_m3_s <= MAX_PERFUSION_KG_PER_M3_S:
            raise ConfigError(
                f"tissue perfusion_kg_per_m3_s must lie in [0, {MAX_PERFUSION_KG_PER_M3_S:g}], "
                f"got {self.perfusion_kg_per_m3_s:g}"
            )
        lo, hi = CONDUCTIVITY_RANGE_W_PER_M_C
        if not lo <= self.k_W_per_m_C <= hi:
            raise ConfigError(
                f"tissue k_W_per_m_C must lie in [{lo:g}, {hi:g}] W/m/C (soft tissues: "
                f"0.2-0.6), got {self.k_W_per_m_C:g}"
            )

    @property
    def alpha_m2_per_s(self) -> float:
        """Thermal diffusivity alpha = k / (rho c) (m^2/s)."""
        return self.k_W_per_m_C / (self.rho_kg_per_m3 * self.c_J_per_kg_C)

    @property
    def perfusion_rate_per_s(self) -> float:
        """Pennes relaxation rate w_b c_b / (rho c) (1/s)."""
        return (
            self.perfusion_kg_per_m3_s
            * self.c_blood_J_per_kg_C
            / (self.rho_kg_per_m3 * self.c_J_per_kg_C)
        )

    def with_errors(self, d_alpha: float = 0.0) -> TissueProperties:
        """Return a copy whose diffusivity is scaled by ``1 + d_alpha``.

        The conductivity carries the scale, so rho c (and with it the meaning of
        perfusion and Q) stays the same. This is how modelling errors reach the
        plant: as a new instance, never by mutation.
        """
        check_relative_error("d_alpha", d_alpha)
        return dataclasses.replace(self, k_W_per_m_C=self.k_W_per_m_C * (1.0 + d_alpha))


#: Human brain, the paper's Table I (k, rho, c from its reference [34]).
BRAIN = TissueProperties(k_W_per_m_C=0.51, rho_kg_per_m3=1046.0, c_J_per_kg_C=3630.0)
