"""Tests for torchrl_aops.offline.fqe: closed-form values, batching, errors, divergence."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.distributions as D
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, OneHot, ReplayBuffer
from torchrl.data import Categorical as CategoricalSpec
from torchrl.modules import OneHotCategorical, ProbabilisticActor

from torchrl_aops.offline.fqe import FQE, FQEConfig, FQEDivergenceWarning, FQEResult

torch.set_num_threads(1)

FAST = dict(num_steps=1200, hidden_sizes=(64, 64), num_bootstrap=2, progress=False)

# --------------------------------------------------------------------------- tabular MDP
S, A = 5, 3  # state S - 1 is terminal


def tabular_data(n=4000, seed=0, one_hot=False):
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))  # (S, A, S)
    R = rng.uniform(0, 1, size=(S, A))
    s = rng.integers(0, S - 1, size=n)
    a = rng.integers(0, A, size=n)
    s2 = np.array([rng.choice(S, p=P[i, j]) for i, j in zip(s, a, strict=True)])
    eye = torch.eye(S)
    action = torch.eye(A, dtype=torch.long)[a] if one_hot else torch.as_tensor(a)
    term = torch.as_tensor(s2 == S - 1).unsqueeze(-1)
    td = TensorDict(
        {
            "observation": eye[s],
            "action": action,
            "is_init": torch.as_tensor(s == 0).unsqueeze(-1),
            ("next", "observation"): eye[s2],
            ("next", "reward"): torch.as_tensor(R[s, a]).float().unsqueeze(-1),
            ("next", "terminated"): term,
            ("next", "done"): term,
        },
        [n],
    )
    # Empirical ("certainty-equivalent") model: the fixed point FQE converges to on this data.
    P_emp = np.zeros((S, A, S))
    np.add.at(P_emp, (s, a, s2), 1.0)
    P_emp[S - 1] = 1.0
    return td, P_emp / P_emp.sum(-1, keepdims=True), R


def tabular_value(P, R, pi, gamma):
    """V^pi by solving the Bellman linear system; no continuation after the terminal state."""
    Pc = P.copy()
    Pc[:, :, S - 1] = 0.0
    P_pi, r_pi = np.einsum("sa,sat->st", pi, Pc), (pi * R).sum(1)
    return np.linalg.solve(np.eye(S) - gamma * P_pi, r_pi)


def logits_actor(logits, one_hot=False):
    lin = nn.Linear(S, A, bias=False)
    lin.weight.data = logits.T.clone()
    return ProbabilisticActor(
        TensorDictModule(lin, ["observation"], ["logits"]),
        in_keys=["logits"],
        distribution_class=OneHotCategorical if one_hot else D.Categorical,
        spec=OneHot(A) if one_hot else CategoricalSpec(A),
    )


LOGITS = [
    torch.as_tensor(np.random.default_rng(1).normal(size=(S, A)) * 2).float() for _ in range(3)
]


@pytest.mark.parametrize("one_hot", [False, True])
@pytest.mark.parametrize("stochastic", [True, False])
def test_tabular_value_matches_linear_solve(one_hot, stochastic):
    gamma = 0.9
    td, P_emp, R = tabular_data(one_hot=one_hot)
    result = FQE(
        [logits_actor(L, one_hot) for L in LOGITS], gamma=gamma, stochastic=stochastic, **FAST
    ).fit(td)
    pis = [
        torch.softmax(L, -1).numpy() if stochastic else np.eye(A)[L.argmax(-1).numpy()]
        for L in LOGITS
    ]
    expected = np.array([tabular_value(P_emp, R, pi, gamma)[0] for pi in pis])
    # Values lie in [0, 10]; a one-hot input MLP can represent Q exactly and the least-squares
    # head solves the empirical Bellman system, so what remains is SGD noise in the features
    # and the ridge term: 0.15 (1.5% of the range) is ~3x the largest error seen over seeds.
    np.testing.assert_allclose(result.value.numpy(), expected, atol=0.15)
    assert not result.diverged.any()
    assert (result.stderr > 0).all()


# --------------------------------------------------------------------------- linear-quadratic
ALPHA, BETA, SIGMA, RHO = 0.9, 0.5, 0.1, 0.5


def lqr_data(n=4000, seed=0, width=1.3):
    g = torch.Generator().manual_seed(seed)
    s = (torch.rand(n, 1, generator=g) * 2 - 1) * width
    a = (torch.rand(n, 1, generator=g) * 2 - 1) * width
    s2 = ALPHA * s + BETA * a + SIGMA * torch.randn(n, 1, generator=g)
    zeros = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": s,
            "action": a,
            ("next", "observation"): s2,
            ("next", "reward"): -(s**2 + RHO * a**2),
            ("next", "terminated"): zeros,
            ("next", "done"): zeros,
        },
        [n],
    )


def lqr_value(kappa, gamma, s0, eta=0.0):
    """V(s) = -(p s^2 + q) for a = -kappa s + eta * noise, from the Bellman equation."""
    p = (1 + RHO * kappa**2) / (1 - gamma * (ALPHA - BETA * kappa) ** 2)
    q = (RHO * eta**2 + gamma * p * (SIGMA**2 + BETA**2 * eta**2)) / (1 - gamma)
    return float(-(p * (s0**2).mean() + q))


class Linear(nn.Module):
    def __init__(self, kappa, scale=None):
        super().__init__()
        self.kappa, self.scale = kappa, scale

    def forward(self, s):
        if self.scale is None:
            return -self.kappa * s
        return -self.kappa * s, torch.full_like(s, self.scale)


def linear_policy(kappa):
    return TensorDictModule(Linear(kappa), ["observation"], ["action"])


def gaussian_policy(kappa, eta):
    return ProbabilisticActor(
        TensorDictModule(Linear(kappa, eta), ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=D.Normal,
        spec=Bounded(-10.0, 10.0, (1,)),
    )


S0 = torch.linspace(-1, 1, 21).unsqueeze(-1)
KAPPAS = [0.2, 0.5, 0.8]


def test_continuous_deterministic_value_matches_closed_form():
    gamma = 0.8
    result = FQE([linear_policy(k) for k in KAPPAS], gamma=gamma, **FAST).fit(
        lqr_data(), initial_states=S0
    )
    expected = np.array([lqr_value(k, gamma, S0) for k in KAPPAS])
    # Values are about -0.7 within a possible range [-12.7, 0]. A 64-unit ReLU MLP fits the
    # quadratic Q to ~1% of its range on the data box, which after 1/(1-gamma) = 5 backups
    # leaves errors up to ~0.1 (seen: 0.03-0.09); 0.15 is 1.2% of the range.
    np.testing.assert_allclose(result.value.numpy(), expected, atol=0.15)


def test_continuous_stochastic_averages_sampled_actions():
    gamma, eta = 0.8, 0.4
    result = FQE(
        [gaussian_policy(k, eta) for k in KAPPAS],
        gamma=gamma,
        stochastic=True,
        num_action_samples=8,
        **FAST,
    ).fit(lqr_data(), initial_states=S0)
    expected = np.array([lqr_value(k, gamma, S0, eta=eta) for k in KAPPAS])
    deterministic = np.array([lqr_value(k, gamma, S0) for k in KAPPAS])
    # Same approximation error budget as the deterministic case; the noise term
    # (rho eta^2 ... = -0.45 here) is 3x the tolerance, so ignoring it would fail.
    np.testing.assert_allclose(result.value.numpy(), expected, atol=0.15)
    assert (np.abs(result.value.numpy() - deterministic) > 0.2).all()


# --------------------------------------------------------------------------- batching & seeds
def test_batched_equals_separate_runs_and_is_repeatable():
    kw = dict(
        num_steps=300,
        hidden_sizes=(32, 32),
        num_bootstrap=3,
        progress=False,
        eval_every=50,
        min_steps=100,
        seed=3,
    )
    data = lqr_data(n=1000)
    # Blocks of 4 critics split policies' ensembles across blocks: results must not care.
    batched = FQE([linear_policy(k) for k in KAPPAS], gamma=0.8, critics_per_block=4, **kw).fit(
        data, initial_states=S0
    )
    singles = [
        FQE([linear_policy(k)], gamma=0.8, **kw).fit(data, initial_states=S0) for k in KAPPAS
    ]
    torch.testing.assert_close(
        batched.member_values, torch.cat([r.member_values for r in singles]), rtol=1e-4, atol=1e-5
    )
    assert batched.num_steps.tolist() == [r.num_steps.item() for r in singles]
    again = FQE([linear_policy(k) for k in KAPPAS], gamma=0.8, critics_per_block=4, **kw).fit(
        data, initial_states=S0
    )
    assert torch.equal(again.member_values, batched.member_values)
    other = FQE([linear_policy(k) for k in KAPPAS], gamma=0.8, **{**kw, "seed": 4}).fit(
        data, initial_states=S0
    )
    assert not torch.equal(other.member_values, batched.member_values)


def test_replay_buffer_input_matches_tensordict_and_step_count_initial_states():
    data = lqr_data(n=600)
    data["step_count"] = (torch.arange(600) % 50).unsqueeze(-1)
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb.extend(data)
    kw = dict(num_steps=100, hidden_sizes=(16,), num_bootstrap=1, progress=False)
    from_rb = FQE([linear_policy(0.5)], gamma=0.8, **kw).fit(rb)
    from_td = FQE([linear_policy(0.5)], gamma=0.8, **kw).fit(data)
    assert torch.equal(from_rb.value, from_td.value)
    assert from_rb.stderr.isnan().all()  # B == 1: no ensemble spread


# --------------------------------------------------------------------------- settings
def test_config_holds_the_defaults_and_keywords_override_it():
    policy = linear_policy(0.5)
    assert FQE([policy]).config == FQEConfig()
    fqe = FQE([policy], FQEConfig(num_steps=10, hidden_sizes=[8]), lr=0.1, gamma=0.5)
    assert (fqe.config.num_steps, fqe.config.hidden_sizes, fqe.config.lr) == (10, (8,), 0.1)
    assert fqe.gamma == 0.5 and fqe.num_steps == 10  # settings read as attributes
    fqe.num_steps = 20  # assigning one replaces the config by a checked copy
    assert fqe.config == FQEConfig(num_steps=20, hidden_sizes=(8,), lr=0.1, gamma=0.5)
    with pytest.raises(ValueError, match="Expected `num_steps` to be an integer >= 1, got 0"):
        fqe.num_steps = 0
    assert fqe.config.num_steps == 20  # a refused assignment changes nothing
    with pytest.raises(TypeError, match=r"unknown FQE setting\(s\) \['num_step'\].*num_steps"):
        FQE([policy], num_step=10)
    with pytest.raises(TypeError, match="Expected `config` to be an FQEConfig or None, got str"):
        FQE([policy], "fast")
    with pytest.warns(DeprecationWarning, match="by position is deprecated"):
        assert FQE([policy], 0.9).gamma == 0.9


@pytest.mark.parametrize(
    ("settings", "error", "message"),
    [
        ({"gamma": 1.0}, ValueError, r"Expected `gamma` in \[0, 1\), got 1.0"),
        ({"tau": 0}, ValueError, r"Expected `tau` in \(0, 1\], got 0.0"),
        ({"lr": -1}, ValueError, "Expected `lr` to be a positive finite number, got -1.0"),
        ({"batch_size": 2.5}, ValueError, "Expected `batch_size` to be an integer >= 1, got 2.5"),
        ({"lstd_every": -1}, ValueError, "Expected `lstd_every` to be an integer >= 0, got -1"),
        ({"critics_per_block": 0}, ValueError, "`critics_per_block` to be None or an integer"),
        ({"loss": "l1"}, ValueError, r"Expected `loss` in \('huber', 'l2'\), got 'l1'"),
        ({"action_space": "box"}, ValueError, "Expected `action_space` in"),
        ({"hidden_sizes": (64, 0)}, ValueError, r"`hidden_sizes` of integers >= 1, got \(64, 0\)"),
        ({"hidden_sizes": 64}, TypeError, "`hidden_sizes` to be a sequence of layer widths"),
        ({"early_stopping": 1}, TypeError, "Expected `early_stopping` to be True or False, got 1"),
        ({"stochastic": [True, "no"]}, TypeError, "`stochastic` to be a bool or one bool per"),
        ({"huber_delta": 0}, ValueError, "Expected `huber_delta` to be a finite number > 0"),
        ({"device": "tpu:x"}, ValueError, "Expected `device` to be None, a torch.device"),
    ],
)
def test_config_refuses_bad_settings_naming_them(settings, error, message):
    with pytest.raises(error, match=message):
        FQEConfig(**settings)
    with pytest.raises(error, match=message):
        FQE([linear_policy(0.5)], **settings)


def test_config_from_key_value_strings_and_its_dict_form():
    parsed = FQEConfig.parse_options(
        [
            "num_steps=500",
            "hidden_sizes=[32, 32]",
            "target_update=hard",
            "early_stopping=no",
            "min_steps=null",
            "lr = 1e-2",
            "stochastic=[true, false]",
        ]
    )
    assert parsed == {
        "num_steps": 500,
        "hidden_sizes": (32, 32),
        "target_update": "hard",
        "early_stopping": False,
        "min_steps": None,
        "lr": 0.01,
        "stochastic": (True, False),
    }
    cfg = FQEConfig.from_options(["num_steps=500", "device=cpu"], gamma=0.9)
    assert cfg == FQEConfig(num_steps=500, device=torch.device("cpu"), gamma=0.9)
    with pytest.raises(ValueError, match="Expected KEY=VALUE .*got 'oops'"):
        FQEConfig.parse_options(["oops"])
    with pytest.raises(ValueError, match="got 'steps'; the settings are: gamma, num_steps, "):
        FQEConfig.parse_options(["steps=5"])
    with pytest.raises(ValueError, match="Expected `num_steps` to be an integer >= 1, got 0"):
        FQEConfig.from_options(["num_steps=0"])
    # The dict form: JSON-ready, complete, and it builds the same config back.
    full = cfg.to_dict()
    assert list(full) == list(FQEConfig.field_names()) and full["device"] == "cpu"
    assert FQEConfig(**full) == cfg and json.loads(json.dumps(full)) == full
    assert cfg.to_dict(changed_only=True) == {"gamma": 0.9, "num_steps": 500, "device": "cpu"}
    assert FQEConfig(num_steps=6000, hidden_sizes=[128, 128]).to_dict(changed_only=True) == {}


def test_resolved_min_steps_spans_the_horizon():
    assert FQEConfig().resolved_min_steps == 500  # 1 / (0.2 * 0.01)
    assert FQEConfig(target_update="hard", num_steps=100_000).resolved_min_steps == 20_000
    assert FQEConfig(num_steps=300).resolved_min_steps == 300
    assert FQEConfig(min_steps=7).resolved_min_steps == 7


def test_a_config_and_its_keywords_fit_the_same_values():
    kw = dict(num_steps=60, hidden_sizes=(16,), num_bootstrap=2, progress=False, gamma=0.8)
    data, policies = lqr_data(n=300), [linear_policy(k) for k in KAPPAS[:2]]
    by_name = FQE(policies, **kw).fit(data, initial_states=S0)
    by_config = FQE(policies, FQEConfig(**kw)).fit(data, initial_states=S0)
    assert torch.equal(by_name.member_values, by_config.member_values)


# --------------------------------------------------------------------------- errors
def test_missing_key_names_key_and_keys_present():
    data = lqr_data(n=50).exclude(("next", "reward"))
    with pytest.raises(ValueError, match=r"'next', 'reward'.*keys present.*observation"):
        FQE([linear_policy(0.5)]).fit(data, initial_states=S0)


def test_set_keys_remaps_and_rejects_unknown_names():
    data = lqr_data(n=200).rename_key_(("next", "terminated"), ("next", "term"))
    fqe = FQE([linear_policy(0.5)], gamma=0.8, num_steps=20, hidden_sizes=(8,), progress=False)
    with pytest.raises(ValueError, match="set_keys\\(terminated='done'\\)"):
        fqe.fit(data, initial_states=S0)
    fqe.set_keys(terminated="term")
    assert fqe.fit(data, initial_states=S0).value.isfinite().all()
    with pytest.raises(ValueError, match="'rewards' is not an accepted tensordict key"):
        fqe.set_keys(rewards="r")


def test_mismatched_action_shape():
    policy = TensorDictModule(nn.Linear(1, 2), ["observation"], ["action"])
    with pytest.raises(ValueError, match=r"policy 0 to output actions of shape \(1,\).*got \(2,\)"):
        FQE([policy]).fit(lqr_data(n=50), initial_states=S0)


def test_empty_buffer_and_empty_tensordict():
    with pytest.raises(ValueError, match="non-empty replay buffer, got one with 0"):
        FQE([linear_policy(0.5)]).fit(ReplayBuffer(storage=LazyTensorStorage(10)))
    with pytest.raises(ValueError, match="at least one transition"):
        FQE([linear_policy(0.5)]).fit(lqr_data(n=50)[:0])


def test_nan_policy_is_rejected():
    policy = TensorDictModule(lambda s: s * float("nan"), ["observation"], ["action"])
    with pytest.raises(ValueError, match="policy 1 to output finite actions"):
        FQE([linear_policy(0.5), policy]).fit(lqr_data(n=50), initial_states=S0)


def test_missing_initial_states_names_the_options():
    with pytest.raises(ValueError, match="initial_states=.*'is_init'.*'step_count'"):
        FQE([linear_policy(0.5)]).fit(lqr_data(n=50))


def test_divergence_is_flagged_per_policy():
    # The second policy acts far outside the data's actions (|a| <= 1.3): its bootstrap
    # targets come from ReLU extrapolation, which grows without bound.
    wild = linear_policy(-400.0)
    fqe = FQE(
        [linear_policy(0.5), wild],
        gamma=0.95,
        num_steps=600,
        hidden_sizes=(32, 32),
        num_bootstrap=2,
        lr=1e-2,
        lstd_every=0,
        progress=False,
        eval_every=50,
    )
    with pytest.warns(FQEDivergenceWarning, match=r"policies \[1\]"):
        result = fqe.fit(lqr_data(n=1000), initial_states=S0)
    assert result.diverged.tolist() == [False, True]
    assert result.value[0].isfinite() and result.value[1].isnan()
    assert "diverged" in result.messages[1]


# --------------------------------------------------------------------------- warm start
def test_warm_start_from_previous_result_and_add_policy():
    gamma, data = 0.8, lqr_data(n=2000)
    kw = dict(hidden_sizes=(32, 32), num_bootstrap=2, progress=False, lstd_every=0, tau=0.05)
    first = FQE([linear_policy(0.5)], gamma=gamma, num_steps=2000, **kw).fit(
        data, initial_states=S0
    )
    fqe = FQE([linear_policy(0.5)], gamma=gamma, num_steps=50, **kw)
    fqe.add_policy(linear_policy(0.55))  # a new candidate close to the previous one
    warm = fqe.fit(data, initial_states=S0, init_from=first)
    cold = fqe.fit(data, initial_states=S0)
    assert isinstance(warm, FQEResult)
    target = np.array([lqr_value(0.5, gamma, S0), lqr_value(0.55, gamma, S0)])
    # 50 steps from scratch are far from converged; both warm-started critics start from
    # the converged critic of kappa=0.5 and stay close to the true values.
    assert (np.abs(warm.value.numpy() - target) < 0.3).all()
    assert (np.abs(cold.value.numpy() - target) > 1.0).all()
    state = warm.state_dict()
    again = FQE([linear_policy(0.5)], gamma=gamma, num_steps=50, **kw).fit(
        data, initial_states=S0, init_from=state, init_index=[1]
    )
    assert again.value.isfinite().all()
    with pytest.raises(ValueError, match="init_index` with one entry per policy"):
        fqe.fit(data, initial_states=S0, init_from=first, init_index=[0])


# --------------------------------------------------------------------------- long horizon
class _Zero(nn.Module):
    def forward(self, s):
        return torch.zeros_like(s[..., :1])


def test_default_settings_propagate_a_termination_over_the_horizon():
    """A 150-step chain to a termination, reward 1 a step: V(0) = (1 - 0.99^150) / 0.01 = 77.9.

    The critics start at the upper bound 100 (mean reward / (1 - gamma)) and only Bellman
    backups bring the value down; with too few backups (the former tau=0.05 over 3000 steps)
    the estimate stayed near 87-99 and early stopping took the stall for convergence.
    """
    length, n = 150, 4000
    g = torch.Generator().manual_seed(0)
    s = torch.cat([torch.arange(length), torch.randint(length, (n,), generator=g)])
    term = (s + 1 == length).unsqueeze(-1)
    td = TensorDict(
        {
            "observation": (s.float() / length).unsqueeze(-1),
            "action": torch.zeros(len(s), 1),
            "is_init": (s == 0).unsqueeze(-1),
            ("next", "observation"): ((s + 1).float() / length).unsqueeze(-1),
            ("next", "reward"): torch.ones(len(s), 1),
            ("next", "terminated"): term,
            ("next", "done"): term,
        },
        [len(s)],
    )
    policy = TensorDictModule(_Zero(), ["observation"], ["action"])
    result = FQE([policy], gamma=0.99, progress=False).fit(td)
    truth = (1 - 0.99**length) / (1 - 0.99)
    assert abs(result.value.item() - truth) < 2.0, (result.value.item(), truth)
