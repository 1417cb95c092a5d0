"""Checkpoints: safetensors weights (float32) + JSON metadata. Nothing is unpickled.

``model.safetensors`` holds the tensors; ``model.json`` beside it holds the format
version, package version, architecture (with ``parameters`` and ``parameter_scale``
for a model with parameter states), normaliser, process noise (with
``n_parameters`` and ``parameter_std`` for one), state and input
names with units, the states by group (``state_groups``, ``[[group, [names]], ...]``
in state order; derived from the architecture for a checkpoint written before it
was recorded), ``dt_s``, training configuration, dataset hash, validation
metrics, the command that reproduces the model, and the SHA-256 of the weights
file. :func:`load` validates all of it and raises :class:`CheckpointError` (one
line) on any mismatch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from nss.architecture import NSSArchitecture
from nss.dynamics import NSSDynamics
from nss.noise import ProcessNoise
from nss.normalization import Normalizer
from plant.errors import ConfigError, DataError
from plant.output_paths import check_output, write_output_bytes
from plant.validation import check_count, check_finite, check_nonnegative, check_positive
from plant.version import package_version

if TYPE_CHECKING:  # pragma: no cover
    from nss.model import NSSNet
    from nss.training import TrainResult

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CheckpointError",
    "NSSCheckpoint",
    "expected_tensors",
    "load",
    "metadata_path",
    "save",
]

FORMAT = "necrotherm-nss"
FORMAT_VERSION = 1
_REQUIRED = (
    "format",
    "format_version",
    "package_version",
    "architecture",
    "normalizer",
    "process_noise",
    "state_names",
    "state_units",
    "input_names",
    "input_units",
    "dt_s",
    "training",
    "dataset_hash",
    "validation",
    "weights_sha256",
)
#: Written by :func:`save`, checked by :func:`load` when present (older checkpoints lack it).
_GROUPS = "state_groups"
#: Keys :func:`save` writes itself (not taken from ``NSSCheckpoint.meta``).
_WRITTEN = (*_REQUIRED, _GROUPS)


class CheckpointError(DataError):
    """A checkpoint is missing, malformed, tampered with or does not match its metadata."""


def metadata_path(path: str | Path) -> Path:
    """The JSON file beside a ``.safetensors`` file (beside its target, for a symlink:
    the weights and their metadata stay together however the checkpoint is named)."""
    path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    return path.with_suffix(".json")


def expected_tensors(arch: NSSArchitecture) -> dict[str, tuple[int, ...]]:
    """Tensor names and shapes an :class:`NSSNet` with ``arch`` stores."""
    out: dict[str, tuple[int, ...]] = {}
    for i, (n_out, n_in) in enumerate(arch.layer_shapes()):
        out[f"mlp.{2 * i}.weight"] = (n_out, n_in)
        out[f"mlp.{2 * i}.bias"] = (n_out,)
    if arch.linear_bypass:
        out["bypass.weight"] = (arch.n_outputs, arch.n_features)
    if arch.dose_structure:
        out["log_R"] = (2,)
    return out


def _units(names: tuple[str, ...]) -> list[str]:
    return [{"T_C": "C", "CEM_min": "min"}.get(n, "1") for n in names]


@dataclass(frozen=True)
class NSSCheckpoint:
    """A loaded (or about to be saved) checkpoint: float32 tensors and metadata."""

    arch: NSSArchitecture
    norm: Normalizer
    noise: ProcessNoise
    dt_s: float
    tensors: dict[str, NDArray[np.float32]]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def state_groups(self) -> dict[str, tuple[str, ...]]:
        """The states by group, in state order (those of the architecture; checked on load)."""
        return self.arch.state_groups

    def dynamics(self, *, parameter_std: float | None = None) -> NSSDynamics:
        """The float64 numpy :class:`NSSDynamics` of these weights.

        Parameters
        ----------
        parameter_std
            Random walk of the parameter states per step (standard deviation),
            instead of the checkpoint's ``process_noise.parameter_std``; only for a
            model with parameter states.
        """
        noise = self.noise
        if parameter_std is not None:
            if not self.arch.parameters:
                raise ConfigError("parameter_std is for a model with parameter states")
            noise = dataclasses.replace(noise, parameter_std=parameter_std)
        t = self.tensors
        n_layers = len(self.arch.hidden) + 1
        layers = [(t[f"mlp.{2 * i}.weight"], t[f"mlp.{2 * i}.bias"]) for i in range(n_layers)]
        return NSSDynamics(
            self.arch,
            self.norm,
            layers,
            t.get("bypass.weight"),
            t.get("log_R"),
            self.dt_s,
            noise,
        )

    def net(self) -> NSSNet:
        """The torch :class:`NSSNet` (float32) of these weights."""
        import torch

        from nss.model import NSSNet

        net = NSSNet(self.arch, self.norm, self.dt_s)
        net.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in self.tensors.items()})
        return net

    @classmethod
    def from_training(
        cls, result: TrainResult, extra: dict[str, Any] | None = None
    ) -> NSSCheckpoint:
        """Checkpoint of a :class:`~nss.training.TrainResult`."""
        return cls.from_net(
            result.net,
            result.noise,
            {
                "training": result.config.to_dict(),
                "dataset_hash": result.dataset_hash,
                "validation": result.metrics,
                "wall_time_s": result.wall_time_s,
                **(extra or {}),
            },
        )

    @classmethod
    def from_net(
        cls, net: NSSNet, noise: ProcessNoise, meta: dict[str, Any] | None = None
    ) -> NSSCheckpoint:
        """Checkpoint of a torch net (weights stored as float32)."""
        tensors = {
            k: v.detach().cpu().to(dtype=_torch_f32()).numpy().copy()
            for k, v in net.state_dict().items()
        }
        return cls(net.arch, net.norm, noise, net.dt_s, tensors, dict(meta or {}))


def _torch_f32() -> Any:
    import torch

    return torch.float32


def _clean(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become None, numpy scalars Python numbers."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _groups_record(groups: dict[str, tuple[str, ...]]) -> list[list[Any]]:
    """``state_groups`` as JSON: ``[[group, [names]], ...]`` (a list keeps the state order)."""
    return [[g, list(names)] for g, names in groups.items()]


def _check_groups(meta: dict[str, Any], arch: NSSArchitecture, where: str) -> None:
    """A recorded ``state_groups`` entry must be the architecture's groups, in order."""
    rec = meta[_GROUPS]
    ok = isinstance(rec, list) and all(
        isinstance(p, list)
        and len(p) == 2
        and isinstance(p[0], str)
        and isinstance(p[1], list)
        and all(isinstance(n, str) for n in p[1])
        for p in rec
    )
    if not ok:
        raise CheckpointError(
            f"{where}: state_groups must be a list of [group, [state names]] pairs, got {rec!r}"
        )
    names = [n for _, members in rec for n in members]
    if names != list(arch.state_names):
        raise CheckpointError(
            f"{where}: state_groups name the states {names!r}, "
            f"not the architecture's {list(arch.state_names)}"
        )
    if rec != _groups_record(arch.state_groups):
        raise CheckpointError(
            f"{where}: state_groups {rec!r} do not match "
            f"the architecture's {_groups_record(arch.state_groups)}"
        )


