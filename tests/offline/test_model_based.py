"""Tests for torchrl_aops.offline.model_based: values against simulated truth, batching, errors.

Every value is checked against the return of the true system simulated
independently (the known dynamics, not the learned model).
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
import torch.distributions as D
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Categorical as CategoricalSpec
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import ProbabilisticActor

from torchrl_aops.offline.model_based import (
    EnsembleMismatchError,
    ModelBasedConfig,
    ModelBasedOPE,
    ModelBasedResult,
    ModelRolloutWarning,
)

torch.set_num_threads(1)

FAST = dict(num_steps=1500, hidden_sizes=(48, 48), num_members=3, progress=False)


# --------------------------------------------------------------------------- continuous system
def linear_step(s, a):
    return (0.8 * s + 0.2 * a).clamp(-1, 1)


def linear_reward(s):
    return 1.0 - s.abs()


def linear_data(n=1024, seed=0, act_range=1.0, episodes=16):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 1, generator=g) * 2 - 1
    a = (torch.rand(n, 1, generator=g) * 2 - 1) * act_range
    return TensorDict(
        {
            "observation": s,
            "action": a,
            "is_init": (torch.arange(n) % (n // episodes) == 0)[:, None],
            ("next", "observation"): linear_step(s, a),
            ("next", "reward"): linear_reward(s),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def gain_policy(gain):
    return TensorDictModule(lambda o: (gain * o).clamp(-1, 1), ["observation"], ["action"])


def simulate(policy, s0, gamma, horizon, step, reward, terminal=None):
    """The true discounted return from each of `s0`, averaged (deterministic policy)."""
    s, v, alive = s0.clone(), torch.zeros(s0.shape[0]), torch.ones(s0.shape[0])
    for t in range(horizon):
        a = policy(TensorDict(observation=s, batch_size=[s.shape[0]])).get("action")
        s2 = step(s, a)
        v += gamma**t * alive * reward(s)[:, 0]
        if terminal is not None:
            alive = alive * (~terminal(s2)).float()[:, 0]
        s = s2
    return float(v.mean())


@pytest.fixture(scope="module")
def linear_fit():
    data = linear_data()
    policies = [gain_policy(g) for g in (-1.0, 0.0, 1.0)]
    ope = ModelBasedOPE(policies, gamma=0.8, sample_dynamics=False, **FAST)
    return data, policies, ope, ope.fit(data)


def test_continuous_values_match_the_simulated_truth(linear_fit):
    data, policies, ope, result = linear_fit
    assert isinstance(result, ModelBasedResult)
    s0 = data["observation"][data["is_init"][:, 0]]
    h = ope.config.resolved_horizon()
    truth = torch.tensor([simulate(p, s0, 0.8, h, linear_step, linear_reward) for p in policies])
    assert result.horizon == h == 21  # 0.8 ** 21 <= 0.01
    assert (result.value.float() - truth).abs().max() < 0.05 * truth.max()
    assert result.value.argsort().tolist() == truth.argsort().tolist()
    assert result.stderr.shape == (3,) and bool((result.stderr > 0).all())
    assert not result.diverged.any()
    assert result.member_values.shape == (3, 3)
    assert torch.allclose(result.member_values.mean(1), result.value)
    assert result.model_error.shape == (3,) and bool((result.model_error < 0.1).all())
    assert all("value" in m and "disagreement" in m for m in result.messages)


def test_a_policy_gets_the_same_estimate_alone_and_in_a_batch(linear_fit):
    data, policies, ope, result = linear_fit
    alone = ModelBasedOPE([policies[2]], ope.config).fit(data)
    assert torch.allclose(alone.value, result.value[2:], rtol=1e-5, atol=1e-6)
    assert torch.allclose(alone.disagreement, result.disagreement[2:], rtol=1e-5, atol=1e-7)
    # chunking the candidates changes nothing either
    chunked = ModelBasedOPE(policies, ope.config, rollout_chunk=1).fit(data)
    assert torch.allclose(chunked.value, result.value, rtol=1e-5, atol=1e-6)


def test_a_trained_ensemble_rolls_out_later_candidates_without_training(linear_fit):
    data, policies, ope, result = linear_fit
    later = ModelBasedOPE([policies[1]], ope.config).fit(data, ensemble=result.model)
    assert torch.allclose(later.value, result.value[1:2], rtol=1e-5, atol=1e-6)
    assert torch.allclose(later.disagreement, result.disagreement[1:2], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(later.model_error, result.model_error)  # measured again
    assert later.data_disagreement == pytest.approx(result.data_disagreement)
    other = dataclasses.replace(ope.config, hidden_sizes=(8,))
    with pytest.raises(EnsembleMismatchError, match="Expected `ensemble` trained with these"):
        ModelBasedOPE([policies[1]], other).fit(data, ensemble=result.model)
    with pytest.raises(ValueError, match="Expected `ensemble` to be a trained model's state"):
        ModelBasedOPE([policies[1]], ope.config).fit(data, ensemble=TensorDict(a=torch.ones(1)))


def test_disagreement_grows_where_the_policy_leaves_the_data():
    data = linear_data(act_range=0.2)  # the data's actions stay in [-0.2, 0.2]
    policies = [
        gain_policy(-0.1),
        TensorDictModule(lambda o: torch.ones_like(o), ["observation"], ["action"]),
    ]
    result = ModelBasedOPE(policies, gamma=0.8, **FAST).fit(data)
    on, off = result.disagreement.tolist()
    assert math.isfinite(result.data_disagreement) and result.data_disagreement > 0
    assert off > 3 * on
    assert on < 3 * result.data_disagreement


def test_replay_buffer_input_gives_the_same_estimate(linear_fit):
    data, policies, ope, result = linear_fit
    rb = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
    rb.extend(data)
    from_rb = ModelBasedOPE(policies[:1], ope.config).fit(rb)
    assert torch.allclose(from_rb.value, result.value[:1], rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- discrete + termination
MOVES = torch.tensor([-0.1, 0.0, 0.1])


def walk_step(s, a_idx):
    return s + MOVES[a_idx.reshape(-1)][:, None]


def walk_terminal(s):
    return s.abs() > 0.5


def walk_data(n=3000, seed=0, one_hot=False):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 1, generator=g) - 0.5
    a = torch.randint(3, (n,), generator=g)
    s2 = walk_step(s, a)
    act = torch.nn.functional.one_hot(a, 3) if one_hot else a
    return TensorDict(
        {
            "observation": s,
            "action": act,
            "is_init": (torch.arange(n) % 100 == 0)[:, None],
            ("next", "observation"): s2,
            ("next", "reward"): torch.ones(n, 1),
            ("next", "terminated"): walk_terminal(s2),
        },
        [n],
    )


def index_policy(fn, one_hot):
    def act(o):
        idx = fn(o).reshape(-1)
        return torch.nn.functional.one_hot(idx, 3) if one_hot else idx

    return TensorDictModule(act, ["observation"], ["action"])


def to_center(o):
    return torch.where(o > 0.05, 0, torch.where(o < -0.05, 2, 1)).reshape(-1)


def to_right(o):
    return torch.full((o.shape[0],), 2, dtype=torch.long)


def stochastic_actor(probs):
    lin = nn.Linear(1, 3)
    lin.weight.data.zero_()
    lin.bias.data = probs.clamp_min(1e-9).log().float()
    return ProbabilisticActor(
        TensorDictModule(lin, ["observation"], ["logits"]),
        in_keys=["logits"],
        distribution_class=D.Categorical,
        spec=CategoricalSpec(3),
        return_log_prob=False,
    )


def random_walk_value(probs, s0, gamma, horizon, repeats=200):
    """The value of drawing actions from `probs` on the true walk, by Monte Carlo."""
    g = torch.Generator().manual_seed(1)
    s = s0.repeat(repeats, 1)
    v, alive = torch.zeros(s.shape[0]), torch.ones(s.shape[0])
    for t in range(horizon):
        a = torch.multinomial(probs, s.shape[0], replacement=True, generator=g)
        v += gamma**t * alive
        s = walk_step(s, a)
        alive = alive * (~walk_terminal(s)).float()[:, 0]
    return float(v.mean())


@pytest.mark.parametrize("one_hot", [False, True])
def test_discrete_actions_termination_and_stochastic_policies_match_the_truth(one_hot):
    data = walk_data(one_hot=one_hot)
    fns = (to_center, to_right)
    policies, flags = [index_policy(f, one_hot) for f in fns], [False, False]
    probs = torch.tensor([0.45, 0.0, 0.55])  # mode: right; drawn: a slow drift
    if not one_hot:  # one stochastic actor, evaluated both ways in the same fit
        policies += [stochastic_actor(probs)] * 2
        flags += [False, True]
    result = ModelBasedOPE(
        policies, gamma=0.9, sample_dynamics=False, stochastic=tuple(flags), **FAST
    ).fit(data)
    s0 = data["observation"][data["is_init"][:, 0]]
    h = result.horizon
    truth = [
        simulate(index_policy(f, False), s0, 0.9, h, walk_step, torch.ones_like, walk_terminal)
        for f in fns
    ]
    assert truth[0] > 2 * truth[1]
    assert abs(float(result.value[0]) - truth[0]) < 0.1 * truth[0]
    assert abs(float(result.value[1]) - truth[1]) < 0.2 * truth[1]
    if one_hot:
        return
    drawn = random_walk_value(probs, s0, 0.9, h)
    assert drawn > truth[1] + 1.0
    det, sto = float(result.value[2]), float(result.value[3])
    assert abs(det - truth[1]) < 0.2 * truth[1]  # DETERMINISTIC: the mode, always right
    assert abs(sto - drawn) < 0.15 * drawn


# --------------------------------------------------------------------------- failures and settings
def test_a_non_finite_rollout_is_marked_not_raised():
    data = linear_data()

    def nan_beyond(o):
        return torch.where(o > 0.5, torch.full_like(o, math.nan), -o)

    policies = [
        gain_policy(-1.0),
        TensorDictModule(nan_beyond, ["observation"], ["action"]),
        gain_policy(1.0),
    ]
    with pytest.warns(ModelRolloutWarning, match=r"policies \[1\]"):
        result = ModelBasedOPE(
            policies, gamma=0.8, num_steps=200, hidden_sizes=(16,), num_members=2, progress=False
        ).fit(data)
    assert result.diverged.tolist() == [False, True, False]
    assert math.isnan(result.value[1]) and math.isnan(result.disagreement[1])
    assert "not finite" in result.messages[1] and "step 0" in result.messages[1]
    assert torch.isfinite(result.value[[0, 2]]).all()


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"gamma": 1.0}, r"`gamma` in \[0, 1\), got 1.0"),
        ({"num_members": 1}, r"`num_members` to be an integer >= 2, got 1"),
        ({"hidden_sizes": (0,)}, r"`hidden_sizes`"),
        ({"horizon": 0}, r"`horizon` to be None or an integer >= 1"),
        ({"holdout_fraction": 1.0}, r"`holdout_fraction` in \[0, 1\)"),
        ({"action_space": "box"}, r"`action_space` in"),
        ({"stochastic": "yes"}, r"`stochastic` to be a bool"),
        ({"lr": -1.0}, r"`lr` in"),
    ],
)
def test_bad_settings_are_refused_naming_the_setting(overrides, match):
    with pytest.raises(ValueError, match=match):
        ModelBasedConfig(**overrides)
    with pytest.raises(ValueError, match=match):
        ModelBasedOPE([gain_policy(1.0)], **overrides)


def test_unknown_settings_and_bad_calls_are_refused():
    with pytest.raises(TypeError, match=r"Unknown setting\(s\) \['num_critics'\]"):
        ModelBasedOPE([], num_critics=3)
    with pytest.raises(TypeError, match="ModelBasedConfig or None"):
        ModelBasedOPE([], config={"gamma": 0.9})
    with pytest.raises(ValueError, match="at least one policy"):
        ModelBasedOPE([]).fit(linear_data(64))
    with pytest.raises(ValueError, match=r"2 bools \(one per policy\), got 3"):
        ModelBasedOPE([gain_policy(1.0)] * 2, stochastic=(True, False, True)).fit(linear_data(64))
    ope = ModelBasedOPE([gain_policy(1.0)])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        ope.set_keys(obs="x")
    ope.set_keys(observation="state")
    with pytest.raises(ValueError, match="under key 'state'"):
        ope.fit(linear_data(64))


def test_cache_dict_is_json_and_changes_only_with_the_estimate():
    base = ModelBasedConfig(gamma=0.9)
    d = base.cache_dict()
    assert json.loads(json.dumps(d, sort_keys=True)) == d
    assert d["estimator"] == "model_based" and d["gamma"] == 0.9
    assert ModelBasedConfig(gamma=0.9, progress=True, device="cpu").cache_dict() == d
    assert ModelBasedConfig(gamma=0.9, rollout_chunk=7).cache_dict() == d
    assert ModelBasedConfig(gamma=0.9, num_steps=10).cache_dict() != d
    assert ModelBasedConfig(gamma=0.9, hidden_sizes=[128, 128]).cache_dict() == d
    cfg = ModelBasedConfig(stochastic=[True, False])
    assert cfg.stochastic == (True, False)
    assert json.dumps(cfg.cache_dict())


def test_initial_states_subset_and_progress_bar(capsys):
    data = linear_data(256)
    result = ModelBasedOPE(
        [gain_policy(-1.0)],
        gamma=0.5,
        num_steps=20,
        hidden_sizes=(8,),
        num_members=2,
        num_initial_states=4,
        progress=True,
    ).fit(data)
    assert result.num_initial_states == 4 and result.horizon == 7
    given = ModelBasedOPE(
        [gain_policy(-1.0)],
        gamma=0.5,
        num_steps=20,
        hidden_sizes=(8,),
        num_members=2,
        progress=False,
    ).fit(data, initial_states=torch.zeros(3, 1))
    assert given.num_initial_states == 3
