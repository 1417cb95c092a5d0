"""Damaged or foreign ``.npz`` files are one DataError line, for datasets and run files."""

from __future__ import annotations

import io

import numpy as np
import pytest

from plant import make_paper_dataset
from plant.dataset import PlantConfig, load_dataset, save_dataset
from plant.errors import DataError
from plant.geometry import Domain
from plant.io import read_npz


@pytest.fixture(scope="module")
def dataset_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("ds") / "d.npz"
    plant = PlantConfig(domain=Domain(dim=1, cells_x=20))
    save_dataset(path, make_paper_dataset(plant, steps=20))
    return path.read_bytes()


def _pickled_npz() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, meta_json=np.array([{"a": 1}], dtype=object))
    return buf.getvalue()


def _npy() -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.zeros(3))
    return buf.getvalue()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (lambda ok: b"", "not a readable .npz dataset"),
        (lambda ok: np.random.default_rng(0).bytes(4000), "not an .npz archive"),
        (lambda ok: b"PK\x03\x04" + b"\x00" * 40, "not a readable .npz dataset"),
        (lambda ok: ok[: len(ok) // 2], "not a readable .npz dataset"),
        (lambda ok: ok[:200] + bytes(b ^ 0xFF for b in ok[200:400]) + ok[400:], "dataset"),
        (lambda ok: _pickled_npz(), "not a readable .npz dataset"),
        (lambda ok: _npy(), "single .npy array"),
    ],
)
def test_damaged_datasets_are_one_line(tmp_path, dataset_bytes, content, message) -> None:
    """Empty, random, truncated, bit-flipped, pickled, or a bare .npy: DataError, no traceback."""
    path = tmp_path / "bad.npz"
    path.write_bytes(content(dataset_bytes))
    with pytest.raises(DataError, match=message) as info:
        load_dataset(path)
    assert "\n" not in str(info.value)


def test_a_valid_archive_without_the_dataset_keys(tmp_path) -> None:
    """Some other program's .npz: the missing array is named."""
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(2))
    with pytest.raises(DataError, match="lacks the array 'meta_json'"):
        load_dataset(path)
    assert set(read_npz(path, "archive")) == {"a"}


def test_a_missing_file_names_the_path(tmp_path) -> None:
    with pytest.raises(DataError, match=r"cannot read dataset .*absent\.npz"):
        load_dataset(tmp_path / "absent.npz")


def test_damaged_run_files_are_one_line(tmp_path) -> None:
    """A study's run file cut short (say, by a full disk) is reported, not a traceback."""
    from studies.montecarlo import load_run

    path = tmp_path / "0000.npz"
    path.write_bytes(b"PK\x03\x04junk")
    with pytest.raises(DataError, match="run file"):
        load_run(path)
    np.savez(path, t_s=np.zeros(2), meta_json=np.str_("[1, 2]"))
    with pytest.raises(DataError, match="cannot read run file"):
        load_run(path)
