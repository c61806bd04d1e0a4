"""Tests for torchrl_aops.integrations.zoo.offline (the tiny fast=True build)."""

from __future__ import annotations

import functools
import json
from dataclasses import asdict

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("dm_control")

from torchrl_aops.integrations.zoo import offline as oz  # noqa: E402
from torchrl_aops.integrations.zoo import snapshots as zoo_mod  # noqa: E402


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("zoo") / oz.OFFLINE_ZOO_NAME
    return oz.build_offline_zoo(out, seed=0, fast=True)


def test_fast_build_writes_checkpoints_paired_returns_and_a_dataset(built):
    path = built.path
    assert {p.name for p in path.iterdir()} == {
        "zoo.json",
        "true_values.json",
        "dataset",
        "checkpoints",
    }
    meta = json.loads((path / "zoo.json").read_text())
    cfg = oz._config("deterministic", True)
    runs = int(cfg.bc) + len(cfg.td3bc_alphas) + len(cfg.iql)
    k = len(built.policies)
    assert k == runs * len(cfg.steps) == len(meta["policies"])
    assert {e["loss"] for e in meta["policies"]} == {"bc", "td3bc"}
    assert built.episode_returns.shape == (k, cfg.eval_episodes)
    torch.testing.assert_close(built.episode_returns.mean(1), built.true_values)
    tv = json.loads((path / "true_values.json").read_text())
    assert len(tv["paired_seeds"]) == cfg.eval_episodes
    assert meta["behaviour"]["good_true_value"] >= meta["behaviour"]["poor_true_value"]
    assert len(built.dataset) == cfg.dataset_episodes * cfg.max_steps
    assert not any(p.name.startswith(".") for p in path.parent.iterdir())


def test_checkpoints_load_through_candidate_set(built):
    from torchrl_aops.workflow.checkpoints import CandidateSet

    config = json.loads((built.path / "zoo.json").read_text())["policies"][0]["config"]
    factory = functools.partial(zoo_mod.make_policy, config)
    cs = CandidateSet(built.path / "checkpoints", factory, scan=False)
    result = cs.scan()
    assert len(result.added) == len(built.policies) and not result.skipped
    assert {c.kind for c in cs.candidates} == {"torchrl"}
    obs = built.dataset.storage[:7]["observation"]
    by_path = {e["checkpoint"].removeprefix("checkpoints/"): i for i, e in
               enumerate(built.info["policies"])}  # fmt: skip
    for i, cand in enumerate(cs.candidates):
        p, q = cs.load(i), built.policies[by_path[cand.path]]
        x = p(TensorDict(observation=obs, batch_size=[7]))["action"]
        y = q(TensorDict(observation=obs, batch_size=[7]))["action"]
        assert torch.equal(x, y)
        assert cand.step == built.info["policies"][by_path[cand.path]]["step"]


