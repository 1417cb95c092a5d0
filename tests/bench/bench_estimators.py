"""Estimator benchmarks (``make bench``): per-step cost on the NSS, with peer figures.

Every figure is printed (run with ``-s``) and measured in the same process as its
peer (filterpy's EKF and UKF with the same model, the MLP alone for the particle
filter, gtsam's BatchFixedLagSmoother for the fixed-lag smoother). Nothing here
asserts a time.

The model is the shipped NSS (``nss.load_dynamics("default")``). When the shipped
checkpoint is absent, an untrained net of the same architecture is used instead
(same cost per call; the printed header says which); when the nss package offers
neither, the benchmarks skip.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
import pytest

from estimators import BatchEKF, Gaussian, create
from estimators.fixed_lag import FixedLagSmoother
from tests.bench.peers import FILTERPY_EKF_ISSUE_S, filterpy_ekf_loop, scaled_target

pytestmark = pytest.mark.bench

STEPS = 300


def _untrained_nss():
    import torch

    from nss.architecture import NSSArchitecture
    from nss.checkpoint import NSSCheckpoint
    from nss.model import NSSNet
    from nss.noise import ProcessNoise
    from nss.normalization import Normalizer

    arch = NSSArchitecture()
    norm = Normalizer(
        T_mean_C=45.0, T_std_C=6.0, dT_scale_C=1.0, u_mean_C=50.0, u_std_C=15.0,
        cem_eps_min=0.01, logc_mean=0.0, logc_std=3.0, lograte_mean=-5.0, lograte_std=3.0,
    )  # fmt: skip
    net = NSSNet(arch, norm, 1.0, generator=torch.Generator().manual_seed(0))
    noise = ProcessNoise(
        T_std_C=0.02, cem_rel_std=0.05, cem_abs_std_min=1e-3, latent_std=0.01,
        n_latent=arch.n_latent,
    )  # fmt: skip
    return NSSCheckpoint.from_net(net, noise).dynamics()


@pytest.fixture(scope="module")
def model():
    nss = pytest.importorskip("nss")
    sensors = pytest.importorskip("plant.sensors")
    try:
        dyn, label = nss.load_dynamics("default"), "shipped NSS 'default'"
    except Exception as exc:  # the shipped checkpoint may not exist yet
        try:
            dyn = _untrained_nss()
        except Exception as exc2:
            pytest.skip(f"no NSS dynamics available ({exc}; {exc2})")
        label = f"untrained NSS of the default architecture (shipped model absent: {exc})"
    meas = sensors.CemMeasurement.for_sensor(0.2)
    rng = np.random.default_rng(0)
    u = np.where(np.arange(STEPS) < 100, 70.0, 37.0)
    x0 = np.zeros(dyn.dim)
    x0[0] = 37.0
    xs = [x0]
    for k in range(STEPS):
        xs.append(dyn.f(xs[-1], u[k]))
    cem = np.array(xs)[1:, 1]
    y = cem * (1.0 + rng.uniform(-0.2, 0.2, STEPS))
    P0 = np.diag([0.25, 1e-6] + [1e-4] * (dyn.dim - 2))
    prior = Gaussian(x0, P0)
    print(f"\nmodel: {label}; n = {dyn.dim}; {STEPS} steps, u 70 C off at 100 s")
    return dyn, meas, prior, u, y


def _median_per_step(run: Callable[[], int], repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = run()
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def _interleaved(
    runs: dict[str, Callable[[], int]], repeats: int = 5
) -> tuple[dict[str, float], dict[str, float]]:
    """Median and minimum seconds per step of each run, interleaved repeat by repeat.

    Interleaving spreads the machine's load drift (other processes share the cores)
    over all of them, so their ratios are meaningful even when absolute times are not.
    The minimum is the least disturbed repeat (what ``timeit`` reports); the
    median is what a run typically takes here.
    """
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            t0 = time.perf_counter()
            n = run()
            times[name].append((time.perf_counter() - t0) / n)
    med = {name: statistics.median(ts) for name, ts in times.items()}
    return med, {name: min(ts) for name, ts in times.items()}


def _estimator_loop(est, prior, u, y, steps=STEPS):
    def run() -> int:
        est.reset(prior)
        for k in range(steps):
            est.step(u[k], y[k])
        return steps

    return run


def _us(s: float, best: float | None = None) -> str:
    low = "" if best is None else f" (min {best * 1e6:.1f})"
    return f"{s * 1e6:8.1f} us/step{low}"


def test_ekf_per_step(model):
    dyn, meas, prior, u, y = model
    peer = filterpy_ekf_loop(dyn, meas, prior, u, y)

    x = prior.mean
    ua = np.array([70.0])

    def model_only() -> int:  # what one EKF step asks of the models
        for _ in range(STEPS):
            dyn.linearize(x, ua)
            meas.linearize(x)
        return STEPS

    t, low = _interleaved(
        {
            "ours": _estimator_loop(create("ekf", dyn, meas), prior, u, y),
            "openloop": _estimator_loop(create("openloop", dyn, meas), prior, u, y),
            "peer": peer,
            "model": model_only,
            "lin": lambda: [dyn.linearize(x, ua) for _ in range(STEPS)] and STEPS,
            "fj": lambda: [dyn.f_and_jacobian(x, ua) for _ in range(STEPS)] and STEPS,
        }
    )
    print(f"EKF (ours)            {_us(t['ours'], low['ours'])}  "
          f"({t['peer'] / t['ours']:.2f}x filterpy)")  # fmt: skip
    print(f"EKF (filterpy, peer)  {_us(t['peer'], low['peer'])}")
    print(f"open loop (ours)      {_us(t['openloop'])}")
    print(f"  models alone        {_us(t['model'])}  (NSS linearize {_us(t['lin'])}, "
          f"f_and_jacobian {_us(t['fj'])})")  # fmt: skip
    print(f"  EKF overhead        {_us(t['ours'] - t['model'])}")
    print(scaled_target(15e-6, t["peer"], FILTERPY_EKF_ISSUE_S))


def test_ukf_per_step(model):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    dyn, meas, prior, u, y = model

    def peer() -> int:
        pts = MerweScaledSigmaPoints(dyn.dim, alpha=1.0, beta=2.0, kappa=0.0)
        kf = UnscentedKalmanFilter(
            dyn.dim, 1, 1.0, hx=meas.h, fx=lambda x, dt, u: dyn.f(x, u), points=pts
        )
        kf.x, kf.P = prior.mean.copy(), prior.cov.copy()
        for k in range(STEPS):
            kf.Q = dyn.process_noise(kf.x, u[k])
            kf.predict(u=u[k])
            kf.update(np.array([y[k]]), R=meas.noise(kf.x))
        return STEPS

    sig = prior.mean + np.zeros((2 * dyn.dim + 1, dyn.dim))
    U = np.full((sig.shape[0], 1), 70.0)
    x, ua = prior.mean, np.array([70.0])

    def model_only() -> int:  # one batched f over the sigma points and Q at the mean
        for _ in range(STEPS):
            dyn.f(sig, U)
            dyn.process_noise(x, ua)
        return STEPS

    t, low = _interleaved(
        {
            "ours": _estimator_loop(create("ukf", dyn, meas), prior, u, y),
            "peer": peer,
            "model": model_only,
        }
    )
    print(f"UKF (ours, batched)   {_us(t['ours'], low['ours'])}  "
          f"({t['peer'] / t['ours']:.2f}x filterpy)")  # fmt: skip
    print(f"UKF (filterpy, peer)  {_us(t['peer'], low['peer'])}")
    print(f"  models alone        {_us(t['model'])}  (f on {sig.shape[0]} points, Q at the mean)")
    print(scaled_target(80e-6, t["peer"], 120e-6))


def test_pf_10k_particles(model):
    dyn, meas, prior, u, y = model
    steps = 20
    runs = {}
    for at in ("particles", "mean"):
        est = create(
            "pf", dyn, meas, {"n_particles": 10_000, "process_noise_at": at},
            np.random.default_rng(0),
        )  # fmt: skip
        runs[at] = _estimator_loop(est, prior, u, y, steps)
    X = prior.mean + np.zeros((10_000, dyn.dim))

    def mlp() -> int:
        for _ in range(10):
            dyn.f(X, 70.0)
        return 10

    def q() -> int:  # right after an f pass at the same states, as in the filter
        for _ in range(10):
            dyn.f(X, 70.0)
            dyn.process_noise(X, 70.0)
        return 10

    t, low = _interleaved({**runs, "mlp": mlp, "q": q})

    def ms(name: str) -> str:
        return f"{t[name] * 1e3:8.2f} ms (min {low[name] * 1e3:.2f})"

    print(f"PF 10k, Q per particle {ms('particles')}/step (the default)")
    print(f"PF 10k, Q at the mean  {ms('mean')}/step")
    print(f"  MLP alone, f on 10k  {ms('mlp')}/call")
    q_ms = (low["q"] - low["mlp"]) * 1e3
    print(f"  Q on 10k particles   {q_ms:8.2f} ms/call (after f at the same states)")
    print("  target 5 ms (the MLP alone is ours, so no peer to scale it by)")


def test_fls_lag20_with_marginal(model):
    import gtsam

    dyn, meas, prior, u, y = model
    ours = _median_per_step(_estimator_loop(create("fls", dyn, meas, {"lag_steps": 20}),
                                            prior, u, y))  # fmt: skip

    class BatchPeer(FixedLagSmoother):
        """The same factors in gtsam's BatchFixedLagSmoother (LM over the window)."""

        def _reset(self, prior):
            super()._reset(prior)
            lm = gtsam.LevenbergMarquardtParams()
            lm.setLinearSolverType("MULTIFRONTAL_QR")  # as ours: the dose noise is tiny
            self._smoother = gtsam.BatchFixedLagSmoother(20.0, lm)

        def _flush(self):
            if not self._dirty:
                return
            self._smoother.update(self._graph, self._values, self._stamps)
            self._graph, self._values, self._stamps = gtsam.NonlinearFactorGraph(), {}, {}
            self._values = gtsam.Values()
            key = gtsam.symbol("x", self._k)
            est = self._smoother.calculateEstimate()
            graph = gtsam.NonlinearFactorGraph()
            for i in range(self._smoother.getFactors().size()):
                f = self._smoother.getFactors().at(i)
                if f is not None:
                    graph.add(f)
            # gtsam.Marginals (Cholesky) fails on the tiny dose noise, as our iSAM2
            # would with Cholesky; take the newest block of a dense QR instead: with
            # A = Q R and the newest state last, its information is R_ll^T R_ll.
            A, _ = graph.linearize(est).jacobian()
            n = self.dynamics.dim
            R_ll = np.linalg.qr(A, mode="r")[-n:, -n:]
            cov = np.linalg.solve(R_ll.T @ R_ll, np.eye(n))
            self._est = Gaussian(est.atVector(key), 0.5 * (cov + cov.T))
            self._dirty = False

    peer_steps = 60
    theirs = _median_per_step(
        _estimator_loop(BatchPeer(dyn, meas), prior, u, y, peer_steps), repeats=1
    )
    print(f"FLS lag 20 + marginal (ours, iSAM2)   {_us(ours)}")
    print(f"FLS lag 20, gtsam Batch + QR marginal {_us(theirs)}  ({peer_steps} steps)")