def save(path: str | Path, ckpt: NSSCheckpoint) -> Path:
    """Write ``path`` (.safetensors) and its JSON metadata; returns ``path``.

    Both follow the output-path policy of :func:`plant.output_paths.check_output` (atomic
    for regular files), and both paths are checked before either is written.
    """
    from safetensors.numpy import save as st_save

    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path must end in .safetensors, got {path.name}")
    expected = expected_tensors(ckpt.arch)
    shapes = {k: tuple(v.shape) for k, v in ckpt.tensors.items()}
    if shapes != expected:
        raise CheckpointError(f"tensors {shapes} do not match the architecture {expected}")
    tensors = {k: np.ascontiguousarray(ckpt.tensors[k], dtype=np.float32) for k in sorted(expected)}
    # One metadata key only: safetensors writes its metadata map in hash order, so two
    # keys come out in either order and saving the same checkpoint twice would differ.
    blob = st_save(tensors, metadata={"format": f"{FORMAT} {FORMAT_VERSION}"})
    names = ckpt.arch.state_names
    meta = {
        **{k: v for k, v in ckpt.meta.items() if k not in _WRITTEN},
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": ckpt.meta.get("package_version", package_version()),
        "architecture": ckpt.arch.to_dict(),
        "normalizer": ckpt.norm.to_dict(),
        "process_noise": ckpt.noise.to_dict(),
        "state_names": list(names),
        "state_units": _units(names),
        _GROUPS: _groups_record(ckpt.arch.state_groups),
        "input_names": ["u_C"],
        "input_units": ["C"],
        "dt_s": ckpt.dt_s,
        "training": ckpt.meta.get("training", {}),
        "dataset_hash": ckpt.meta.get("dataset_hash", ""),
        "validation": ckpt.meta.get("validation", {}),
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
    }
    text = json.dumps(_clean(meta), indent=2, sort_keys=True) + "\n"
    targets = check_output(path), check_output(metadata_path(path))
    write_output_bytes(targets[0], blob)
    write_output_bytes(targets[1], text.encode())
    return path