def test_get_zoo_loads_instead_of_rebuilding(built, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("rebuilt a cached zoo")

    monkeypatch.setattr(oz, "build_offline_zoo", fail)
    zoo = oz.get_offline_zoo(built.path, fast=True)
    assert zoo.policy_names == built.policy_names
    torch.testing.assert_close(zoo.episode_returns, built.episode_returns)
    env = zoo.make_env(seed=1)
    assert env.rollout(3, zoo.policies[0])["action"].shape == (3, 1)


def test_the_snapshot_zoo_calls_point_to_the_offline_zoo(built):
    with pytest.raises(ValueError, match="get_offline_zoo"):
        zoo_mod.load_zoo(oz.OFFLINE_ZOO_NAME, built.path)
    assert zoo_mod.default_zoo_dir(oz.OFFLINE_ZOO_NAME).name == oz.OFFLINE_ZOO_NAME


def test_load_refuses_another_zoo(tmp_path, built):
    with pytest.raises(FileNotFoundError, match="build_offline_zoo"):
        oz.load_offline_zoo(tmp_path)
    meta = json.loads((built.path / "zoo.json").read_text())
    (tmp_path / "zoo.json").write_text(json.dumps({**meta, "name": "cartpole_v1"}))
    with pytest.raises(ValueError, match="cartpole_swingup_offline"):
        oz.load_offline_zoo(tmp_path)


def test_paired_true_values_share_initial_states():
    from torchrl_aops.integrations.zoo import _training as _zoo_training

    config = {"type": "td3_actor", "obs_dim": 5, "action_dim": 1, "hidden": [8]}
    torch.manual_seed(0)
    p = zoo_mod.make_policy(config)
    paired = _zoo_training.true_values_dmc(
        [p, p], episodes=3, max_steps=10, gamma=0.99, seed=5, paired=True, chunk=2
    )
    assert torch.allclose(torch.as_tensor(paired[0]), torch.as_tensor(paired[1]))
    unpaired = _zoo_training.true_values_dmc([p, p], episodes=3, max_steps=10, gamma=0.99, seed=5)
    assert not torch.allclose(torch.as_tensor(unpaired[0]), torch.as_tensor(unpaired[1]))


def test_perturbation_is_paired_by_seed_and_changes_the_task():
    from torchrl_aops.integrations.zoo import _training as _zoo_training

    config = {"type": "td3_actor", "obs_dim": 5, "action_dim": 1, "hidden": [8]}
    torch.manual_seed(0)
    p = zoo_mod.make_policy(config)
    noise = _zoo_training.Perturbation(init_angle=0.5, init_velocity=0.2, action_noise=0.5)
    kw = {"episodes": 3, "max_steps": 20, "gamma": 0.99, "seed": 5, "paired": True}
    noisy = _zoo_training.true_values_dmc([p, p], perturb=noise, **kw)
    # Paired episodes share the initial state and the actuator noise, chunked or not.
    assert torch.allclose(torch.as_tensor(noisy[0]), torch.as_tensor(noisy[1]))
    chunked = _zoo_training.true_values_dmc([p], perturb=noise, chunk=2, **kw)
    assert torch.allclose(torch.as_tensor(chunked[0]), torch.as_tensor(noisy[0]))
    plain = _zoo_training.true_values_dmc([p], **kw)
    assert not torch.allclose(torch.as_tensor(plain[0]), torch.as_tensor(noisy[0]))
    # Only the actuator noise: the same first observation, other returns.
    act = _zoo_training.Perturbation(action_noise=0.5)
    acting = _zoo_training.true_values_dmc([p], perturb=act, **kw)
    assert not torch.allclose(torch.as_tensor(acting[0]), torch.as_tensor(plain[0]))


def test_perturbed_dataset_records_commanded_actions_from_wider_initial_states():
    from torchrl_aops.integrations.zoo import _training as _zoo_training

    def zero(td):
        return td.set("action", torch.zeros(td.shape[0], 1))

    kw = {"episodes": 6, "max_steps": 5, "seed": 3}
    plain = _zoo_training.collect_dataset_dmc([zero], **kw)[:]
    wide = _zoo_training.Perturbation(init_angle=0.5, init_velocity=0.2, action_noise=0.5)
    noisy = _zoo_training.collect_dataset_dmc([zero], perturb=wide, **kw)[:]
    assert torch.equal(noisy["action"], torch.zeros(30, 1))  # the commanded action
    first = noisy["observation"][noisy["is_init"].squeeze(-1)]
    base = plain["observation"][plain["is_init"].squeeze(-1)]
    # observation = (cart x, pole angle cosine, sine, velocities): the pole starts within
    # 0.5 rad of its usual start (|cos| >= cos(0.5)), farther from it than dm-control's 0.01.
    assert (first[:, 1].abs() >= torch.cos(torch.tensor(0.5)) - 1e-6).all()
    assert (base[:, 1].abs() >= 0.999).all() and (first[:, 1].abs() < 0.999).any()
    # the actuator noise moves the cart differently under the same commanded action
    assert not torch.allclose(noisy["observation"][1:5], plain["observation"][1:5])


@pytest.fixture(scope="module")
def built_noisy(tmp_path_factory, built):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("zoo") / oz.NOISY_OFFLINE_ZOO_NAME
    return oz.build_offline_zoo(out, seed=0, fast=True, variant="noisy")


def test_noisy_variant_is_its_own_zoo_on_the_stochastic_task(built_noisy, built, monkeypatch):
    meta = built_noisy.info
    assert built_noisy.name == meta["name"] == oz.NOISY_OFFLINE_ZOO_NAME
    noise = asdict(oz._config("noisy", True).perturb)
    assert meta["build_config"]["perturb"] == noise and noise["action_noise"] > 0
    assert meta["behaviour"]["perturb"] == meta["build_config"]["perturb"]
    assert built.info["build_config"]["perturb"] is None
    assert built_noisy.policy_names == built.policy_names
    # Same behaviour and seeds, another task: other data, other returns.
    assert not torch.allclose(
        built_noisy.dataset[:]["observation"], built.dataset[:]["observation"]
    )
    assert not torch.allclose(built_noisy.episode_returns, built.episode_returns)
    with pytest.raises(ValueError, match="cartpole_swingup_offline_noisy"):
        oz.load_offline_zoo(built.path, variant="noisy")
    with pytest.raises(ValueError, match="`variant`"):
        oz.get_offline_zoo(built.path, variant="stochastic")

    def fail(*args, **kwargs):
        raise AssertionError("rebuilt a cached zoo")

    monkeypatch.setattr(oz, "build_offline_zoo", fail)
    again = oz.get_offline_zoo(built_noisy.path, fast=True, variant="noisy")
    torch.testing.assert_close(again.episode_returns, built_noisy.episode_returns)
    assert zoo_mod.default_zoo_dir(oz.NOISY_OFFLINE_ZOO_NAME).name == oz.NOISY_OFFLINE_ZOO_NAME


def test_a_zoo_saved_before_perturb_existed_is_not_rebuilt():
    cfg = oz._config("deterministic", False)
    saved = json.loads(json.dumps({k: v for k, v in asdict(cfg).items() if k != "perturb"}))
    assert oz._same_build(saved, cfg)
    assert not oz._same_build(saved, oz._config("noisy", False))
    assert not oz._same_build(None, cfg)


@pytest.mark.parametrize(
    "old, new",
    [
        ("offline_zoo", "zoo.offline"),
        ("_zoo_training", "zoo._training"),
        ("_offline_training", "zoo._offline_training"),
    ],
)
def test_the_old_module_paths_are_the_new_modules_with_a_deprecation_warning(old, new):
    import importlib
    import sys

    sys.modules.pop(f"torchrl_aops.integrations.{old}", None)
    with pytest.warns(DeprecationWarning, match=f"moved to `torchrl_aops.integrations.{new}`"):
        module = importlib.import_module(f"torchrl_aops.integrations.{old}")
    assert module is importlib.import_module(f"torchrl_aops.integrations.{new}")
    assert module.__spec__.name == f"torchrl_aops.integrations.{new}"


def test_the_zoo_package_exports_the_zoos_public_names():
    from torchrl_aops.integrations import zoo

    assert zoo.__all__ == sorted(zoo.__all__)
    assert zoo.get_offline_zoo is oz.get_offline_zoo and zoo.get_zoo is zoo_mod.get_zoo
    assert {n for n in dir(zoo) if not n.startswith("_")} - {
        m for m in dir(zoo) if type(getattr(zoo, m)).__name__ == "module"
    } == set(zoo.__all__)
