"""Open-loop error of the shipped models on long, regulated treatments (held out).

Run with ``make bench`` (or ``pytest -s -m bench tests/bench/bench_long_inputs.py``).
Twenty 1500 s episodes of :func:`plant.dataset.regulated_inputs` (a safety governor
holding the target at 42-50 C, slow modulations and staircases; seed 1, which no
shipped model was trained on: their datasets have no regulated episodes at all) on
the 2D FEM at 5 mm. Prints each model's max ``|T error|`` over the whole episode and
over its first 500 s (the length of the paper's episodes). Issue 14's target is
0.2 C over the whole 1500 s. Nothing here asserts a value.

Why the shipped ``default`` and ``parametric`` have five latent states: the temperature
at the depth is a linear system of the surface temperature, so the order a linear
state-space model needs (the temperature and ``n - 1`` latent states) shows how many
states long treatments take. The second benchmark realises the FEM's exact impulse
response at each order (Ho-Kalman truncation) and prints the same errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from nss import load_dynamics
from plant.bioheat import step_response
from plant.dataset import PlantConfig, make_paper_dataset, make_regulated_dataset

pytestmark = pytest.mark.bench


def test_open_loop_error_on_long_regulated_treatments() -> None:
    plant = PlantConfig()
    ds = make_regulated_dataset(plant, n_episodes=20, steps=1500, seed=1)
    under = make_regulated_dataset(
        plant, n_episodes=40, steps=1500, seed=1, halfwidth=0.3, n_alpha=7
    )  # the same kind of inputs, each episode under its own d_alpha and d_R in +-30 %
    paper = make_paper_dataset(plant)
    print(
        f"\n{ds.n_episodes} regulated episodes of {ds.n_steps} s, T at 5 mm "
        f"{ds.T_C.min():.1f}-{ds.T_C.max():.1f} C, "
        f"median {np.median((ds.T_C > 42.0).sum(axis=1)):.0f} s above 42 C"
    )
    for name in ("default", "parametric"):
        dyn = load_dynamics(name)  # the parametric model at its nominal parameters
        err = _errors(dyn, ds)
        whole, first = err.max(axis=1), err[:, :501].max(axis=1)
        step_offs = _errors(dyn, paper).max()
        print(
            f"  {name:10s}: max |T error| over 1500 s {whole.mean():.3f} C on average "
            f"(worst {whole.max():.3f}; target 0.2), over the first 500 s "
            f"{first.mean():.3f} C (worst {first.max():.3f}); the paper's 500 step-offs "
            f"{step_offs:.3f} C"
        )
        if dyn.arch.parameters:
            e = _errors(dyn, under).max(axis=1)
            print(
                f"  {name:10s}: {under.n_episodes} episodes under d_alpha, d_R in +-30 %: "
                f"{e.mean():.3f} C on average (worst {e.max():.3f})"
            )


def _errors(dyn, ds) -> np.ndarray:
    """``|T error| (E, K + 1)`` of ``dyn`` open loop on ``ds``, at each episode's parameters."""
    x0 = np.tile(dyn.rest_state(), (ds.n_episodes, 1))
    for name in dyn.arch.parameters:
        x0[:, dyn.state_names.index(name)] = ds.parameters.get(name, 0.0)
    return np.abs(dyn.rollout(x0, ds.u_C)[..., 0] - ds.T_C)


def _realisation(g: np.ndarray, order: int, rows: int = 400) -> tuple[np.ndarray, ...]:
    """Ho-Kalman: ``(A, B, C)`` of ``order`` from the Markov parameters ``g``."""
    H0 = np.array([g[i : i + rows] for i in range(rows)])
    H1 = np.array([g[i + 1 : i + 1 + rows] for i in range(rows)])
    U, S, Vt = np.linalg.svd(H0)
    sq = np.sqrt(S[:order])
    O, Cc = U[:, :order] * sq, Vt[:order].T * sq
    return np.linalg.pinv(O) @ H1 @ np.linalg.pinv(Cc.T), Cc[0], O[0]


def _linear_T(A: np.ndarray, B: np.ndarray, C: np.ndarray, u_C: np.ndarray) -> np.ndarray:
    x = np.zeros((u_C.shape[0], A.shape[0]))
    T = np.full((u_C.shape[0], u_C.shape[1] + 1), 37.0)
    for k in range(u_C.shape[1]):
        x = x @ A.T + np.outer(u_C[:, k] - 37.0, B)
        T[:, k + 1] += x @ C
    return T


def test_the_best_linear_model_of_each_order_on_long_treatments() -> None:
    plant = PlantConfig()
    ds = make_regulated_dataset(plant, n_episodes=20, steps=1500, seed=1)
    paper = make_paper_dataset(plant)
    _, unit = step_response(plant.operator(), 1800, (0.005,))
    g = np.diff(unit[:, 0])  # the response m steps after a one-step pulse of 1 C: g[m - 1]
    print("\nExact linear realisations of the FEM at 5 mm (order = T + latent states):")
    for order in range(3, 8):
        A, B, C = _realisation(g, order)
        whole = np.abs(_linear_T(A, B, C, ds.u_C) - ds.T_C).max(axis=1)
        step_offs = np.abs(_linear_T(A, B, C, paper.u_C) - paper.T_C).max()
        print(
            f"  order {order} ({order - 1} latent): 1500 s regulated {whole.mean():.3f} C on "
            f"average (worst {whole.max():.3f}), paper step-offs worst {step_offs:.3f} C"
        )