_ARCH_FLAGS = ("dose_input", "linear_bypass", "dose_structure", "alpha_time_scale")


def _check_metadata_types(meta: dict[str, Any]) -> None:
    """JSON types and ranges of the fields :func:`load` builds objects from.

    The records' own constructors coerce (``int("32")``, ``float(True)``) and
    overflow on integers beyond a float; a checkpoint's metadata must hold the
    types :func:`save` writes. Raises :class:`~plant.errors.ConfigError`.
    """
    for section in ("architecture", "normalizer", "process_noise"):
        if not isinstance(meta[section], dict):
            raise ConfigError(f"{section} must be a JSON object, got {meta[section]!r}")
    arch = meta["architecture"]
    if "hidden" in arch:
        hidden = arch["hidden"]
        if not isinstance(hidden, list) or not hidden:
            raise ConfigError(f"architecture hidden must be a list of widths, got {hidden!r}")
        for i, width in enumerate(hidden):
            check_count(f"architecture hidden[{i}]", width, minimum=1)
    if "n_latent" in arch:
        check_count("architecture n_latent", arch["n_latent"], minimum=0)
    for name in _ARCH_FLAGS:
        if name in arch and not isinstance(arch[name], bool):
            raise ConfigError(f"architecture {name} must be true or false, got {arch[name]!r}")
    if "activation" in arch and not isinstance(arch["activation"], str):
        raise ConfigError(f"architecture activation must be a name, got {arch['activation']!r}")
    if "dose_breakpoint_C" in arch:
        check_finite("architecture dose_breakpoint_C", arch["dose_breakpoint_C"])
    if "init_scale" in arch:
        check_nonnegative("architecture init_scale", arch["init_scale"])
    if "parameters" in arch:
        params = arch["parameters"]
        if not isinstance(params, list) or not all(isinstance(p, str) for p in params):
            raise ConfigError(f"architecture parameters must be a list of names, got {params!r}")
    if "parameter_scale" in arch:
        check_positive("architecture parameter_scale", arch["parameter_scale"])
    for name, value in meta["normalizer"].items():
        check_finite(f"normalizer {name}", value)
    for name, value in meta["process_noise"].items():
        if name in ("n_latent", "n_parameters"):
            check_count(f"process_noise {name}", value, minimum=0)
        else:
            check_finite(f"process_noise {name}", value)
    check_positive("dt_s", meta["dt_s"])


