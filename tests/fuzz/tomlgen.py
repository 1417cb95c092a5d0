"""A small TOML writer for the fuzzers (the project reads TOML, it never writes it)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

__all__ = ["dumps"]


def _string(s: str) -> str:
    # JSON escapes every control character TOML forbids except DEL.
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _key(k: str) -> str:
    return _string(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_key(str(k))} = {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def dumps(doc: Mapping[str, Any]) -> str:
    """TOML text of ``doc``: top-level scalars, then tables and arrays of tables.

    Parameters
    ----------
    doc
        Strings, ints, floats (NaN and infinities too), bools, lists and mappings.

    Returns
    -------
    str
        A document that :mod:`tomllib` reads back as ``doc``.
    """
    lines: list[str] = []
    later: list[str] = []
    for k, v in doc.items():
        if isinstance(v, Mapping):
            later.append(f"[{_key(k)}]")
            later += [f"{_key(str(kk))} = {_value(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v):
            for x in v:
                later.append(f"[[{_key(k)}]]")
                later += [f"{_key(str(kk))} = {_value(vv)}" for kk, vv in x.items()]
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    return "\n".join([*lines, *later]) + "\n"
