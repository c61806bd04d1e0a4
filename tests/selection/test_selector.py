"""The public `ActivePolicySelector` contract."""

from __future__ import annotations

import copy
import functools

import numpy as np
import pytest
import torch
from conftest import random_problem

from torchrl_aops import ActivePolicySelector, GPPriors
from torchrl_aops.selection.acquisition import ACQUISITIONS


def _selector(k=6, seed=0, **kw):
    d, ope, _ = random_problem(k, seed)
    return ActivePolicySelector(d, ope=ope[0], seed=seed, **kw), d, ope[0]


def _assert_same_state(a, b):
    """Two selector state_dicts are identical (tensors equal bit for bit)."""
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert sorted(a) == sorted(b)
        for key in a:
            _assert_same_state(a[key], b[key])
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a.nan_to_num(1.2345), b.nan_to_num(1.2345))
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same_state(x, y)
    else:
        assert a == b


def _run(sel, steps, seed=0):
    g = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        k = sel.suggest()
        out.append(k)
        sel.observe(k, float(g.normal(k, 1.0)))
    return out


@pytest.mark.parametrize("model", ["gp", "independent"])
@pytest.mark.parametrize("acquisition", ACQUISITIONS)
def test_contract(model, acquisition):
    sel, _, _ = _selector(model=model, acquisition=acquisition)
    k = sel.suggest()
    assert isinstance(k, int) and 0 <= k < 6
    sel.observe(k, 12.5)
    best = sel.recommend()
    assert isinstance(best, int) and 0 <= best < 6
    mean, std = sel.posterior()
    assert mean.shape == (6,) and std.shape == (6,)
    assert torch.isfinite(mean).all() and (std >= 0).all()
    assert best == int(mean.argmax())


def test_recommendation_follows_the_data():
    d = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]])
    sel = ActivePolicySelector(d, ope=[5.0, 5.0, 5.0])
    for _ in range(10):
        sel.observe(2, 20.0 + np.random.default_rng(0).normal())
        sel.observe(0, 1.0)
    assert sel.recommend() == 2


def test_determinism_and_state_dict_round_trip():
    a, _, _ = _selector(k=8, seed=3)
    b, _, _ = _selector(k=8, seed=3)
    assert _run(a, 12) == _run(b, 12)
    sd = copy.deepcopy(a.state_dict())
    c, _, _ = _selector(k=8, seed=99)
    c.load_state_dict(sd)
    future_a = _run(a, 10, seed=5)
    future_c = _run(c, 10, seed=5)
    assert future_a == future_c
    torch.testing.assert_close(a.posterior()[0], c.posterior()[0], rtol=0, atol=0)


def test_state_dict_survives_torch_save(tmp_path):
    a, _, _ = _selector(k=5, seed=1, acquisition="thompson")
    _run(a, 6)
    torch.save(a.state_dict(), tmp_path / "sel.pt")
    b, _, _ = _selector(k=5, seed=7)
    b.load_state_dict(torch.load(tmp_path / "sel.pt", weights_only=True))
    assert _run(a, 5, seed=2) == _run(b, 5, seed=2)


@pytest.mark.parametrize("fit_policies", [None, 4])
def test_a_state_without_distances_restores_exactly_with_them(fit_policies):
    a, d, _ = _selector(k=9, seed=3, fit_policies=fit_policies)
    _run(a, 7)
    sd = a.state_dict(distances=False)
    assert sd["distances"] is None
    assert all(t.numel() < 9 * 9 for t in sd["model"].values())  # no (K, K) copy is left
    b, _, _ = _selector(k=9, seed=11)
    before = b.state_dict()
    with pytest.raises(ValueError, match="distances"):
        b.load_state_dict(sd)  # they must be given
    with pytest.raises(ValueError, match="distances"):
        b.load_state_dict(a.state_dict(), distances=d)  # and only then
    _assert_same_state(b.state_dict(), before)  # refused: unchanged
    b.load_state_dict(sd, distances=d)
    assert _run(a, 6, seed=4) == _run(b, 6, seed=4)
    torch.testing.assert_close(a.posterior()[0], b.posterior()[0], rtol=0, atol=0)


