"""``necrotherm demo`` end to end (short settings) and ``necrotherm view``."""

from __future__ import annotations

import json

import pytest

from studies.cli import main
from studies.commands import view
from studies.figures import figure_names

FAST = ["--runs", "1", "--steps", "40", "--estimators", "openloop,ekf", "--executor", "local"]


def _outputs_complete(out) -> None:
    for name in ("summary.json", "runs.csv", "report.md", "recording.rrd", "study.json"):
        assert (out / name).is_file(), name
    study = json.loads((out / "study.json").read_text())["config"]
    assert study["name"] == "demo"
    assert study["stop"]["T_limit_C"] == 46.0 and study["stop"]["buffer_C"] == 1.5
    for c in study["conditions"]:
        assert (c["d_alpha"], c["d_R"], c["random_halfwidth"]) == (0.2, -0.2, 0.2)
    for name in ("overview.png", "table2_estimates.png", "table2_errors.png"):
        assert (out / "figures" / name).is_file()
        assert f"figures/{name}" in (out / "report.md").read_text()


def test_demo_writes_everything_and_replaces_an_earlier_demo(tmp_path, capsys) -> None:
    out = tmp_path / "necrotherm-demo"
    assert main(["demo", "--out", str(out), *FAST]) == 0
    text = capsys.readouterr().out
    _outputs_complete(out)
    assert f"necrotherm view {out}" in text
    assert "ekf/paper" in text and "ekf/predictive" in text and "oracle" in text
    (out / "stale.txt").write_text("from the earlier demo")
    assert main(["demo", "--out", str(out), *FAST]) == 0
    _outputs_complete(out)
    assert not (out / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["necrotherm-demo"]  # no temporaries


def test_demo_refuses_to_replace_other_directories(tmp_path, capsys) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "precious.txt").write_text("keep")
    assert main(["demo", "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "not an earlier demo" in err
    assert (out / "precious.txt").read_text() == "keep"


def test_demo_rejects_bad_options(tmp_path, capsys) -> None:
    assert main(["demo", "--out", str(tmp_path / "d"), "--runs", "0"]) == 2
    assert main(["demo", "--out", str(tmp_path / "d"), "--estimators", "nope"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 2
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
def test_demo_default_settings(tmp_path, capsys) -> None:
    """The demo as shipped (all estimators, both stop rules), with two runs."""
    out = tmp_path / "necrotherm-demo"
    assert main(["demo", "--out", str(out), "--runs", "2", "--workers", "2"]) == 0
    _outputs_complete(out)
    records = json.loads((out / "summary.json").read_text())["records"]
    labels = {r["estimator"] for r in records}
    for name in ("openloop", "ekf", "ukf", "pf", "fls"):
        assert {f"{name}/paper", f"{name}/predictive"} <= labels
    assert len(list((out / "figures").glob("*.png"))) == len(figure_names_demo())


def figure_names_demo() -> list[str]:
    from studies.commands.demo import demo_study

    return figure_names(demo_study())


# ----------------------------------------------------------------- view
def test_view_without_display_prints_the_web_viewer_command(tmp_path, capsys, monkeypatch):
    rrd = tmp_path / "recording.rrd"
    rrd.write_bytes(b"RRF2")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(view, "has_display", lambda: False)
    assert main(["view", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "No display" in out
    assert "--web-viewer" in out and str(rrd) in out


def test_view_with_display_starts_the_viewer(tmp_path, monkeypatch) -> None:
    rrd = tmp_path / "x.rrd"
    rrd.write_bytes(b"RRF2")
    calls = []
    monkeypatch.setattr(view, "has_display", lambda: True)
    monkeypatch.setattr("subprocess.call", lambda cmd: calls.append(cmd) or 0)
    assert main(["view", str(rrd)]) == 0
    assert calls and calls[0][-1] == str(rrd) and calls[0][0].endswith("rerun")


def test_view_missing_recording_is_one_line(tmp_path, capsys) -> None:
    assert main(["view", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no recording" in err
    assert main(["view", str(tmp_path)]) == 2  # a directory without recording.rrd


def test_view_refuses_a_file_that_is_not_a_recording(tmp_path, capsys) -> None:
    """A CSV given as the recording: one line, no viewer started."""
    bogus = tmp_path / "sim.rrd"
    bogus.write_text("t_s,u_C\n")
    assert main(["view", str(bogus)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "is not a rerun recording" in err


def test_has_display() -> None:
    assert not view.has_display({}, "linux")
    assert view.has_display({"DISPLAY": ":0"}, "linux")
    assert view.has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert view.has_display({}, "darwin")


def test_control_demo_runs_mpc_beside_the_governor_and_the_stop_rules(tmp_path, capsys) -> None:
    out = tmp_path / "control"
    short = ["--runs", "1", "--steps", "60", "--executor", "local"]
    assert main(["demo", "--control", "--out", str(out), *short]) == 0
    text = capsys.readouterr().out
    assert text.startswith("Control demo (Table II")
    head = next(line for line in text.splitlines() if line.startswith("condition"))
    assert head.split()[-2:] == ["ablated", "t_abl_s"]
    study = json.loads((out / "study.json").read_text())["config"]
    assert study["name"] == "demo-control" and study["kind"] == "closed_loop"
    assert [c["name"] for c in study["controllers"]] == ["governor", "mpc", "paper", "predictive"]
    assert [e["name"] for e in study["estimators"]] == ["ekf"]
    labels = {r["estimator"] for r in json.loads((out / "summary.json").read_text())["records"]}
    assert labels == {"oracle", "governor", "ekf/mpc", "ekf/paper", "ekf/predictive"}
    assert "Ablation control:" in (out / "report.md").read_text()
    assert main(["demo", "--control", "--estimators", "ekf", "--out", str(out)]) == 2
    assert "--estimators does not apply to --control" in capsys.readouterr().err


def test_control_demo_defaults() -> None:
    from studies.commands.demo import CONTROL_STEPS, control_study

    study = control_study()
    assert (study.runs, study.steps) == (3, CONTROL_STEPS)
    (table2,) = study.conditions
    assert (table2.d_alpha, table2.d_R, table2.random_halfwidth) == (0.2, -0.2, 0.2)
    assert study.total_runs == 3  # the preset's 100 runs of Table II do not carry over
