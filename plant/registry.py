"""A registry of named plug-ins: built-ins plus the entry points of one group.

The error models (``necrotherm.errors``) and the controllers
(``necrotherm.controllers``) are each one :class:`Registry`. A plug-in is one
file with a factory and its frozen parameter dataclass, plus an entry point::

    [project.entry-points."necrotherm.controllers"]
    hold = "my_package.hold:REGISTRATION"

where ``REGISTRATION`` is a :class:`Registration`. Entry points are read on
first use, so importing the project loads no plug-in.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

from plant.errors import ConfigError

__all__ = ["Registration", "Registry", "build_params"]


@dataclass(frozen=True, slots=True)
class Registration:
    """One named plug-in.

    Parameters
    ----------
    name
        Registry name (lower case, no spaces).
    factory
        Called with the registry's build arguments and the parameters.
    params_type
        Frozen dataclass of the parameters (its ``__post_init__`` validates them).
    summary
        One line for listings.
    traits
        What users of the registry need to know before building it (e.g. a
        controller's ``{"needs_estimator": False}``); empty for most.
    """

    name: str
    factory: Callable[..., Any]
    params_type: type
    summary: str
    traits: Mapping[str, Any] = field(default_factory=dict)


def build_params(params_type: type, settings: Mapping[str, Any], where: str) -> Any:
    """``params_type(**settings)``, with unknown keys and wrong types as one-line errors."""
    if not isinstance(settings, Mapping):
        raise ConfigError(f"{where} must be a table of settings")
    names = {f.name for f in dataclasses.fields(params_type)}
    unknown = sorted((k for k in settings if k not in names), key=repr)
    if unknown:
        raise ConfigError(
            f"unknown setting {unknown[0]!r} of {where}; allowed: {', '.join(sorted(names))}"
        )
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
    try:
        return params_type(**values)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


class Registry:
    """Named plug-ins of one kind: built-ins given as ``module:attribute``, then entry points.

    Parameters
    ----------
    group
        Entry-point group of the plug-ins.
    kind
        What the plug-ins are, for messages (``"controller"``).
    builtins
        Name -> ``"module:ATTRIBUTE"`` of a :class:`Registration`, imported on first use.
    """

    def __init__(self, group: str, kind: str, builtins: Mapping[str, str]) -> None:
        self.group = group
        self.kind = kind
        self._builtins = dict(builtins)
        self._registered: dict[str, Registration] = {}
        self._from_entry_points: set[str] = set()
        self._broken: dict[str, str] = {}
        self._entry_points_read = False

    def register(self, registration: Registration, *, replace: bool = False) -> None:
        """Register a plug-in in this process (packages normally use entry points)."""
        name = registration.name
        if not replace and (name in self._builtins or name in self._registered):
            raise ConfigError(f"{self.kind} {name!r} is already registered")
        self._registered[name] = registration

    def reload_entry_points(self) -> None:
        """Forget what was read from entry points; read them again on next use."""
        for name in self._from_entry_points:
            self._registered.pop(name, None)
        self._from_entry_points.clear()
        self._broken.clear()
        self._entry_points_read = False

    def _read_entry_points(self) -> None:
        if self._entry_points_read:
            return
        self._entry_points_read = True
        for ep in metadata.entry_points(group=self.group):
            if ep.name in self._builtins or ep.name in self._registered:
                continue
            try:
                obj = ep.load()
            except Exception as exc:  # a broken plug-in must not break the others
                self._broken[ep.name] = f"plug-in {self.kind} {ep.name!r} failed to load: {exc}"
                continue
            if not isinstance(obj, Registration):
                self._broken[ep.name] = (
                    f"plug-in {self.kind} {ep.name!r} ({ep.value}) is not a Registration"
                )
                continue
            self._registered[ep.name] = dataclasses.replace(obj, name=ep.name)
            self._from_entry_points.add(ep.name)

    def get(self, name: str) -> Registration:
        """The registration of ``name``."""
        if name in self._builtins and name not in self._registered:
            module, _, attribute = self._builtins[name].partition(":")
            self._registered[name] = getattr(importlib.import_module(module), attribute)
        if name not in self._registered:
            self._read_entry_points()
        if name in self._registered:
            return self._registered[name]
        if name in self._broken:
            raise ConfigError(self._broken[name])
        raise ConfigError(
            f"unknown {self.kind} {name!r} (available: {', '.join(sorted(self.available()))})"
        )

    def available(self) -> dict[str, str]:
        """Names with one-line summaries: built-ins first, then plug-ins."""
        self._read_entry_points()
        out = {name: self.get(name).summary for name in self._builtins}
        for name, reg in sorted(self._registered.items()):
            out.setdefault(name, reg.summary)
        for name, msg in sorted(self._broken.items()):
            out.setdefault(name, f"(broken) {msg}")
        return out

    def params(self, name: str, settings: Mapping[str, Any] | None = None) -> Any:
        """The validated parameters of ``name`` from ``settings``."""
        return build_params(self.get(name).params_type, settings or {}, f"{self.kind} {name!r}")