def test_no_ope_first_suggestions_are_uniform():
    d, _, _ = random_problem(40, 0)
    picks = set()
    for seed in range(6):
        sel = ActivePolicySelector(d, ope=None, seed=seed)
        for _ in range(5):
            k = sel.suggest()
            picks.add(k)
            sel.observe(k, 1.0)
    assert len(picks) > 15  # UCB on an empty posterior would always pick the same ties


def test_batch_suggestions_spread_out():
    sel, _, _ = _selector(k=10, seed=2)
    batch = sel.suggest(4)
    assert len(batch) == 4 and all(0 <= k < 10 for k in batch)
    assert len(set(batch)) > 1
    with pytest.raises(ValueError, match="positive"):
        sel.suggest(0)


def test_pending_conditions_like_a_batch():
    sel, _, _ = _selector(k=10, seed=2)
    for _ in range(3):
        sel.observe(sel.suggest(), 1.0)
    state = sel.state_dict()
    first, second = sel.suggest(2)
    other, _, _ = _selector(k=10, seed=2)
    other.load_state_dict(state)
    # A worker freed while `first` still runs gets what a batch of two would give it.
    assert other.suggest(pending=[first]) == second
    assert other.suggest(pending=[other.names[first]]) == second
    with pytest.raises(TypeError, match="`pending` to be a sequence"):
        other.suggest(pending=first)
    with pytest.raises(ValueError, match=r"`pending`: Expected `policy` in \[0, 10\), got 99"):
        other.suggest(pending=[99])


def test_names_and_add_policy():
    d = torch.tensor([[0.0, 0.5], [0.5, 0.0]])
    sel = ActivePolicySelector(d, ope=[1.0, 2.0], names=["a", "b"])
    sel.observe("b", 3.0)
    k = sel.add_policy([0.4, 0.6], ope=2.5, name="c")
    assert k == 2 and sel.num_policies == 3 and sel.names == ["a", "b", "c"]
    sel.observe("c", 4.0)
    mean, _ = sel.posterior()
    assert mean.shape == (3,)
    assert sel.counts.tolist() == [0, 1, 1]
    with pytest.raises(ValueError, match="already used"):
        sel.add_policy([0.1, 0.1, 0.1], name="a")
    with pytest.raises(ValueError, match="length 3"):
        sel.add_policy([0.1, 0.1])


def test_from_fingerprints():
    acts = torch.randn(4, 30, 2, generator=torch.Generator().manual_seed(0))
    sel = ActivePolicySelector.from_fingerprints(acts, ope=[1.0, 2.0, 3.0, 4.0])
    assert sel.num_policies == 4
    assert float(sel.distances[0, 1]) == pytest.approx(
        float((acts[0] - acts[1]).norm(dim=-1).mean()), rel=1e-6
    )
    discrete = ActivePolicySelector.from_fingerprints(torch.tensor([[0, 1, 1], [0, 1, 0]]))
    assert float(discrete.distances[0, 1]) == pytest.approx(1 / 3)


def test_probability_best_and_expected_regret_do_not_change_suggestions():
    a, _, _ = _selector(k=6, seed=4)
    b, _, _ = _selector(k=6, seed=4)
    _run(a, 5)
    _run(b, 5)
    pb = a.probability_best()
    assert pb.shape == (6,) and float(pb.sum()) == pytest.approx(1.0)
    assert a.expected_regret() >= 0.0
    assert _run(a, 5, seed=1) == _run(b, 5, seed=1)


@pytest.mark.parametrize(
    "value,exc,match",
    [
        (float("nan"), ValueError, "finite"),
        (float("inf"), ValueError, "finite"),
        ("3", TypeError, "real number"),
        (torch.tensor([1.0, 2.0]), ValueError, "one return"),
    ],
)
def test_bad_returns_change_nothing(value, exc, match):
    sel, _, _ = _selector()
    sel.observe(0, 1.0)
    before = sel.state_dict()
    with pytest.raises(exc, match=match):
        sel.observe(1, value)
    assert sel.history == [(0, 1.0)] and sel.counts.tolist() == [1, 0, 0, 0, 0, 0]
    _assert_same_state(sel.state_dict(), before)


@pytest.mark.parametrize(
    "policy,exc", [(6, ValueError), (-1, ValueError), (1.5, TypeError), ("zz", ValueError)]
)
def test_bad_policy_index(policy, exc):
    sel, _, _ = _selector()
    with pytest.raises(exc, match="policy"):
        sel.observe(policy, 1.0)
    assert sel.history == []


