"""Named state layouts: which states a model has, in which groups, at which index.

A model declares its states in groups, in state order::

    state_groups = {"physical": ("T_C", "CEM_min"), "latent": ("z_1", "z_2"), "parameters": ()}

and every consumer (process-noise tuning, priors, recording, stop rules, metrics)
reads the states it needs by name through a :class:`StateLayout`, so a model
with more states (parameters estimated jointly, say) needs no edit elsewhere.
A model without ``state_groups`` has one group, ``physical``, holding all its
``state_names``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimators.errors import EstimatorConfigError

__all__ = ["LATENT", "PARAMETERS", "PHYSICAL", "StateLayout"]

#: States with a physical meaning and units in their names (``T_C``, ``CEM_min``).
PHYSICAL = "physical"
#: A learned model's hidden states (dimensionless, zero at rest).
LATENT = "latent"
#: Uncertain model parameters carried as states (constant between steps).
PARAMETERS = "parameters"


@dataclass(frozen=True, slots=True)
class StateLayout:
    """The states of a model, by group and name, in state order.

    Parameters
    ----------
    groups
        ``(group, names)`` pairs in state order; a group may be empty.

    Examples
    --------
    >>> layout = StateLayout.from_groups({"physical": ("T_C", "CEM_min"), "latent": ("z_1",)})
    >>> layout.index("CEM_min"), layout.slice("latent"), layout.dim
    (1, slice(2, 3, None), 3)
    """

    groups: tuple[tuple[str, tuple[str, ...]], ...]

    def __post_init__(self) -> None:
        seen_groups: set[str] = set()
        seen: set[str] = set()
        for group, names in self.groups:
            if not isinstance(group, str) or not group or group in seen_groups:
                raise EstimatorConfigError(f"state groups need distinct names, got {group!r}")
            seen_groups.add(group)
            for name in names:
                if not isinstance(name, str) or not name or name in seen:
                    raise EstimatorConfigError(f"states need distinct names, got {name!r}")
                seen.add(name)

    @classmethod
    def from_groups(cls, groups: Mapping[str, Sequence[str]]) -> StateLayout:
        """A layout from a mapping of group name to state names (in state order)."""
        return cls(tuple((g, tuple(names)) for g, names in groups.items()))

    @classmethod
    def of(cls, dynamics: Any) -> StateLayout:
        """The layout a model declares (``state_groups``), else one physical group."""
        groups = getattr(dynamics, "state_groups", None)
        if groups is None:
            return cls(((PHYSICAL, tuple(dynamics.state_names)),))
        layout = cls.from_groups(groups)
        if layout.names != tuple(dynamics.state_names):
            raise EstimatorConfigError(
                f"state_groups {layout.names} disagree with state_names "
                f"{tuple(dynamics.state_names)}"
            )
        return layout

    def with_parameters(self, names: Sequence[str]) -> StateLayout:
        """This layout with the states ``names`` appended to its (last) ``parameters`` group."""
        groups = [(g, tuple(n)) for g, n in self.groups]
        if groups and groups[-1][0] == PARAMETERS:
            groups[-1] = (PARAMETERS, groups[-1][1] + tuple(names))
        elif PARAMETERS in dict(groups):
            raise EstimatorConfigError(
                "the parameters group is not last: appended states would not be in it"
            )
        else:
            groups.append((PARAMETERS, tuple(names)))
        return StateLayout(tuple(groups))

    @property
    def names(self) -> tuple[str, ...]:
        """Every state's name, in state order."""
        return tuple(name for _, names in self.groups for name in names)

    @property
    def dim(self) -> int:
        """Number of states."""
        return sum(len(names) for _, names in self.groups)

    def index(self, name: str) -> int:
        """Index of the state ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise EstimatorConfigError(
                f"no state named {name!r}; states: {', '.join(self.names)}"
            ) from None

    def indices(self, names: Sequence[str]) -> tuple[int, ...]:
        """Indices of several states, in the order given."""
        return tuple(self.index(n) for n in names)

    def group(self, group: str) -> tuple[str, ...]:
        """Names of the states in ``group`` (empty for a group the model lacks)."""
        return next((names for g, names in self.groups if g == group), ())

    def slice(self, group: str) -> slice:
        """Where ``group``'s states lie (an empty slice for a group the model lacks)."""
        start = 0
        for g, names in self.groups:
            if g == group:
                return slice(start, start + len(names))
            start += len(names)
        return slice(start, start)

    def group_of(self, name: str) -> str:
        """The group holding the state ``name``."""
        for g, names in self.groups:
            if name in names:
                return g
        raise EstimatorConfigError(f"no state named {name!r}; states: {', '.join(self.names)}")

    def per_group(self, values: Mapping[str, float], default: float = 0.0) -> np.ndarray:
        """A vector with ``values[group]`` at each state of that group, ``default`` elsewhere.

        A standard group the model lacks (``parameters``, say) sets nothing.
        """
        unknown = set(values) - {g for g, _ in self.groups} - {PHYSICAL, LATENT, PARAMETERS}
        if unknown:
            raise EstimatorConfigError(
                f"unknown state group {sorted(unknown)[0]!r}; groups: "
                f"{', '.join(g for g, _ in self.groups)}"
            )
        out = np.full(self.dim, float(default))
        for group, value in values.items():
            out[self.slice(group)] = value
        return out
