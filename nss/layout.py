"""The NSS's states by group and name, and where each group lies.

A model declares its states in groups, in state order, as plain data::

    {"physical": ("T_C", "CEM_min"), "latent": ("z1", "z2"), "parameters": ("d_alpha", "d_R")}

(``state_groups`` of :class:`nss.architecture.NSSArchitecture` and of
:class:`nss.dynamics.NSSDynamics`); the estimators' ``StateLayout.of`` reads it.
The group names are the estimators' (:mod:`estimators.layout`), written out here
because :mod:`nss` does not import :mod:`estimators`.

Inside :mod:`nss`, code that needs a group's position takes it from
:class:`StateSlices`, computed once (at construction, never per call).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

from plant.errors import ConfigError

__all__ = [
    "CEM",
    "D_ALPHA",
    "D_R",
    "GROUPS",
    "LATENT",
    "PARAMETERS",
    "PARAMETER_STATES",
    "PHYSICAL",
    "PHYSICAL_STATES",
    "StateSlices",
    "T",
    "check_parameters",
    "latent_names",
    "slices",
    "state_groups",
]

#: States with a physical meaning and units in their names.
PHYSICAL = "physical"
#: The learned model's hidden states (dimensionless, zero at rest).
LATENT = "latent"
#: Uncertain model parameters carried as states (constant under the map).
PARAMETERS = "parameters"
#: The groups, in state order.
GROUPS = (PHYSICAL, LATENT, PARAMETERS)

#: Name of the temperature at the target [C].
T = "T_C"
#: Name of the thermal dose at the target [min].
CEM = "CEM_min"
#: The physical states, in state order.
PHYSICAL_STATES = (T, CEM)

#: Relative error of the thermal diffusivity (the plant's ``Diffusivity`` error model).
D_ALPHA = "d_alpha"
#: Relative error of CEM43's ``R_high`` (the plant's ``DoseConstant`` error model).
D_R = "d_R"
#: The parameter states an NSS may carry, each with its own role in the map.
PARAMETER_STATES = (D_ALPHA, D_R)


def latent_names(n_latent: int) -> tuple[str, ...]:
    """Names of ``n_latent`` latent states: ``z1 .. zm``."""
    return tuple(f"z{i + 1}" for i in range(n_latent))


def check_parameters(parameters: Sequence[str]) -> tuple[str, ...]:
    """``parameters`` as a tuple: known parameter states (:data:`PARAMETER_STATES`), distinct."""
    names = tuple(parameters)
    for name in names:
        if name not in PARAMETER_STATES:
            raise ConfigError(
                f"unknown parameter state {name!r}; choose from {', '.join(PARAMETER_STATES)}"
            )
    if len(set(names)) != len(names):
        raise ConfigError(f"parameter states must be distinct, got {list(names)}")
    return names


def state_groups(n_latent: int, parameters: Sequence[str] = ()) -> dict[str, tuple[str, ...]]:
    """The groups of an NSS with ``n_latent`` latent states and ``parameters``, in state order.

    A fresh dict.
    """
    return {
        PHYSICAL: PHYSICAL_STATES,
        LATENT: latent_names(n_latent),
        PARAMETERS: check_parameters(parameters),
    }


@dataclass(frozen=True, slots=True)
class StateSlices:
    """Where the NSS's groups and physical states lie in its state vector.

    Attributes
    ----------
    T, CEM
        Indices of the temperature and of the dose.
    physical, latent, parameters
        Slices of the groups (empty for a group without states).
    dim
        Number of states.
    d_alpha, d_R
        Indices of the parameter states :data:`D_ALPHA` and :data:`D_R`, None for a
        model without them.
    """

    T: int
    CEM: int
    physical: slice
    latent: slice
    parameters: slice
    dim: int
    d_alpha: int | None = None
    d_R: int | None = None

    @classmethod
    def from_groups(cls, groups: Mapping[str, Sequence[str]]) -> StateSlices:
        """The slices of ``groups`` (group name to state names, in state order)."""
        unknown = set(groups) - set(GROUPS)
        if unknown:
            raise ConfigError(f"unknown state group {sorted(unknown)[0]!r}; groups: {GROUPS}")
        where: dict[str, slice] = {}
        names: list[str] = []
        for group, members in groups.items():
            where[group] = slice(len(names), len(names) + len(members))
            names.extend(members)
        if tuple(groups.get(PHYSICAL, ())) != PHYSICAL_STATES:
            raise ConfigError(f"the physical states must be {PHYSICAL_STATES}")
        end = slice(len(names), len(names))
        params = tuple(groups.get(PARAMETERS, ()))
        return cls(
            T=names.index(T),
            CEM=names.index(CEM),
            physical=where[PHYSICAL],
            latent=where.get(LATENT, end),
            parameters=where.get(PARAMETERS, end),
            dim=len(names),
            d_alpha=names.index(D_ALPHA) if D_ALPHA in params else None,
            d_R=names.index(D_R) if D_R in params else None,
        )


@lru_cache(maxsize=32)
def slices(n_latent: int, parameters: tuple[str, ...] = ()) -> StateSlices:
    """:class:`StateSlices` of an NSS with ``n_latent`` latent states and ``parameters``.

    Cached.
    """
    return StateSlices.from_groups(state_groups(n_latent, parameters))
