"""How calibrated the joint estimators are on error mixes that no preset names.

The ``joint`` preset's estimators (the parametric model with the tissue, the sensor's
gain and the body temperature estimated) on three held-out mixes of the paper's
errors: ``prior-mix`` draws every run's diffusivity, dose-constant and sensor-gain
errors across the estimators' own prior (so a calibrated estimator covers the truth
95 % of the time there, whatever it does elsewhere), ``mix-b`` a noisy sensor that
under-reads in a tissue with a larger dose constant, ``mix-c`` a precise sensor that
over-reads in a hot, dose-sensitive tissue (every value inside the prior). It prints
each estimator's 95 % coverage of the true temperature, the median over the runs of
its mean NEES of T (a run whose truth the exact posterior's prior excludes gives that
row a NEES of 1e13, which the mean would carry) and its mean max error after the
switch-off.

    python examples/held_out_mixes.py --runs 100 --out results/held-out
"""

from __future__ import annotations

import argparse
import dataclasses

from studies import Condition, load_study, run_study

#: Inside the estimators' prior (uniform +-30 %, +-30 % and +-60 %): Gaussian spreads
#: of the uniform's sd for the tissue, and a narrower one for the gain (the study
#: refuses a spread whose +-4 sd would give a negative sensed dose).
MIXES = (
    Condition(
        name="prior-mix",
        d_alpha={"mean": 0.0, "sd": 0.17},
        d_R={"mean": 0.0, "sd": 0.17},
        shift={"mean": 0.0, "sd": 0.15},
        random_halfwidth=0.2,
    ),
    Condition(
        name="mix-b",
        d_alpha={"mean": -0.1, "sd": 0.05},
        d_R={"mean": 0.15, "sd": 0.05},
        shift={"mean": -0.3, "sd": 0.05},
        random_halfwidth=0.3,
    ),
    Condition(name="mix-c", d_alpha=0.25, d_R=-0.25, shift=0.35, random_halfwidth=0.1),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", default="results/held-out")
    parser.add_argument("--executor", default="process")
    args = parser.parse_args()

    (joint,) = load_study("joint")
    study = dataclasses.replace(
        joint, name="held-out", conditions=MIXES, runs=args.runs, steps=args.steps
    )
    results = run_study(study, args.out, executor=args.executor, figures=False)

    runs = results.runs_frame()
    runs = runs[runs.estimator != "openloop"]
    table = runs.groupby(["condition", "estimator"], sort=False).agg(
        coverage95=("coverage95", "mean"),
        nees_T_median=("mean_nees_T", "median"),
        err_after_stop_C=("max_err_after_stop_C", "mean"),
    )
    table = table.reindex([c.name for c in MIXES], level="condition")  # the study's order
    print(table.round(3).to_string())
    print(f"wrote {args.out}/report.md")


if __name__ == "__main__":
    main()
