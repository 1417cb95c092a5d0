"""Fuzzing of the CSV reader: float columns, or one DataError line naming the file."""

from __future__ import annotations

import atexit
import codecs
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant.errors import DataError
from plant.io import read_csv_columns
from tests.fuzz.strategies import count_case, nasty_number_texts, property_settings

REQUIRED = ("t_s", "u_C", "y_CEM_min")
# One scratch directory per process, made again if something cleans /tmp meanwhile.
_DIR = Path(tempfile.gettempdir()) / f"necrotherm-csv-fuzz-{os.getpid()}"


def _scratch() -> Path:
    _DIR.mkdir(exist_ok=True)
    return _DIR


atexit.register(shutil.rmtree, _DIR, True)  # hypothesis examples share one directory


def _first_bad_byte(data: bytes) -> int | None:
    """Offset of the first NUL or invalid UTF-8 byte (after a UTF-8 BOM), or None."""
    skip = 3 if data.startswith(codecs.BOM_UTF8) else 0
    nul = data.find(b"\0")
    try:
        data[skip:].decode("utf-8")
    except UnicodeDecodeError as exc:
        bad = skip + exc.start
        return nul if 0 <= nul < bad else bad
    return nul if nul >= 0 else None


def _read(data: bytes, required=REQUIRED):
    path = _scratch() / "in.csv"
    path.write_bytes(data)
    bad = _first_bad_byte(data)
    try:
        cols = read_csv_columns(path, required)
    except DataError as exc:
        msg = str(exc)
        assert "\n" not in msg and "\r" not in msg, "an error is one line"
        assert str(path) in msg, "the error names the file"
        if bad is not None:
            assert f"at offset {bad})" in msg, msg
        return None, msg
    assert bad is None, "binary or non-UTF-8 content is an error"
    assert isinstance(cols, dict)
    assert all(c in cols for c in required)
    lengths = {len(v) for v in cols.values()}
    assert len(lengths) == 1, "columns have one length"
    for v in cols.values():
        assert isinstance(v, np.ndarray) and v.dtype == np.float64 and v.ndim == 1
    return cols, None


_field = st.one_of(
    nasty_number_texts,
    st.text(max_size=8),
    st.sampled_from(['""', '"1"', '"1,2"', '"a""b"', '"', '"\n1"', " ", "1e308", "1e309"]),
)
_header = st.one_of(
    st.just(list(REQUIRED)),
    st.permutations(list(REQUIRED)).map(list),
    st.lists(st.sampled_from([*REQUIRED, "x", "", " t_s ", "T_C", "t_s"]), max_size=6),
)


@st.composite
def _csv_text(draw: st.DrawFn) -> str:
    header = draw(_header)
    n_rows = draw(st.integers(0, 6))
    rows = []
    for _ in range(n_rows):
        width = len(header) + draw(st.sampled_from([0, 0, 0, -1, 1]))
        rows.append(",".join(draw(_field) for _ in range(max(width, 0))))
    eol = draw(st.sampled_from(["\n", "\r\n", "\r", "\n\n"]))
    return eol.join([",".join(header), *rows]) + draw(st.sampled_from(["", eol]))


_encoded = st.one_of(
    _csv_text().map(lambda s: s.encode("utf-8")),
    _csv_text().map(lambda s: codecs.BOM_UTF8 + s.encode("utf-8")),
    _csv_text().map(lambda s: s.encode("utf-16")),
    _csv_text().map(lambda s: s.encode("latin-1", errors="replace")),
)


@st.composite
def _mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(draw(_encoded))
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["flip", "insert", "truncate"]))
        pos = draw(st.integers(0, len(data)))
        if op == "flip" and pos < len(data):
            data[pos] = draw(st.integers(0, 255))
        elif op == "insert":
            data[pos:pos] = draw(st.sampled_from([b"\x00", b"\xff", b"\xc3", b"\xef\xbb\xbf"]))
        else:
            del data[pos:]
    return bytes(data)


@property_settings(150)
@given(_mutated())
def test_structured_csv(data: bytes) -> None:
    count_case("csv/structured")
    _read(data)


@property_settings(150)
@given(st.binary(max_size=300))
def test_arbitrary_bytes(data: bytes) -> None:
    count_case("csv/bytes")
    _read(data)


