"""``necrotherm view``: open a study's recording in the rerun viewer."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "open a study's recording (DIR or FILE.rrd) in the rerun viewer"

# The first bytes of every file rerun's RecordingStream.save writes (rerun 0.41: "RRF2").
_RRD_MAGIC = b"RRF"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    parser.add_argument(
        "path", metavar="DIR|FILE.rrd", help="study directory (its recording.rrd) or a .rrd file"
    )


def has_display(environ: dict[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a native viewer window can open (X11/Wayland set, or macOS/Windows)."""
    import os
    import sys

    env = os.environ if environ is None else environ
    plat = sys.platform if platform is None else platform
    if plat in ("darwin", "win32"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def recording_file(path: str) -> Path:
    """The .rrd file named by a study directory or a file path; DataError if missing."""
    from plant.errors import DataError

    p = Path(path)
    if p.is_dir():
        p = p / "recording.rrd"
    if not p.is_file():
        raise DataError(f"no recording at {p} (run `necrotherm study` or `necrotherm demo` first)")
    try:
        with p.open("rb") as f:
            magic = f.read(len(_RRD_MAGIC))
    except OSError as exc:
        raise DataError(f"cannot read {p}: {exc.strerror or exc}") from None
    if magic != _RRD_MAGIC:
        raise DataError(f"{p} is not a rerun recording (an .rrd file starts with {_RRD_MAGIC!r})")
    return p


def rerun_command() -> list[str]:
    """The ``rerun`` executable of the installed rerun-sdk (beside this interpreter)."""
    import shutil
    import sys

    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return [str(beside)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def run(args: argparse.Namespace) -> int:
    """Open the viewer, or print the web-viewer command when there is no display."""
    import shlex
    import subprocess

    path = recording_file(args.path)
    cmd = rerun_command()
    if not has_display():
        web = shlex.join([*cmd, "--web-viewer", str(path)])
        print("No display found ($DISPLAY and $WAYLAND_DISPLAY are unset). Serve the recording")
        print("to a browser instead (the command prints the address to open):")
        print(f"  {web}")
        return 0
    return subprocess.call([*cmd, str(path)])
