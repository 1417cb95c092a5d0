"""Fuzzing of the checkpoint loader: a checkpoint, or one CheckpointError / DataError line."""

from __future__ import annotations

import atexit
import copy
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nss.checkpoint import CheckpointError, NSSCheckpoint, load
from plant.errors import DataError
from tests.fuzz.strategies import count_case, nasty_floats, nasty_ints, property_settings

_SHIPPED = Path(__file__).parents[2] / "nss" / "pretrained" / "default.safetensors"
BLOB = _SHIPPED.read_bytes()
META = json.loads(_SHIPPED.with_suffix(".json").read_text())
# One scratch directory per process, made again if something cleans /tmp meanwhile.
_DIR = Path(tempfile.gettempdir()) / f"necrotherm-ckpt-fuzz-{os.getpid()}"


def _scratch() -> Path:
    _DIR.mkdir(exist_ok=True)
    return _DIR


atexit.register(shutil.rmtree, _DIR, True)  # hypothesis examples share one directory


def _write(blob: bytes, meta: object, *, rehash: bool) -> Path:
    """Write a checkpoint pair; ``rehash`` makes the metadata match the (mutated) weights."""
    if rehash and isinstance(meta, dict):
        meta = {**meta, "weights_sha256": hashlib.sha256(blob).hexdigest()}
    path = _scratch() / "model.safetensors"
    path.write_bytes(blob)
    text = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    path.with_suffix(".json").write_bytes(text)
    return path


def _load(path: Path) -> None:
    try:
        ckpt = load(path)
    except DataError as exc:  # CheckpointError is a DataError
        assert "\n" not in str(exc), f"an error is one line: {exc!s:.300}"
        return
    assert isinstance(ckpt, NSSCheckpoint)
    # A checkpoint that loads is usable: its dynamics build and step. (Finite
    # results are not promised: the metadata is not hashed, and an edited
    # normaliser may be absurd yet finite.)
    dyn = ckpt.dynamics()
    with np.errstate(all="ignore"):
        assert dyn.f(dyn.rest_state(), 50.0).shape == (dyn.dim,)


def test_the_shipped_checkpoint_loads() -> None:
    _load(_write(BLOB, META, rehash=False))
    assert isinstance(load(_write(BLOB, META, rehash=False)), NSSCheckpoint)


@st.composite
def _mutated_blob(draw: st.DrawFn) -> bytes:
    data = bytearray(BLOB)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "flip", "truncate", "insert", "header"]))
        if op == "truncate":
            del data[draw(st.integers(0, len(data))) :]
        elif op == "insert":
            pos = draw(st.integers(0, len(data)))
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "header" and len(data) > 8:
            # The header: 8 bytes of little-endian length, then JSON.
            pos = draw(st.integers(0, min(len(data) - 1, 600)))
            data[pos] = draw(st.integers(0, 255))
        elif data:
            pos = draw(st.integers(0, len(data) - 1))
            data[pos] ^= 1 << draw(st.integers(0, 7))
    return bytes(data)


@property_settings(150)
@given(_mutated_blob(), st.booleans())
def test_mutated_weights(blob: bytes, rehash: bool) -> None:
    count_case("checkpoint/weights")
    _load(_write(blob, META, rehash=rehash))


_nasty = st.one_of(
    nasty_floats,
    nasty_ints,
    st.booleans(),
    st.none(),
    st.text(max_size=8),
    st.lists(nasty_ints | nasty_floats, max_size=4),
    st.dictionaries(st.text(max_size=4), nasty_ints, max_size=2),
)


@st.composite
def _mutated_meta(draw: st.DrawFn) -> dict:
    meta = copy.deepcopy(META)
    for _ in range(draw(st.integers(1, 3))):
        node: dict | list = meta
        while True:
            children = [
                k
                for k, v in (node.items() if isinstance(node, dict) else enumerate(node))
                if isinstance(v, dict | list) and v
            ]
            if not children or draw(st.booleans()):
                break
            node = node[draw(st.sampled_from(children))]
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            continue
        key = draw(st.sampled_from(keys))
        action = draw(st.sampled_from(["replace", "replace", "remove", "wrap", "add"]))
        if action == "remove":
            del node[key]
        elif action == "wrap":
            node[key] = [node[key]]
        elif action == "add" and isinstance(node, dict):
            node[draw(st.text(max_size=6))] = draw(_nasty)
        else:
            node[key] = draw(_nasty)
    return meta


@property_settings(120)
@given(_mutated_meta())
def test_mutated_metadata(meta: dict) -> None:
    count_case("checkpoint/metadata")
    _load(_write(BLOB, meta, rehash=False))