def load(path: str | Path) -> NSSCheckpoint:
    """Read and validate a checkpoint written by :func:`save`.

    Raises
    ------
    CheckpointError
        Missing file, malformed JSON, unknown format or version, a weights file
        whose hash differs from the metadata (tampered), metadata fields of the
        wrong type or range, tensors whose names, shapes or dtypes differ from
        the architecture, non-finite values, or inconsistent state names or
        state groups. A checkpoint without ``state_groups`` (written before they
        were recorded) gets the architecture's.
    """
    from safetensors.numpy import load as st_load

    path = Path(path)
    meta_file = metadata_path(path)
    for p in (path, meta_file):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file {p} not found")
    try:
        meta = json.loads(meta_file.read_bytes().decode("utf-8"))
        blob = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read {exc.filename}: {exc.strerror or exc}") from None
    except (ValueError, RecursionError) as exc:
        # JSONDecodeError, UnicodeDecodeError, an integer of over 4300 digits, deep nesting.
        raise CheckpointError(f"cannot read {meta_file.name}: not valid JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_file.name} is not a JSON object")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise CheckpointError(f"{meta_file.name} lacks {', '.join(missing)}")
    version = meta["format_version"]
    if meta["format"] != FORMAT or type(version) is not int or version != FORMAT_VERSION:
        raise CheckpointError(
            f"{meta_file.name}: unsupported format {meta['format']!r} "
            f"version {version!r} (expected {FORMAT!r} {FORMAT_VERSION})"
        )
    if hashlib.sha256(blob).hexdigest() != meta["weights_sha256"]:
        raise CheckpointError(f"{path.name} does not match its metadata (weights hash differs)")
    try:
        _check_metadata_types(meta)
        arch = NSSArchitecture.from_dict(meta["architecture"])
        norm = Normalizer.from_dict(meta["normalizer"])
        noise = ProcessNoise.from_dict(meta["process_noise"])
    except (TypeError, ValueError, OverflowError) as exc:
        # OverflowError: plant.validation converts an integer beyond a float.
        raise CheckpointError(f"{meta_file.name}: {exc}") from None
    dt_s = float(meta["dt_s"])
    if noise.n_latent != arch.n_latent or noise.n_parameters != len(arch.parameters):
        raise CheckpointError(f"{meta_file.name}: process noise is for another state size")
    try:
        tensors = st_load(blob)
    except Exception as exc:  # the Rust SafetensorError is not exported
        raise CheckpointError(f"cannot read {path.name}: {exc}") from None
    # Shapes before names: a corrupt n_latent of 10**12 must not build 10**12 state names.
    expected = expected_tensors(arch)
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if got != expected:
        raise CheckpointError(f"{path.name}: tensors {got} do not match the architecture")
    for k, v in tensors.items():
        if v.dtype != np.float32:
            raise CheckpointError(f"{path.name}: tensor {k} is {v.dtype}, expected float32")
        if not np.isfinite(v).all():
            raise CheckpointError(f"{path.name}: tensor {k} has non-finite values")
    names = meta["state_names"]
    if not isinstance(names, list) or names != list(arch.state_names):
        raise CheckpointError(
            f"{meta_file.name}: state names {names!r} do not match "
            f"the architecture {list(arch.state_names)}"
        )
    if _GROUPS in meta:
        _check_groups(meta, arch, meta_file.name)
    if meta["input_names"] != ["u_C"]:
        raise CheckpointError(
            f"{meta_file.name}: input names {meta['input_names']!r} are not ['u_C']"
        )
    ckpt_meta = {k: v for k, v in meta.items() if k not in ("weights_sha256",)}
    ckpt_meta[_GROUPS] = _groups_record(arch.state_groups)
    return NSSCheckpoint(arch, norm, noise, dt_s, tensors, ckpt_meta)