@pytest.mark.parametrize("B", [1000, 10_000])
def test_batch_ekf_throughput(model, B):
    dyn, meas, prior, u, y = model
    steps = 30
    bekf = BatchEKF(dyn, meas)
    U = np.ascontiguousarray(np.broadcast_to(u[:steps], (B, steps)).T)
    Y = np.ascontiguousarray(np.broadcast_to(y[:steps], (B, steps)).T)

    def run() -> int:
        bekf.reset(prior, batch=B)
        for k in range(steps):
            bekf.predict(U[k])
            bekf.update(Y[k])
        return B * steps

    run()  # compiles the kernels for these shapes (cached on disk afterwards)
    per = _median_per_step(run, repeats=3)
    X = prior.mean + np.zeros((B, dyn.dim))
    uu = np.full((B, 1), 70.0)
    model_only = _median_per_step(lambda: dyn.linearize(X, uu) and B, repeats=3)
    single = _median_per_step(_estimator_loop(create("ekf", dyn, meas), prior, u, y))
    print(f"BatchEKF B={B:<6}         {1.0 / per:12,.0f} filter-steps/s (target 500,000)")
    print(f"  model alone (f, F, Q)  {1.0 / model_only:12,.0f} states/s (the bound)")
    print(f"  EKF one run            {1.0 / single:12,.0f} filter-steps/s")


