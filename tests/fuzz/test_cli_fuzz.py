"""Fuzzing of the command line: ``studies.cli.main(argv)`` in-process, every subcommand.

Each case draws an argument list for one subcommand (small sizes, so a case takes
well under a second except ``demo``), nasty option values, and output paths of
every kind (new, existing, a directory, under a file, ``-``, ``/dev/null``,
``/dev/full``, a symlink, a FIFO drained by a thread, a read-only directory),
plus input files of random bytes. The contract (:func:`cli_harness.judge`):
exit code 0, or 2 with one ``necrotherm ...`` line on stderr; no exception.

The default suite runs a few derandomised cases per subcommand. With
``NECROTHERM_FUZZ_SECONDS=600`` (``make fuzz``) the subcommands share that budget,
each case gets a fresh random seed, every distinct failure is collected instead
of stopping at the first, and the session ends with the list.

Failures already reported to the lead and not fixed yet are in
:data:`KNOWN_FAILURES`: a case that hits one passes, and the summary names it,
so the default suite stays green while they wait for a fix.
"""

from __future__ import annotations

import codecs
import contextlib
import fcntl
import json
import os
import shutil
import struct
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

from tests.fuzz.cli_harness import (
    FINDINGS,
    WARNINGS,
    FifoReader,
    Finding,
    judge,
    run_case,
    strip_progress,
)
from tests.fuzz.strategies import (
    FUZZ_SECONDS,
    count_case,
    nasty_number_texts,
    near_valid_protocols,
    plausible_protocols,
)
from tests.fuzz.tomlgen import dumps

#: Failures reported and awaiting a fix: signature (with
#: or without its ``command:`` prefix) -> how to reproduce it. Remove an entry with its fix.
KNOWN_FAILURES: dict[str, str] = {}


def is_known(signature: str) -> bool:
    """Whether ``signature`` is one of :data:`KNOWN_FAILURES` (for any command)."""
    return signature in KNOWN_FAILURES or signature.partition(": ")[2] in KNOWN_FAILURES


#: Share of the long-run budget per test (they sum to 1).
_SHARES = {
    "simulate": 0.12,
    "dataset": 0.10,
    "train": 0.12,
    "estimate": 0.20,
    "study": 0.22,
    "demo": 0.12,
    "view": 0.04,
    "toplevel": 0.08,
}
_CASE_LIMIT_S = 120.0 if FUZZ_SECONDS else 60.0
#: A file that gets one line per case (name, exit code, seconds, verdict, argv, stderr).
_LOG = os.environ.get("NECROTHERM_FUZZ_LOG", "")

_SHIPPED = Path(__file__).parents[2] / "nss" / "pretrained" / "default.safetensors"
_ESTIMATORS = ["openloop", "ekf", "ukf", "pf", "fls"]


# --------------------------------------------------------------------- sandbox
def _set_immutable(path: Path, on: bool) -> bool:
    """Set or clear the immutable flag (chattr +i): read-only even for root."""
    fs_ioc_getflags, fs_ioc_setflags, immutable = 0x80086601, 0x40086602, 0x10
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        flags = struct.unpack("l", fcntl.ioctl(fd, fs_ioc_getflags, struct.pack("l", 0)))[0]
        flags = flags | immutable if on else flags & ~immutable
        fcntl.ioctl(fd, fs_ioc_setflags, struct.pack("l", flags))
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


