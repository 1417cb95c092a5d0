"""The particle filter's error against its particle count, with and without regularisation.

Run with ``make bench`` (or ``pytest -s -m bench tests/bench/bench_pf_particles.py``).
The shipped ``default`` NSS model estimates a plant whose R_high is 20 % low
(sensor error +-20 %), open loop, 300 steps, through the studies machinery
(:func:`studies.runs.execute_run`, so every row sees the same plant, protocol and
measurements). Per row, the mean over runs of the maximum absolute temperature error
before ``eval_until_s`` (100 s), the final dose error, and the mean NIS, next to the
EKF's. Nothing is timed; the asserts are the convergence facts below.

Measured (4 runs, seed 7, two worker processes, 130-145 s on a shared 2-core machine; mean
over runs, standard error in brackets; ``c`` is ``bandwidth_scale``, 1.5 where not
given)::

    filter                  N   max|T err| <100 s, C   final CEM err, min  mean NIS
    EKF                     -          1.198 (0.038)         0.98 (0.16)      1.08
    bootstrap (none)      100          0.856 (0.058)       -29.93 (2.45)     13.67
    bootstrap (none)      300          0.983 (0.045)       -22.41 (3.65)      7.84
    bootstrap (none)      500          0.989 (0.069)       -18.02 (3.55)      6.02
    bootstrap (none)     1000          1.040 (0.049)       -13.65 (3.50)      4.28
    bootstrap (none)     3000          1.061 (0.027)        -6.59 (1.22)      2.35
    bootstrap (none)    10000          1.112 (0.041)        -1.74 (0.87)      1.68
    shrinkage kernel      100          1.136 (0.040)         0.39 (0.49)      1.42
    shrinkage kernel      300          1.143 (0.085)         0.76 (0.24)      1.23
    shrinkage kernel      500          1.179 (0.070)         0.33 (0.32)      1.17
    shrinkage kernel     1000          1.138 (0.018)         0.83 (0.17)      1.20
    shrinkage kernel     3000          1.172 (0.042)         0.89 (0.10)      1.13
    shrinkage kernel    10000          1.178 (0.037)         0.90 (0.15)      1.09
    plain kernel, c 1     500          1.309 (0.054)         0.99 (0.25)      0.96
    plain kernel, c 1   10000          1.230 (0.029)         0.90 (0.22)      1.00
    shrinkage, c 1        500          1.114 (0.090)        -1.87 (2.11)      1.66
    shrinkage, c 1      10000          1.216 (0.061)         0.79 (0.17)      1.13

The point: the bootstrap filter (``regularization="none"``, the behaviour before the
kernel) collapses at the presets' 500 particles (its particles become copies and the
dose measurement stops moving them: the dose ends 18 min low, NIS 6), and its errors
still change between 3,000 and 10,000 particles; its lower temperature error there
comes with a dose estimate the measurements contradict, not from following them.
With the shrinkage kernel at ``c = 1.5`` (the default) the errors are flat from 100
particles on (1.14-1.18 C, CEM within 1 min, NIS 1.1-1.4), next to the EKF's. At
``c = 1`` the shrinkage kernel still lets one run in a few half-collapse at 500
particles (the CEM error's standard error); the plain kernel does not collapse but
adds ``h^2 C`` at each resampling, which shows as a larger temperature error at 500
particles than at 10,000 (and in the nominal case: see estimators/particle.py).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytestmark = pytest.mark.bench

PARTICLES = (100, 300, 500, 1000, 3000, 10_000)
#: ``regularization`` settings compared (at the default bandwidth_scale, 1.5, which the
#: bootstrap filter ignores), with their labels in the table
FILTERS = {"none": "bootstrap (none)", "shrinkage_kernel": "shrinkage kernel"}
#: At two sizes only, ``(regularization, bandwidth_scale)``: the plain kernel, which
#: converges too, to a noisier filter, and the shrinkage kernel at the optimal bandwidth
OTHERS = {
    ("gaussian_kernel", 1.0): "plain kernel, c 1",
    ("shrinkage_kernel", 1.0): "shrinkage, c 1",
}
OTHERS_AT = (500, 10_000)
#: Four runs on two worker processes: two rounds of one run per core
RUNS, STEPS, SEED, WORKERS = 4, 300, 7, 2


def _estimators() -> list[dict]:
    out: list[dict] = [{"name": "ekf"}]
    for reg in FILTERS:
        for n in PARTICLES:
            settings = {"n_particles": n, "regularization": reg, "bandwidth_scale": 1.5}
            out.append({"name": "pf", "label": f"pf-{reg}-{n}", "settings": settings})
    for reg, c in OTHERS:
        for n in OTHERS_AT:
            settings = {"n_particles": n, "regularization": reg, "bandwidth_scale": c}
            out.append({"name": "pf", "label": f"pf-{reg}-c{c:g}-{n}", "settings": settings})
    return out


@pytest.fixture(scope="module")
def table() -> dict[str, dict[str, float]]:
    nss = pytest.importorskip("nss")
    try:
        nss.load_dynamics("default")
    except Exception as exc:  # the shipped checkpoint may be absent
        pytest.skip(f"the shipped NSS 'default' is not available ({exc})")
    from studies.config import Condition, study_from_dict
    from studies.executors import make_executor
    from studies.runs import execute_run, make_specs

    study = study_from_dict(
        {
            "name": "pf-particles",
            "kind": "open_loop",
            "runs": RUNS,
            "seed": SEED,
            "steps": STEPS,
            "model": "default",
            "conditions": [{"d_R": -0.2, "random_halfwidth": 0.2}],
            "estimators": _estimators(),
        }
    )
    assert study.conditions[0].d_R == Condition(d_R=-0.2).d_R
    rows: dict[str, list[tuple[float, float, float]]] = {}
    t0 = time.perf_counter()
    for _, result in make_executor("process", workers=WORKERS).map(execute_run, make_specs(study)):
        for label, m in result.metrics.items():
            s = result.series[label]
            cem_err = float(s["cem_mean_min"][-1] - s["cem_true_min"][-1])
            rows.setdefault(label, []).append(
                (float(m["max_err_before_stop_C"]), cem_err, float(m["mean_nis"]))
            )
    wall = time.perf_counter() - t0
    out = {}
    for label, values in rows.items():
        v = np.array(values)
        out[label] = {
            "max_T_err_C": float(v[:, 0].mean()),
            "max_T_err_se": float(v[:, 0].std(ddof=1) / np.sqrt(len(v))),
            "cem_err_min": float(v[:, 1].mean()),
            "cem_err_se": float(v[:, 1].std(ddof=1) / np.sqrt(len(v))),
            "nis": float(v[:, 2].mean()),
        }
    print(f"\nshipped NSS 'default', plant R_high -20 %, sensor +-20 %, open loop, {STEPS} steps,")
    print(f"{RUNS} runs (seed {SEED}) on {WORKERS} processes, {wall:.0f} s; mean over runs (se)")
    print(f"{'filter':18s} {'N':>6s}  {'max|T err| <100 s, C':>21s}  {'final CEM err, min':>19s}  "
          f"{'mean NIS':>8s}")  # fmt: skip

    def line(name: str, n: str, row: dict[str, float]) -> None:
        T = f"{row['max_T_err_C']:13.3f} ({row['max_T_err_se']:.3f})"
        cem = f"{row['cem_err_min']:11.2f} ({row['cem_err_se']:.2f})"
        print(f"{name:18s} {n:>6s}  {T}  {cem}  {row['nis']:8.2f}")

    line("EKF", "-", out["ekf"])
    for reg, name in FILTERS.items():
        for n in PARTICLES:
            line(name, str(n), out[f"pf-{reg}-{n}"])
    for (reg, c), name in OTHERS.items():
        for n in OTHERS_AT:
            line(name, str(n), out[f"pf-{reg}-c{c:g}-{n}"])
    return out


def test_the_regularised_filter_has_converged_at_500_particles(table) -> None:
    small, large = table["pf-shrinkage_kernel-500"], table["pf-shrinkage_kernel-10000"]
    assert abs(small["max_T_err_C"] - large["max_T_err_C"]) < 0.1
    assert abs(small["cem_err_min"] - large["cem_err_min"]) < 3.0
    assert small["nis"] < 2.5
    # and it is near the EKF's errors
    assert abs(small["max_T_err_C"] - table["ekf"]["max_T_err_C"]) < 0.2


def test_the_bootstrap_filter_collapses_at_500_particles(table) -> None:
    small, large = table["pf-none-500"], table["pf-none-10000"]
    regularised = table["pf-shrinkage_kernel-500"]
    assert small["cem_err_min"] < -10.0  # the dose measurement no longer moves it
    assert small["nis"] > 3.0
    assert abs(small["cem_err_min"] - large["cem_err_min"]) > abs(
        regularised["cem_err_min"] - table["pf-shrinkage_kernel-10000"]["cem_err_min"]
    )
