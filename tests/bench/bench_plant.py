"""Plant benchmarks (``make bench``): dataset generation and closed-loop stepping.

Figures are printed and recorded by pytest-benchmark; nothing here asserts a time.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from plant import (
    BioheatOperator,
    BioheatStepper,
    Domain,
    PlantConfig,
    ResponseStepper,
    make_paper_dataset,
    simulate,
)

pytestmark = pytest.mark.bench


def test_paper_dataset_superposition_2d(benchmark) -> None:
    """Issue target: the 500-episode paper dataset under 5 s from the default 2D mesh."""
    plant = PlantConfig()
    ds = benchmark.pedantic(make_paper_dataset, args=(plant,), rounds=3, iterations=1)
    benchmark.extra_info["nodes"] = plant.domain.n_nodes
    print(
        f"\npaper dataset, superposition, {plant.domain.n_nodes}-node 2D: "
        f"{benchmark.stats.stats.median:.3f} s"
    )
    assert ds.n_episodes == 500


def test_paper_dataset_direct_batched_2d(benchmark) -> None:
    """For comparison: all 500 episodes simulated directly as one matrix right-hand side."""
    plant = PlantConfig()
    op = plant.operator()
    u = make_paper_dataset(PlantConfig(domain=Domain(dim=1, cells_x=10)), steps=500).u_C
    benchmark.pedantic(simulate, args=(u, op), rounds=1, iterations=1)
    print(
        f"\npaper dataset, direct batched, {op.n_nodes}-node 2D: "
        f"{benchmark.stats.stats.median:.2f} s"
    )


@pytest.mark.parametrize("dim", [1, 2])
def test_closed_loop_stepping_1000_runs(benchmark, dim: int) -> None:
    """Time per lockstep step of 1000 independent runs."""
    op = BioheatOperator(Domain(dim=dim))
    stepper = BioheatStepper(op, n_runs=1000)
    rng = np.random.default_rng(0)
    u = rng.uniform(37, 70, size=1000)
    benchmark.pedantic(stepper.step, args=(u,), rounds=20, iterations=1, warmup_rounds=2)
    print(
        f"\nstepper, 1000 runs, {op.n_nodes}-node {dim}D: "
        f"{benchmark.stats.stats.median * 1e3:.2f} ms/step "
        f"({benchmark.stats.stats.median / 1000 * 1e6:.1f} us per run-step)"
    )


def test_single_run_stepping_2d() -> None:
    """One run (B = 1) on the default 2D mesh: the closed-loop cost per estimator run."""
    stepper = BioheatStepper(BioheatOperator(Domain()), n_runs=1)
    start = time.perf_counter()
    for _ in range(500):
        stepper.step(70.0)
    per_step = (time.perf_counter() - start) / 500
    print(f"\nstepper, 1 run, default 2D: {per_step * 1e6:.0f} us/step")


def test_response_stepping_1000_runs(benchmark) -> None:
    """The exact step-response stepper, 1000 runs, averaged over a 500-step horizon."""
    op = BioheatOperator(Domain())
    stepper = ResponseStepper(op, n_runs=1000, max_steps=500)
    u = np.random.default_rng(0).uniform(37, 70, size=1000)

    def episode() -> None:
        stepper.reset()
        for _ in range(500):
            stepper.step(u)

    benchmark.pedantic(episode, rounds=3, iterations=1)
    print(
        f"\nresponse stepper, 1000 runs, default 2D: "
        f"{benchmark.stats.stats.median / 500 * 1e3:.3f} ms/step"
    )
