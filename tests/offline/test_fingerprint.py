"""Tests for torchrl_aops.offline.fingerprint.PolicyFingerprint."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_aops.offline.fingerprint import PolicyFingerprint
from torchrl_aops.offline.weights import policy_weights_hash


def _linear_policy(in_dim: int, out_dim: int, seed: int) -> TensorDictModule:
    torch.manual_seed(seed)
    return TensorDictModule(
        nn.Linear(in_dim, out_dim), in_keys=["observation"], out_keys=["action"]
    )


class _ArgmaxNet(nn.Module):
    def __init__(self, in_dim: int, n: int, seed: int) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.lin = nn.Linear(in_dim, n)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lin(x).argmax(-1)


def _data(n: int = 40, obs_dim: int = 3, act_dim: int = 2, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    ep_len = 10
    step = torch.arange(n) % ep_len
    return TensorDict(
        observation=torch.randn(n, obs_dim, generator=g),
        action=torch.randn(n, act_dim, generator=g) * torch.tensor([1.0, 10.0])[:act_dim],
        step_count=step[:, None],
        is_init=(step == 0)[:, None],
        next=TensorDict(done=(step == ep_len - 1)[:, None], batch_size=[n]),
        batch_size=[n],
    )


def _buffer(data: TensorDict) -> ReplayBuffer:
    rb = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]), batch_size=8)
    rb.extend(data)
    return rb


def test_euclidean_distances_match_hand_computation():
    data = _data()
    policies = [_linear_policy(3, 2, s) for s in range(3)]
    fp = PolicyFingerprint(num_states=15, seed=1).fit(_buffer(data))
    actions = fp(policies)
    assert actions.shape == (3, 15, 2)
    obs = data["observation"][fp.indices].numpy().astype(np.float64)
    acts = [
        obs @ p.module.weight.detach().numpy().T + p.module.bias.detach().numpy() for p in policies
    ]
    expected = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            expected[i, j] = np.mean(
                [math.dist(a, b) for a, b in zip(acts[i], acts[j], strict=True)]
            )
    torch.testing.assert_close(
        fp.distances(actions), torch.from_numpy(expected), atol=1e-5, rtol=1e-5
    )


@pytest.mark.parametrize("normalize", ["std", "range", True])
def test_normalized_distances_divide_by_dataset_scale(normalize):
    data = _data()
    policies = [_linear_policy(3, 2, s) for s in range(2)]
    fp = PolicyFingerprint(num_states=20, seed=0, normalize=normalize).fit(data)
    a = data["action"].double()
    scale = a.amax(0) - a.amin(0) if normalize == "range" else a.std(0)
    torch.testing.assert_close(fp.action_scale, scale)
    x = fp(policies).double() / scale
    expected = (x[0] - x[1]).pow(2).sum(-1).sqrt().mean()
    torch.testing.assert_close(fp.distances(fp(policies))[0, 1], expected)


def test_hamming_distances_for_discrete_policies():
    data = _data()
    policies = [
        TensorDictModule(_ArgmaxNet(3, 4, s), ["observation"], ["action"]) for s in range(3)
    ]
    fp = PolicyFingerprint(num_states=25, seed=0, normalize=True).fit(data)
    actions = fp(policies)
    assert actions.dtype == torch.int64 and actions.shape == (3, 25)
    a = actions.numpy()
    expected = np.array([[np.mean(a[i] != a[j]) for j in range(3)] for i in range(3)])
    torch.testing.assert_close(fp.distances(actions), torch.from_numpy(expected))


def test_uniform_states_are_seeded_and_capped():
    data = _data(n=40)
    idx0 = PolicyFingerprint(num_states=10, seed=0).fit(data).indices
    assert torch.equal(idx0, PolicyFingerprint(num_states=10, seed=0).fit(data).indices)
    assert not torch.equal(idx0, PolicyFingerprint(num_states=10, seed=1).fit(data).indices)
    assert idx0.unique().numel() == 10
    everything = PolicyFingerprint(num_states=1000).fit(data)
    assert torch.equal(everything.indices, torch.arange(40))


@pytest.mark.parametrize("drop", [[], ["is_init"], ["is_init", "step_count"]])
def test_episode_starts_strategy(drop):
    data = _data(n=40).exclude(*drop)
    fp = PolicyFingerprint(num_states=3, seed=0, strategy="episode_starts").fit(data)
    assert fp.indices.numel() == 3
    assert bool((fp.indices % 10 == 0).all())


def test_cache_computes_one_new_row_per_new_checkpoint():
    data = _data()
    policies = [_linear_policy(3, 2, s) for s in range(4)]
    fp = PolicyFingerprint(num_states=10).fit(data)
    first = fp(policies)
    assert fp.cache_info() == (0, 4, 4)
    more = fp(policies + [_linear_policy(3, 2, 99)])
    assert fp.cache_info() == (4, 5, 5)
    torch.testing.assert_close(more[:4], first)
    with torch.no_grad():
        policies[0].module.weight.add_(1.0)  # a changed checkpoint is a new entry
    changed = fp(policies[:1])
    assert fp.cache_info().misses == 6
    assert not torch.allclose(changed[0], first[0])
    fp.fit(data)
    assert fp.cache_info() == (0, 0, 0)


def test_parameter_hash_tracks_weights():
    a, b = _linear_policy(3, 2, 0), _linear_policy(3, 2, 0)
    assert policy_weights_hash(a) == policy_weights_hash(b)
    assert policy_weights_hash(a) != policy_weights_hash(_linear_policy(3, 2, 1))


def test_state_dict_round_trip_keeps_states(tmp_path):
    data = _data()
    policies = [_linear_policy(3, 2, s) for s in range(2)]
    fp = PolicyFingerprint(num_states=12, seed=3, normalize="range").fit(data)
    torch.save(fp.state_dict(), tmp_path / "fp.pt")
    fresh = PolicyFingerprint(num_states=12)
    fresh.load_state_dict(torch.load(tmp_path / "fp.pt", weights_only=False))
    assert torch.equal(fresh.indices, fp.indices)
    assert torch.equal(fresh.states["observation"], fp.states["observation"])
    torch.testing.assert_close(fresh.action_scale, fp.action_scale)
    torch.testing.assert_close(fresh(policies), fp(policies))


def test_transform_on_replay_buffer_and_compose():
    from torchrl.envs import Compose

    data = _data()
    policies = [_linear_policy(3, 2, s) for s in range(3)]
    fp = PolicyFingerprint(num_states=5, policies=policies)
    rb = _buffer(data)
    rb.append_transform(Compose(fp))
    fp.fit(rb)  # reads the storage: the transform itself does not run
    sample = rb.sample()
    assert sample["fingerprint"].shape == (8, 3, 2)
    with torch.no_grad():
        expected = torch.stack([p.module(sample["observation"]) for p in policies], 1)
    torch.testing.assert_close(sample["fingerprint"], expected)
    # extend runs the (identity) inverse: stored data stays free of the fingerprint key
    rb.extend(data[:4])
    assert "fingerprint" not in rb.storage[:4].keys()
    # a multi-dim batch keeps its shape
    td = fp(data[:6].reshape(2, 3))
    assert td["fingerprint"].shape == (2, 3, 3, 2)


def test_transform_in_env_follows_torchrl_checks():
    from torchrl.envs import GymEnv, TransformedEnv
    from torchrl.envs.utils import check_env_specs

    base = GymEnv("Pendulum-v1")
    policies = [_linear_policy(3, 1, s) for s in range(2)]
    env = TransformedEnv(base, PolicyFingerprint(policies=policies))
    assert env.observation_spec["fingerprint"].shape == (2, 1)
    check_env_specs(env, seed=0)
    reset = env.reset()
    assert reset["fingerprint"].shape == (2, 1)
    td = env.rollout(4, policies[0])
    assert td["next", "fingerprint"].shape == (4, 2, 1)
    with torch.no_grad():
        expected = torch.stack([p.module(td["next", "observation"]) for p in policies], 1)
    torch.testing.assert_close(td["next", "fingerprint"], expected)
    env.close()


def test_distribution_distances_closed_forms():
    from torch.distributions import Categorical, Normal
    from torchrl.modules import ProbabilisticActor

    data = _data(obs_dim=3)

    class Const(nn.Module):
        def __init__(self, mu, sigma):
            super().__init__()
            self.register_buffer("p", torch.tensor([mu, sigma]))

        def forward(self, obs):
            return self.p[0].expand(obs.shape[0], 1), self.p[1].expand(obs.shape[0], 1)

    def gauss(mu, sigma):
        net = TensorDictModule(Const(mu, sigma), ["observation"], ["loc", "scale"])
        return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=Normal)

    fp = PolicyFingerprint(num_states=20, num_samples=2000).fit(data)
    d = fp.distribution_distances([gauss(0.0, 1.0), gauss(1.0, 2.0), gauss(0.0, 1.0)])
    assert d[0, 2] == 0
    assert d[0, 1] == pytest.approx(math.sqrt(1.0 + 1.0), rel=0.02)

    class Probs(nn.Module):
        def __init__(self, p):
            super().__init__()
            self.register_buffer("p", torch.tensor(p).log())

        def forward(self, obs):
            return self.p.expand(obs.shape[0], -1)

    def cat(p):
        net = TensorDictModule(Probs(p), ["observation"], ["logits"])
        return ProbabilisticActor(net, in_keys=["logits"], distribution_class=Categorical)

    d = fp.distribution_distances([cat([0.5, 0.5, 0.0]), cat([0.2, 0.3, 0.5])])
    assert d[0, 1].item() == pytest.approx(0.5 * (0.3 + 0.2 + 0.5))


def test_errors_name_the_problem():
    policies = [_linear_policy(3, 2, 0)]
    empty = ReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(ValueError, match="non-empty replay buffer"):
        PolicyFingerprint().fit(empty)
    with pytest.raises(TypeError, match="ReplayBuffer or a TensorDict"):
        PolicyFingerprint().fit([1, 2])
    with pytest.raises(KeyError, match="Expected observation key 'obs'"):
        PolicyFingerprint(observation_key="obs").fit(_data())
    with pytest.raises(ValueError, match="call fit"):
        PolicyFingerprint()(policies)
    fp = PolicyFingerprint(num_states=5).fit(_data())
    bad = _linear_policy(3, 2, 1)
    with torch.no_grad():
        bad.module.bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="from policy 1 .* on 5 of 5 states"):
        fp([policies[0], bad])
    with pytest.raises(TypeError, match="wrap it in a list"):
        fp(policies[0])
    with pytest.raises(ValueError, match="needs policies"):
        fp(_data()[:3])
    with pytest.raises(ValueError, match="`strategy`"):
        PolicyFingerprint(strategy="first")
    with pytest.raises(KeyError, match="episode starts"):
        PolicyFingerprint(strategy="episode_starts").fit(
            TensorDict(observation=torch.zeros(4, 3), batch_size=[4])
        )


def test_clone_keeps_states_and_policies():
    policies = [_linear_policy(3, 2, s) for s in range(2)]
    fp = PolicyFingerprint(num_states=6, policies=policies).fit(_data())
    twin = fp.clone()
    assert twin.policies == policies
    assert torch.equal(twin.states["observation"], fp.states["observation"])
    torch.testing.assert_close(twin(policies), fp(policies))
    assert "fingerprint" in repr(twin) and "S=6" in repr(twin)