@property_settings(100)
@given(st.integers(0, 3000), st.binary(max_size=4), st.booleans())
def test_mutated_metadata_bytes(pos: int, insert: bytes, truncate: bool) -> None:
    count_case("checkpoint/metadata_bytes")
    text = json.dumps(META).encode()
    pos = min(pos, len(text))
    text = text[:pos] if truncate else text[:pos] + insert + text[pos:]
    _load(_write(BLOB, text, rehash=False))


_TENSORS = None


def _tensors() -> dict[str, np.ndarray]:
    global _TENSORS
    if _TENSORS is None:
        from safetensors.numpy import load as st_load

        _TENSORS = st_load(BLOB)
    return {k: v.copy() for k, v in _TENSORS.items()}


@property_settings(100)
@given(
    st.sampled_from(["dtype", "shape", "value", "drop", "extra", "rename", "zero"]),
    st.integers(0, 100),
    nasty_floats,
    st.sampled_from([np.float16, np.float64, np.int32, np.uint8, np.int64]),
)
def test_reencoded_tensors(what: str, which: int, value: float, dtype: type) -> None:
    """Well-formed safetensors whose tensors differ from the architecture (hash updated)."""
    from safetensors.numpy import save as st_save

    count_case("checkpoint/tensors")
    tensors = _tensors()
    name = sorted(tensors)[which % len(tensors)]
    t = tensors[name]
    if what == "dtype":
        tensors[name] = t.astype(dtype)
    elif what == "shape":
        tensors[name] = t.reshape(-1)[: max(t.size - 1, 0)] if t.size > 1 else np.zeros((1, 1))
    elif what == "value":
        with np.errstate(over="ignore"):
            t.reshape(-1)[which % t.size] = value
    elif what == "drop":
        del tensors[name]
    elif what == "extra":
        tensors["extra"] = np.zeros(3, np.float32)
    elif what == "rename":
        tensors[name + "x"] = tensors.pop(name)
    else:
        tensors[name] = np.zeros((0,), np.float32)
    blob = st_save({k: np.ascontiguousarray(v) for k, v in tensors.items()})
    _load(_write(blob, META, rehash=True))


# ------------------------------------------------ regressions found by the fuzzer
def _set(meta: dict, path: tuple, value: object) -> dict:
    meta = copy.deepcopy(meta)
    node = meta
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return meta


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        # Each was an exception other than CheckpointError (the type in the comment).
        (("state_names",), 0.0, "state names 0.0 do not match"),  # TypeError
        (("architecture", "n_latent"), 3.0, "n_latent must be an integer, got 3.0"),  # TypeError
        (("process_noise", "n_latent"), 1e400, "n_latent must be an integer, got inf"),  # Overflow
        (("normalizer", "T_std_C"), 10**400, "must be a finite number, got an integer of 401"),
        (("dt_s",), 10**400, "must be a finite number, got an integer of 401"),
        # Each was accepted, coerced to another type.
        (("dt_s",), "1", "dt_s must be a number, got '1'"),
        (("format_version",), True, "unsupported format"),
        (("architecture", "hidden"), ["32", 64, 32], r"hidden\[0\] must be an integer"),
        (("architecture", "dose_input"), "no", "dose_input must be true or false"),
        (("architecture", "hidden"), 32, "hidden must be a list of widths"),
    ],
    ids=[
        "state_names-float",
        "n_latent-float",
        "noise_n_latent-inf",
        "normalizer-huge-int",
        "dt_s-huge-int",
        "dt_s-string",
        "format_version-bool",
        "hidden-strings",
        "dose_input-string",
        "hidden-int",
    ],
)
def test_metadata_of_the_wrong_type(path: tuple, value: object, message: str) -> None:
    with pytest.raises(CheckpointError, match=message):
        load(_write(BLOB, _set(META, path, value), rehash=False))


def test_a_corrupt_latent_size_fails_fast() -> None:
    # Was a hang: the state-name check built 10**12 names before the tensor check.
    meta = _set(
        _set(META, ("architecture", "n_latent"), 10**12), ("process_noise", "n_latent"), 10**12
    )
    with pytest.raises(CheckpointError, match="do not match the architecture"):
        load(_write(BLOB, meta, rehash=False))


@pytest.mark.parametrize(
    "text",
    [
        b"[" * 100_000 + b"]" * 100_000,  # was RecursionError
        b'{"a": 1' + b"0" * 5000 + b"}",  # was ValueError: Exceeds the limit (4300 digits)
        json.dumps(META).encode("utf-16"),  # a CheckpointError before and after: not UTF-8
    ],
    ids=["deep", "digits", "utf16"],
)
def test_metadata_that_is_not_json(text: bytes) -> None:
    with pytest.raises(CheckpointError, match=r"cannot read model\.json: not valid JSON"):
        load(_write(BLOB, text, rehash=False))
