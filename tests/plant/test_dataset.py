"""Datasets: the paper's episodes, superposition vs direct, file round trip."""

from __future__ import annotations

import numpy as np
import pytest

from plant import (
    Domain,
    PlantConfig,
    load_dataset,
    make_extended_dataset,
    make_paper_dataset,
    save_dataset,
)
from plant.errors import DataError

SMALL = PlantConfig(domain=Domain(dim=1, cells_x=100))


def test_paper_dataset_layout() -> None:
    ds = make_paper_dataset(SMALL, steps=120)
    assert (ds.n_episodes, ds.n_steps) == (120, 120)
    k_drop = (ds.u_C == 70.0).sum(axis=1)
    np.testing.assert_array_equal(k_drop, np.arange(1, 121))
    assert np.all(ds.T_C[:, 0] == 37.0) and np.all(ds.cem_min[:, 0] == 0.0)
    assert np.all(np.diff(ds.cem_min, axis=1) >= 0)


def test_superposition_agrees_with_direct_simulation() -> None:
    a = make_paper_dataset(SMALL, steps=200, method="superposition")
    b = make_paper_dataset(SMALL, steps=200, method="direct")
    np.testing.assert_allclose(a.T_C, b.T_C, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.cem_min, b.cem_min, rtol=1e-9, atol=1e-12)
    e1 = make_extended_dataset(SMALL, n_episodes=6, steps=200, seed=4)
    e2 = make_extended_dataset(SMALL, n_episodes=6, steps=200, seed=4, method="direct")
    np.testing.assert_allclose(e1.T_C, e2.T_C, rtol=0, atol=1e-10)


def test_extended_inputs_stay_in_device_range_and_vary() -> None:
    ds = make_extended_dataset(SMALL, n_episodes=40, steps=300, seed=1)
    assert ds.u_C.min() >= 37.0 and ds.u_C.max() <= 70.0
    assert len(np.unique(np.round(ds.u_C, 3))) > 1000


def test_round_trip_and_tamper_detection(tmp_path) -> None:
    ds = make_paper_dataset(SMALL, steps=50)
    path = save_dataset(tmp_path / "paper.npz", ds)
    back = load_dataset(path)
    np.testing.assert_array_equal(back.T_C, ds.T_C)
    assert back.content_hash == ds.content_hash
    assert back.meta["generator_version"] == "1" and back.meta["plant"]["domain"]["dim"] == 1

    with np.load(path) as z:
        arrays = dict(z)
    arrays["T_C"] = arrays["T_C"] + 1e-9
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match="content hash"):
        load_dataset(tmp_path / "bad.npz")
    with pytest.raises(DataError, match="cannot read"):
        load_dataset(tmp_path / "missing.npz")


def test_parametric_dataset_is_the_plant_under_each_episodes_errors(tmp_path) -> None:
    import dataclasses

    from plant.dataset import make_parametric_dataset, simulate_at_depth
    from plant.dose import cumulative_cem43
    from plant.error_models import Diffusivity, DoseConstant

    ds = make_parametric_dataset(SMALL, n_extended=9, steps=60, seed=3, halfwidth=0.3, n_alpha=3)
    assert (ds.n_episodes, ds.n_steps, ds.name) == (69, 60, "parametric")
    assert sorted(ds.parameters) == ["d_R", "d_alpha"]
    a, r = ds.parameters["d_alpha"], ds.parameters["d_R"]
    values, counts = np.unique(a, return_counts=True)
    np.testing.assert_allclose(values, [-0.3, 0.0, 0.3])
    assert counts.tolist() == [23, 23, 23]  # equal shares
    assert np.abs(r).max() <= 0.3 and np.unique(r).size == 69
    np.testing.assert_array_equal(ds.u_C[:60], make_paper_dataset(SMALL, steps=60).u_C)
    np.testing.assert_array_equal(
        ds.u_C[60:], make_extended_dataset(SMALL, n_episodes=9, steps=60, seed=3).u_C
    )
    for i in (0, 17, 42, 68):  # each episode is the error models' plant, simulated directly
        errors = (Diffusivity(float(a[i])), DoseConstant(float(r[i])))
        plant = SMALL
        for e in errors:
            plant = e.plant(plant)
        T, c = simulate_at_depth(ds.u_C[i], plant=plant, method="direct")
        np.testing.assert_allclose(ds.T_C[i], T, rtol=0, atol=1e-10)
        np.testing.assert_allclose(ds.cem_min[i], c, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(
            ds.cem_min[i], cumulative_cem43(ds.T_C[i], 1.0, plant.cem)
        )  # the dose from the temperature, with the episode's R_high
    # Deterministic, saved and read back with its parameters; the hash covers them.
    again = make_parametric_dataset(SMALL, n_extended=9, steps=60, seed=3, halfwidth=0.3, n_alpha=3)
    assert again.content_hash == ds.content_hash
    back = load_dataset(save_dataset(tmp_path / "p.npz", ds))
    assert back.content_hash == ds.content_hash
    np.testing.assert_array_equal(back.parameters["d_R"], r)
    nominal = make_paper_dataset(SMALL, steps=60)
    with pytest.raises(DataError, match="episode parameters"):
        ds.concat(nominal)
    assert ds.concat(ds).parameters["d_alpha"].shape == (138,)
    with pytest.raises(DataError, match="unknown episode parameter"):
        dataclasses.replace(nominal, parameters={"d_k": np.zeros(60)})
