"""The output-path policy of :mod:`plant.io`: what each kind of path becomes."""

from __future__ import annotations

import contextlib
import os
import socket
import stat
import subprocess
import threading
from pathlib import Path

import pytest

from plant.errors import DataError
from plant.output_paths import check_output, output_file, write_output_bytes, write_output_text
from tests.conftest import HANG_TIMEOUT_S


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def test_new_and_existing_regular_files_are_replaced_atomically(tmp_path) -> None:
    """A regular file gets a new inode (rename), and no temporary stays behind."""
    out = tmp_path / "a.csv"
    assert check_output(out).mode == "atomic"
    write_output_text(out, "one\n")
    inode = out.stat().st_ino
    write_output_text(out, "two\n")
    assert out.read_text() == "two\n"
    assert out.stat().st_ino != inode
    assert _leftovers(tmp_path) == []


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path) -> None:
    """An exception inside the write removes the temporary; the old content survives."""
    out = tmp_path / "a.csv"
    out.write_text("keep me")
    with pytest.raises(RuntimeError), output_file(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert out.read_text() == "keep me"
    assert _leftovers(tmp_path) == []


def test_a_symlink_is_kept_and_its_target_written(tmp_path) -> None:
    """The link stays a link; the file it points at gets the new content."""
    target = tmp_path / "data" / "real.csv"
    target.parent.mkdir()
    target.write_text("old")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    spec = check_output(link)
    assert spec.mode == "atomic" and spec.target == target.resolve()
    write_output_text(link, "new")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new"
    assert _leftovers(tmp_path) == [] and _leftovers(target.parent) == []


def test_a_dangling_symlink_creates_its_target(tmp_path) -> None:
    """A link to a file not yet there: the file is created, the link kept."""
    link = tmp_path / "link.csv"
    link.symlink_to(tmp_path / "later.csv")
    write_output_text(link, "x")
    assert link.is_symlink() and (tmp_path / "later.csv").read_text() == "x"


def test_a_symlink_loop_is_one_error(tmp_path) -> None:
    """A loop of links cannot be resolved: a DataError, nothing written."""
    a, b = tmp_path / "a", tmp_path / "b"
    a.symlink_to(b)
    b.symlink_to(a)
    with pytest.raises(DataError, match="cannot write"):
        check_output(a)


def test_a_fifo_is_written_directly_and_stays_a_fifo(tmp_path) -> None:
    """A named pipe is opened and written, never replaced by a regular file."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    assert check_output(fifo).mode == "direct"
    received: list[bytes] = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()))
    reader.start()
    write_output_bytes(fifo, b"t_s,u_C\n0,37\n")
    reader.join(timeout=HANG_TIMEOUT_S)
    assert not reader.is_alive()
    assert received == [b"t_s,u_C\n0,37\n"]
    assert stat.S_ISFIFO(fifo.lstat().st_mode)
    assert _leftovers(tmp_path) == []


def test_a_character_device_is_written_directly(tmp_path) -> None:
    """A copy of /dev/null (made with mknod) takes the write and stays a device."""
    node = tmp_path / "null"
    try:
        os.mknod(node, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except (PermissionError, OSError) as exc:
        pytest.skip(f"cannot create a device node here ({exc.strerror})")
    assert check_output(node).mode == "direct"
    write_output_text(node, "discarded")
    assert stat.S_ISCHR(node.lstat().st_mode)
    assert _leftovers(tmp_path) == []


def test_dash_is_standard_output_only_where_allowed(capfd) -> None:
    """``-`` writes to file descriptor 1 for CSV outputs and is refused elsewhere."""
    with pytest.raises(DataError, match="standard output"):
        check_output("-")
    write_output_text(check_output("-", allow_stdout=True), "a,b\n1,2\n")
    assert capfd.readouterr().out == "a,b\n1,2\n"


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: d.mkdir(), "is a directory"),
        (lambda d: None, "does not exist"),
    ],
)
def test_unwritable_kinds_are_one_error(tmp_path, make, message) -> None:
    """A directory given as a file, or a missing parent: one line, nothing created."""
    path = tmp_path / "x"
    make(path)
    target = path if message == "is a directory" else tmp_path / "missing" / "x.csv"
    with pytest.raises(DataError, match=message):
        check_output(target)


def test_a_parent_that_is_a_file_is_one_error(tmp_path) -> None:
    """``file/out.csv`` where ``file`` is a regular file."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for make_parents in (False, True):
        with pytest.raises(DataError, match=r"(?i)cannot write .* not a directory"):
            check_output(blocker / "out.csv", make_parents=make_parents)
        with pytest.raises(DataError, match=r"(?i)not a directory"):
            check_output(blocker / "sub" / "out.csv", make_parents=make_parents)
    assert blocker.read_text() == "x"


def test_a_socket_is_refused(tmp_path) -> None:
    """Neither a file, a device nor a FIFO: refused, not replaced."""
    path = tmp_path / "s"
    with contextlib.closing(socket.socket(socket.AF_UNIX)) as s:
        s.bind(str(path))
        with pytest.raises(DataError, match="not a regular file"):
            check_output(path)
    assert stat.S_ISSOCK(path.lstat().st_mode)


@contextlib.contextmanager
def read_only_directory(base: Path):
    """A directory nobody can create files in: a read-only tmpfs, or no write bits.

    Root ignores permission bits, so as root the directory is a read-only mount
    (skipped where mounting is not allowed); others get a directory mode 0555.
    """
    path = base / "ro"
    path.mkdir()
    if os.geteuid() != 0:
        path.chmod(0o555)
        try:
            yield path
        finally:
            path.chmod(0o755)
        return
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs as root here: {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=False)


def test_a_read_only_location_is_one_error(tmp_path) -> None:
    """Probed before any work: the error names the path and the reason."""
    with read_only_directory(tmp_path) as ro:
        with pytest.raises(DataError, match=r"cannot write .*out\.csv"):
            check_output(ro / "out.csv")
        with pytest.raises(DataError, match="cannot create directory"):
            check_output(ro / "sub" / "out.csv", make_parents=True)