class Sandbox:
    """Inputs made once per session, and a fresh working directory per case."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.inputs = root / "inputs"
        self.inputs.mkdir()
        self.case_no = 0
        self._make_inputs()
        # A directory nobody can write to: mode 0555 stops a normal user; root
        # needs the immutable flag; where neither works, /proc refuses new files.
        self.read_only = root / "read-only"
        self.read_only.mkdir()
        (self.read_only / "existing.csv").write_text("t_s\n0\n")
        self.read_only.chmod(0o555)
        self._immutable = False
        if os.access(self.read_only, os.W_OK):
            self._immutable = _set_immutable(self.read_only, True)
            if not self._immutable:
                self.read_only = Path("/proc/self")

    def _make_inputs(self) -> None:
        from studies.cli import main

        d = self.inputs
        with contextlib.redirect_stdout(None), contextlib.redirect_stderr(None):
            sim = ["simulate", "--dim", "1", "--cells-x", "20", "--steps", "8"]
            assert main([*sim, "--random", "0.2", "--out", str(d / "sim.csv")]) == 0
            assert main([*sim, "--dropout", "0.3", "--out", str(d / "dropout.csv")]) == 0
            data = ["dataset", "--kind", "extended", "--episodes", "3", "--steps", "6"]
            assert main([*data, "--dim", "1", "--cells-x", "20", "--out", str(d / "ds.npz")]) == 0
        shutil.copy(_SHIPPED, d / "model.safetensors")
        shutil.copy(_SHIPPED.with_suffix(".json"), d / "model.json")
        # A checkpoint with its weights cut short (the hash then differs).
        (d / "cut.safetensors").write_bytes(_SHIPPED.read_bytes()[:5000])
        shutil.copy(_SHIPPED.with_suffix(".json"), d / "cut.json")
        # A checkpoint whose metadata lost a field.
        meta = json.loads(_SHIPPED.with_suffix(".json").read_text())
        del meta["normalizer"]["T_std_C"]
        shutil.copy(_SHIPPED, d / "nonorm.safetensors")
        (d / "nonorm.json").write_text(json.dumps(meta))
        text = (d / "sim.csv").read_text()
        variants = {
            "bom.csv": codecs.BOM_UTF8 + text.encode(),
            "latin1.csv": text.replace("t_s", "t_µs").encode("latin-1"),
            "utf16.csv": text.encode("utf-16"),
            "nul.csv": text.encode()[:40] + b"\0" + text.encode()[40:],
            "ragged.csv": (text + "1,2\n").encode(),
            "header.csv": b"t_s,u_C,y_CEM_min\n",
            "negative.csv": text.replace(",0.0", ",-1.0").encode(),
            "columns.csv": b"t_s,u_C,y_CEM_min\n0,37,0\n1,37,1e308\n2,37,inf\n",
            "unsorted.csv": b"t_s,u_C,y_CEM_min\n0,37,0\n2,37,0\n1,37,0\n",
            "hot.csv": b"t_s,u_C,y_CEM_min\n0,99,0\n1,70,0\n2,37,0\n",
            "dt.csv": b"t_s,u_C,y_CEM_min\n0,37,0\n0.5,37,0\n1,37,0\n",
            "one.csv": b"t_s,u_C,y_CEM_min\n0,37,0\n",
            "empty.csv": b"",
            "junk.bin": bytes(range(256)) * 4,
        }
        for name, data in variants.items():
            (d / name).write_bytes(data)
        for name in ("junk.npz", "junk.toml", "junk.safetensors", "junk.rrd"):
            (d / name).write_bytes(os.urandom(300))
        (d / "junk.json").write_bytes(os.urandom(300))
        (d / "dir.npz").mkdir()
        (d / "study").mkdir()
        (d / "study" / "recording.rrd").write_bytes(os.urandom(100))
        (d / "empty-dir").mkdir()

    @contextlib.contextmanager
    def case(self) -> Iterator[Case]:
        """A fresh working directory with the fixtures a case may name."""
        self.case_no += 1
        cwd = self.root / f"case-{self.case_no}"
        cwd.mkdir()
        case = Case(self, cwd)
        try:
            yield case
        finally:
            case.close()
            shutil.rmtree(cwd, ignore_errors=True)

    def close(self) -> None:
        """Undo the read-only directory so the sandbox can be removed."""
        if self._immutable:
            _set_immutable(self.read_only, False)
        if self.read_only.is_relative_to(self.root):
            self.read_only.chmod(0o755)
        shutil.rmtree(self.root, ignore_errors=True)


class Case:
    """One case's working directory and the paths drawn for it."""

    def __init__(self, box: Sandbox, cwd: Path) -> None:
        self.box = box
        self.cwd = cwd
        self.readers: list[FifoReader] = []

    def close(self) -> None:
        """Stop FIFO readers."""
        for r in self.readers:
            r.close()

    def output(self, kind: str, suffix: str) -> str:
        """Materialise an output path of ``kind`` and return it as text."""
        c = self.cwd
        name = f"out{suffix}"
        if kind == "new":
            return str(c / name)
        if kind == "relative":
            return name
        if kind == "nested":
            return str(c / "a" / "b" / name)
        if kind == "existing":
            (c / name).write_text("old\n")
            return str(c / name)
        if kind == "directory":
            (c / "adir").mkdir(exist_ok=True)
            return str(c / "adir")
        if kind == "under-file":
            (c / "afile").write_text("x")
            return str(c / "afile" / name)
        if kind == "symlink":
            (c / f"target{suffix}").write_text("old\n")
            (c / f"link{suffix}").symlink_to(c / f"target{suffix}")
            return str(c / f"link{suffix}")
        if kind == "dangling":
            (c / f"dangling{suffix}").symlink_to(c / "nowhere" / name)
            return str(c / f"dangling{suffix}")
        if kind == "dir-symlink":
            (c / "realdir").mkdir(exist_ok=True)
            (c / "dirlink").symlink_to(c / "realdir")
            return str(c / "dirlink")
        if kind == "fifo":
            fifo = c / f"fifo{suffix}"
            os.mkfifo(fifo)
            self.readers.append(FifoReader(fifo))
            return str(fifo)
        if kind == "read-only":
            return str(self.box.read_only / name)
        if kind == "read-only-existing":
            return str(self.box.read_only / "existing.csv")
        if kind == "long":
            return str(c / ("x" * 300 + suffix))
        if kind == "odd-name":
            return str(c / f"é ü\t'quote\"{suffix}")
        if kind == "trailing-slash":
            return str(c / name) + "/"
        return kind  # a literal: "-", "/dev/null", "/dev/full", "", "."

    def input(self, name: str) -> str:
        """An input: a fixture by name, or a literal path."""
        if name.startswith("/") or name in ("-", "", ".", "missing.csv"):
            return name
        return str(self.box.inputs / name)


