"""Name -> estimator factory, with lazily loaded third-party plug-ins.

Built-in estimators are imported only when first used (``ukf`` needs filterpy,
``fls`` needs gtsam). Third-party estimators register through the entry-point group
``necrotherm.estimators``; the entry point's name is the estimator name and its
object is either

- a :class:`Registration` (preferred: it carries the config type, a one-line
  summary and the conformance-suite settings), or
- a factory ``make(dynamics, measurement, config, rng) -> Estimator``; its config type
  is read from an optional ``make.config_type`` attribute and its summary from the
  first line of its docstring.

Entry points are read the first time :func:`available`, :func:`get` or
:func:`create` needs a name that is not built in, never at import.

Examples
--------
In a plug-in's ``pyproject.toml``::

    [project.entry-points."necrotherm.estimators"]
    myfilter = "mypkg.estimator:REGISTRATION"
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Literal, get_args, get_origin

import numpy as np

from estimators.errors import EstimatorConfigError
from estimators.interfaces import Dynamics, Measurement

__all__ = [
    "ENTRY_POINT_GROUP",
    "Registration",
    "available",
    "create",
    "get",
    "make_config",
    "register",
    "reload_entry_points",
]

ENTRY_POINT_GROUP = "necrotherm.estimators"

Factory = Callable[[Dynamics, Measurement, Any, "np.random.Generator | None"], Any]


@dataclass(frozen=True, slots=True)
class Registration:
    """What the registry knows about one estimator.

    Parameters
    ----------
    name : str
        Registry name (lower case, no spaces).
    factory : callable
        ``factory(dynamics, measurement, config, rng) -> Estimator``.
    config_type : type or None
        Frozen dataclass of the configuration (None: the factory takes no config).
    summary : str
        One line for ``necrotherm estimators``.
    conformance : mapping
        Keyword arguments for :func:`estimators.testing.check_estimator` that tell
        the suite which exactness applies (e.g. ``{"exact": False, "mc": True}``).
    """

    name: str
    factory: Factory
    config_type: type | None
    summary: str
    conformance: Mapping[str, Any] = field(default_factory=dict)


# name -> (module, factory attribute, config attribute, summary, conformance)
_BUILTIN: dict[str, tuple[str, str, str, str, dict[str, Any]]] = {
    "openloop": (
        "estimators.openloop",
        "make",
        "OpenLoopConfig",
        "model prediction only, covariance through the Jacobian (the baseline)",
        {"kind": "openloop"},
    ),
    "ekf": (
        "estimators.ekf",
        "make",
        "EKFConfig",
        "extended Kalman filter; optional iterated update and mean constraints",
        {},
    ),
    "ukf": (
        "estimators.ukf",
        "make",
        "UKFConfig",
        "unscented Kalman filter (filterpy, Merwe sigma points, batched propagation)",
        {},
    ),
    "pf": (
        "estimators.particle",
        "make",
        "PFConfig",
        "particle filter; log-weights, ESS-triggered resampling, shrinkage-kernel moves",
        {"exact": False},
    ),
    "fls": (
        "estimators.fixed_lag",
        "make",
        "FLSConfig",
        "gtsam incremental fixed-lag smoother; newest state + marginal covariance",
        {"kind": "smoother", "smoother_config": {"lag_steps": 100}},
    ),
    "mm": (
        "estimators.multiple_model",
        "make",
        "MMConfig",
        "bank of EKFs over a grid of the parameter states, weighted by their likelihoods (MMAE)",
        {},
    ),
}

_registered: dict[str, Registration] = {}
_from_eps: set[str] = set()
_broken: dict[str, str] = {}
_entry_points_loaded = False


def register(registration: Registration, *, replace: bool = False) -> None:
    """Register an estimator in this process (plug-ins normally use entry points)."""
    name = registration.name
    if not replace and (name in _BUILTIN or name in _registered):
        raise EstimatorConfigError(f"estimator {name!r} is already registered")
    _registered[name] = registration


def _from_entry_point(ep: metadata.EntryPoint) -> Registration:
    try:
        obj = ep.load()
    except Exception as exc:  # a broken plug-in must not break the others
        raise EstimatorConfigError(
            f"plug-in estimator {ep.name!r} ({ep.value}) failed to load: {exc}"
        ) from None
    if isinstance(obj, Registration):
        return obj if obj.name == ep.name else dataclasses.replace(obj, name=ep.name)
    if callable(obj):
        doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
        return Registration(
            name=ep.name,
            factory=obj,
            config_type=getattr(obj, "config_type", None),
            summary=doc[0] if doc else f"plug-in from {ep.value}",
            conformance=dict(getattr(obj, "conformance", {}) or {}),
        )
    raise EstimatorConfigError(
        f"plug-in estimator {ep.name!r} ({ep.value}) is neither a Registration nor callable"
    )


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _BUILTIN or ep.name in _registered:
            continue
        try:
            _registered[ep.name] = _from_entry_point(ep)
            _from_eps.add(ep.name)
        except EstimatorConfigError as exc:
            _broken[ep.name] = str(exc)


def reload_entry_points() -> None:
    """Forget the plug-ins read from entry points; they are read again on next use.

    Useful after the environment changed (e.g. a test added a distribution to
    ``sys.path``).
    """
    global _entry_points_loaded
    for name in _from_eps:
        _registered.pop(name, None)
    _from_eps.clear()
    _broken.clear()
    _entry_points_loaded = False


def get(name: str) -> Registration:
    """The :class:`Registration` of ``name`` (imports a built-in's module on first use)."""
    if name in _BUILTIN:
        if name not in _registered:
            module, fac, cfg, summary, conf = _BUILTIN[name]
            mod = importlib.import_module(module)
            _registered[name] = Registration(
                name, getattr(mod, fac), getattr(mod, cfg), summary, dict(conf)
            )
        return _registered[name]
    if name not in _registered:
        _load_entry_points()
    if name in _registered:
        return _registered[name]
    if name in _broken:
        raise EstimatorConfigError(_broken[name])
    raise EstimatorConfigError(
        f"unknown estimator {name!r} (available: {', '.join(sorted(available()))})"
    )


def available() -> dict[str, str]:
    """Registered names with one-line summaries (built-ins first, then plug-ins)."""
    _load_entry_points()
    out = {name: entry[3] for name, entry in _BUILTIN.items()}
    for name, reg in sorted(_registered.items()):
        out.setdefault(name, reg.summary)
    for name, msg in sorted(_broken.items()):
        out.setdefault(name, f"(broken) {msg}")
    return out


# --------------------------------------------------------------- configs

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def _convert(text: str, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)
    s = text.strip()
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and s.lower() in ("none", "null", ""):
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(s, a, key)
            except EstimatorConfigError as exc:
                errors.append(str(exc))
        raise EstimatorConfigError(errors[0] if errors else f"{key}: cannot parse {text!r}")
    if origin is Literal:
        for a in args:
            if str(a) == s:
                return a
        raise EstimatorConfigError(
            f"{key} must be one of {', '.join(map(str, args))}, got {text!r}"
        )
    if origin is tuple:
        inner = args[0] if args else str
        body = s.strip("()[] ")
        parts = [p for p in (q.strip() for q in body.split(",")) if p]
        return tuple(_convert(p, inner, key) for p in parts)
    if tp is bool:
        if s.lower() in _TRUE:
            return True
        if s.lower() in _FALSE:
            return False
        raise EstimatorConfigError(f"{key} must be true or false, got {text!r}")
    if tp is int:
        try:
            return int(s)
        except ValueError:
            raise EstimatorConfigError(f"{key} must be an integer, got {text!r}") from None
    if tp is float:
        try:
            return float(s)
        except ValueError:
            raise EstimatorConfigError(f"{key} must be a number, got {text!r}") from None
    if tp is str:
        return s
    raise EstimatorConfigError(f"{key}: cannot set a {tp} from text")


def make_config(config_type: type | None, config: Any, *, name: str = "estimator") -> Any:
    """Build a config instance from None, an instance, or a mapping of values or strings.

    String values (from ``--config key=value``) are converted to each field's type:
    ``int``, ``float``, ``bool`` (true/false/1/0/yes/no/on/off), ``str``, ``Literal``
    choices, ``X | None`` (``none``) and ``tuple[T, ...]`` (comma separated, e.g.
    ``1,2``; empty for ``()``). Unknown keys and non-finite numbers are rejected.

    Raises
    ------
    EstimatorConfigError
        One-line message for an unknown key, a value that does not parse, or a value
        the config's own validation rejects.
    """
    if config_type is None:
        if config is None or (isinstance(config, Mapping) and not config):
            return None
        if isinstance(config, Mapping):
            raise EstimatorConfigError(
                f"{name} takes no configuration (got {', '.join(map(str, config))})"
            )
        return config
    if config is None:
        return config_type()
    if isinstance(config, config_type):
        return config
    if not isinstance(config, Mapping):
        raise EstimatorConfigError(
            f"{name}: config must be a {config_type.__name__}, a mapping or None, "
            f"got {type(config).__name__}"
        )
    hints = typing.get_type_hints(config_type)
    fields = {f.name for f in dataclasses.fields(config_type) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in config.items():
        if key not in fields:
            known = ", ".join(sorted(fields)) or "none"
            raise EstimatorConfigError(f"{name}: unknown config key {key!r} (known: {known})")
        tp = hints.get(key, str)
        if isinstance(value, str) and tp is not str:
            value = _convert(value, tp, f"{name}.{key}")
        elif isinstance(value, list) and get_origin(tp) is tuple:
            value = tuple(value)
        if isinstance(value, float) and not math.isfinite(value):
            # No estimator setting is meaningful at NaN or infinity; one check for all.
            raise EstimatorConfigError(f"{name}.{key} must be a finite number, got {value}")
        kwargs[key] = value
    try:
        return config_type(**kwargs)
    except EstimatorConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise EstimatorConfigError(f"{name}: {exc}") from None


def create(
    name: str,
    dynamics: Dynamics,
    measurement: Measurement,
    config: Any = None,
    rng: np.random.Generator | None = None,
) -> Any:
    """Build the estimator ``name`` over ``dynamics`` and ``measurement``.

    Parameters
    ----------
    name : str
        A name from :func:`available`.
    dynamics, measurement
        The models.
    config : None, config instance, or mapping
        See :func:`make_config`.
    rng : numpy.random.Generator, optional
        Random stream (required by stochastic estimators such as ``pf``).

    Returns
    -------
    Estimator
    """
    reg = get(name)
    cfg = make_config(reg.config_type, config, name=name)
    return reg.factory(dynamics, measurement, cfg, rng)