@property_settings(100)
@given(st.text(max_size=200))
def test_arbitrary_text(text: str) -> None:
    count_case("csv/text")
    _read(text.encode("utf-8"), required=())


# ------------------------------------------------ regressions found by the fuzzer
def test_non_utf8_names_the_file_and_the_offset(tmp_path: Path) -> None:
    # Was AttributeError: 'UnicodeDecodeError' object has no attribute 'strerror'.
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"t_s,u_C,y_CEM_min\n0,37,\xb5\n")
    with pytest.raises(DataError, match=r"latin1.csv: not UTF-8 text \(byte 0xb5 at offset 23\)"):
        read_csv_columns(path, REQUIRED)


def test_nul_byte_is_a_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "bin.csv"
    path.write_bytes(b"t_s,u_C,y_CEM_min\n0,\x0037,1\n")
    with pytest.raises(DataError, match=r"binary file.*NUL byte at offset 20\)"):
        read_csv_columns(path, REQUIRED)


def test_utf16_reports_its_first_byte(tmp_path: Path) -> None:
    path = tmp_path / "utf16.csv"
    path.write_bytes("t_s,u_C,y_CEM_min\n0,37,1\n".encode("utf-16"))
    with pytest.raises(DataError, match=r"not UTF-8 text \(byte 0xff at offset 0\)"):
        read_csv_columns(path, REQUIRED)


def test_utf8_bom_is_accepted(tmp_path: Path) -> None:
    # Was DataError "lacks column(s) t_s": the BOM stuck to the first header name.
    path = tmp_path / "bom.csv"
    path.write_bytes(codecs.BOM_UTF8 + b"t_s,u_C,y_CEM_min\n0,37,1\n")
    assert read_csv_columns(path, REQUIRED)["t_s"].tolist() == [0.0]


def test_field_over_the_csv_size_limit(tmp_path: Path) -> None:
    # Was csv.Error: field larger than field limit (131072).
    path = tmp_path / "big.csv"
    path.write_text("t_s,u_C,y_CEM_min\n0,37," + "1" * 200_000 + "\n")
    with pytest.raises(DataError, match=r"big.csv:2: not valid CSV: field larger"):
        read_csv_columns(path, REQUIRED)


def test_repeated_column(tmp_path: Path) -> None:
    # Was a silent column of twice the length: both t_s fields went to one list.
    path = tmp_path / "dup.csv"
    path.write_text("t_s,u_C,y_CEM_min,t_s\n0,37,1,5\n")
    with pytest.raises(DataError, match="column t_s appears more than once"):
        read_csv_columns(path, REQUIRED)


def test_line_numbers_count_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "blank.csv"
    path.write_text("t_s,u_C,y_CEM_min\n\n0,37,1\n\n1,x,1\n")
    with pytest.raises(DataError, match=r"blank.csv:5: column u_C: 'x' is not a number"):
        read_csv_columns(path, REQUIRED)


def test_header_name_with_a_newline_stays_one_line(tmp_path: Path) -> None:
    path = tmp_path / "nl.csv"
    path.write_text('"a\nb",u_C\n1,2\n')
    with pytest.raises(DataError, match=r"has 'a\\nb', u_C\)$"):
        read_csv_columns(path, REQUIRED)


@property_settings(100)
@given(_mutated() | st.binary(max_size=60), st.integers(1, 7))
def test_chunked_reading_reports_the_same_offset(data: bytes, chunk: int) -> None:
    # The reader checks the file chunk by chunk; a chunk boundary inside a UTF-8
    # sequence, a BOM or before a NUL must not change the verdict or the offset.
    count_case("csv/chunked")
    import plant.io

    saved = plant.io._CHUNK_BYTES
    plant.io._CHUNK_BYTES = chunk
    try:
        cols, msg = _read(data)
    finally:
        plant.io._CHUNK_BYTES = saved
    whole_cols, whole_msg = _read(data)
    assert msg == whole_msg
    if cols is not None:
        assert list(cols) == list(whole_cols)
        for name, values in cols.items():
            np.testing.assert_array_equal(values, whole_cols[name])


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_endless_binary_stream_fails_at_once(device: str) -> None:
    # Was a read to the end of the stream (never, for these devices).
    with pytest.raises(DataError, match=rf"cannot read {device}: .*at offset"):
        read_csv_columns(device, REQUIRED)
