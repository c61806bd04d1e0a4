"""Tests for torchrl_aops.integrations.zoo.suite (every task's tiny fast=True build)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("dm_control")
pytest.importorskip("gymnasium")

from torchrl_aops.integrations.zoo import _tasks  # noqa: E402
from torchrl_aops.integrations.zoo import suite as zs  # noqa: E402
from torchrl_aops.integrations.zoo.snapshots import make_named_env, make_policy  # noqa: E402


def _expected_k(task: zs.SuiteTask) -> int:
    if task.discrete:
        runs = int(task.bc) + len(task.cql)
    else:
        runs = int(task.bc) + len(task.td3bc_alphas) + len(task.iql) + len(task.cql)
    return runs * len(task.steps)


@pytest.mark.parametrize("name", list(zs.SUITE))
def test_every_fast_zoo_has_its_sweep_paired_returns_and_its_dataset(suite_cache, name):
    root, zoos = suite_cache
    zoo, task = zoos[name], zs.SUITE[name].fast()
    assert zoo.path == root / "zoo" / f"suite_{name}_fast"
    k = _expected_k(task)
    assert len(zoo.policies) == k and zoo.episode_returns.shape == (k, task.eval_episodes)
    torch.testing.assert_close(zoo.true_values, zoo.episode_returns.mean(1))
    meta = json.loads((zoo.path / "zoo.json").read_text())
    assert meta["env"] == task.env and meta["hardness"]["K"] == k
    assert {e["loss"] for e in meta["policies"]} == (
        {"bc", "dqn", "cql"} if task.discrete else {"bc", "td3bc", "cql"}
    )
    assert set(meta["timings"]) >= {"behaviour_s", "dataset_s", "train_s", "true_values_s"}
    data = zoo.dataset[:]
    env = zoo.make_env()
    obs = env.reset()["observation"]
    assert data["observation"].shape[1:] == obs.shape and data["observation"].dtype == obs.dtype
    action = zoo.policies[0](TensorDict(observation=obs[None], batch_size=[1]))["action"]
    if task.discrete:
        assert data["action"].dtype == torch.int64 and data["action"].shape == data.shape
        assert data["action"].max() < env.action_spec.space.n
    else:
        assert data["action"].shape[1:] == env.action_spec.shape == action.shape[1:]
        assert data["action"].abs().max() <= 1.0
    # every episode ends once: by the time limit (truncated) or, in CartPole, by a fall
    ends = data["next", "done"].sum()
    assert ends == task.dataset_episodes == data["is_init"].sum()
    assert (data["next", "done"] == data["next", "truncated"] | data["next", "terminated"]).all()


def test_a_zoo_gets_a_gap_where_its_fast_version_can(suite_cache):
    _, zoos = suite_cache
    # dense rewards give the tiny zoos distinct true values (sparse ones may all be 0)
    for name in ("walker_stand", "cheetah_run", "cartpole_v1"):
        assert zoos[name].info["hardness"]["gap"] > 0, name


def test_the_cached_zoo_is_loaded_and_a_changed_task_is_rebuilt(suite_cache, monkeypatch):
    _, zoos = suite_cache
    built = zoos["cartpole_v1"]
    again = zs.get_suite_zoo("cartpole_v1", fast=True)
    assert again.info["timings"] == built.info["timings"]  # loaded, not rebuilt
    out = built.path.parent / "changed"
    shutil.copytree(built.path, out)
    changed = dataclasses.replace(zs.SUITE["cartpole_v1"], good_fraction=0.9)
    monkeypatch.setitem(zs.SUITE, "cartpole_v1", changed)
    rebuilt = zs.get_suite_zoo("cartpole_v1", out, fast=True)
    assert rebuilt.info["build_config"]["good_fraction"] == 0.9
    assert rebuilt.info["timings"] != built.info["timings"]
    assert (
        zs.get_suite_zoo("cartpole_v1", out, fast=True).info["timings"] == rebuilt.info["timings"]
    )


def test_true_values_go_on_until_resolved_as_one_measurement_would(suite_cache, monkeypatch):
    _, zoos = suite_cache
    built = zoos["cartpole_v1"]
    out = built.path.parent / "more_episodes"
    shutil.copytree(built.path, out)
    first = built.episode_returns.numpy()
    n = first.shape[1]
    # A rule that no zoo meets (resolve_z inf) stops at the cap: two more rounds of n episodes.
    task = zs.SUITE["cartpole_v1"]
    more = {**task.fast_overrides, "max_eval_episodes": 3 * n, "resolve_z": float("inf")}
    monkeypatch.setitem(zs.SUITE, "cartpole_v1", dataclasses.replace(task, fast_overrides=more))
    lines = []
    zoo = zs.get_suite_zoo("cartpole_v1", out, fast=True, log=lines.append)
    returns = zoo.episode_returns.numpy()
    assert returns.shape == (len(built.policies), 3 * n)
    np.testing.assert_array_equal(returns[:, :n], first)  # the stored episodes are kept
    # the next seeds, as one measurement of all 3n episodes gives them
    small = zs.SUITE["cartpole_v1"].fast()
    once = _tasks.paired_returns(
        zs._sim_factory(small), zoo.policies, episodes=3 * n, max_steps=small.max_steps,
        gamma=zs.GAMMA, seed=built.info["seed"] + 10_000, chunk=small.eval_chunk,
    )  # fmt: skip
    np.testing.assert_allclose(returns, once, rtol=1e-5)
    # only the true values changed: the build (dataset, checkpoints, its time) is the same
    assert zoo.info["timings"]["total_s"] == built.info["timings"]["total_s"]
    assert "true_values_more_s" in zoo.info["timings"]
    assert zoo.info["build_config"] == zs._config(small)
    assert zoo.info["hardness"] == zs.truth_hardness(returns)
    tv = json.loads((out / "true_values.json").read_text())
    assert tv["paired_seeds"] == [built.info["seed"] + 10_000 + e for e in range(3 * n)]
    assert sum("measuring" in line for line in lines) == 2
    again = zs.get_suite_zoo("cartpole_v1", out, fast=True)  # now up to the rule: loaded
    assert again.info["timings"] == zoo.info["timings"]


def test_best_minus_second_z_on_hand_worked_returns():
    r = np.array([[3.0, 5.0, 4.0], [2.0, 3.0, 4.0], [0.0, 0.0, 0.0]])  # pairs differ 1, 2, 0
    assert zs.best_minus_second_z(r) == pytest.approx(1.0 / (1.0 / np.sqrt(3.0)))
    assert zs.best_minus_second_z(np.array([[2.0, 2.0], [1.0, 1.0]])) == np.inf
    assert zs.best_minus_second_z(np.array([[1.0, 1.0], [1.0, 1.0]])) == 0.0


def test_an_unknown_task_is_refused_with_the_list():
    with pytest.raises(ValueError, match="Expected a suite task in .*walker_stand.*got 'pong'"):
        zs.get_suite_zoo("pong", fast=True)
    with pytest.raises(ValueError, match="got 'pong'"):
        zs.suite_zoo_dir("pong")


@pytest.mark.parametrize("env", ["walker/stand", "finger/spin"])
def test_the_raw_simulator_observation_is_the_torchrl_envs(env):
    e = make_named_env(f"dm_control:{env}", seed=3, max_steps=5)
    td = e.reset()
    raw = e.base_env._env
    flat = _tasks.DmcSim.flat(raw.task.get_observation(raw.physics)).astype(np.float32)
    np.testing.assert_array_equal(flat, td["observation"].numpy())


@pytest.mark.parametrize(
    "make_sim, config",
    [
        (lambda s: _tasks.DmcSim("walker", "stand", s, action_noise=0.3), "td3_actor"),
        (lambda s: _tasks.GymSim("CartPole-v1", s, action_flip=0.3), "dqn_qvalue"),
    ],
)
def test_paired_episodes_share_their_seed_and_noise_and_reused_simulators_match_fresh(
    make_sim, config
):
    torch.manual_seed(0)
    dims = {"obs_dim": 24, "action_dim": 6} if config == "td3_actor" else {"obs_dim": 4}
    p = make_policy({"type": config, "hidden": [8], "n_actions": 2, **dims}).eval()
    kw = {"episodes": 4, "max_steps": 40, "gamma": 0.99, "seed": 11}
    paired = _tasks.paired_returns(make_sim, [p, p], chunk=4, **kw)
    np.testing.assert_array_equal(paired[0], paired[1])
    assert len(set(paired[0].round(6))) > 1  # different seeds: different episodes
    # the second chunk re-seeds the first chunk's simulators: the episodes of fresh ones
    reused = _tasks.paired_returns(make_sim, [p], chunk=2, **kw)[0]
    fresh = _tasks.paired_returns(make_sim, [p], chunk=2, **{**kw, "episodes": 2, "seed": 13})
    np.testing.assert_array_equal(reused[2:], fresh[0])
    np.testing.assert_allclose(reused, paired[0], rtol=1e-5)  # batched calls round differently


def test_offline_dqn_with_the_cql_term_keeps_q_of_the_data_actions_on_top(suite_cache):
    from torchrl_aops.integrations.zoo._offline_training import train_dqn_offline

    _, zoos = suite_cache
    zoo = zoos["cartpole_v1"]
    data = zoo.dataset[:]
    config = zoo.info["policies"][0]["config"]

    def gap_of(weight: float) -> float:
        (_, state), *_ = train_dqn_offline(
            data, lambda: make_policy(config), cql_weight=weight, steps=(150,), batch_size=32,
            lr=1e-2, gamma=0.99, seed=0,
        )  # fmt: skip
        q = make_policy(config)
        q.load_state_dict(state)
        with torch.no_grad():
            values = q(data.select("observation").clone())["action_value"]
        chosen = values.gather(-1, data["action"].reshape(-1, 1)).squeeze(-1)
        return float((torch.logsumexp(values, -1) - chosen).mean())

    assert gap_of(5.0) < gap_of(0.0)


def test_truth_hardness_against_a_hand_worked_zoo():
    returns = np.array([[1.0, 3.0], [0.0, 0.0], [1.4, 2.1]])  # true values 2, 0, 1.75
    h = zs.truth_hardness(returns)
    assert h["gap"] == 2.0 and h["within_10pct"] == 1  # 1.75 < 2 - 0.2
    assert h["best_minus_second"] == pytest.approx(0.25)
    assert h["return_sd_best"] == pytest.approx(np.sqrt(2.0))
    assert h["return_sd_median"] == pytest.approx(np.std([1.4, 2.1], ddof=1))
    assert h["sd_over_gap"] == pytest.approx(h["return_sd_median"] / 2.0)
    sds = returns.std(1, ddof=1)
    assert h["return_sd_top3"] == pytest.approx(sds.mean())  # all three are the best three
    diff = returns[0] - returns[2]  # best minus second, paired: -0.4, 0.9
    assert h["best_minus_second_z"] == pytest.approx(0.25 / (diff.std(ddof=1) / np.sqrt(2)))


def test_the_choosing_set_and_the_held_out_tasks_partition_the_suite():
    assert set(zs.CHOOSING_SET).isdisjoint(zs.HELD_OUT)
    assert set(zs.CHOOSING_SET) | set(zs.HELD_OUT) == {*zs.SUITE, "cartpole_swingup"}
    assert len(zs.CHOOSING_SET) == 2
    multi = [n for n in zs.SUITE if not zs.SUITE[n].discrete]
    assert sum(zs.SUITE[n].discrete for n in zs.SUITE) >= 1 and len(multi) >= 4