def test_batch_ekf_kernel_throughput_on_a_linear_model():
    """The filter's own cost per run-step, with a model that costs almost nothing."""
    from estimators import LinearDynamics, LinearMeasurement

    n, B, steps = 5, 10_000, 30
    dyn = LinearDynamics(0.9 * np.eye(n), np.ones((n, 1)), 0.01 * np.eye(n))
    meas = LinearMeasurement([[0.0, 1.0] + [0.0] * (n - 2)], [[0.1]])
    bekf = BatchEKF(dyn, meas)
    U = np.ones(B)
    Y = np.full(B, 0.5)

    def run() -> int:
        bekf.reset(Gaussian(np.zeros(n), np.eye(n)), batch=B)
        for _ in range(steps):
            bekf.predict(U)
            bekf.update(Y)
        return B * steps

    print(f"BatchEKF kernels, n={n}, B={B}: {1.0 / _median_per_step(run):12,.0f} filter-steps/s")


def test_noise_adaptive_overhead(model):
    """What learning the sensor's noise level adds to a step (``estimators.NoiseAdaptive``:
    one more estimate and measurement linearisation, the inverse-gamma update)."""
    from estimators import NoiseAdaptive

    dyn, meas, prior, u, y = model
    runs = {}
    for name in ("ekf", "ukf"):
        runs[name] = _estimator_loop(create(name, dyn, meas), prior, u, y)
        wrapped = NoiseAdaptive(create(name, dyn, meas))
        runs[f"{name}+noise"] = _estimator_loop(wrapped, prior, u, y)
    t, low = _interleaved(runs)
    for name in ("ekf", "ukf"):
        learn = f"{name}+noise"
        extra = (t[learn] - t[name]) * 1e6
        print(f"{name:4s} {_us(t[name], low[name])}, learning the noise "
              f"{_us(t[learn], low[learn])} (+{extra:.1f} us)")  # fmt: skip
