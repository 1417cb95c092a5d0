"""The learned dynamics: a neural state-space (NSS) model of the tissue at the target depth.

``load_dynamics()`` gives the shipped model as a float64 numpy
:class:`NSSDynamics` (the estimators' ``Dynamics``); :func:`nss.training.train`
trains a new one (needs torch); :mod:`nss.checkpoint` reads and writes
safetensors + JSON checkpoints.
"""

from __future__ import annotations

from pathlib import Path

from nss.architecture import NSSArchitecture
from nss.checkpoint import CheckpointError, NSSCheckpoint, load, save
from nss.dynamics import NSSDynamics
from nss.noise import ProcessNoise
from nss.normalization import Normalizer

__all__ = [
    "PRETRAINED",
    "CheckpointError",
    "NSSArchitecture",
    "NSSCheckpoint",
    "NSSDynamics",
    "Normalizer",
    "ProcessNoise",
    "load",
    "load_dynamics",
    "pretrained_path",
    "save",
]

_PRETRAINED_DIR = Path(__file__).parent / "pretrained"
#: Shipped models: ``paper`` (paper dataset only), ``default`` (paper + extended),
#: ``parametric`` (paper + extended inputs under per-episode errors of the diffusivity
#: and of R_high, carried as the parameter states ``d_alpha`` and ``d_R``).
PRETRAINED = ("paper", "default", "parametric")


def pretrained_path(name: str) -> Path:
    """Path of a shipped model's ``.safetensors`` file."""
    if name not in PRETRAINED:
        choices = ", ".join(PRETRAINED)
        raise CheckpointError(f"unknown shipped model {name!r}; choose from {choices}")
    return _PRETRAINED_DIR / f"{name}.safetensors"


def load_dynamics(
    name_or_path: str | Path = "default", *, parameter_std: float | None = None
) -> NSSDynamics:
    """Load a shipped model by name (``"paper"``, ``"default"``, ``"parametric"``) or a
    ``.safetensors`` path.

    Parameters
    ----------
    name_or_path
        Shipped model or checkpoint file.
    parameter_std
        Random walk of the parameter states per step (standard deviation of their
        process noise), instead of the checkpoint's; only for a model with
        parameter states (``parametric``).

    Raises
    ------
    CheckpointError
        Unknown name, missing or invalid file (one line).
    ConfigError
        ``parameter_std`` not a positive number, or given for a model without
        parameter states.
    """
    s = str(name_or_path)
    path = pretrained_path(s) if s in PRETRAINED else Path(s)
    if s not in PRETRAINED and path.suffix != ".safetensors":
        raise CheckpointError(
            f"{s!r} is neither a shipped model ({', '.join(PRETRAINED)}) nor a .safetensors file"
        )
    return load(path).dynamics(parameter_std=parameter_std)
