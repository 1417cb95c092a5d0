"""State groups: declared by the model, recorded in and checked by the checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import nss
from estimators.layout import StateLayout
from nss import kernels
from nss.architecture import NSSArchitecture
from nss.checkpoint import CheckpointError, NSSCheckpoint, load, metadata_path, save
from nss.layout import StateSlices, slices, state_groups
from plant.errors import ConfigError
from tests.nss.conftest import ARCHS, make_net, noise_for

PHYS = ("T_C", "CEM_min")


@pytest.mark.parametrize("name", nss.PRETRAINED)
def test_shipped_models_declare_their_groups(name: str) -> None:
    dyn = nss.load_dynamics(name)
    params = ("d_alpha", "d_R") if name == "parametric" else ()
    # paper: three latent states; default and parametric: five (the slow modes of long
    # treatments need them)
    latent = ("z1", "z2", "z3") if name == "paper" else ("z1", "z2", "z3", "z4", "z5")
    m = 2 + len(latent)
    assert dyn.state_groups == {
        "physical": PHYS,
        "latent": latent,
        "parameters": params,
    }
    # What the estimators read: the same names, the latent block after the physical states.
    layout = StateLayout.of(dyn)
    assert layout.names == dyn.state_names
    assert layout.slice("latent") == slice(2, m) == dyn.arch.slices.latent
    assert layout.group("parameters") == params
    assert layout.slice("parameters") == slice(m, m + len(params)) == dyn.arch.slices.parameters
    assert (layout.index("T_C"), layout.index("CEM_min")) == (0, 1)
    assert load(nss.pretrained_path(name)).meta["state_groups"] == [
        ["physical", list(PHYS)],
        ["latent", list(latent)],
        ["parameters", list(params)],
    ]


@pytest.mark.parametrize("n_latent", [0, 1, 4])
def test_groups_and_slices_of_an_architecture(n_latent: int) -> None:
    arch = NSSArchitecture(hidden=(4,), n_latent=n_latent)
    groups = arch.state_groups
    assert list(groups) == ["physical", "latent", "parameters"]
    assert tuple(n for g in groups.values() for n in g) == arch.state_names
    s = arch.slices
    assert (s.T, s.CEM, s.dim) == (0, 1, arch.n_state)
    assert s.physical == slice(0, 2) and s.latent == slice(2, 2 + n_latent)
    assert s.parameters == slice(2 + n_latent, 2 + n_latent)
    assert arch.state_groups is not arch.state_groups  # a fresh dict: callers may not share it


def test_slices_reject_unknown_groups_and_other_physical_states() -> None:
    with pytest.raises(ConfigError, match="unknown state group"):
        StateSlices.from_groups({"physical": PHYS, "colour": ("red",)})
    with pytest.raises(ConfigError, match="physical states"):
        StateSlices.from_groups({"physical": ("CEM_min", "T_C")})
    assert slices(2) == StateSlices.from_groups(state_groups(2))


def _meta(path: Path) -> dict:
    return json.loads(metadata_path(path).read_text())


def _write_meta(path: Path, meta: dict) -> None:
    metadata_path(path).write_text(json.dumps(meta))


def test_saved_checkpoint_keeps_its_groups(ckpt_path: Path, tmp_path: Path) -> None:
    arch = ARCHS["latent"]
    assert _meta(ckpt_path)["state_groups"] == [
        ["physical", list(PHYS)],
        ["latent", ["z1", "z2"]],
        ["parameters", []],
    ]
    ck = load(ckpt_path)
    assert ck.state_groups == arch.state_groups
    assert ck.dynamics().state_groups == arch.state_groups
    # A stale entry in the metadata handed to save does not override the architecture's.
    stale = NSSCheckpoint(
        ck.arch, ck.norm, ck.noise, ck.dt_s, ck.tensors, {**ck.meta, "state_groups": "junk"}
    )
    again = save(tmp_path / "again.safetensors", stale)
    assert _meta(again)["state_groups"] == _meta(ckpt_path)["state_groups"]
    assert load(again).state_groups == arch.state_groups


def test_checkpoint_without_groups_loads_with_derived_groups(
    ckpt_path: Path, tmp_path: Path
) -> None:
    meta = _meta(ckpt_path)
    del meta["state_groups"]  # as written before the groups were recorded
    _write_meta(ckpt_path, meta)
    ck = load(ckpt_path)
    assert ck.state_groups == ARCHS["latent"].state_groups
    assert ck.meta["state_groups"] == [
        ["physical", list(PHYS)],
        ["latent", ["z1", "z2"]],
        ["parameters", []],
    ]
    assert StateLayout.of(ck.dynamics()).slice("latent") == slice(2, 4)
    # Saved again, the groups are recorded and the weights are unchanged.
    again = save(tmp_path / "again.safetensors", ck)
    assert again.read_bytes() == ckpt_path.read_bytes()
    assert "state_groups" in _meta(again)


@pytest.mark.parametrize(
    ("groups", "match"),
    [
        (
            [["physical", ["T_C", "CEM_min"]], ["latent", ["z1", "z9"]], ["parameters", []]],
            "name the states",
        ),
        ([["physical", ["T_C", "CEM_min"]], ["latent", ["z1"]]], "name the states"),
        (
            [["physical", ["T_C", "CEM_min"]], ["latent", ["z1"]], ["parameters", ["z2"]]],
            "do not match the architecture",
        ),
        ({"physical": ["T_C", "CEM_min"], "latent": ["z1", "z2"]}, "must be a list"),
        ([["physical", ["T_C", "CEM_min", 3]]], "must be a list"),
        ([["latent"]], "must be a list"),
    ],
)
def test_tampered_groups_are_one_line_errors(ckpt_path: Path, groups: object, match: str) -> None:
    meta = _meta(ckpt_path)
    meta["state_groups"] = groups
    _write_meta(ckpt_path, meta)
    with pytest.raises(CheckpointError, match=match) as info:
        load(ckpt_path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", sorted(ARCHS))
def test_the_kernels_read_each_matrix_where_pack_put_it(name: str) -> None:
    arch = ARCHS[name]
    dyn = NSSCheckpoint.from_net(make_net(arch), noise_for(arch)).dynamics()
    flat, layout, _, _ = dyn._kernel_args
    rng = np.random.default_rng(0)
    L = len(arch.hidden)
    n, wl = arch.n_state, arch.hidden[-1]
    Wa = [rng.normal(size=(arch.hidden[k] + 1, arch.hidden[k + 1])) for k in range(L - 1)]
    weights = kernels.FoldedWeights(
        A1=rng.normal(size=(n + 2, arch.hidden[0])),
        Wa=Wa,
        Wlast=rng.normal(size=(wl + n + 2, n)),
        Wout=rng.normal(size=(n, wl)),
        Wh=[rng.normal(size=(arch.hidden[k + 1], arch.hidden[k])) for k in range(L - 1)],
        A1Jh=rng.normal(size=(arch.hidden[0], n + 1)),
        Jdir=rng.normal(size=(n, n + 1)),
        Q0=rng.normal(size=(n, n)),
    )
    flat2, layout2 = kernels.pack(weights)
    assert layout2.shape == layout.shape and flat2.shape == flat.shape
    for k in range(L - 1):
        assert np.array_equal(kernels._mat(flat2, layout2, kernels._WA, k), Wa[k])
        assert np.array_equal(kernels._mat(flat2, layout2, kernels._WA_W, k), Wa[k][:-1])
        assert np.array_equal(kernels._mat(flat2, layout2, kernels._WA_B, k), Wa[k][-1:])
        assert np.array_equal(kernels._mat(flat2, layout2, kernels._WH, k), weights.Wh[k])
    for kind, M in [
        (kernels._A1, weights.A1),
        (kernels._WLAST, weights.Wlast),
        (kernels._WOUT, weights.Wout),
        (kernels._A1JH, weights.A1Jh),
        (kernels._JDIR, weights.Jdir),
        (kernels._WLAST_H, weights.Wlast[:wl]),
        (kernels._WLAST_Y, weights.Wlast[wl:]),
        (kernels._Q0, weights.Q0),
    ]:
        assert np.array_equal(kernels._mat(flat2, layout2, kind), M)
    # Every element of flat is some matrix's, once.
    used = np.zeros(flat2.size, dtype=int)
    for o, r, c in layout2.reshape(-1, 3):
        used[o : o + r * c] += 1
    assert (used == 1).all()
