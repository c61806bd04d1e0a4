"""Which observations each posterior mean leaned on, against dense weights and by hand."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import random_problem

from torchrl_aops.selection.influence import ObservationInfluence, observation_influence
from torchrl_aops.selection.models.gp import GPPriors, PolicyGP
from torchrl_aops.selection.models.independent import IndependentModel
from torchrl_aops.selection.models.trust import OPETrust
from torchrl_aops.selection.observations import PolicyObservations
from torchrl_aops.selection.selector import ActivePolicySelector


def _observations(ope, returns):
    obs = PolicyObservations.empty(ope.shape[1], ope=ope.clone())
    for k, v in returns:
        obs.add_return(k, v)
    return obs


def _dense_weights(gp: PolicyGP, obs: PolicyObservations, returns):
    """`(K, N)` weights of every single observation in the posterior means, and their kinds.

    The textbook GP: one row per OPE value and per return, `W = K_:o (K_oo + D)⁻¹`, in
    standardised units with the model's own noise variances (and, with an OPE bias, each
    source's errors correlated by `r_m` times the kernel).
    """
    centre, scale = gp.units(obs)
    ope_var, ret_var = gp.noise_variances(obs)
    idx, val, var, kind = [], [], [], []
    for m in range(obs.ope.shape[0]):
        for k in range(obs.ope.shape[1]):
            if not math.isnan(float(obs.ope[m, k])):
                idx.append(k)
                val.append((float(obs.ope[m, k]) - centre) / scale)
                var.append(float(ope_var[m, k]))
                kind.append(("ope", m))
    for k, v in returns:
        idx.append(k)
        val.append((v - centre) / scale)
        var.append(float(ret_var[k]))
        kind.append(("ret", k))
    kf = gp.covariance()
    i = torch.tensor(idx)
    c = kf[i][:, i] + torch.diag(torch.tensor(var, dtype=torch.float64))
    if gp.priors.ope_bias is not None:
        h = gp.hyperparameters()
        kern = kf - h["bias"] - h["nugget"] * torch.eye(kf.shape[0], dtype=kf.dtype)
        for a, (ta, ma) in enumerate(kind):
            for b, (tb, mb) in enumerate(kind):
                if ta == tb == "ope" and ma == mb:
                    c[a, b] += h["ope_bias"][ma] * kern[idx[a], idx[b]]
    w = torch.linalg.solve(c, kf[i]).T  # (K, N) = K_:o C⁻¹ (C symmetric)
    m0 = float(gp.mean_module.constant.detach())
    mean = centre + scale * (m0 + w @ (torch.tensor(val, dtype=torch.float64) - m0))
    return w, kind, mean


@pytest.mark.parametrize("bias", [None, (0.3, 2.0)])
@pytest.mark.parametrize("trust", [None, "outlier"])
@pytest.mark.parametrize("seed", [0, 1])
def test_gp_influence_is_the_dense_weight_mass(seed, trust, bias):
    d, ope, returns = random_problem(6, seed, num_returns=12, sources=2)
    ope[1, 3] = float("nan")
    obs = _observations(ope, returns)
    gp = PolicyGP(
        d, num_ope_sources=2, trust=None if trust is None else OPETrust(trust),
        priors=GPPriors(ope_bias=bias),
    )  # fmt: skip
    gp.fit(obs)
    w, kind, mean = _dense_weights(gp, obs, returns)
    # The dense weights are the model's: they rebuild its posterior mean.
    torch.testing.assert_close(mean, gp.posterior(obs).mean, rtol=1e-8, atol=1e-8)
    inf = gp.observation_influence(obs)
    a = w.abs()
    for k in range(6):
        own = sum(float(a[k, n]) for n, (t, j) in enumerate(kind) if t == "ret" and j == k)
        other = sum(float(a[k, n]) for n, (t, j) in enumerate(kind) if t == "ret" and j != k)
        assert float(inf.own_returns[k]) == pytest.approx(own, rel=1e-7, abs=1e-12)
        assert float(inf.other_returns[k]) == pytest.approx(other, rel=1e-7, abs=1e-12)
        for m in range(2):
            src = sum(float(a[k, n]) for n, (t, j) in enumerate(kind) if (t, j) == ("ope", m))
            assert float(inf.ope[m, k]) == pytest.approx(src, rel=1e-7, abs=1e-12)


def test_without_returns_every_mean_leans_on_ope():
    d, ope, _ = random_problem(4, 0)
    sel = ActivePolicySelector(d, ope=ope[0], seed=0)
    for row in sel.observation_influence().leaned_on(["fqe"]):
        assert row == {"returns": 0.0, "other_returns": 0.0, "fqe": 1.0}


def test_many_returns_of_a_policy_outweigh_its_ope():
    d, ope, _ = random_problem(4, 0)
    sel = ActivePolicySelector(d, ope=ope[0], seed=0)
    sel.observe_many([2] * 40, [9.0 + 0.1 * (i % 5) for i in range(40)])
    rows = sel.observation_influence().leaned_on(["fqe"])
    assert rows[2]["returns"] > 0.7 > rows[2]["fqe"]
    assert rows[2]["returns"] > max(r["returns"] for i, r in enumerate(rows) if i != 2)
    assert all(abs(sum(r.values()) - 1.0) < 1e-12 for r in rows)


def test_independent_arm_weighs_each_observation_equally():
    obs = _observations(torch.tensor([[10.0, float("nan"), 5.0]], dtype=torch.float64),
                        [(0, 12.0), (0, 9.0), (0, 14.0), (1, 3.0)])  # fmt: skip
    rows = IndependentModel().observation_influence(obs).leaned_on(["fqe"])
    assert rows[0] == {"returns": 0.75, "other_returns": 0.0, "fqe": 0.25}
    assert rows[1] == {"returns": 1.0, "other_returns": 0.0, "fqe": 0.0}
    assert rows[2] == {"returns": 0.0, "other_returns": 0.0, "fqe": 1.0}
    # With nothing observed an arm's mean is its prior: nothing to lean on.
    empty = IndependentModel().observation_influence(PolicyObservations.empty(2))
    assert empty.leaned_on() == [None, None]


def test_checks_and_names():
    inf = observation_influence(torch.eye(2), torch.ones(2, 2), torch.zeros(2))
    assert inf.leaned_on()[0] == {"returns": 0.0, "other_returns": 0.0, "ope_0": 0.5, "ope_1": 0.5}
    with pytest.raises(ValueError, match="Expected 2 distinct `sources` names, got \\['a'\\]"):
        inf.leaned_on(["a"])
    with pytest.raises(ValueError, match="`return_precision` of shape \\(2,\\), got \\(3,\\)"):
        observation_influence(torch.eye(2), torch.ones(1, 2), torch.zeros(3))
    with pytest.raises(ValueError, match="`ope_precision` to be finite and non-negative"):
        observation_influence(torch.eye(2), -torch.ones(1, 2), torch.zeros(2))
    assert isinstance(inf, ObservationInfluence) and inf.num_policies == 2


def test_a_model_without_influence_is_named():
    sel = ActivePolicySelector([[0.0, 1.0], [1.0, 0.0]], ope=[1.0, 2.0])
    sel._model = object()  # a custom model that predates the method
    with pytest.raises(TypeError, match="model with `observation_influence\\(obs\\)`, got object"):
        sel.observation_influence()