def test_bad_constructor_arguments():
    d, ope, _ = random_problem(3, 0)
    with pytest.raises(ValueError, match="square"):
        ActivePolicySelector(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="symmetric"):
        ActivePolicySelector(np.array([[0.0, 1.0], [2.0, 0.0]]))
    with pytest.raises(ValueError, match="non-negative"):
        ActivePolicySelector(np.array([[0.0, -1.0], [-1.0, 0.0]]))
    with pytest.raises(ValueError, match=r"`ope` of shape \(3,\)"):
        ActivePolicySelector(d, ope=[1.0, 2.0])
    with pytest.raises(ValueError, match="model"):
        ActivePolicySelector(d, model="forest")
    with pytest.raises(ValueError, match="acquisition"):
        ActivePolicySelector(d, acquisition="greedy")
    with pytest.raises(ValueError, match="names"):
        ActivePolicySelector(d, names=["a", "a", "b"])
    with pytest.raises(ValueError, match="ope_stderr"):
        ActivePolicySelector(d, ope=ope[0], ope_stderr=[1.0, 1.0])


def test_several_ope_sources_and_known_stderr():
    d, ope, _ = random_problem(5, 1, sources=2)
    ope[1, 3] = float("nan")
    sel = ActivePolicySelector(d, ope=ope, ope_stderr=torch.full_like(ope, 0.5))
    sel.observe(0, 10.0)
    mean, std = sel.posterior()
    assert torch.isfinite(mean).all() and torch.isfinite(std).all()
    assert len(sel.model.hyperparameters()["ope_noise"]) == 2


def test_selection_on_paper_data_beats_ope_alone(paper_data):
    """Ten experiments on the released policies: A-OPS after 30 rollouts beats the FQE arg-max."""
    from torchrl_aops import action_distances

    true = paper_data["returns"].mean(1)
    regret_aops, regret_ope = [], []
    for i in range(10):
        g = np.random.default_rng(100 + i)
        idx = np.sort(g.choice(76, 20, replace=False))
        sel = ActivePolicySelector(
            action_distances(paper_data["actions"][idx]), ope=paper_data["fqe"][idx], seed=i
        )
        for _ in range(30):
            k = sel.suggest()
            sel.observe(k, float(paper_data["returns"][idx[k], g.integers(5000)]))
        t = true[idx]
        regret_aops.append(t.max() - t[sel.recommend()])
        regret_ope.append(t.max() - t[np.argmax(paper_data["fqe"][idx])])
    assert np.mean(regret_aops) < 0.5 * np.mean(regret_ope)


# ---------------------------------------------------------------------- kernels
# Computed on main before the GP mathematics was merged into one implementation (commit f7be32d):
# the built-in kernels must keep taking the fast path and giving the same numbers.
PINNED = {
    ("matern12+52", "pooled"): (
        [1, 2, 6, 6, 6, 6, 6, 4, 6, 6, 5, 0],
        [9.481920905206636, 9.287314992561669, 8.649998975304921],
        0.874254021202759,
    ),
    ("matern12", "homoscedastic"): (
        [1, 2, 5, 5, 5, 4, 6, 6, 0, 4, 6, 6],
        [10.44330498526542, 9.486006354407209, 8.953284166804956],
        0.9198124284081401,
    ),
    ("rbf", "heteroscedastic"): (
        [1, 2, 6, 4, 6, 6, 6, 6, 6, 6, 6, 6],
        [9.219766234604283, 9.112669763801817, 8.255042853170517],
        1.1867074666497464,
    ),
}


@pytest.mark.parametrize("kernel,noise", list(PINNED))
def test_builtin_kernels_give_the_numbers_of_before(kernel, noise):
    d, ope, returns = random_problem(7, 3, num_returns=12, sources=1)
    # The model of then: no nugget, no OPE bias (GPPriors.nugget and .ope_bias, added later).
    sel = ActivePolicySelector(
        d,
        ope[0],
        kernel=kernel,
        noise=noise,
        seed=1,
        priors=GPPriors(nugget=None, ope_bias=None, ope_noise=(1.0, 5.0)),
    )
    seq = []
    for i in range(12):
        k = sel.suggest()
        seq.append(k)
        sel.observe(k, returns[i][1] + k)
    mean, std = sel.posterior()
    want_seq, want_mean, want_std = PINNED[(kernel, noise)]
    assert seq == want_seq
    np.testing.assert_allclose(mean[:3].numpy(), want_mean, rtol=1e-12)
    assert float(std[0]) == pytest.approx(want_std, rel=1e-12)


