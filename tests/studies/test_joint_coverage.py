"""A small Monte Carlo of joint estimation: under Table II's errors every filter's 95 % band
covers the truth (slow: 20 runs of 300 steps on the 2D plant).

``mm`` grids the sensor shift, as the ``joint`` preset's does (over all three parameters
on its default grid it covered 0.80 with the five-latent ``parametric``, 0.87 with the
earlier one: the grid is coarser than the model is accurate). The particle filter has
1,000 particles: at 500 it covered 0.849 here (0.851 with the earlier model), at the
threshold either way.
"""

from __future__ import annotations

import numpy as np
import pytest

from studies.config import study_from_dict
from studies.runs import RunSpec, execute_run

FILTERS = ("ekf", "ukf", "pf", "fls", "mm")


@pytest.mark.slow
def test_every_filter_covers_the_truth_under_alpha_and_R_errors() -> None:
    study = study_from_dict(
        {
            "name": "joint-coverage",
            "runs": 20,
            "steps": 300,
            "seed": 21,
            "model": "parametric",
            "measurement": {"estimate_shift": True},
            "conditions": [{"d_alpha": 0.2, "d_R": -0.2, "random_halfwidth": 0.2}],
            "estimators": [
                "ekf",
                "ukf",
                {"name": "pf", "settings": {"n_particles": 1000}},
                {"name": "fls", "settings": {"lag_steps": 20}},
                {"name": "mm", "settings": {"grid_states": ["sensor_shift"]}},
            ],
            "bayes": False,
        }
    )
    runs = [execute_run(RunSpec(study, 0, r)) for r in range(study.runs)]
    for name in FILTERS:
        coverage = np.mean([r.metrics[name]["coverage95"] for r in runs])
        assert coverage >= 0.85, (name, coverage)
    # the parameters are learnt: d_alpha and d_R within 0.05 of the truth on average
    for name in ("ekf", "ukf"):
        d_alpha = np.mean([r.metrics[name]["d_alpha_mean_end"] for r in runs])
        d_R = np.mean([r.metrics[name]["d_R_mean_end"] for r in runs])
        assert abs(d_alpha - 0.2) < 0.05 and abs(d_R + 0.2) < 0.05, (name, d_alpha, d_R)
