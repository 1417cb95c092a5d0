"""A figure of your own from a study directory that has finished (nothing is rerun).

For one condition, each estimator's error ``T_mean - T_true`` over time: the median
over the runs and the band holding the middle 90 % of them, beside the estimator's
own mean 2-sd band, so that one sees at a glance where a filter is overconfident.

    necrotherm study fig6 --runs 20 --out results/fig6
    python examples/custom_figure.py results/fig6 --condition alpha+20pct
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from studies import load_results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directory", help="a study directory (necrotherm study --out)")
    parser.add_argument("--condition", help="condition name (default: the first)")
    parser.add_argument("--out", help="figure path (default: DIRECTORY/error_bands.png)")
    args = parser.parse_args()

    results = load_results(args.directory)
    condition = args.condition or results.study.conditions[0].name
    series = results.series_frame()
    series = series[series.condition == condition]
    if series.empty:
        names = ", ".join(c.name for c in results.study.conditions)
        parser.error(f"no condition {condition!r}; the study has {names}")
    series = series.assign(err_C=series.T_mean_C - series.T_true_C)

    labels = list(dict.fromkeys(series.estimator))
    fig, axes = plt.subplots(
        1, len(labels), figsize=(3.2 * len(labels), 3.2), sharey=True, layout="constrained"
    )
    for ax, label in zip(list(fig.axes) if len(labels) > 1 else [axes], labels, strict=True):
        by_t = series[series.estimator == label].groupby("t_s")
        q = by_t["err_C"].quantile([0.05, 0.5, 0.95]).unstack()
        sd = by_t["T_std_C"].mean()
        ax.fill_between(q.index, q[0.05], q[0.95], alpha=0.3, label="runs, 5-95 %")
        ax.plot(q.index, q[0.5], label="runs, median")
        ax.plot(sd.index, 2 * sd, "k--", lw=0.8, label="own +-2 sd")
        ax.plot(sd.index, -2 * sd, "k--", lw=0.8)
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_title(label)
        ax.set_xlabel("t (s)")
    fig.axes[0].set_ylabel("T estimate - truth (C)")
    fig.axes[0].legend(fontsize=7)
    fig.suptitle(f"{results.study.name}: {condition}")
    path = args.out or f"{args.directory}/error_bands.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