#: Output paths a command writes (some through a symlink, a FIFO or a device) ...
GOOD_OUTPUTS = ["new", "relative", "nested", "existing", "symlink", "dangling", "fifo"]
GOOD_OUTPUTS += ["odd-name", "-", "/dev/null"]
#: ... and paths it must refuse with one line.
BAD_OUTPUTS = ["directory", "under-file", "dir-symlink", "read-only", "read-only-existing"]
BAD_OUTPUTS += ["long", "trailing-slash", "/dev/full", "", "."]
#: CSV inputs ``estimate`` reads ...
GOOD_CSV = ["sim.csv", "dropout.csv", "bom.csv"]
#: ... and ones it must refuse (or reads with a warning-free error).
BAD_CSV = ["latin1.csv", "utf16.csv", "nul.csv", "ragged.csv", "header.csv", "negative.csv"]
BAD_CSV += ["columns.csv", "unsorted.csv", "hot.csv", "dt.csv", "one.csv", "empty.csv"]
BAD_CSV += ["junk.bin", "empty-dir", "missing.csv", "/dev/null", "/dev/zero", "/dev/urandom"]
BAD_CSV += ["-", ""]


@pytest.fixture(scope="module")
def sandbox() -> Iterator[Sandbox]:
    """The session's sandbox (module scope: the inputs are made once)."""
    box = Sandbox(Path(tempfile.mkdtemp(prefix="necrotherm-cli-fuzz-")))
    try:
        yield box
    finally:
        box.close()


# ------------------------------------------------------------------ strategies
_no_nul = nasty_number_texts.filter(lambda s: "\0" not in s)
_text = st.text(
    alphabet=st.characters(codec="utf-8", exclude_characters="\0"), max_size=12
) | st.sampled_from(["", " ", "-", "--", "-h", "--help", "é", "💥", "a\nb", "x" * 200])


_BAD_COUNTS = st.sampled_from(["0", "-1", "-0", "2.5", "1e3", "nan", "inf", "", "x", " 2", "0x10"])


@dataclass(frozen=True)
class Pool:
    """Values of one option: ``valid`` ones, and ``nasty`` ones a case may swap in."""

    valid: st.SearchStrategy[str]
    nasty: st.SearchStrategy[str]


def _pool(strategy: st.SearchStrategy[str] | Pool) -> Pool:
    return strategy if isinstance(strategy, Pool) else Pool(strategy, strategy)


def _count(lo: int, hi: int) -> Pool:
    """A small valid count, or text that is not one (never a huge valid count: too slow)."""
    return Pool(st.integers(lo, hi).map(str), _BAD_COUNTS)


def _number(valid: st.SearchStrategy[float] | None = None) -> Pool:
    """A number in ``valid`` (default: a small integer such as a seed), or a nasty text."""
    good = st.integers(0, 99).map(str) if valid is None else valid.map(repr)
    return Pool(good, _no_nul)


