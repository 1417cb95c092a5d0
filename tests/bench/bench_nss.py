"""NSS benchmarks: issue-3 target figures and NSSDynamics timings (printed, never asserted).

Run: ``.venv/bin/python -m pytest -q -m bench tests/bench/bench_nss.py -s -p no:cacheprovider``
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from nss import load_dynamics
from plant.dataset import make_paper_dataset, simulate_at_depth
from plant.protocols import parse
from tests.bench.peers import FILTERPY_EKF_ISSUE_S, filterpy_ekf_loop, scaled_target

pytestmark = pytest.mark.bench

HELD_OUT = ("constant:55", "ramp:37,70,150", "step-off:150,60", "pulses:40,40,3")


def _errors(dyn, spec: str, k_split: int | None = None) -> dict[str, float]:
    u = parse(spec).values(500)
    T, c = simulate_at_depth(u)
    x = dyn.rollout(dyn.rest_state(), u)
    eT, ec = np.abs(x[:, 0] - T), np.abs(x[:, 1] - c)
    if k_split is None:
        return {"T": float(eT.max()), "CEM": float(ec.max())}
    b, a = slice(0, k_split + 1), slice(k_split + 1, None)
    return {
        "T_before": float(eT[b].max()),
        "T_after": float(eT[a].max()),
        "CEM_before": float(ec[b].max()),
        "CEM_after": float(ec[a].max()),
    }


@pytest.mark.parametrize("name", ["paper", "default"])
def test_bench_targets(name: str) -> None:
    dyn = load_dynamics(name)
    paper = _errors(dyn, "step-off:100", 100)
    print(
        f"\n[{name}] paper protocol (off at 100 s): "
        + ", ".join(f"max|{k} err| {v:.3f}" for k, v in paper.items())
        + "  (targets 0.25/0.5 C, 1/5 min)"
    )
    ds = make_paper_dataset()
    x = dyn.rollout(np.broadcast_to(dyn.rest_state(), (ds.n_episodes, dyn.dim)), ds.u_C)
    print(
        f"[{name}] largest |T err| over the 500 paper episodes: "
        f"{np.abs(x[..., 0] - ds.T_C).max():.3f} C (target 1.0)"
    )
    for spec in HELD_OUT:
        e = _errors(dyn, spec)
        print(f"[{name}] {spec}: max|T err| {e['T']:.3f} C, max|CEM err| {e['CEM']:.3g} min")


def _median_times(cases: dict, rounds: int = 15) -> dict[str, float]:
    """Median seconds per call of each case, the cases interleaved round by round.

    ``cases`` maps a name to ``(fn, calls per round)``. Interleaving and the median
    keep the figures comparable on a machine shared with other jobs.
    """
    for fn, _ in cases.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(rounds):
        for k, (fn, n) in cases.items():
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            times[k].append((time.perf_counter() - t0) / n)
    return {k: float(np.median(v)) for k, v in times.items()}


def test_bench_dynamics_timing() -> None:
    dyn = load_dynamics("default")
    rng = np.random.default_rng(0)
    x1 = dyn.rest_state(45.0)
    u1 = np.array([60.0])  # what the estimators pass
    X = np.tile(x1, (10_000, 1))
    X[:, 0] += rng.normal(0, 1, 10_000)
    U = rng.uniform(37, 70, 10_000)
    t = _median_times(
        {
            "fj1": (lambda: dyn.f_and_jacobian(x1, u1), 500),
            "f_j1": (lambda: (dyn.f(x1, u1), dyn.jacobian(x1, u1)), 300),
            "q1": (lambda: dyn.process_noise(x1, u1), 500),
            "f1": (lambda: dyn.f(x1, u1), 500),
            "fjb": (lambda: dyn.f_and_jacobian(X, U), 2),
            "fb": (lambda: dyn.f(X, U), 5),
            "qb": (lambda: dyn.process_noise(X, U), 5),
        }
    )
    print(
        f"\nNSSDynamics (n={dyn.dim}, median of interleaved rounds):\n"
        f"  one state : f_and_jacobian {t['fj1'] * 1e6:.1f} us (target 20 us), "
        f"f + jacobian separately {t['f_j1'] * 1e6:.1f} us, f {t['f1'] * 1e6:.1f} us, "
        f"process_noise {t['q1'] * 1e6:.1f} us\n"
        f"  10,000 states: f_and_jacobian {t['fjb'] * 1e3:.2f} ms (target 2 ms), "
        f"f {t['fb'] * 1e3:.2f} ms, process_noise {t['qb'] * 1e3:.2f} ms"
    )


def test_bench_parametric_vs_default() -> None:
    """What one EKF step costs with the parameter states (``parametric``, n = 9), without
    (``default``, n = 7), with the body offset too (n = 10, :class:`nss.body.BodyOffset`)
    and with the dose's lognormal increment compensated (n = 9), beside filterpy's EKF
    over ``parametric`` in the same rounds (the issue's 25 us target is scaled by it)."""
    from estimators import Gaussian, create
    from nss.body import BodyOffset
    from plant.sensors import CemMeasurement

    meas = CemMeasurement.for_sensor(0.2)
    steps = 300
    u = np.where(np.arange(steps) < 100, 70.0, 37.0)
    cases: dict = {}
    names = ("default", "parametric", "parametric+body", "parametric+lognormal")
    for name in names:
        nss = load_dynamics(name.split("+")[0])
        n_par = len(nss.arch.parameters)
        x1 = nss.rest_state(45.0)
        x1[nss.arch.slices.parameters] = (0.1, -0.1)[:n_par]
        xs = [nss.rest_state()]
        for k in range(steps):
            xs.append(nss.f(xs[-1], u[k]))
        y = np.array(xs)[1:, 1] * 1.05
        P0 = [0.25, 1e-6] + [1e-4] * nss.arch.n_latent + [0.04] * n_par
        x0 = nss.rest_state()
        dyn = nss
        if name.endswith("+body"):
            dyn = BodyOffset(nss, nss.dose_law, 1e-4)
            x1, x0, P0 = np.r_[x1, 0.2], np.r_[x0, 0.0], [*P0, 0.25]
        prior = Gaussian(x0, np.diag(P0))
        # the dose's lognormal increment (EKFConfig.lognormal_increments): what it costs
        settings = {"lognormal_increments": ["CEM_min"]} if name.endswith("+lognormal") else {}
        ekf = create("ekf", dyn, meas, settings)

        def run(ekf=ekf, prior=prior, y=y) -> None:
            ekf.reset(prior)
            for k in range(steps):
                ekf.step(u[k], y[k])

        u1 = np.array([60.0])
        cases[f"{name}/lin"] = ((lambda d=dyn, x=x1, v=u1: d.linearize(x, v)), 500)
        cases[f"{name}/fj"] = ((lambda d=dyn, x=x1, v=u1: d.f_and_jacobian(x, v)), 500)
        cases[f"{name}/ekf"] = (run, 1)
        if name == "parametric":  # the peer, over the same model and readings
            peer = filterpy_ekf_loop(dyn, meas, prior, u, y)
            cases["peer"] = (peer, 1)
    t = _median_times(cases)
    print("\nOne EKF-style step, default (n=7), parametric (n=9), with the body offset (n=10)")
    print("and with the dose's lognormal increment (n=9),")
    print("median of interleaved rounds:")
    for name in names:
        print(
            f"  {name:16s}: linearize {t[f'{name}/lin'] * 1e6:.1f} us, "
            f"f_and_jacobian {t[f'{name}/fj'] * 1e6:.1f} us, "
            f"EKF step {t[f'{name}/ekf'] / steps * 1e6:.1f} us"
        )
    peer_s = t["peer"] / steps
    print(f"  filterpy's EKF over parametric (peer): {peer_s * 1e6:.1f} us")
    print(scaled_target(25e-6, peer_s, FILTERPY_EKF_ISSUE_S))
