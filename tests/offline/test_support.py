"""Tests for torchrl_aops.offline.support."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_aops.offline import support
from torchrl_aops.offline.fingerprint import PolicyFingerprint
from torchrl_aops.offline.support import behaviour_actions, support_distances


def _data(n=60):
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, 3, generator=g)
    return TensorDict(observation=obs, action=obs[:, :2].tanh(), batch_size=[n])


def _policy(fn):
    return TensorDictModule(fn, ["observation"], ["action"])


def test_behaviour_actions_are_the_data_actions_at_the_fingerprint_states():
    data = _data()
    fp = PolicyFingerprint(num_states=20, seed=1).fit(data)
    b = behaviour_actions(fp, data)
    assert b.shape == (20, 2)
    torch.testing.assert_close(b, data["action"][fp.indices])


def test_support_distance_grows_as_a_policy_leaves_the_data():
    data = _data()
    fp = PolicyFingerprint(num_states=30, seed=0).fit(data)
    policies = [_policy(lambda o, s=s: o[:, :2].tanh() + s) for s in (0.0, 0.1, 0.5)]
    d = support_distances(fp(policies), behaviour_actions(fp, data))
    assert d.dtype == torch.float64 and d.shape == (3,)
    torch.testing.assert_close(d, torch.tensor([0.0, 0.1, 0.5], dtype=torch.float64) * 2**0.5)
    scaled = support_distances(
        fp(policies), behaviour_actions(fp, data), scale=torch.tensor([2.0, 2.0])
    )
    torch.testing.assert_close(scaled, d / 2)


def test_discrete_actions_count_disagreements():
    a = torch.tensor([[[0], [1], [1], [0]], [[1], [1], [1], [1]]])
    b = torch.tensor([[0], [1], [1], [0]])
    torch.testing.assert_close(
        support_distances(a, b), torch.tensor([0.0, 0.5], dtype=torch.float64)
    )


def test_bad_inputs_name_the_argument():
    data = _data()
    with pytest.raises(ValueError, match="fitted"):
        behaviour_actions(PolicyFingerprint(num_states=5), data)
    fp = PolicyFingerprint(num_states=5).fit(data)
    with pytest.raises(KeyError, match="action"):
        behaviour_actions(fp, data.exclude("action"))
    with pytest.raises(ValueError, match="actions"):
        support_distances(torch.zeros(3, 5, 1), torch.zeros(5, 2))


def _episodes(rewards: list[list[float]]) -> TensorDict:
    r = torch.tensor([x for ep in rewards for x in ep]).unsqueeze(-1)
    init = torch.tensor([i == 0 for ep in rewards for i in range(len(ep))]).unsqueeze(-1)
    return TensorDict({("next", "reward"): r, "is_init": init}, batch_size=[len(r)])


def test_episode_returns_are_discounted_from_each_start():
    data = _episodes([[1.0, 1.0, 1.0], [0.0, 4.0], [2.0]])
    got = support.episode_returns(data, gamma=0.5)
    torch.testing.assert_close(got, torch.tensor([1.75, 2.0, 2.0], dtype=torch.float64))
    # The first transition starts an episode even without its flag.
    data.get("is_init")[0] = False
    torch.testing.assert_close(support.episode_returns(data, gamma=0.5), got)


def test_value_excess_is_the_part_above_the_best_episode():
    data = _episodes([[1.0, 1.0], [3.0]])  # returns 2 and 3 with gamma 1
    got = support.value_excess(torch.tensor([1.0, 3.0, 4.5]), data, gamma=1.0)
    torch.testing.assert_close(got, torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64))


def test_episode_returns_and_value_excess_refuse_bad_input():
    data = _episodes([[1.0]])
    with pytest.raises(ValueError, match="`gamma` in"):
        support.episode_returns(data, gamma=0.0)
    with pytest.raises(KeyError, match="reward_key="):
        support.episode_returns(data, gamma=0.9, reward_key="r")
    with pytest.raises(ValueError, match="for policy 1"):
        support.value_excess(torch.tensor([1.0, float("nan")]), data, gamma=0.9)