def _choice(valid: list[str], nasty: list[str]) -> Pool:
    """One of ``valid``, or one of ``nasty``."""
    return Pool(st.sampled_from(valid), st.sampled_from(nasty) | _text)


def _value(draw: st.DrawFn, pool: st.SearchStrategy[str] | Pool, nasty: bool = False) -> str:
    pool = _pool(pool)
    return draw(pool.nasty if nasty else pool.valid)


@st.composite
def _options(
    draw: st.DrawFn,
    pools: dict[str, st.SearchStrategy[str] | Pool | None],
    *,
    keep: float = 0.6,
) -> list[str]:
    """A random subset of ``pools`` (option -> values; None for a flag).

    Most cases set every value from the valid pool, so they reach the command's
    own checks and work; some swap in one or two nasty values. A value that
    starts with ``-`` is often attached (``--shift=-0.5``) as a user must.
    """
    chosen = [o for o in pools if draw(st.floats(0, 1)) <= keep]
    n_nasty = draw(st.sampled_from([0, 0, 0, 0, 1, 1, 1, 2, 3]))
    nasty = set(draw(st.permutations(chosen))[:n_nasty]) if chosen else set()
    argv: list[str] = []
    for option in chosen:
        pool = pools[option]
        if pool is None:
            argv.append(option)
            continue
        value = _value(draw, pool, option in nasty)
        if value.startswith("-") and draw(st.integers(0, 3)) < 3:
            argv.append(f"{option}={value}")
        else:
            argv += [option, value]
    if draw(st.integers(0, 19)) == 19:  # an unknown option or a stray positional
        argv.append(draw(st.sampled_from(["--bogus", "--steps", "extra", "-x", "--", "--out"])))
    return draw(st.permutations(argv)) if draw(st.integers(0, 19)) == 19 else argv


def _mostly(good: list[str], bad: list[str]) -> st.SearchStrategy[str]:
    """One of ``good`` three times in four, else one of ``bad``."""
    g = st.sampled_from(good)
    return st.one_of(g, g, g, st.sampled_from(bad))


def _out(suffix: str, *, stdout: bool = True) -> st.SearchStrategy[tuple[str, str]]:
    good = GOOD_OUTPUTS if stdout else [k for k in GOOD_OUTPUTS if k != "-"]
    return st.tuples(_mostly(good, BAD_OUTPUTS), st.just(suffix))


_PLANT = {
    "--dim": _choice(["1", "1", "1", "2"], ["0", "3", "1.0"]),
    "--cells-x": _count(2, 24),
    "--conductivity": _number(st.floats(0.1, 2)),
    "--perfusion": _number(st.floats(0, 10)),
}
_PROTOCOLS = Pool(
    st.sampled_from(["step-off:100", "constant:55", "pulses:2,1,2", "ramp:37,70,4", "random:1,2"])
    | plausible_protocols(),
    near_valid_protocols() | _text,
)


@st.composite
def simulate_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``simulate`` with the plant kept 1D (or a small 2D) and a few steps."""
    opts = draw(
        _options(
            {
                "--protocol": _PROTOCOLS,
                "--steps": _count(1, 8),
                "--depth-mm": _number(st.floats(0.1, 20)),
                "--alpha-error": _number(st.floats(-0.5, 0.5)),
                "--r-error": _number(st.floats(-0.5, 0.5)),
                "--random": _number(st.floats(0, 0.5)),
                "--shift": _number(st.floats(-0.5, 0.5)),
                "--noise": _choice(["uniform", "gaussian"], ["cauchy", ""]),
                "--dropout": _number(st.floats(0, 0.9)),
                "--seed": _number(),
                **_PLANT,
            }
        )
    )
    if "--dim" not in opts:
        opts = ["--dim", "1", *opts]
    if "--steps" not in opts:
        opts += ["--steps", "5"]
    if "--cells-x" not in opts:
        opts += ["--cells-x", "20"]
    out = draw(_out(".csv")) if draw(st.integers(0, 15)) < 15 else None
    return ["simulate", *opts], out


@st.composite
def dataset_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``dataset`` with a few short episodes on a 1D plant."""
    opts = draw(
        _options(
            {
                "--kind": _choice(["paper", "extended", "both"], ["other"]),
                "--episodes": _count(1, 4),
                "--steps": _count(1, 6),
                "--seed": _number(),
                "--depth-mm": _number(st.floats(0.1, 20)),
                "--method": _choice(["superposition", "direct"], ["magic"]),
                **_PLANT,
            }
        )
    )
    for option, value in (("--dim", "1"), ("--steps", "4"), ("--episodes", "2")):
        if option not in opts:
            opts += [option, value]
    if "--cells-x" not in opts:
        opts += ["--cells-x", "16"]
    return ["dataset", *opts], draw(_out(".npz", stdout=False))


