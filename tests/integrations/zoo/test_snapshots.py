"""Tests for torchrl_aops.integrations.zoo.snapshots (tiny fast=True builds)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("dm_control")
pytest.importorskip("gymnasium")

from torchrl_aops.integrations.zoo import _training as _zoo_training  # noqa: E402
from torchrl_aops.integrations.zoo import snapshots as zoo_mod  # noqa: E402


@pytest.fixture(scope="module", params=zoo_mod.ZOO_NAMES)
def built(request, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("zoo") / request.param
    return zoo_mod.build_zoo(request.param, out, seed=0, fast=True)


def test_fast_build_writes_a_complete_zoo(built):
    path = built.path
    assert {p.name for p in path.iterdir()} == {
        "zoo.json",
        "true_values.json",
        "dataset",
        "policies",
    }
    meta = json.loads((path / "zoo.json").read_text())
    tv = json.loads((path / "true_values.json").read_text())
    k = len(built.policies)
    assert k >= 4 and len(meta["policies"]) == k == len(tv["policies"])
    assert built.true_values.shape == built.true_stderr.shape == built.n_episodes.shape == (k,)
    assert bool(torch.isfinite(built.true_values).all()) and bool((built.true_stderr >= 0).all())
    assert tv["gamma"] == built.gamma == 0.99
    assert len(built.dataset) == meta["dataset"]["size"] > 0
    assert not any(p.name.startswith(".") for p in path.parent.iterdir())  # no temp dir left


def test_saved_files_round_trip(built):
    again = zoo_mod.load_zoo(built.name, built.path)
    assert again.policy_names == built.policy_names
    torch.testing.assert_close(again.true_values, built.true_values)
    n = len(built.dataset)
    a, b = built.dataset.storage[:n], again.dataset.storage[:n]
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    obs = a["observation"][:7]
    for p, q in zip(built.policies, again.policies, strict=True):
        x = p(TensorDict(observation=obs, batch_size=[7]))["action"]
        y = q(TensorDict(observation=obs, batch_size=[7]))["action"]
        assert torch.equal(x, y)


def test_dataset_has_the_torchrl_transition_keys(built):
    data = built.dataset.storage[: len(built.dataset)]
    keys = set(data.keys(True, True))
    for key in [
        "observation",
        "action",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "terminated"),
        ("next", "truncated"),
        ("next", "done"),
        "is_init",
    ]:
        assert key in keys, key
    assert data["observation"].dtype == torch.float32
    assert int(data["is_init"].sum()) == built.info["train_config"]["dataset_episodes"]


def test_true_value_rollouts(built):
    """Swingup: the raw lockstep evaluation equals a TorchRL rollout; CartPole: returns are
    discounted episode lengths."""
    from torchrl.envs import ExplorationType, set_exploration_type

    if built.name == "cartpole_swingup":
        # dm-control's reset is seeded by task_kwargs["random"]: replay that seed via TorchRL
        from dm_control import suite
        from torchrl.envs import (
            CatTensors,
            Compose,
            DMControlWrapper,
            DoubleToFloat,
            TransformedEnv,
        )

        raw = suite.load("cartpole", "swingup", task_kwargs={"random": 123})
        env = TransformedEnv(
            DMControlWrapper(raw),
            Compose(CatTensors(["position", "velocity"], "observation"), DoubleToFloat()),
        )
        returns = _zoo_training.true_values_dmc(
            built.policies[-1:], episodes=1, max_steps=50, gamma=0.99, seed=123
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.rollout(50, built.policies[-1])
        r = td["next", "reward"].squeeze(-1).double().numpy()
        np.testing.assert_allclose(returns[0, 0], (0.99 ** np.arange(len(r)) * r).sum(), rtol=1e-5)
    else:
        returns = _zoo_training.true_values_gym(
            built.policies, episodes=4, max_steps=50, gamma=0.99, seed=1
        )
        lengths = np.round(np.log1p(-returns * 0.01) / np.log(0.99)).astype(int)
        np.testing.assert_allclose(returns, (1 - 0.99**lengths) / 0.01, rtol=1e-9)
        assert bool(((lengths >= 1) & (lengths <= 50)).all())


def test_make_policy_rejects_unknown_config():
    with pytest.raises(ValueError, match="config\\['type'\\]"):
        zoo_mod.make_policy({"type": "sac"})


def test_names_and_cache_dir(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="Expected `name`"):
        zoo_mod.build_zoo("pong", tmp_path)
    monkeypatch.setenv(zoo_mod.CACHE_ENV_VAR, str(tmp_path))
    assert zoo_mod.default_zoo_dir("cartpole_v1") == tmp_path / "zoo" / "cartpole_v1"
    with pytest.raises(FileNotFoundError, match="build_zoo"):
        zoo_mod.load_zoo("cartpole_v1")


def test_get_zoo_loads_instead_of_rebuilding(built, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("rebuilt a cached zoo")

    monkeypatch.setattr(zoo_mod, "build_zoo", fail)
    zoo = zoo_mod.get_zoo(built.name, built.path, fast=True)
    assert zoo.policy_names == built.policy_names


@pytest.mark.parametrize("name", zoo_mod.ZOO_NAMES)
def test_behaviour_mixture_weights(name):
    """Every snapshot at every noise level, later snapshots weighted up, a random share."""
    import dataclasses

    cfg = dataclasses.replace(
        zoo_mod._BUILD_CONFIGS[(name, True)],
        behaviour_noise=(0.1, 0.5),
        stage_bias=2.0,
        random_fraction=0.2,
    )
    config = zoo_mod._policy_config(name, cfg.hidden)
    runs = [[(f, zoo_mod.make_policy(config).state_dict()) for f in (0, 50, 100)]] * 2
    env = zoo_mod.make_zoo_env(name, max_steps=5)
    behaviours, weights = zoo_mod._behaviours(name, runs, cfg, 0, env)
    assert len(behaviours) == len(weights) == 2 * 3 * 2 + 1
    w = np.asarray(weights)
    np.testing.assert_allclose(w[-1] / w.sum(), 0.2)
    np.testing.assert_allclose(w[[0, 2, 4]], [0.5, 1.0, 1.5])  # 1 + 2 j / 2, halved per noise
    td = env.reset()
    for b in behaviours:
        assert env.action_spec.is_in(b(td.clone())["action"])
    data = _zoo_training.collect_dataset(
        env, behaviours, episodes=3, max_steps=5, seed=0, weights=weights
    )
    assert int(data.storage[: len(data)]["is_init"].sum()) == 3
    env.close()
