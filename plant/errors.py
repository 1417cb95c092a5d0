"""Error hierarchy shared by the project.

Every error a user can cause with bad input derives from :class:`NecrothermError`
(a ``ValueError``), so the command line maps all of them to one stderr line and
exit code 2.
"""

from __future__ import annotations

__all__ = ["ConfigError", "DataError", "NecrothermError"]


class NecrothermError(ValueError):
    """Base class of every input error the project raises on purpose."""


class ConfigError(NecrothermError):
    """A parameter, protocol string or configuration value is invalid."""


class DataError(NecrothermError):
    """A data file (CSV, npz, checkpoint) is missing, malformed or inconsistent."""