_DATA_INPUTS = ["junk.npz", "dir.npz", "missing.npz", "sim.csv", "/dev/null", "/dev/zero"]


@st.composite
def train_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``train`` for at most a couple of epochs of a tiny net on the tiny dataset."""
    opts = draw(
        _options(
            {
                "--preset": _choice(["fast", "default", "paper"], ["slow"]),
                "--seed": _number(),
                "--latent": _count(0, 2),
                "--hidden": _choice(
                    ["4", "3,2", "2"], ["0", "-1", "", "a", "4,", ",", "2.5", " 4"]
                ),
                "--max-minutes": _number(st.floats(0.001, 1)),
                "--threads": _count(1, 2),
                "--quiet": None,
            }
        )
    )
    # Bounded training: always an epoch count, and no warm-up beyond one epoch.
    opts += ["--epochs", _value(draw, _count(0, 1)), "--warmup-epochs", _value(draw, _count(0, 1))]
    if "--hidden" not in opts:
        opts += ["--hidden", "4"]
    if "--quiet" not in opts and draw(st.booleans()):
        opts.append("--quiet")
    for _ in range(draw(st.integers(1, 2))):
        opts += ["--data", f"@input:{draw(_mostly(['ds.npz'], _DATA_INPUTS))}"]
    suffix = draw(_mostly([".safetensors"], [".pt", "", ".SAFETENSORS"]))
    return ["train", *opts], draw(_out(suffix, stdout=False))


_CONFIG = {
    "openloop": {"x": _text},
    "ekf": {
        "iterations": _count(1, 3),
        "nonnegative_states": _choice(["CEM_min", "T_C,CEM_min", ""], ["9", "-1", "CEM"]),
    },
    "ukf": {
        "alpha": _number(st.floats(0.01, 1)),
        "beta": _number(st.floats(0, 3)),
        "kappa": _number(st.floats(-1, 3)),
    },
    "pf": {
        "n_particles": _count(1, 50),
        "resample_threshold": _number(st.floats(0, 1)),
        "resampler": _choice(["systematic", "stratified", "multinomial"], ["x"]),
        "roughening": _number(st.floats(0, 0.1)),
        "regularization": _choice(["shrinkage_kernel", "gaussian_kernel", "none"], ["kernel"]),
        "bandwidth_scale": _number(st.floats(0.1, 3)),
        "parameter_discount": _number(st.floats(0.34, 1)),
        "process_noise_at": _choice(["particles", "mean"], ["?"]),
    },
    "fls": {
        "lag_steps": _count(1, 5),
        "huber_k": Pool(st.floats(0.1, 5).map(repr) | st.just("none"), _no_nul),
        "relinearize_threshold": _number(st.floats(0, 1)),
        "relinearize_skip": _count(1, 5),
        "wildfire_threshold": _number(st.floats(0, 1)),
        "prior_jitter": _number(st.floats(0, 1e-6)),
        "factorization": _choice(["qr", "cholesky"], ["lu"]),
    },
}
_MODELS = Pool(
    st.sampled_from(["default", "paper", "@input:model.safetensors"]),
    st.sampled_from(
        [
            *("@input:cut.safetensors", "@input:nonorm.safetensors", "@input:junk.safetensors"),
            *("@input:sim.csv", "nope", "@input:missing.safetensors", "/dev/null"),
        ]
    ),
)


@st.composite
def estimate_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``estimate`` on one of the small CSVs, with any estimator and its settings."""
    estimator = draw(st.sampled_from([*_ESTIMATORS, *_ESTIMATORS, "kalman", ""]))
    opts = draw(
        _options(
            {
                "--model": _MODELS,
                "--seed": _number(),
                "--random-halfwidth": _number(st.floats(0, 0.9)),
                "--noise": _choice(["uniform", "gaussian"], ["x"]),
                "--prior-T": _number(st.floats(30, 70)),
                "--prior-T-std": _number(st.floats(0, 3)),
                "--prior-CEM-std": _number(st.floats(0, 1)),
                "--q-scale": _number(st.floats(0.1, 10)),
                "--latent-std": _number(st.floats(0, 0.1)),
                "--allow-raw-doses": None,
            },
            keep=0.3,
        )
    )
    pools = _CONFIG.get(estimator, {})
    known = [k for k in pools if k != "x"]  # openloop takes no settings: "x" is always bogus
    keys = st.sampled_from(known) if known else st.nothing()
    if draw(st.integers(0, 4)) == 4:
        keys = keys | st.sampled_from([*pools, "bogus"])
    for key in draw(st.lists(keys, max_size=3, unique=True)) if not keys.is_empty else []:
        value = _value(draw, pools.get(key, _text), draw(st.integers(0, 3)) == 3)
        forms = [f"{key}={value}"] * 18 + [key, f"={value}"]
        opts += ["--config", draw(st.sampled_from(forms))]
    if estimator in ("pf",) and not any(o.startswith("n_particles") for o in opts):
        opts += ["--config", "n_particles=40"]
    model = [] if "--model" in opts else ["--model", "@input:model.safetensors"]
    csv = f"@input:{draw(_mostly(GOOD_CSV, BAD_CSV))}"
    return ["estimate", csv, "--estimator", estimator, *model, *opts], draw(_out(".csv"))


