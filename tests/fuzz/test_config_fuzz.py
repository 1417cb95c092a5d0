"""Fuzzing of the study loader: a list of StudyConfig, or one ConfigError line."""

from __future__ import annotations

import atexit
import copy
import os
import shutil
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant.errors import ConfigError
from studies.config import StudyConfig, load_study, study_from_dict
from tests.fuzz.strategies import count_case, nasty_floats, nasty_ints, property_settings
from tests.fuzz.tomlgen import dumps

# One scratch directory per process, made again if something cleans /tmp meanwhile.
_DIR = Path(tempfile.gettempdir()) / f"necrotherm-toml-fuzz-{os.getpid()}"


def _scratch() -> Path:
    _DIR.mkdir(exist_ok=True)
    return _DIR


atexit.register(shutil.rmtree, _DIR, True)  # hypothesis examples share one directory

TOP = ["name", "kind", "runs", "seed", "steps", "model", "q_scale", "latent_std"]
TOP += ["eval_until_s", "representative_runs", "description", "include", "grid_base"]
CONDITION = ["name", "d_alpha", "d_R", "random_halfwidth", "shift", "noise", "dropout_prob"]
CONDITION += ["protocol"]
STOP = ["rules", "T_limit_C", "buffer_C", "margin_C", "z", "horizon_s", "cem_target_min"]
STOP += ["level_C"]
TABLES = {
    "stop": STOP,
    "measurement": ["rel_std", "floor_min"],
    "prior": ["T_std_C", "cem_std_min"],
    "plant": ["dim", "cells_x", "depth_m"],
}
WORDS = ["open_loop", "closed_loop", "uniform", "gaussian", "paper", "predictive", "ekf"]
WORDS += ["pf", "openloop", "default", "fig6", "nominal", "step-off:100", "constant:70", ""]
WORDS += ["random:-1", "a/b", "é", "💥", "x" * 300, "fig9.toml", "../fig6", "\n"]

_scalar = st.one_of(
    nasty_floats,
    nasty_ints,
    st.booleans(),
    st.sampled_from(WORDS),
    st.text(max_size=10),
)
_value = st.recursive(
    _scalar,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=8,
)


def _table(keys: list[str]) -> st.SearchStrategy[dict]:
    return st.dictionaries(
        st.sampled_from(keys) | st.text(max_size=6), _scalar | _value, max_size=len(keys)
    )


_condition = _table(CONDITION)
_estimator = st.one_of(
    st.sampled_from(WORDS),
    st.fixed_dictionaries(
        {"name": st.sampled_from(WORDS) | _scalar},
        optional={
            "label": _scalar,
            "settings": st.dictionaries(st.text(max_size=8), _value, max_size=3) | _scalar,
            "other": _scalar,
        },
    ),
    _value,
)
_grid = st.dictionaries(
    st.sampled_from(CONDITION[1:]) | st.text(max_size=5),
    st.lists(_scalar, min_size=0, max_size=3) | _scalar,
    max_size=3,
)


@st.composite
def study_dicts(draw: st.DrawFn) -> dict:
    """Near-valid study documents: known keys with nasty values, plus stray keys and types."""
    doc: dict = {}
    for key in draw(st.lists(st.sampled_from(TOP), max_size=6, unique=True)):
        doc[key] = draw(_scalar | _value)
    if draw(st.booleans()):
        doc["conditions"] = draw(st.lists(_condition, max_size=3) | _value)
    if draw(st.booleans()):
        doc["grid"] = draw(_grid | _value)
    if draw(st.booleans()):
        doc["estimators"] = draw(st.lists(_estimator, max_size=3) | _value)
    for table, keys in TABLES.items():
        if draw(st.integers(0, 3)) == 0:
            doc[table] = draw(_table(keys) | _value)
    if draw(st.integers(0, 4)) == 0:
        doc[draw(st.text(max_size=6))] = draw(_value)
    return doc


_PRESETS = Path(__file__).parents[2] / "studies" / "presets"
PRESET_DOCS = [
    tomllib.loads(p.read_text()) for p in sorted(_PRESETS.glob("*.toml")) if p.stem != "paper"
]


