"""Learning datasets: the paper's 500 step-off episodes, an extended set, and both
under per-episode modelling errors (the parametric set).

Episodes are built from step responses (:func:`plant.bioheat.simulate_superposition`),
exact for the linear time-invariant scheme and about two orders of magnitude
faster than direct simulation; ``method="direct"`` simulates them instead.

Files are ``.npz`` (arrays only, no pickles) with a JSON metadata string:
parameters, depth, dt, generator version and a content hash of the arrays.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant.bioheat import (
    BioheatOperator,
    Boundaries,
    TimeScheme,
    simulate,
    simulate_superposition,
    step_response,
)
from plant.dose import CemParameters, cumulative_cem43
from plant.errors import ConfigError, DataError
from plant.geometry import Domain
from plant.io import read_npz
from plant.output_paths import write_output_bytes
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C
from plant.tissue import BRAIN, TissueProperties

__all__ = [
    "EPISODE_PARAMETERS",
    "GENERATOR_VERSION",
    "Dataset",
    "PlantConfig",
    "governed_inputs",
    "load_dataset",
    "make_extended_dataset",
    "make_paper_dataset",
    "make_parametric_dataset",
    "make_regulated_dataset",
    "regulated_inputs",
    "save_dataset",
    "simulate_at_depth",
]

GENERATOR_VERSION = "1"

#: Modelling errors a dataset may vary per episode, named as the error models'
#: fields: ``d_alpha`` (``Diffusivity``) and ``d_R`` (``DoseConstant``).
EPISODE_PARAMETERS = ("d_alpha", "d_R")
#: Prefix of the per-episode parameters' arrays in a dataset file.
_PARAM_PREFIX = "param_"


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantConfig:
    """Everything that defines the plant: geometry, tissue, scheme, boundaries, dose."""

    domain: Domain = Domain()
    tissue: TissueProperties = BRAIN
    scheme: TimeScheme = TimeScheme()
    boundaries: Boundaries = Boundaries()
    cem: CemParameters = CemParameters()

    def operator(self) -> BioheatOperator:
        """Assemble and factorise the FEM problem."""
        return BioheatOperator(self.domain, self.tissue, self.scheme, self.boundaries)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data record (for metadata)."""
        return dataclasses.asdict(self)


