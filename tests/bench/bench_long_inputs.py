"""Open-loop error of the shipped models on long, regulated treatments (held out).

Run with ``make bench`` (or ``pytest -s -m bench tests/bench/bench_long_inputs.py``).
Twenty 1500 s episodes of :func:`plant.dataset.regulated_inputs` (a safety governor
holding the target at 42-50 C, slow modulations and staircases; seed 1, which no
shipped model was trained on: their datasets have no regulated episodes at all) on
the 2D FEM at 5 mm. Prints each model's max ``|T error|`` over the whole episode and
over its first 500 s (the length of the training episodes). Issue 14's target is
0.2 C over the whole 1500 s. Nothing here asserts a value.
"""

from __future__ import annotations

import numpy as np
import pytest

from nss import load_dynamics
from plant.dataset import PlantConfig, make_regulated_dataset

pytestmark = pytest.mark.bench


def test_open_loop_error_on_long_regulated_treatments() -> None:
    ds = make_regulated_dataset(PlantConfig(), n_episodes=20, steps=1500, seed=1)
    print(
        f"\n{ds.n_episodes} regulated episodes of {ds.n_steps} s, T at 5 mm "
        f"{ds.T_C.min():.1f}-{ds.T_C.max():.1f} C, "
        f"median {np.median((ds.T_C > 42.0).sum(axis=1)):.0f} s above 42 C"
    )
    for name in ("default", "parametric"):
        dyn = load_dynamics(name)  # the parametric model at its nominal parameters
        x0 = np.broadcast_to(dyn.rest_state(), (ds.n_episodes, dyn.dim))
        T = dyn.rollout(x0, ds.u_C)[..., 0]
        err = np.abs(T - ds.T_C)
        whole, first = err.max(axis=1), err[:, :501].max(axis=1)
        print(
            f"  {name:10s}: max |T error| over 1500 s {whole.mean():.2f} C on average "
            f"(worst {whole.max():.2f}; target 0.2), over the first 500 s "
            f"{first.mean():.3f} C (worst {first.max():.3f})"
        )
