"""Checkpoints: bitwise round trip; tampered or mismatched files raise CheckpointError."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import nss
from nss.checkpoint import CheckpointError, load, metadata_path, save
from plant.errors import DataError


def test_round_trip_is_bitwise(ckpt_path: Path, tmp_path: Path) -> None:
    ck = load(ckpt_path)
    again = tmp_path / "again.safetensors"
    save(again, ck)
    assert again.read_bytes() == ckpt_path.read_bytes()
    assert metadata_path(again).read_bytes() == metadata_path(ckpt_path).read_bytes()
    ck2 = load(again)
    for k, v in ck.tensors.items():
        assert v.dtype == np.float32 and v.tobytes() == ck2.tensors[k].tobytes()
    net = ck.net()
    for k, v in net.state_dict().items():
        assert v.numpy().tobytes() == ck.tensors[k].tobytes()
    assert ck2.arch == ck.arch and ck2.norm == ck.norm and ck2.noise == ck.noise


def test_error_is_one_line_data_error() -> None:
    assert issubclass(CheckpointError, DataError) and issubclass(CheckpointError, ValueError)


def _expect(path: Path, match: str) -> None:
    with pytest.raises(CheckpointError, match=match) as info:
        load(path)
    assert "\n" not in str(info.value)


def test_tampered_weights(ckpt_path: Path) -> None:
    blob = bytearray(ckpt_path.read_bytes())
    blob[-3] ^= 0xFF
    ckpt_path.write_bytes(bytes(blob))
    _expect(ckpt_path, "hash")


def test_mismatched_architecture(ckpt_path: Path) -> None:
    meta_file = metadata_path(ckpt_path)
    meta = json.loads(meta_file.read_text())
    meta["architecture"]["hidden"] = [8, 16, 9]
    meta_file.write_text(json.dumps(meta))
    _expect(ckpt_path, "do not match the architecture")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m.pop("normalizer"), "lacks normalizer"),
        (lambda m: m.update(format_version=99), "unsupported format"),
        (lambda m: m.update(state_names=["T_C", "CEM_min", "a", "b"]), "state names"),
        (lambda m: m["normalizer"].update(T_std_C=-1.0), "must be > 0"),
        (lambda m: m["architecture"].update(colour="red"), "unknown architecture keys"),
    ],
)
def test_bad_metadata(ckpt_path: Path, edit, match: str) -> None:
    meta_file = metadata_path(ckpt_path)
    meta = json.loads(meta_file.read_text())
    edit(meta)
    meta_file.write_text(json.dumps(meta))
    _expect(ckpt_path, match)


def test_missing_and_garbage_files(ckpt_path: Path, tmp_path: Path) -> None:
    _expect(tmp_path / "nope.safetensors", "not found")
    metadata_path(ckpt_path).write_text("{not json")
    _expect(ckpt_path, "cannot read")
    with pytest.raises(CheckpointError, match="neither"):
        nss.load_dynamics(str(tmp_path / "model.pt"))
    with pytest.raises(CheckpointError):
        nss.pretrained_path("nonexistent")


def test_load_dynamics_by_path(ckpt_path: Path, tmp_path: Path) -> None:
    other = tmp_path / "copy.safetensors"
    shutil.copy(ckpt_path, other)
    shutil.copy(metadata_path(ckpt_path), metadata_path(other))
    dyn = nss.load_dynamics(other)
    assert dyn.dim == 4 and dyn.noise == load(ckpt_path).noise


@pytest.mark.parametrize("name", nss.PRETRAINED)
def test_shipped_models_load(name: str) -> None:
    dyn = nss.load_dynamics(name)
    meta = load(nss.pretrained_path(name)).meta
    assert dyn.state_names[:2] == ("T_C", "CEM_min")
    assert meta["train_command"].startswith("necrotherm train")
    x = dyn.f(dyn.rest_state(), 37.0)
    assert abs(x[0] - 37.0) < 0.01 and 0 <= x[1] < 1e-3
