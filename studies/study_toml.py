"""A study configuration written back as TOML text (what ``necrotherm study FILE.toml`` reads).

The recording stores it as a property, so a recording names the exact study that
made it.
"""

from __future__ import annotations

from typing import Any

__all__ = ["study_toml", "toml_value"]


def toml_value(v: Any) -> str:
    """One value as TOML: booleans, numbers, strings, inline tables and arrays."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)  # TOML spells inf and nan like Python
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return toml_value(str(v))


def study_toml(study: Any) -> str:
    """The study configuration as TOML text that :func:`studies.config.load_study` reads."""
    d = study.to_dict()
    lines, tables = [], []
    for key, value in d.items():
        if isinstance(value, dict):
            tables.append(f"\n[{key}]")
            tables += [f"{k} = {toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list | tuple) and value and isinstance(value[0], dict):
            for item in value:
                tables.append(f"\n[[{key}]]")
                tables += [f"{k} = {toml_value(v)}" for k, v in item.items()]
        else:
            lines.append(f"{key} = {toml_value(value)}")
    return "\n".join(lines + tables) + "\n"