@st.composite
def perturbed_presets(draw: st.DrawFn) -> dict:
    """A shipped preset with one to three values replaced, removed or retyped."""
    doc = copy.deepcopy(draw(st.sampled_from(PRESET_DOCS)))
    for _ in range(draw(st.integers(1, 3))):
        # Walk to a random table or array inside the document.
        node: dict | list = doc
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
        action = draw(st.sampled_from(["replace", "replace", "remove", "wrap"]))
        if action == "remove":
            del node[key]
        elif action == "wrap":
            node[key] = [node[key]]
        else:
            node[key] = draw(_scalar | _value)
    return doc


def _check_studies(result: object) -> None:
    assert isinstance(result, list) and result
    assert all(isinstance(s, StudyConfig) for s in result)


def _one_line(exc: ConfigError) -> None:
    assert "\n" not in str(exc), f"an error is one line: {exc!s:.300}"


@property_settings(120)
@given(study_dicts() | perturbed_presets())
def test_study_from_dict(doc: dict) -> None:
    count_case("config/study_from_dict")
    doc.pop("include", None)  # load_study's key, not a study's
    try:
        _check_studies([study_from_dict(doc)])
    except ConfigError as exc:
        _one_line(exc)


@property_settings(100)
@given(study_dicts() | perturbed_presets())
def test_load_study_file(doc: dict) -> None:
    count_case("config/load_study")
    path = _scratch() / "study.toml"
    text = dumps(doc)
    assert tomllib.loads(text) is not None
    path.write_text(text, encoding="utf-8")
    try:
        _check_studies(load_study(path))
    except ConfigError as exc:
        _one_line(exc)


@property_settings(100)
@given(st.binary(max_size=200) | st.text(max_size=200).map(lambda s: s.encode("utf-8")))
def test_load_study_bytes(data: bytes) -> None:
    count_case("config/load_study_bytes")
    path = _scratch() / "bytes.toml"
    path.write_bytes(data)
    try:
        _check_studies(load_study(path))
    except ConfigError as exc:
        _one_line(exc)


