"""Figures: every expected PNG exists, has the documented size and is not blank."""

from __future__ import annotations

import re

import numpy as np
import pytest
from matplotlib.image import imread

from studies.figures import DPI, FIGSIZE_IN, estimator_color, figure_names, write_figures
from studies.montecarlo import StudyResults
from tests.studies.test_recording import tiny_results


@pytest.fixture(scope="module", params=["open_loop", "closed_loop"])
def results(request, tmp_path_factory) -> StudyResults:
    return tiny_results(tmp_path_factory.mktemp(request.param), request.param)


def test_every_figure_is_written_with_its_size_and_content(results) -> None:
    written = write_figures(results)
    expected = [results.out_dir / "figures" / n for n in figure_names(results.study)]
    assert written == expected
    for path in written:
        kind = "overview" if path.stem == "overview" else path.stem.rsplit("_", 1)[1]
        w_in, h_in = FIGSIZE_IN[kind]
        img = imread(path)
        assert img.shape[:2] == (round(h_in * DPI), round(w_in * DPI)), path.name
        gray = img[..., :3].mean(axis=-1)
        assert gray.std() > 0.05, f"{path.name} looks blank"
        # Not just axes: a good share of pixels carry colour or ink.
        assert np.mean(gray < 0.9) > 0.02, path.name
    assert not list((results.out_dir / "figures").glob(".*"))  # no temporaries left


def test_figures_read_results_only(results, monkeypatch) -> None:
    import studies.runs

    def boom(*args, **kwargs):
        raise AssertionError("figures must not re-run the study")

    monkeypatch.setattr(studies.runs, "execute_run", boom)
    monkeypatch.setattr(studies.runs, "assumed_dynamics", boom)
    assert write_figures(results)


def test_palette_is_stable_and_distinct() -> None:
    shipped = ["openloop", "ekf", "ukf", "pf", "fls", "oracle"]
    colors = [estimator_color(n) for n in shipped]
    assert len(set(colors)) == len(colors)
    assert all(re.fullmatch(r"#[0-9a-f]{6}", c) for c in colors)
    assert estimator_color("ekf/paper") == estimator_color("ekf")
    assert estimator_color("ekf/predictive") != estimator_color("ekf")
    assert estimator_color("myfilter") == estimator_color("myfilter")  # plug-ins: stable hash


def test_a_control_figure_only_where_a_controller_does_more_than_stop() -> None:
    from studies.config import study_from_dict

    base = {"name": "s", "kind": "closed_loop", "estimators": ["ekf"]}
    assert figure_names(study_from_dict(base)) == [
        "overview.png",
        "nominal_estimates.png",
        "nominal_errors.png",
    ]
    control = study_from_dict({**base, "controllers": ["governor", "mpc", "paper"]})
    assert figure_names(control)[-1] == "nominal_control.png"
    assert "nominal_control.png" not in figure_names(study_from_dict({"name": "open"}))