# Study TOML: a tiny valid study, then perturbed.
_TINY_STUDY = {
    "runs": 1,
    "steps": 4,
    "seed": 0,
    "representative_runs": 1,
    "plant": {"dim": 1, "cells_x": 16},
    "estimators": [{"name": "ekf"}],
}
_SMALL_INT = st.integers(-2, 5)
_STUDY_VALUES = st.one_of(
    _SMALL_INT,
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e308, 1e12, 0.5, 2**63 - 1, -(2**63), 46.0, 70.0, 37.0]),
    st.booleans(),
    st.sampled_from(["", "x", "ekf", "pf", "uniform", "gaussian", "constant:70", "random:1,2"]),
    st.lists(_SMALL_INT, max_size=2),
)
# Values for fields whose size sets the cost of a run: small, or invalid. Only the
# study's own sizes have an upper bound; an estimator's (n_particles, lag_steps)
# have none, so a huge one would be a huge allocation, not an error.
_SIZE_KEYS = {"runs", "steps", "cells_x", "n_particles", "lag_steps", "iterations"}
_SIZE_VALUES = st.one_of(_SMALL_INT, st.sampled_from([0, -1, 2.5, "4", True]))
_BOUNDED_SIZE_VALUES = _SIZE_VALUES | st.sampled_from([10**9, 2**63 - 1])


@st.composite
def study_toml(draw: st.DrawFn) -> dict:
    """A tiny study, open or closed loop, with one to three fields set to nasty values."""
    doc = json.loads(json.dumps(_TINY_STUDY))
    doc["kind"] = draw(st.sampled_from(["open_loop", "closed_loop"] * 4 + ["sideways"]))
    names = draw(st.lists(st.sampled_from(_ESTIMATORS), min_size=1, max_size=3, unique=True))
    doc["estimators"] = [{"name": n} for n in names]
    for e in doc["estimators"]:
        if e["name"] == "pf":
            e["settings"] = {"n_particles": draw(st.integers(5, 30))}
    if draw(st.booleans()):
        doc["conditions"] = [
            {
                "d_alpha": draw(st.sampled_from([0.0, 0.2, -0.2])),
                "random_halfwidth": draw(st.sampled_from([0.0, 0.2])),
                "protocol": _value(draw, _PROTOCOLS, draw(st.integers(0, 3)) == 3),
            }
        ]
    if doc["kind"] == "closed_loop" and draw(st.booleans()):
        doc["stop"] = {"rules": draw(st.sampled_from([["paper"], ["predictive"], ["paper", "x"]]))}
        doc["stop"]["horizon_s"] = draw(st.sampled_from([5.0, 20.0, 1e9, 1e300, -1.0]))
    fields = {
        "": ["name", "seed", "model", "q_scale", "latent_std", "eval_until_s", "steps", "runs"],
        "plant": ["dim", "cells_x", "depth_m"],
        "stop": ["T_limit_C", "buffer_C", "margin_C", "z", "horizon_s", "cem_target_min"],
        "measurement": ["rel_std", "floor_min"],
        "prior": ["T_std_C", "cem_std_min"],
        "conditions": ["d_alpha", "d_R", "shift", "noise", "dropout_prob", "protocol"],
        "estimators": ["settings", "label"],
    }
    for _ in range(draw(st.integers(0, 3))):
        table = draw(st.sampled_from(sorted(fields)))
        key = draw(st.sampled_from(fields[table]))
        if key in ("runs", "steps", "cells_x"):
            value = draw(_BOUNDED_SIZE_VALUES)
        else:
            value = draw(_SIZE_VALUES if key in _SIZE_KEYS else _STUDY_VALUES)
        if key == "horizon_s" and isinstance(value, int | float) and value > 100:
            value = draw(st.sampled_from([5.0, 20.0, 1e300]))
        if table == "":
            doc[key] = value
        elif table in ("conditions", "estimators"):
            doc.setdefault(table, [{}])
            if not doc[table]:
                doc[table] = [{}]
            doc[table][0][key] = value
        else:
            doc.setdefault(table, {})[key] = value
    if doc.get("model") not in (None, "default", "paper"):
        doc["model"] = draw(st.sampled_from(["default", "paper", "nope", ""]))
    return doc