def test_a_custom_gpytorch_kernel_changes_the_posterior_and_equals_the_dense_gp():
    import gp_reference as ref

    from torchrl_aops.selection.models.kernels import scaled_distance_kernel

    d, ope, _ = random_problem(7, 4)
    steps = torch.arange(7.0, dtype=torch.float64)
    d_steps = (steps[:, None] - steps[None, :]).abs()
    kernel = scaled_distance_kernel(d) + scaled_distance_kernel(d_steps)
    before = copy.deepcopy(kernel.state_dict())
    default = ActivePolicySelector(d, ope=ope[0], seed=0)
    custom = ActivePolicySelector(d, ope=ope[0], seed=0, kernel=kernel)
    for k, v in [(0, 9.0), (3, 12.0), (3, 12.5), (6, 7.0), (2, 10.0)]:
        default.observe(k, v)
        custom.observe(k, v)
    m_default, _ = default.posterior()
    m_custom, _ = custom.posterior()
    assert float((m_default - m_custom).abs().max()) > 1e-2
    # The selector's posterior is the dense GP's with that kernel's (fitted) covariance.
    mean, cov, _ = ref.dense(custom.model, custom.observations, custom.history)
    torch.testing.assert_close(m_custom, mean, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(custom.joint_posterior().covariance, cov, rtol=1e-8, atol=1e-10)
    # The user's kernel object is copied, not fitted in place.
    for key, value in kernel.state_dict().items():
        assert torch.equal(value, before[key])
    with pytest.raises(ValueError, match="custom GPyTorch kernel"):
        custom.add_policy(torch.ones(7))
    assert custom.num_policies == 7


def test_custom_kernel_state_round_trip():
    from gpytorch.kernels import ScaleKernel

    from torchrl_aops.selection.models.kernels import PolicyDistanceKernel

    d, ope, _ = random_problem(5, 2)
    a = ActivePolicySelector(d, ope=ope[0], kernel=ScaleKernel(PolicyDistanceKernel(d, "rbf")))
    _run(a, 6)
    state = a.state_dict()
    b = ActivePolicySelector(d, ope=ope[0], kernel=ScaleKernel(PolicyDistanceKernel(d, "rbf")))
    b.load_state_dict(state)
    torch.testing.assert_close(a.posterior()[0], b.posterior()[0], rtol=0, atol=0)
    plain = ActivePolicySelector(d, ope=ope[0])
    with pytest.raises(ValueError, match="custom GPyTorch kernel"):
        plain.load_state_dict(state)


# ---------------------------------------------------------------------- snapshot format
def test_state_dict_is_plain_data_that_weights_only_loads(tmp_path):
    d, ope, _ = random_problem(5, 3)
    priors = GPPriors(ope_noise=(0.5, 4.0))
    a = ActivePolicySelector(d, ope=ope[0], priors=priors, acquisition="thompson", seed=4)
    _run(a, 7)
    torch.save(a.state_dict(), tmp_path / "sel.pt")
    state = torch.load(tmp_path / "sel.pt", weights_only=True)
    assert state["priors"]["ope_noise"] == [0.5, 4.0]
    b = ActivePolicySelector(d, ope=ope[0])
    b.load_state_dict(state)
    assert b.config.priors == priors
    assert _run(a, 5, seed=2) == _run(b, 5, seed=2)


def _as_version_1(state):
    """The layout torchrl_aops 0.1 wrote (a pickled GPPriors, a list of (policy, return))."""
    old = copy.deepcopy(state)
    old["version"] = 1
    old["config"]["independent_prior"] = tuple(old["config"]["independent_prior"])
    old["priors"] = None if state["priors"] is None else GPPriors.from_dict(state["priors"])
    h = state["history"]
    old["history"] = list(zip(h["policy"].tolist(), h["value"].tolist(), strict=True))
    if not old["model"]:
        old["model"] = None
    return old


@pytest.mark.parametrize("model", ["gp", "independent"])
def test_loads_version_1_states(model):
    # A model 0.1 could write: no nugget, no OPE bias.
    a, _, _ = _selector(
        k=5, seed=2, model=model, priors=GPPriors(bias=(0.2, 2.0), nugget=None, ope_bias=None)
    )
    _run(a, 6)
    b, _, _ = _selector(k=5, seed=9, model=model)
    b.load_state_dict(_as_version_1(a.state_dict()))
    _assert_same_state(b.state_dict(), a.state_dict())
    assert _run(a, 4, seed=1) == _run(b, 4, seed=1)


@pytest.mark.parametrize("saved_priors", ["dict", "none"])
def test_a_version_3_state_continues_as_the_model_without_the_ope_bias(saved_priors):
    # What 0.2 (state version 3) wrote: priors without `ope_bias`, or none (its defaults then,
    # whose OPE-noise prior was (1.0, 5.0)), and a model state without `raw_ope_bias`.
    then = GPPriors(ope_bias=None, ope_noise=(1.0, 5.0))
    a, _, _ = _selector(k=5, seed=2, priors=then)
    _run(a, 6)
    state = copy.deepcopy(a.state_dict())
    state["version"] = 3
    if saved_priors == "dict":
        state["priors"] = {k: v for k, v in state["priors"].items() if k != "ope_bias"}
    else:
        state["priors"] = None
    state["model"] = {k: v for k, v in state["model"].items() if k != "raw_ope_bias"}
    b, _, _ = _selector(k=5, seed=9)
    b.load_state_dict(state)
    assert b.config.priors.ope_bias is None and b.config.priors.ope_noise == (1.0, 5.0)
    assert _run(a, 4, seed=1) == _run(b, 4, seed=1)
    torch.testing.assert_close(a.posterior()[0], b.posterior()[0], rtol=1e-10, atol=1e-10)


def _history_out_of_range(s):
    s["history"]["policy"][1] = 7


def _nan_return(s):
    s["history"]["value"][0] = float("nan")


def _huge_return(s):
    s["history"]["value"][0] = 1e200


def _short_names(s):
    s["names"] = s["names"][:-1]


def _duplicate_names(s):
    s["names"][1] = s["names"][0]


def _bad_acquisition(s):
    s["config"]["acquisition"] = "greedy"


def _bad_model_state(s):
    key = next(iter(s["model"]))
    s["model"][key] = torch.zeros(17, 3)


def _inf_ope(s):
    s["ope"][0, 1] = float("inf")


def _negative_stderr(s):
    s["ope_stderr"] = torch.full_like(s["ope"], -1.0)


def _bad_rng(s):
    s["rng"] = torch.zeros(3, dtype=torch.uint8)


def _bad_version(s):
    s["version"] = 99


def _drop(s, key):
    del s[key]


@pytest.mark.parametrize(
    "corrupt",
    [
        _history_out_of_range,
        _nan_return,
        _huge_return,
        _short_names,
        _duplicate_names,
        _bad_acquisition,
        _bad_model_state,
        _inf_ope,
        _negative_stderr,
        _bad_rng,
        _bad_version,
        functools.partial(_drop, key="history"),
        functools.partial(_drop, key="model"),
        functools.partial(_drop, key="names"),
        functools.partial(_drop, key="rng"),
    ],
)
def test_a_refused_state_changes_nothing(corrupt):
    src, _, _ = _selector(k=6, seed=1)
    _run(src, 5)
    state = copy.deepcopy(src.state_dict())
    corrupt(state)
    sel, _, _ = _selector(k=6, seed=5, model="independent", acquisition="ei")
    _run(sel, 3)
    post = sel.posterior()[0]
    before = copy.deepcopy(sel.state_dict())
    with pytest.raises((ValueError, TypeError)):
        sel.load_state_dict(state)
    _assert_same_state(sel.state_dict(), before)
    torch.testing.assert_close(sel.posterior()[0], post, rtol=0, atol=0)


def test_refused_add_policy_and_unrepresentable_values_change_nothing():
    d, ope, _ = random_problem(4, 0)
    sel = ActivePolicySelector(d, ope=ope[0], ope_stderr=torch.ones(4))
    _run(sel, 3)
    before = copy.deepcopy(sel.state_dict())
    row = torch.ones(4)
    for kwargs, match in [
        ({"ope": [1.0], "ope_stderr": [float("inf")]}, "ope_stderr"),
        ({"ope": [1.0], "ope_stderr": [-1.0]}, "ope_stderr"),
        ({"ope": [1e160]}, "magnitude"),
        ({"ope": [float("inf")]}, "finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            sel.add_policy(row, **kwargs)
        _assert_same_state(sel.state_dict(), before)
    for value in (1e200, -1e101):
        with pytest.raises(ValueError, match="magnitude"):
            sel.observe(0, value)
        with pytest.raises(ValueError, match="magnitude"):
            sel.observe_many([1, 0], [1.0, value])
        _assert_same_state(sel.state_dict(), before)
    with pytest.raises(ValueError, match="magnitude"):
        ActivePolicySelector(d, ope=ope[0] * 1e160)
    with pytest.raises(ValueError, match="ope_stderr"):
        ActivePolicySelector(d, ope=ope[0], ope_stderr=torch.full((4,), float("inf")))


@pytest.mark.parametrize("distance_scale", [1e-300, 1e-30, 1.0, 1e30, 1e300])
@pytest.mark.parametrize("value_scale", [1e-3, 1.0, 1e98])
def test_any_finite_scale_gives_a_finite_posterior(distance_scale, value_scale):
    d, ope, returns = random_problem(5, 2)
    sel = ActivePolicySelector(d * distance_scale, ope=ope[0] * value_scale, seed=0)
    for k, v in returns[:8]:
        sel.observe(k, v * value_scale)
    mean, std = sel.posterior()
    assert bool(torch.isfinite(mean).all() and torch.isfinite(std).all())
    assert isinstance(sel.suggest(), int)
    assert bool(torch.isfinite(sel.probability_best(64)).all())
    sel.add_policy(
        torch.full((5,), 0.5 * distance_scale, dtype=torch.float64),
        ope=[float(ope[0, 0]) * value_scale],
    )
    assert bool(torch.isfinite(sel.posterior()[0]).all())


def test_probability_good_is_the_same_whether_the_samples_were_kept(monkeypatch):
    import torchrl_aops.selection.selector as selector_module

    d, ope, returns = random_problem(6, 4, num_returns=8, sources=1)
    values = []
    for keep in (10**9, 1):  # kept between reads, or drawn again from the same seed
        monkeypatch.setattr(selector_module, "_KEEP_SAMPLES", keep)
        sel = ActivePolicySelector(d, ope[0], seed=3)
        for k, v in returns:
            sel.observe(k, v)
        tol = sel.tolerance()
        values.append(
            (sel.probability_good(), sel.probability_good(0.0), sel.stop_reason(0.5, tolerance=tol))
        )
        assert sel.probability_good(0.0) == float(sel.probability_best()[sel.recommend()])
    assert values[0] == values[1]


def test_set_ope_gives_a_policy_its_estimate_after_it_was_added():
    dist, ope, _ = random_problem(6, seed=3)
    ope = ope[0]  # one source
    whole = ActivePolicySelector(dist, ope, seed=0)
    late = ActivePolicySelector(dist[:5, :5], ope[:5], seed=0)
    for k, r in [(0, 11.0), (2, 9.5), (4, 8.5)]:
        whole.observe(k, r)
        late.observe(k, r)
    late.add_policy(dist[5, :5], ope=None, name="5")  # its estimate still training
    assert bool(torch.isnan(late.observations.ope[0, 5]))
    late.set_ope(5, [float(ope[5])])
    torch.testing.assert_close(late.observations.ope, whole.observations.ope.reshape(1, -1))
    # The same posterior as a selector that had the estimate from the start (both fitted to
    # the same observations; the late one warm-started from its earlier fit).
    for a, b in zip(late.posterior(), whole.posterior(), strict=True):
        torch.testing.assert_close(a, b, rtol=0.05, atol=0.05)
    with pytest.raises(ValueError, match="Expected `ope`"):
        late.set_ope(5, None)
    with pytest.raises(ValueError, match="1 finite value"):
        late.set_ope(5, [1.0, 2.0])
    with pytest.raises(ValueError):
        late.set_ope(9, [1.0])
    before = late.observations.ope.clone()
    with pytest.raises(ValueError, match="without OPE"):
        ActivePolicySelector(dist, None, seed=0).set_ope(0, [1.0])
    torch.testing.assert_close(late.observations.ope, before)  # refused: nothing changed