# ------------------------------------------------ regressions found by the fuzzer
def _toml(tmp_path: Path, text: str | bytes, name: str = "s.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, str):
        path.write_text(text, encoding="utf-8")
    else:
        path.write_bytes(text)
    return path


def test_non_utf8_study_file(tmp_path: Path) -> None:
    # Was UnicodeDecodeError.
    path = _toml(tmp_path, b'name = "x\xb5"\n')
    with pytest.raises(ConfigError, match=r"s.toml is not UTF-8 text \(byte 0xb5 at offset 9\)"):
        load_study(path)


def test_integer_beyond_tomllib_digit_limit(tmp_path: Path) -> None:
    # Was ValueError: Exceeds the limit (4300 digits) for integer string conversion.
    path = _toml(tmp_path, "runs = 1" + "0" * 5000 + "\n")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_study(path)


@pytest.mark.parametrize("key", ["q_scale", "latent_std", "eval_until_s"])
def test_integer_beyond_64_bits(tmp_path: Path, key: str) -> None:
    # Was OverflowError: int too large to convert to float.
    path = _toml(tmp_path, f"{key} = 1" + "0" * 400 + "\n")
    with pytest.raises(ConfigError, match=f"{key}: an integer of 1329 bits is outside TOML"):
        load_study(path)
    with pytest.raises(ConfigError, match=r"conditions\[0\].d_alpha: an integer"):
        study_from_dict({"conditions": [{"d_alpha": 10**400}]})


@pytest.mark.parametrize(
    ("include", "message"),
    [
        ("5", "include in .* must be a list of preset names or .toml files, got 5"),
        ("[5]", r"must be a list of preset names or .toml files, got \[5\]"),
        ("[{a = 1}]", "must be a list of preset names"),
        ("[]", "must be a list of preset names"),
    ],
)
def test_include_of_the_wrong_type(tmp_path: Path, include: str, message: str) -> None:
    # Were TypeError: 'int' object is not iterable / expected str, bytes or os.PathLike.
    with pytest.raises(ConfigError, match=message):
        load_study(_toml(tmp_path, f"include = {include}\n"))


def test_include_cycle(tmp_path: Path) -> None:
    # Was RecursionError.
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(f'include = ["{b}"]\n')
    b.write_text(f'include = ["fig6", "{a}"]\n')
    with pytest.raises(ConfigError, match=r"a.toml includes itself \(.*a.toml -> .*b.toml -> "):
        load_study(a)


def test_the_paper_preset_still_includes_its_figures() -> None:
    assert [s.name for s in load_study("paper")] == ["fig5", "fig6", "fig7", "fig8", "fig9"]


@pytest.mark.parametrize("base", ["5", '"ab"', "[1, 2]"])
def test_grid_base_must_be_a_table(tmp_path: Path, base: str) -> None:
    # '"ab"' was ValueError: dictionary update sequence element #0 has length 1.
    path = _toml(tmp_path, f"grid_base = {base}\n[grid]\nd_alpha = [0.1]\n")
    with pytest.raises(ConfigError, match="grid_base must be a table"):
        load_study(path)


def test_grid_base_without_a_grid() -> None:
    # Was silently ignored.
    with pytest.raises(ConfigError, match="there is no \\[grid\\]"):
        study_from_dict({"grid_base": {"d_R": 0.1}})


def test_empty_grid_list() -> None:
    # Was a study of the default nominal condition, not the grid asked for.
    with pytest.raises(ConfigError, match=r"\[grid\] d_alpha is an empty list"):
        study_from_dict({"grid": {"d_alpha": [], "d_R": [0.1]}})


def test_grid_too_large() -> None:
    # Was 10**6 conditions built (minutes, gigabytes) before any other check.
    grid = {k: [0.0] * 10 for k in ("d_alpha", "d_R", "shift", "dropout_prob", "random_halfwidth")}
    grid["noise"] = ["uniform"] * 10
    with pytest.raises(ConfigError, match=r"\[grid\] combinations must be an integer in"):
        study_from_dict({"grid": grid})


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"conditions": 5}, "conditions must be an array of tables"),
        ({"conditions": {"name": "a"}}, "conditions must be an array of tables"),
        ({"stop": {"rules": 5}}, r"\[stop\] rules must be a list"),
        ({"stop": {"rules": "paper"}}, r"\[stop\] rules must be a list"),
        ({"estimators": [{"name": 5}]}, "estimator name must be a registered name, got 5"),
        ({"estimators": [{"name": ""}]}, "estimator name must be a registered name"),
        ({"estimators": [{"name": "ekf", "label": 3}]}, "estimator label must be a string"),
        ({1: 2, "a": 3}, "unknown key"),
        ({"estimators": [{"name": "pf", "settings": {1: 2, "a": 3}}]}, None),
    ],
)
def test_wrong_types(raw: dict, message: str | None) -> None:
    # Were ConfigErrors quoting a TypeError ("'int' object is not iterable"), a
    # name silently made a string ("5"), or TypeError from sorting mixed keys.
    if message is None:
        study_from_dict(raw)
        return
    with pytest.raises(ConfigError, match=message):
        study_from_dict(raw)


def test_nul_in_a_study_path() -> None:
    # Was ValueError: embedded null byte.
    with pytest.raises(ConfigError, match="cannot contain NUL"):
        load_study("a\0.toml")


@pytest.mark.parametrize("horizon", [1e300, 1e9, 1_000_001.0])
def test_stop_horizon_is_bounded(horizon: float) -> None:
    # Was accepted; each closed-loop run then simulated steps + horizon_s / dt steps
    # (1e300: OverflowError in plant.bioheat.step_response; 1e9: lists of 1e9 floats).
    with pytest.raises(ConfigError, match=r"\[stop\] horizon_s must be at most 1000000 s"):
        study_from_dict({"kind": "closed_loop", "stop": {"horizon_s": horizon}})
    assert study_from_dict({"stop": {"horizon_s": 1e6}}).stop.horizon_s == 1e6
