"""How the estimators' error grows with the tissue's diffusivity error.

A sweep of ``d_alpha`` (the plant's thermal diffusivity off by -30 % ... +30 % from
what the model assumes), the paper's random +-20 % sensor error in every condition,
the EKF and UKF beside the open-loop model and the exact posterior (``bayes``). It
plots the mean max abs temperature error before the stop against the error size.

    python examples/alpha_sweep.py --runs 20 --out results/alpha-sweep
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from studies import Condition, Study, run_study


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", default="results/alpha-sweep")
    parser.add_argument("--executor", default="process")
    args = parser.parse_args()

    sizes = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)
    study = Study(
        name="alpha-sweep",
        runs=args.runs,
        steps=args.steps,
        conditions=[Condition(d_alpha=a, random_halfwidth=0.2) for a in sizes],
        estimators=["openloop", "ekf", "ukf"],
    )
    results = run_study(study, args.out, executor=args.executor, figures=False)

    runs = results.runs_frame()
    error = runs.groupby(["true_d_alpha", "estimator"])["max_err_before_stop_C"].mean()
    table = error.unstack("estimator")
    print(table.round(3).to_string())

    fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    for name in table.columns:
        ax.plot(100 * table.index, table[name], marker="o", label=name)
    ax.set_xlabel("diffusivity error d_alpha (%)")
    ax.set_ylabel("mean max |T error| before the stop (C)")
    ax.set_title(f"{study.total_runs // len(sizes)} runs per error size")
    ax.legend()
    path = f"{args.out}/alpha_sweep.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