@st.composite
def study_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None, dict | None]:
    """``study`` on a tiny TOML file (or a junk input), local executor mostly."""
    doc = draw(study_toml())
    opts = draw(
        _options(
            {
                "--runs": _count(1, 2),
                "--executor": _choice(["local", "local", "local", "process"], ["x"]),
                "--workers": _choice(["1", "2"], ["0", "-1", "x", "1025"]),
                "--resume": None,
                "--no-recording": None,
            },
            keep=0.4,
        )
    )
    if "--executor" not in opts:
        opts += ["--executor", "local"]
    if "--no-recording" not in opts and draw(st.integers(0, 3)) < 3:
        opts.append("--no-recording")
    study = draw(
        st.sampled_from(
            ["@study"] * 16 + ["@input:junk.toml", "fig99", "@input:sim.csv", "@input:empty-dir"]
        )
    )
    return ["study", study, *opts], draw(_out("", stdout=False)), doc


@st.composite
def demo_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``demo`` shortened to one run of a few steps."""
    opts = draw(
        _options(
            {
                "--estimators": _choice(["ekf", "ekf,pf", "openloop"], ["", "x", "ekf,", " ekf"]),
                "--model": _MODELS,
                "--executor": _choice(["local"], ["x"]),
            },
            keep=0.4,
        )
    )
    bad = draw(st.integers(0, 5)) - 3  # which of the three sizes is nasty (mostly none)
    opts += ["--runs", _value(draw, _count(1, 1), bad == 0)]
    opts += ["--steps", _value(draw, _count(2, 5), bad == 1)]
    opts += ["--particles", _value(draw, _count(5, 20), bad == 2)]
    if "--estimators" not in opts:
        opts += ["--estimators", "ekf"]
    if "--executor" not in opts:
        opts += ["--executor", "local"]
    out = draw(st.none() | _out("", stdout=False))
    return ["demo", *opts], out


@st.composite
def view_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``view`` on a study directory, a .rrd file, or anything else."""
    target = draw(
        st.sampled_from(
            ["@input:study", "@input:junk.rrd", "@input:empty-dir", "@input:sim.csv", "missing"]
        )
        | _text
    )
    return ["view", target, *draw(st.lists(st.sampled_from(["--x", "y"]), max_size=1))], None


@st.composite
def toplevel_argv(draw: st.DrawFn) -> tuple[list[str], tuple[str, str] | None]:
    """``estimators``, help, no command, or garbage."""
    argv = draw(
        st.one_of(
            st.just(["estimators"]),
            st.lists(st.sampled_from(["estimators", "--help", "-h", "x", "--x"]), max_size=3),
            st.lists(_text, max_size=3),
            st.sampled_from([[], ["--version"], ["simulate", "--help"], ["study", "-h"]]),
        )
    )
    return list(argv), None


# --------------------------------------------------------------------- running
def _materialise(
    argv: list[str], out: tuple[str, str] | None, case: Case, doc: dict | None = None
) -> list[str]:
    """Replace ``@input:`` and ``@study`` markers with real paths; append ``--out``."""
    real = []
    for a in argv:
        if a.startswith("@input:"):
            a = case.input(a.removeprefix("@input:"))
        elif a == "@study":
            path = case.cwd / "s.toml"
            path.write_text(dumps(doc or {}), encoding="utf-8")
            a = str(path)
        real.append(a)
    if out is not None:
        real += ["--out", case.output(*out)]
    return real


