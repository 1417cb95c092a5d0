"""The installed package's version, as checkpoints, study.json and recordings record it."""

from __future__ import annotations

__all__ = ["package_version"]


def package_version() -> str:
    """``necrotherm``'s installed version, or ``"unknown"`` when it is not installed."""
    try:
        from importlib.metadata import version

        return version("necrotherm")
    except Exception:
        return "unknown"
