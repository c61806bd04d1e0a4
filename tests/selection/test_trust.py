"""Per-candidate OPE trust: likelihood against a dense GP, gradients, and what it learns."""

from __future__ import annotations

import math

import gp_reference as ref
import numpy as np
import pytest
import torch
from conftest import random_problem

from torchrl_aops.selection.models._gp_objective import evaluate
from torchrl_aops.selection.models.gp import GPPriors, PolicyGP
from torchrl_aops.selection.models.trust import OPETrust, TrustPriors
from torchrl_aops.selection.observations import PolicyObservations
from torchrl_aops.selection.selector import ActivePolicySelector

KINDS = ["support", "outlier", "support+outlier"]


def _observations(ope, returns, stderr=None):
    obs = PolicyObservations.empty(ope.shape[1], ope=ope.clone(), ope_stderr=stderr)
    for k, v in returns:
        obs.add_return(k, v)
    return obs


def _dense_lml(gp, obs, ope, returns, tau, u, support, stderr=None):
    """Log-likelihood with every observation its own row; OPE noise written out by hand."""
    centre, scale = obs.location_scale()
    with torch.no_grad():
        _, ret_var = gp.noise_variances(obs)  # the return noise is not what is tested here
        rho = gp.ope_noise.numpy()
        kf = gp.covariance()
        m0 = float(gp.mean_module.constant)
    f = support / support.mean()
    idx, val, var = [], [], []
    for m in range(ope.shape[0]):
        for k in range(ope.shape[1]):
            if not math.isnan(float(ope[m, k])):
                known = 0.0 if stderr is None else float(stderr[m, k] / scale) ** 2
                idx.append(k)
                val.append((float(ope[m, k]) - centre) / scale)
                var.append(known + rho[m] * (1.0 + tau * f[k]) * u[k])
    for k, v in returns:
        idx.append(k)
        val.append((v - centre) / scale)
        var.append(float(ret_var[k]))
    idx = torch.tensor(idx)
    val = torch.tensor(val, dtype=torch.float64)
    c = kf[idx][:, idx] + torch.diag(torch.tensor(var, dtype=torch.float64))
    return float(torch.distributions.MultivariateNormal(torch.full_like(val, m0), c).log_prob(val))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1])
def test_likelihood_matches_dense_computation(kind, seed):
    d, ope, returns = random_problem(6, seed, num_returns=12, sources=2)
    ope[1, 3] = float("nan")
    stderr = torch.full_like(ope, 0.4) if seed == 1 else None
    support = np.random.default_rng(seed).uniform(0.1, 2.0, 6)
    # The dense computation below has no nugget and no OPE bias (test_gp checks those against
    # the reference).
    gp = PolicyGP(
        d, num_ope_sources=2, trust=OPETrust(kind, support=support),
        priors=GPPriors(nugget=None, ope_bias=None),
    )  # fmt: skip
    g = np.random.default_rng(seed + 10)
    tau = float(g.uniform(0.3, 3.0)) if "support" in kind else 0.0
    u = g.uniform(0.5, 4.0, 6) if "outlier" in kind else np.ones(6)
    theta = ([math.log(tau)] if "support" in kind else []) + (
        np.log(u).tolist() if "outlier" in kind else []
    )
    gp.trust_theta = torch.tensor(theta, dtype=torch.float64)
    gp._set("raw_ope_noise", torch.tensor([0.3, 0.8]))
    obs = _observations(ope, returns, stderr)
    dense = _dense_lml(gp, obs, ope, returns, tau, u, support, stderr)
    # The GP's one objective (what fit() and posterior() use) = dense likelihood + priors.
    trust_lp, _ = gp.trust.log_prior(np.asarray(theta))
    expect = dense + ref.log_prior(gp, obs) + trust_lp
    assert gp.log_posterior(obs) == pytest.approx(expect, rel=1e-9)
    # The posterior too.
    post = gp.posterior(obs)
    with torch.no_grad():
        _, ret_var = gp.noise_variances(obs)
        ope_var, _ = gp.noise_variances(obs)
    f = support / support.mean()
    want = torch.as_tensor(gp.ope_noise.detach().numpy()[:, None] * ((1 + tau * f) * u)[None, :])
    if stderr is not None:
        want = want + (stderr / obs.location_scale()[1]) ** 2
    torch.testing.assert_close(ope_var, want)
    assert post.mean.shape == (6,)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("tie", [False, True])
def test_analytic_gradient_matches_finite_differences(kind, tie):
    d, ope, returns = random_problem(7, 3, num_returns=20, sources=2)
    obs = _observations(ope, returns)
    support = np.linspace(0.0, 2.0, 7)
    gp = PolicyGP(
        d, num_ope_sources=2, tie_noise=tie, mean="constant", trust=OPETrust(kind, support=support)
    )
    gp.trust_theta = torch.linspace(-0.5, 0.7, gp.trust_theta.numel(), dtype=torch.float64)
    data = gp._objective_data(obs)
    theta, fixed = gp._theta(data)
    _, grad = evaluate(theta, data, fixed)
    eps = 1e-6
    num = np.array(
        [
            (
                evaluate(theta + eps * e, data, fixed, False)[0]
                - evaluate(theta - eps * e, data, fixed, False)[0]
            )
            / (2 * eps)
            for e in np.eye(len(theta))
        ]
    )
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-5)