def simulate_at_depth(
    u_C: np.ndarray,
    depth_m: float = 0.005,
    plant: PlantConfig = PlantConfig(),
    *,
    method: str = "superposition",
    body_offset_C: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Temperature and CEM43 at one depth on the mid-line for a batch of inputs.

    A body at ``T_blood + body_offset_C`` at rest is, by linearity, the nominal
    body driven by ``u - body_offset_C`` with every temperature shifted by the
    offset; the dose is that of the shifted temperature.

    Parameters
    ----------
    u_C
        Surface temperatures (C), shape (episodes, steps) or (steps,).
    depth_m
        Readout depth (m).
    plant
        Plant definition (tissue with any modelling error already applied).
    method
        ``"superposition"`` (exact, fast) or ``"direct"``.
    body_offset_C
        The body's temperature at rest less the tissue's blood temperature (C).

    Returns
    -------
    T_C, cem_min : numpy.ndarray
        Shape (episodes, steps + 1) each (or (steps + 1,) for 1-D input).
    """
    u = np.asarray(u_C, dtype=float) - body_offset_C
    op = plant.operator()
    if method == "superposition":
        T = simulate_superposition(u, op, (depth_m,))[..., 0]
    elif method == "direct":
        T = simulate(u, op, (depth_m,))[..., 0]
    else:
        raise DataError(f"method must be 'superposition' or 'direct', got {method!r}")
    T = T + body_offset_C
    cem = cumulative_cem43(T, plant.scheme.dt_s, plant.cem)
    if u.ndim == 1:
        return T[0], cem[0]
    return T, cem


@dataclass(frozen=True, kw_only=True)
class Dataset:
    """Episodes of input, temperature and dose at the target depth.

    Attributes
    ----------
    name
        ``"paper"``, ``"extended"`` or a concatenation.
    u_C
        Input during step k -> k+1 (C), shape (E, K).
    T_C, cem_min
        Temperature (C) and CEM43 (min) at the target depth, shape (E, K + 1);
        column 0 is the initial state.
    dt_s, depth_m
        Step (s) and depth (m).
    meta
        Generation parameters.
    parameters
        Per-episode modelling errors the episodes were simulated under, by name
        (from :data:`EPISODE_PARAMETERS`), each of shape (E,); empty for a nominal
        dataset.
    """

    name: str
    u_C: np.ndarray
    T_C: np.ndarray
    cem_min: np.ndarray
    dt_s: float
    depth_m: float
    meta: dict[str, Any] = field(default_factory=dict)
    parameters: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for attr in ("u_C", "T_C", "cem_min"):
            arr = np.array(getattr(self, attr), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)
        E, K = self.u_C.shape if self.u_C.ndim == 2 else (0, 0)
        if self.u_C.ndim != 2 or self.T_C.shape != (E, K + 1) or self.cem_min.shape != (E, K + 1):
            raise DataError(
                f"dataset arrays disagree: u_C {self.u_C.shape}, T_C {self.T_C.shape}, "
                f"cem_min {self.cem_min.shape}; expected (E, K), (E, K+1), (E, K+1)"
            )
        params: dict[str, np.ndarray] = {}
        for name in sorted(self.parameters, key=str):
            if name not in EPISODE_PARAMETERS:
                raise DataError(
                    f"unknown episode parameter {name!r}; choose from "
                    f"{', '.join(EPISODE_PARAMETERS)}"
                )
            arr = np.array(self.parameters[name], dtype=float)
            if arr.shape != (E,) or not np.isfinite(arr).all():
                raise DataError(f"episode parameter {name} must be {E} finite values")
            arr.setflags(write=False)
            params[name] = arr
        object.__setattr__(self, "parameters", params)

    @property
    def n_episodes(self) -> int:
        """Number of episodes E."""
        return self.u_C.shape[0]

    @property
    def n_steps(self) -> int:
        """Steps per episode K."""
        return self.u_C.shape[1]

    @property
    def content_hash(self) -> str:
        """SHA-256 of the arrays, dt and depth (hex)."""
        h = hashlib.sha256()
        for arr in (self.u_C, self.T_C, self.cem_min):
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        h.update(repr((float(self.dt_s), float(self.depth_m))).encode())
        for name, arr in self.parameters.items():  # none in a nominal dataset
            h.update(name.encode())
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        return h.hexdigest()

    def concat(self, other: Dataset, name: str | None = None) -> Dataset:
        """Episodes of both datasets (same K, dt, depth and episode parameters)."""
        if (self.n_steps, self.dt_s, self.depth_m) != (other.n_steps, other.dt_s, other.depth_m):
            raise DataError("datasets differ in steps, dt or depth and cannot be joined")
        if set(self.parameters) != set(other.parameters):
            raise DataError("datasets differ in their episode parameters and cannot be joined")
        return Dataset(
            name=name or f"{self.name}+{other.name}",
            u_C=np.vstack([self.u_C, other.u_C]),
            T_C=np.vstack([self.T_C, other.T_C]),
            cem_min=np.vstack([self.cem_min, other.cem_min]),
            dt_s=self.dt_s,
            depth_m=self.depth_m,
            meta={"parts": [self.meta, other.meta]},
            parameters={
                k: np.concatenate([v, other.parameters[k]]) for k, v in self.parameters.items()
            },
        )


def _build(
    name: str, u: np.ndarray, depth_m: float, plant: PlantConfig, method: str, extra: dict
) -> Dataset:
    T, cem = simulate_at_depth(u, depth_m, plant, method=method)
    meta = {
        "name": name,
        "generator_version": GENERATOR_VERSION,
        "method": method,
        "depth_m": depth_m,
        "dt_s": plant.scheme.dt_s,
        "n_nodes": plant.domain.n_nodes,
        "plant": plant.to_dict(),
        **extra,
    }
    return Dataset(
        name=name, u_C=u, T_C=T, cem_min=cem, dt_s=plant.scheme.dt_s, depth_m=depth_m, meta=meta
    )


def make_paper_dataset(
    plant: PlantConfig = PlantConfig(),
    *,
    steps: int = 500,
    level_C: float = DEVICE_MAX_C,
    depth_m: float = 0.005,
    method: str = "superposition",
) -> Dataset:
    """The paper's learning set: u = ``level_C`` for k < k_drop, then 37 C, k_drop = 1..steps."""
    k_drop = np.arange(1, steps + 1)
    u = np.where(np.arange(steps)[None, :] < k_drop[:, None], level_C, DEVICE_MIN_C)
    return _build("paper", u, depth_m, plant, method, {"k_drop": [1, steps], "level_C": level_C})


def _extended_inputs(n: int, steps: int, dt_s: float, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(steps) * dt_s
    lo, hi = DEVICE_MIN_C, DEVICE_MAX_C
    u = np.empty((n, steps))
    kinds = rng.integers(0, 5, size=n)
    for i, kind in enumerate(kinds):
        if kind == 0:  # random levels with random holds
            edges = np.cumsum(rng.uniform(5.0, 60.0, size=steps))
            seg = np.searchsorted(edges, t, side="right")
            levels = rng.uniform(lo, hi, size=seg.max() + 1)
            levels[rng.random(levels.size) < 0.3] = lo
            u[i] = levels[seg]
        elif kind == 1:  # ramp up or down, hold, off
            a, b = rng.uniform(lo, hi, size=2)
            dur, hold = rng.uniform(20.0, 300.0), rng.uniform(0.0, 200.0)
            ramp = a + (b - a) * np.clip(t / dur, 0, 1)
            u[i] = np.where(t < dur + hold, ramp, lo)
        elif kind == 2:  # pulses
            on, off = rng.uniform(5.0, 80.0), rng.uniform(5.0, 80.0)
            level, count = rng.uniform(45.0, hi), rng.integers(1, 8)
            pulse = (np.mod(t, on + off) < on) & (t < count * (on + off))
            u[i] = np.where(pulse, level, lo)
        elif kind == 3:  # step-off at a random level and time
            level, t_off = rng.uniform(lo, hi), rng.uniform(0.0, steps * dt_s)
            u[i] = np.where(t < t_off, level, lo)
        else:  # piecewise-linear through random knots
            knots_t = np.sort(rng.uniform(0.0, steps * dt_s, size=rng.integers(2, 7)))
            knots_v = rng.uniform(lo, hi, size=knots_t.size)
            u[i] = np.interp(t, knots_t, knots_v)
    return np.clip(u, lo, hi)


def make_extended_dataset(
    plant: PlantConfig = PlantConfig(),
    *,
    n_episodes: int = 500,
    steps: int = 500,
    seed: int = 0,
    depth_m: float = 0.005,
    method: str = "superposition",
) -> Dataset:
    """Richer inputs in [37, 70] C: random levels, ramps, pulses, step-offs, piecewise-linear."""
    rng = np.random.default_rng(seed)
    u = _extended_inputs(n_episodes, steps, plant.scheme.dt_s, rng)
    return _build("extended", u, depth_m, plant, method, {"seed": seed})


#: Steps after a switch-off over which :func:`regulated_inputs` bounds the peak.
REGULATED_HORIZON_STEPS = 240


def regulated_inputs(
    plant: PlantConfig,
    n_episodes: int,
    steps: int,
    rng: np.random.Generator,
    *,
    depth_m: float = 0.005,
) -> np.ndarray:
    """Inputs as a safety governor on the plant gives them: long holds at the target.

    Each step the input is the largest in ``[37, u_max]`` such that switching off
    after it keeps the temperature at ``depth_m`` at or below the episode's level
    over the next :data:`REGULATED_HORIZON_STEPS` steps (the oracle governor of
    the control studies, computed exactly from the plant's step responses: the
    scheme is linear). Per episode, drawn from ``rng``: a level ``L`` in [42, 50] C,
    a slow modulation of it (amplitude up to 1.5 C, period 120-900 s) or, in 40 %
    of the episodes, a staircase of 2-4 levels; the device's cap ``u_max`` in
    [50, 70] C; the end of the treatment between 40 % and all of ``steps`` (off
    after it). Such inputs hold the target near a level for as long as a
    controller does, which the step-off and random inputs never do.

    Returns
    -------
    numpy.ndarray
        ``(n_episodes, steps)`` inputs (C), within the device's range.
    """
    free, unit = step_response(plant.operator(), steps + REGULATED_HORIZON_STEPS, (depth_m,))
    t = np.arange(steps) * plant.scheme.dt_s
    E = int(n_episodes)
    base = rng.uniform(42.0, 50.0, E)
    amp = rng.uniform(0.0, 1.5, E)
    period = rng.uniform(120.0, 900.0, E)
    phase = rng.uniform(0.0, 2.0 * np.pi, E)
    level = base[:, None] + amp[:, None] * np.sin(2 * np.pi * t / period[:, None] + phase[:, None])
    for i in np.flatnonzero(rng.random(E) < 0.4):  # staircases
        edges = np.sort(rng.uniform(0.0, t[-1], rng.integers(1, 4)))
        values = rng.uniform(42.0, 50.0, edges.size + 1)
        level[i] = values[np.searchsorted(edges, t, side="right")]
    u_max = rng.uniform(50.0, DEVICE_MAX_C, E)
    end = rng.integers(int(0.4 * steps), steps + 1, E)
    return governed_inputs(free[:, 0], unit[:, 0], level, u_max, end)


def governed_inputs(
    free_C: np.ndarray,
    unit_C: np.ndarray,
    level_C: np.ndarray,
    u_max_C: np.ndarray,
    end_steps: np.ndarray,
) -> np.ndarray:
    """The governor of :func:`regulated_inputs` on a linear plant's step responses.

    Parameters
    ----------
    free_C, unit_C
        The free and the unit-step response at the depth (:func:`plant.bioheat.step_response`),
        at least ``K + REGULATED_HORIZON_STEPS + 1`` steps.
    level_C
        ``(E, K)``: the level the temperature must stay at or below, per step.
    u_max_C, end_steps
        ``(E,)``: the largest input, and the step from which the input is off.

    Returns
    -------
    numpy.ndarray
        ``(E, K)``: each step the largest input in ``[37, u_max]`` such that switching
        off after it keeps the temperature at or below the level over the horizon.
    """
    H = REGULATED_HORIZON_STEPS
    E, K = level_C.shape
    g = np.diff(unit_C)  # g[m - 1]: the response m steps after a one-step pulse of 1 C
    g_h = g[:H]
    usable = g_h > 1e-12 * g_h.max()
    off = DEVICE_MIN_C
    # B[e, k]: the temperature at step k if every input from now on were off
    B = np.broadcast_to(free_C, (E, free_C.size)).copy()
    u = np.full((E, K), off)
    for k in range(K):
        ahead = B[:, k + 1 : k + 1 + H][:, usable]
        room = (level_C[:, k : k + 1] - ahead) / g_h[usable]
        v = np.clip(off + room.min(axis=1), off, u_max_C)
        v[k >= end_steps] = off
        u[:, k] = v
        B[:, k + 1 :] += (v - off)[:, None] * g[: free_C.size - k - 1]
    return np.clip(u, DEVICE_MIN_C, DEVICE_MAX_C)


def make_regulated_dataset(
    plant: PlantConfig = PlantConfig(),
    *,
    n_episodes: int = 300,
    steps: int = 1500,
    seed: int = 0,
    depth_m: float = 0.005,
    method: str = "superposition",
    halfwidth: float | None = None,
    n_alpha: int = 11,
) -> Dataset:
    """Long treatments under a safety governor (:func:`regulated_inputs`), ``seed``'s draws.

    With ``halfwidth``, each episode is simulated under its own modelling errors
    ``d_alpha`` and ``d_R`` drawn as in :func:`make_parametric_dataset` (the inputs
    are those the governor gives on the nominal plant, so an episode's target holds
    near, rather than at, its level); the dataset is then ``"parametric-regulated"``.
    """
    if int(n_episodes) != n_episodes or n_episodes < 1:
        raise ConfigError(f"n_episodes must be a positive integer, got {n_episodes}")
    rng = np.random.default_rng([seed, 2])
    u = regulated_inputs(plant, int(n_episodes), steps, rng, depth_m=depth_m)
    if halfwidth is None:
        return _build("regulated", u, depth_m, plant, method, {"seed": seed})
    return _under_errors(
        "parametric-regulated", u, plant, depth_m, method, seed, halfwidth, n_alpha, {}
    )


def make_parametric_dataset(
    plant: PlantConfig = PlantConfig(),
    *,
    n_extended: int = 500,
    steps: int = 500,
    seed: int = 0,
    halfwidth: float = 0.35,
    n_alpha: int = 11,
    depth_m: float = 0.005,
    method: str = "superposition",
) -> Dataset:
    """The paper's and the extended inputs, each episode under its own modelling errors.

    The inputs are those of :func:`make_paper_dataset` (``steps`` step-offs) then
    of :func:`make_extended_dataset` (``n_extended`` episodes, ``seed``). Episode
    ``i`` is simulated with the diffusivity ``(1 + d_alpha[i])`` times ``plant``'s
    and CEM43's ``R_high`` ``(1 + d_R[i])`` times (``R_low`` unchanged), as the
    error models ``Diffusivity`` and ``DoseConstant`` change a plant. ``d_R`` is
    uniform in ``+-halfwidth``; ``d_alpha`` takes ``n_alpha`` evenly spaced values
    in ``+-halfwidth`` (one FEM solve each: the episodes of one value come from
    its step responses; an odd count includes the nominal 0), in equal shares
    assigned in random order. Both come from ``numpy.random.default_rng([seed,
    1])``, apart from the inputs' generator. The dose needs no FEM solve: it is
    accumulated from each episode's temperature with its own ``R_high``.

    Returns
    -------
    Dataset
        ``name="parametric"``, ``parameters={"d_alpha": ..., "d_R": ...}``.
    """
    k_drop = np.arange(1, steps + 1)
    u_paper = np.where(np.arange(steps)[None, :] < k_drop[:, None], DEVICE_MAX_C, DEVICE_MIN_C)
    u_ext = _extended_inputs(n_extended, steps, plant.scheme.dt_s, np.random.default_rng(seed))
    extra = {"k_drop": [1, steps], "level_C": DEVICE_MAX_C, "n_extended": n_extended}
    return _under_errors(
        "parametric", np.vstack([u_paper, u_ext]), plant, depth_m, method, seed, halfwidth,
        n_alpha, extra,
    )  # fmt: skip


def _under_errors(
    name: str,
    u: np.ndarray,
    plant: PlantConfig,
    depth_m: float,
    method: str,
    seed: int,
    halfwidth: float,
    n_alpha: int,
    extra: dict[str, Any],
) -> Dataset:
    """Episodes of inputs ``u`` each under its own ``d_alpha`` and ``d_R`` (see
    :func:`make_parametric_dataset`), drawn from ``numpy.random.default_rng([seed, 1])``."""
    if not 0.0 <= halfwidth < 1.0:
        raise ConfigError(f"halfwidth must lie in [0, 1), got {halfwidth}")
    plant.cem.with_errors(halfwidth)  # R_high (1 + halfwidth) must stay below 1
    if int(n_alpha) != n_alpha or n_alpha < 1:
        raise ConfigError(f"n_alpha must be a positive integer, got {n_alpha}")
    E, steps = u.shape
    rng = np.random.default_rng([seed, 1])
    grid = np.linspace(-halfwidth, halfwidth, int(n_alpha))
    d_alpha = rng.permutation(np.resize(grid, E))
    d_R = rng.uniform(-halfwidth, halfwidth, E)
    T = np.empty((E, steps + 1))
    for a in grid:
        idx = np.flatnonzero(d_alpha == a)
        if idx.size:
            tissue = plant.tissue.with_errors(float(a))
            T[idx] = simulate_at_depth(
                u[idx], depth_m, dataclasses.replace(plant, tissue=tissue), method=method
            )[0]
    cem = np.stack(
        [cumulative_cem43(T[i], plant.scheme.dt_s, plant.cem.with_errors(d_R[i])) for i in range(E)]
    )
    meta = {
        "name": name,
        "generator_version": GENERATOR_VERSION,
        "method": method,
        "depth_m": depth_m,
        "dt_s": plant.scheme.dt_s,
        "n_nodes": plant.domain.n_nodes,
        "plant": plant.to_dict(),
        **extra,
        "seed": seed,
        "halfwidth": halfwidth,
        "alpha_values": grid.tolist(),
    }
    return Dataset(
        name=name,
        u_C=u,
        T_C=T,
        cem_min=cem,
        dt_s=plant.scheme.dt_s,
        depth_m=depth_m,
        meta=meta,
        parameters={"d_alpha": d_alpha, "d_R": d_R},
    )


def save_dataset(path: str | Path, dataset: Dataset) -> Path:
    """Write ``dataset`` as ``.npz`` with JSON metadata (atomically for a regular file)."""
    meta = {**dataset.meta, "content_hash": dataset.content_hash}
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        u_C=dataset.u_C,
        T_C=dataset.T_C,
        cem_min=dataset.cem_min,
        dt_s=np.float64(dataset.dt_s),
        depth_m=np.float64(dataset.depth_m),
        name=np.str_(dataset.name),
        meta_json=np.str_(json.dumps(meta, sort_keys=True, default=str)),
        **{_PARAM_PREFIX + k: v for k, v in dataset.parameters.items()},
    )
    return write_output_bytes(path, buf.getvalue())


def load_dataset(path: str | Path) -> Dataset:
    """Read a dataset written by :func:`save_dataset`; verifies its content hash."""
    z = read_npz(path, "dataset")
    try:
        meta = json.loads(str(z["meta_json"]))
        if not isinstance(meta, dict):
            raise ValueError("meta_json is not a JSON object")
        ds = Dataset(
            name=str(z["name"]),
            u_C=z["u_C"],
            T_C=z["T_C"],
            cem_min=z["cem_min"],
            dt_s=float(z["dt_s"]),
            depth_m=float(z["depth_m"]),
            meta=meta,
            parameters={
                k[len(_PARAM_PREFIX) :]: v for k, v in z.items() if k.startswith(_PARAM_PREFIX)
            },
        )
    except KeyError as exc:
        raise DataError(f"dataset {path} lacks the array {exc}") from None
    except (TypeError, ValueError) as exc:
        raise DataError(f"cannot read dataset {path}: {exc}") from None
    if meta.get("content_hash") != ds.content_hash:
        raise DataError(f"dataset {path} is corrupt: content hash does not match")
    return ds
