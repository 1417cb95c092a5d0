"""Interrupted studies: SIGINT, SIGTERM and SIGKILL leave whole run files only, and resume.

The in-process tests stop a study at an exact run (an interrupt raised while the
third run file is being written), so they are deterministic. The subprocess tests
send real signals, but only after waiting for a run file to exist, to a study far
too long to finish in the meantime: nothing depends on how fast the machine is.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import plant.output_paths
import studies.montecarlo as montecarlo
from studies.cli import main
from studies.interrupts import Terminated
from tests.conftest import HANG_TIMEOUT_S
from tests.studies.test_montecarlo import TINY, _write_toml

RUNS = 3
TOTAL = RUNS * len(TINY["conditions"])


def _cmd(cfg: Path, out: Path, *extra: str) -> list[str]:
    return ["study", str(cfg), "--executor", "local", "--no-recording", "--out", str(out), *extra]


def _temporaries(out: Path) -> list[Path]:
    return [p for p in out.rglob(".*") if p.name.endswith((".tmp", ".probe"))]


def _run_files(out: Path) -> list[Path]:
    return sorted(out.glob("runs/*/*.npz"))


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    return _write_toml(tmp_path_factory.mktemp("cfg") / "s.toml", {**TINY, "runs": RUNS})


@pytest.fixture(scope="module")
def whole(config, tmp_path_factory) -> Path:
    """The same study, never interrupted: what every resumed study must equal."""
    out = tmp_path_factory.mktemp("whole") / "out"
    assert main(_cmd(config, out)) == 0
    return out


def _same_results(a: Path, b: Path) -> None:
    assert (a / "runs.csv").read_text() == (b / "runs.csv").read_text()
    assert (a / "summary.json").read_text() == (b / "summary.json").read_text()


@pytest.mark.parametrize(
    ("interrupt", "code"), [(KeyboardInterrupt, 130), (lambda: Terminated(15), 143)]
)
def test_an_interrupt_mid_write_discards_that_run_and_resume_completes(
    tmp_path, capsys, monkeypatch, config, whole, interrupt, code
) -> None:
    """The third run file is half written when the interrupt comes: it is discarded."""
    real_save = montecarlo.save_run
    saved: list[Path] = []

    def save_then_interrupt(path: Path, result) -> None:
        if len(saved) == 2:
            with plant.output_paths.output_file(path) as tmp:
                tmp.write_bytes(b"half a run file")
                raise interrupt()
        real_save(path, result)
        saved.append(path)

    monkeypatch.setattr(montecarlo, "save_run", save_then_interrupt)
    out = tmp_path / "out"
    assert main(_cmd(config, out)) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"necrotherm study: interrupted after 2 of {TOTAL} runs; --resume continues"
    assert _run_files(out) == sorted(saved)
    assert _temporaries(out) == []
    assert not (out / "summary.json").exists()

    monkeypatch.setattr(montecarlo, "save_run", real_save)
    assert main(_cmd(config, out, "--resume")) == 0
    _same_results(out, whole)


def test_resume_removes_what_a_killed_write_left(tmp_path, config, whole) -> None:
    """Temporaries a SIGKILL leaves (run files, outputs, probes) are gone after --resume."""
    out = tmp_path / "out"
    assert main(_cmd(config, out)) == 0
    for f in _run_files(out)[2:]:
        f.unlink()
    (out / "summary.json").unlink()
    cond = _run_files(out)[0].parent
    stale = [
        cond / ".0002.npz.0123456789ab.tmp",
        out / ".summary.json.fedcba987654.tmp",
        out / ".runs.csv.00aa11bb22cc.probe",
    ]
    for f in stale:
        f.write_bytes(b"left by SIGKILL")
    keep = out / ".user-notes.tmp"  # not named like ours: left alone
    keep.write_text("mine")
    assert main(_cmd(config, out, "--resume")) == 0
    assert _temporaries(out) == [keep]
    _same_results(out, whole)


def _start(cfg: Path, out: Path, runs: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "studies", *_cmd(cfg, out, "--runs", str(runs), *extra)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's job is
    )


def _wait_for_a_run_file(proc: subprocess.Popen, out: Path) -> None:
    deadline = time.monotonic() + HANG_TIMEOUT_S
    while not _run_files(out):
        assert proc.poll() is None, f"the study ended early: {proc.stderr.read()}"
        assert time.monotonic() < deadline, f"no run file after {HANG_TIMEOUT_S:g} s"
        time.sleep(0.02)


@pytest.mark.parametrize(
    "sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)]
)
def test_a_real_signal_stops_the_study_cleanly(tmp_path, config, whole, sig) -> None:
    """A study of 2 x 5000 runs gets the signal after its first run file: it cannot finish first."""
    out = tmp_path / "out"
    proc = _start(config, out, 5000)
    _wait_for_a_run_file(proc, out)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=HANG_TIMEOUT_S)
    assert proc.returncode == 128 + sig, err  # the traceback, should it ever differ
    last = err.strip().splitlines()[-1]
    match = re.fullmatch(
        r"necrotherm study: interrupted after (\d+) of 10000 runs; --resume continues", last
    )
    assert match, last
    assert int(match.group(1)) == len(_run_files(out)) >= 1
    assert _temporaries(out) == []
    assert main(_cmd(config, out, "--resume", "--runs", str(RUNS))) == 0
    _same_results(out, whole)


@pytest.mark.slow  # starts a pool of two spawned workers: 30-40 s
def test_ctrl_c_stops_a_process_pool_study(tmp_path, config, whole) -> None:
    """SIGINT to the whole process group (Ctrl-C): workers leave it to the parent."""
    out = tmp_path / "out"
    proc = _start(config, out, 5000, "--executor", "process", "--workers", "2")
    _wait_for_a_run_file(proc, out)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=HANG_TIMEOUT_S)
    assert proc.returncode == 130
    assert "Traceback" not in err
    assert re.search(r"interrupted after \d+ of 10000 runs; --resume continues\n?$", err), err
    assert _temporaries(out) == []
    assert main(_cmd(config, out, "--resume", "--runs", str(RUNS))) == 0
    _same_results(out, whole)


def test_sigkill_then_resume_gives_the_same_numbers(tmp_path, config, whole) -> None:
    """Nothing can clean up after SIGKILL; --resume does, and the numbers are unchanged."""
    out = tmp_path / "out"
    proc = _start(config, out, 5000)
    _wait_for_a_run_file(proc, out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=HANG_TIMEOUT_S)
    assert proc.returncode == -signal.SIGKILL
    assert main(_cmd(config, out, "--resume", "--runs", str(RUNS))) == 0
    assert _temporaries(out) == []
    _same_results(out, whole)