def _record(finding: Finding) -> bool:
    """Count a finding; True when it is known or was already seen in a long run."""
    first, n = FINDINGS.get(finding.signature, (finding, 0))
    FINDINGS[finding.signature] = (first, n + 1)
    return is_known(finding.signature) or (bool(FUZZ_SECONDS) and n > 0)


_DEADLINES: dict[str, float] = {}


def _fuzz(
    name: str,
    strategy: st.SearchStrategy,
    sandbox: Sandbox,
    monkeypatch: pytest.MonkeyPatch,
    *,
    examples: int,
) -> None:
    """Run ``strategy``'s argument lists through the CLI: default round, or the time budget."""
    # No viewer window, no colour codes, no progress-bar terminal tricks.
    for var in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    budget = FUZZ_SECONDS * _SHARES[name]
    end = time.monotonic() + budget
    new: list[Finding] = []

    def one(drawn: tuple) -> None:
        if budget and time.monotonic() > end:
            return
        argv, out, *rest = drawn
        with sandbox.case() as case:
            real = _materialise(argv, out, case, rest[0] if rest else None)
            result = run_case(real, cwd=case.cwd, limit_s=_CASE_LIMIT_S)
        count_case(f"cli/{name}")
        finding = judge(result)
        for w in dict.fromkeys(result.warnings):
            key = f"{name}: exit {result.code}: {w[:120]}"
            first, n = WARNINGS.get(key, (tuple(real), 0))
            WARNINGS[key] = (first, n + 1)
        if _LOG:
            last = (strip_progress(result.stderr) or [""])[-1][:160]
            with open(_LOG, "a", encoding="utf-8") as log:
                log.write(
                    f"{name}\trc={result.code}\t{result.seconds:.2f}s\t"
                    f"{finding.signature if finding else 'ok'}\t{real!r}\t{last}\n"
                )
        if finding is None or _record(finding):
            return
        if FUZZ_SECONDS:
            new.append(finding)  # a long run collects every distinct failure
            return
        detail = result.stderr[-2000:]
        raise AssertionError(
            f"{finding.signature}\nargv: {finding.argv!r}\nlast line: {finding.last_line}\n"
            f"stderr:\n{detail}"
        ) from result.exc

    def make(s: settings) -> Callable[[], None]:
        return s(given(strategy)(one))

    base = {
        "deadline": None,
        "database": None,
        "suppress_health_check": list(HealthCheck),
        "report_multiple_bugs": False,
    }
    if not budget:
        make(settings(max_examples=examples, derandomize=True, **base))()
        return
    round_no = 0
    while time.monotonic() < end:
        # Seeded rounds: a long run is reproducible round by round.
        test = make(settings(max_examples=25, derandomize=False, phases=_NO_SHRINK, **base))
        hypothesis_seed(round_no)(test)()
        round_no += 1
    if new:
        lines = [f"{f.signature}\n    argv: {f.argv!r}\n    {f.last_line}" for f in new]
        pytest.fail(f"{len(new)} new CLI failure(s):\n" + "\n".join(lines), pytrace=False)


def _phases() -> tuple:
    from hypothesis import Phase

    return (Phase.generate,)


_NO_SHRINK = _phases()


def test_simulate(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("simulate", simulate_argv(), sandbox, monkeypatch, examples=8)


def test_dataset(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("dataset", dataset_argv(), sandbox, monkeypatch, examples=6)


def test_train(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("train", train_argv(), sandbox, monkeypatch, examples=3)


def test_estimate(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("estimate", estimate_argv(), sandbox, monkeypatch, examples=8)


def test_study(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("study", study_argv(), sandbox, monkeypatch, examples=4)


# A demo case takes 5-10 s (figures and a recording): not in the default suite.
@pytest.mark.slow
def test_demo(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("demo", demo_argv(), sandbox, monkeypatch, examples=1)


def test_view(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("view", view_argv(), sandbox, monkeypatch, examples=6)


def test_toplevel(sandbox: Sandbox, monkeypatch: pytest.MonkeyPatch) -> None:
    _fuzz("toplevel", toplevel_argv(), sandbox, monkeypatch, examples=6)