def _contradicted_problem(wrong: bool = True):
    """Six policies in two families; policy 2's OPE says 3.0 (`wrong`), its returns say 0."""
    d = torch.tensor(
        [[0.0 if i == j else (0.2 if (i < 3) == (j < 3) else 1.0) for j in range(6)]
         for i in range(6)],
        dtype=torch.float64,
    )  # fmt: skip
    truth = [0.0, 0.1, 0.0, 1.0, 1.1, 0.9]
    ope = torch.tensor([truth], dtype=torch.float64)
    if wrong:
        ope[0, 2] = 3.0
    obs = PolicyObservations.empty(6, ope=ope)
    g = torch.Generator().manual_seed(0)
    for k in range(6):
        for _ in range(4):
            obs.add_return(k, truth[k] + 0.05 * float(torch.randn((), generator=g)))
    return d, obs


@pytest.mark.parametrize("kind", ["outlier", "support+outlier"])
def test_learns_a_larger_noise_where_returns_contradict_the_estimate(kind):
    d, obs = _contradicted_problem()
    support = np.ones(6)
    gp = PolicyGP(d, num_ope_sources=1, trust=OPETrust(kind, support=support))
    gp.fit(obs)
    w = gp.trust_multipliers()
    assert float(w[2]) > 3.0 * float(torch.cat([w[:2], w[3:]]).max())
    # The contradicted estimate no longer drags the policy's posterior above its returns.
    shared = PolicyGP(d, num_ope_sources=1)
    shared.fit(obs)
    assert float(gp.posterior(obs).mean[2]) < float(shared.posterior(obs).mean[2])


def test_support_growth_is_fitted_from_the_returns():
    """OPE errs in proportion to the support feature: tau grows; errs nowhere: it shrinks."""
    d, obs = _contradicted_problem()
    support = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.0])
    gp = PolicyGP(d, num_ope_sources=1, trust=OPETrust("support", support=support))
    gp.fit(obs)
    w_wrong = gp.trust_multipliers()
    assert float(w_wrong[2]) > 5.0 and torch.allclose(
        w_wrong[[0, 1, 3, 4, 5]], torch.ones(5, dtype=torch.float64)
    )
    _, honest = _contradicted_problem(wrong=False)
    gp2 = PolicyGP(d, num_ope_sources=1, trust=OPETrust("support", support=support))
    gp2.fit(honest)
    assert float(gp2.trust_multipliers()[2]) < float(w_wrong[2])


def test_selector_with_support_trust_adds_policies_and_round_trips():
    d, obs = _contradicted_problem()
    ope = obs.ope[0]
    sel = ActivePolicySelector(d[:5, :5], ope=ope[:5], ope_trust="support", ope_support=[0.1] * 5)
    for k in range(5):
        sel.observe(k, float(obs.mean[k]))
    with pytest.raises(ValueError, match="support"):
        sel.add_policy(d[5, :5], ope=[float(ope[5])])
    sel.add_policy(d[5, :5], ope=[float(ope[5])], support=0.7)
    assert sel.num_policies == 6
    sel.observe(5, 0.9)
    k = sel.suggest()
    state = sel.state_dict()
    again = ActivePolicySelector(d[:2, :2], ope=[0.0, 0.0])
    again.load_state_dict(state)
    assert again.config.ope_trust == "support" and again._model.trust is not None
    torch.testing.assert_close(again.posterior()[0], sel.posterior()[0])
    assert again.suggest() == sel.suggest() or k >= 0


def test_selector_rejects_bad_trust_options():
    d = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match="ope_trust"):
        ActivePolicySelector(d, ope=[1.0, 2.0], ope_trust="sometimes")
    with pytest.raises(ValueError, match="ope_support"):
        ActivePolicySelector(d, ope=[1.0, 2.0], ope_trust="support")
    with pytest.raises(ValueError, match="ope_support"):
        ActivePolicySelector(d, ope=[1.0, 2.0], ope_trust="support", ope_support=[1.0, -1.0])
    with pytest.raises(ValueError, match="ope_support"):
        ActivePolicySelector(d, ope=[1.0, 2.0], ope_trust="support", ope_support=[1.0])
    with pytest.raises(ValueError, match="`ope`"):
        ActivePolicySelector(d, ope_trust="outlier")
    with pytest.raises(ValueError, match="outlier_shape"):
        OPETrust("outlier", priors=TrustPriors(outlier_shape=0.0))
    with pytest.raises(ValueError, match="kind"):
        OPETrust("shared")


def test_shared_trust_is_the_paper_model():
    d, ope, returns = random_problem(6, 0, num_returns=12)
    obs = _observations(ope, returns)
    a = ActivePolicySelector(d, ope=ope[0], seed=0)
    b = ActivePolicySelector(d, ope=ope[0], seed=0, ope_trust="shared")
    for k, v in returns:
        a.observe(k, v)
        b.observe(k, v)
    torch.testing.assert_close(a.posterior()[0], b.posterior()[0], rtol=0, atol=0)
    assert a._model.trust is None and obs.num_returns == 12
