"""README's tour stays true: its runnable snippets run, its files exist.

Shell blocks marked ```` ```sh runnable ```` run in order in one temporary directory
with ``.venv/bin`` first on PATH and no display, with settings shortened where the
README shows the full command (the demo gets one run, two estimators, 40 s).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from studies.config import study_from_dict
from tests.conftest import HANG_TIMEOUT_S

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
_BLOCK = re.compile(r"^```([^\n]*)\n(.*?)^```\s*$", re.S | re.M)

#: Appended to commands whose full-size version the README shows.
SHORTEN = {
    "necrotherm demo": "--runs 1 --steps 40 --estimators openloop,ekf --executor local",
    "necrotherm study": "--executor local",
}


def blocks(info: str) -> list[str]:
    """Code blocks of README whose info string is ``info``."""
    return [body for tag, body in _BLOCK.findall(README.read_text()) if tag.strip() == info]


def shorten(script: str) -> str:
    """Add the short settings to the commands of :data:`SHORTEN` (not inside heredocs)."""
    out = []
    for line in script.splitlines():
        for prefix, extra in SHORTEN.items():
            if line.startswith(prefix):
                cmd, sep, comment = line.partition("#")
                line = f"{cmd.rstrip()} {extra}" + (f"  #{comment}" if sep else "")
        out.append(line)
    return "\n".join(out) + "\n"


def test_readme_has_runnable_snippets_and_its_figure() -> None:
    runnable = blocks("sh runnable")
    assert any("necrotherm demo" in b for b in runnable)
    assert any("necrotherm view" in b for b in runnable)
    assert any("necrotherm estimate" in b for b in runnable)
    text = README.read_text()
    for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (ROOT / target).is_file(), target
    assert text.index("make demo") < text.index("## A short tour")  # set-up commands first


def test_readme_shell_snippets_run(tmp_path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["MPLBACKEND"] = "Agg"
    for i, block in enumerate(blocks("sh runnable")):
        proc = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", shorten(block)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=HANG_TIMEOUT_S,
        )
        assert proc.returncode == 0, f"snippet {i} failed:\n{block}\n{proc.stderr[-3000:]}"
        if "necrotherm view" in block:
            assert "--web-viewer" in proc.stdout  # no display here
    demo = tmp_path / "necrotherm-demo"
    for name in ("report.md", "recording.rrd", "summary.json", "runs.csv", "study.json"):
        assert (demo / name).is_file(), name
    assert list((demo / "figures").glob("*.png"))
    assert (tmp_path / "results" / "my-study" / "report.md").is_file()
    header = (tmp_path / "est.csv").read_text().splitlines()[0]
    assert header == "t_s,T_mean_C,T_std_C,CEM_mean_min,CEM_std_min"


def test_readme_study_with_controllers_and_errors_loads() -> None:
    (text,) = blocks("toml study")
    study = study_from_dict(tomllib.loads(text))
    assert [r.label for r in study.rows()] == [
        "oracle",
        "ekf/paper",
        "ekf/predictive-z3",
        "pf/paper",
    ]
    spread = study.conditions[1]
    assert spread.has_spreads and spread.d_alpha.sd == 0.05
    sparse = study.conditions[2]
    assert [type(e).__name__ for e in sparse.error_models()] == ["SensorShift", "Dropout"]
    assert study.runs_of(sparse) == 50 and study.runs_of(spread) == 20
    assert study.rows()[2].controller.settings_with(study.stop)["z"] == 3.0


def test_readme_plugin_snippets_are_valid() -> None:
    (entry_points,) = blocks("toml")
    assert tomllib.loads(entry_points)["project"]["entry-points"]["necrotherm.estimators"]
    (code,) = blocks("python")
    # The same test, run against a shipped estimator in place of the plug-in.
    namespace: dict = {}
    exec(compile(code.replace("mypkg.estimator", "estimators.ekf"), "README", "exec"), namespace)
    checks = namespace["check_estimator"](namespace["make"])
    assert checks
    for check in checks:
        namespace["test_conformance"](check)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("necrotherm demo", f"necrotherm demo {SHORTEN['necrotherm demo']}"),
        (
            "necrotherm study a.toml --out x  # c",
            "necrotherm study a.toml --out x --executor local  # c",
        ),
        ("necrotherm view d", "necrotherm view d"),
    ],
)
def test_shorten(line: str, expected: str) -> None:
    assert shorten(line) == expected + "\n"


def test_readme_script_runs_as_written(tmp_path) -> None:
    (script,) = blocks("python runnable")
    assert len(script.strip().splitlines()) <= 12  # a short script, as the README promises
    (tmp_path / "script.py").write_text(script)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, "script.py"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=HANG_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    head, _, *rows = proc.stdout.splitlines()
    assert head.split() == ["estimator", "bayes", "ekf", "ukf"]
    assert [r.split()[0] for r in rows] == [
        "alpha+20pct_random20pct",
        "alpha-20pct_random20pct",
        "random20pct",
    ]
    assert (tmp_path / "results" / "alpha-sweep" / "recording.rrd").is_file()
