"""Tests for torchrl_aops.selection.posterior against closed forms of a Gaussian."""

from __future__ import annotations

import math
from statistics import NormalDist

import pytest
import torch

from torchrl_aops import ActivePolicySelector
from torchrl_aops.selection.posterior import DeployDecision, PolicyPosterior, deploy_decision


def normal_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def normal_pdf(x: float) -> float:
    return math.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)


def two_policies(m0=0.0, m1=0.7, v0=1.0, v1=2.0, c=0.4) -> PolicyPosterior:
    mean = torch.tensor([m0, m1], dtype=torch.float64)
    cov = torch.tensor([[v0, c], [c, v1]], dtype=torch.float64)
    return PolicyPosterior(mean, cov)


def test_needs_a_covariance():
    mean = torch.zeros(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="needs `covariance`, or `variance` and `covariance_fn`"):
        PolicyPosterior(mean)
    with pytest.raises(ValueError, match="needs `covariance`"):
        PolicyPosterior(mean, variance=torch.ones(2))  # no way to get the covariance


def test_lazy_covariance_is_computed_once_and_only_when_needed():
    calls = []
    cov = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64)

    def covariance_fn():
        calls.append(1)
        return cov

    post = PolicyPosterior(
        torch.zeros(2, dtype=torch.float64),
        variance=cov.diagonal().clone(),
        covariance_fn=covariance_fn,
    )
    assert post.std.tolist() == pytest.approx([math.sqrt(2.0), 1.0])  # UCB needs no more
    assert calls == []
    assert torch.equal(post.covariance, cov) and torch.equal(post.covariance, cov)
    assert calls == [1]


def test_variance_is_clamped_at_zero():
    # round-off can give a tiny negative diagonal; a standard deviation must stay real
    cov = torch.tensor([[-1e-15, 0.0], [0.0, 4.0]], dtype=torch.float64)
    post = PolicyPosterior(torch.zeros(2, dtype=torch.float64), cov)
    assert post.variance.tolist() == [0.0, 4.0] and post.std.tolist() == [0.0, 2.0]
    assert post.num_policies == 2


def test_samples_have_the_posterior_moments_and_are_seeded():
    post = two_policies()
    g = torch.Generator().manual_seed(0)
    s = post.sample(200_000, generator=g)
    assert s.shape == (200_000, 2) and s.dtype == torch.float64
    assert s.mean(0).tolist() == pytest.approx([0.0, 0.7], abs=0.01)
    assert torch.cov(s.T).flatten().tolist() == pytest.approx([1.0, 0.4, 0.4, 2.0], abs=0.02)
    again = post.sample(5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again, post.sample(5, generator=torch.Generator().manual_seed(3)))


def test_probability_best_matches_the_closed_form():
    post = two_policies()
    # P(mu_1 > mu_0) = Phi((m1 - m0) / sd(mu_1 - mu_0))
    sd = math.sqrt(1.0 + 2.0 - 2 * 0.4)
    expected = normal_cdf(0.7 / sd)
    p = post.probability_best(200_000, generator=torch.Generator().manual_seed(1))
    assert float(p.sum()) == pytest.approx(1.0)
    assert float(p[1]) == pytest.approx(expected, abs=0.005)


def test_expected_regret_matches_the_closed_form():
    post = two_policies()
    # E[max(mu) - mu_0] = E[(mu_1 - mu_0)^+] = d Phi(d / s) + s phi(d / s)
    d, s = 0.7, math.sqrt(1.0 + 2.0 - 2 * 0.4)
    expected_0 = d * normal_cdf(d / s) + s * normal_pdf(d / s)
    # and choosing policy 1: E[(mu_0 - mu_1)^+]
    expected_1 = -d * normal_cdf(-d / s) + s * normal_pdf(d / s)
    g = torch.Generator().manual_seed(2)
    assert post.expected_regret(0, 200_000, generator=g) == pytest.approx(expected_0, abs=0.01)
    assert post.expected_regret(1, 200_000, generator=g) == pytest.approx(expected_1, abs=0.01)


def test_a_certain_posterior_has_no_regret():
    mean = torch.tensor([1.0, 3.0, 2.0], dtype=torch.float64)
    post = PolicyPosterior(mean, torch.zeros(3, 3, dtype=torch.float64))
    assert post.probability_best(100).tolist() == [0.0, 1.0, 0.0]
    assert post.expected_regret(1, 100) == pytest.approx(0.0)
    assert post.expected_regret(0, 100) == pytest.approx(2.0)


def test_rank_deficient_and_indefinite_covariances_still_sample():
    mean = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    # perfectly correlated: singular but positive semi-definite (jittered Cholesky)
    singular = torch.ones(3, 3, dtype=torch.float64)
    s = PolicyPosterior(mean, singular).sample(20_000, torch.Generator().manual_seed(0))
    assert torch.isfinite(s).all()
    diffs = s - s[:, :1]  # every sample moves all three together
    assert diffs.std(0).max() < 1e-3
    # slightly indefinite (an eigenvalue of -0.05): falls back to the eigen-decomposition,
    # dropping the negative direction
    indefinite = torch.tensor(
        [[1.0, 0.0, 0.0], [0.0, 1.0, 1.05], [0.0, 1.05, 1.0]], dtype=torch.float64
    )
    s = PolicyPosterior(mean, indefinite).sample(50_000, torch.Generator().manual_seed(0))
    assert torch.isfinite(s).all()
    evals, evecs = torch.linalg.eigh(indefinite)
    clipped = evecs @ torch.diag(evals.clamp_min(0)) @ evecs.T
    assert torch.cov(s.T).flatten().tolist() == pytest.approx(clipped.flatten().tolist(), abs=0.03)


# ----------------------------------------------------------- deploy rules, against closed forms

_N = NormalDist()


def _independent(mean, std) -> PolicyPosterior:
    std = torch.tensor(std, dtype=torch.float64)
    return PolicyPosterior(torch.tensor(mean, dtype=torch.float64), torch.diag(std**2))


def test_probability_above_and_lower_bound_are_the_normal_closed_forms():
    post = _independent([1.0, -2.0, 0.5, 3.0], [2.0, 0.5, 1e-3, 0.0])
    value = 0.25
    expected = [1 - _N.cdf((value - m) / s) for m, s in [(1.0, 2.0), (-2.0, 0.5), (0.5, 1e-3)]]
    got = post.probability_above(value).tolist()
    assert got[:3] == pytest.approx(expected, abs=1e-12) and got[3] == 1.0  # std 0: exact
    assert post.probability_above(3.0)[3] == 0.0  # not strictly above
    z = _N.inv_cdf(0.9)
    assert post.lower_bound(0.9).tolist() == pytest.approx(
        [1.0 - 2.0 * z, -2.0 - 0.5 * z, 0.5 - 1e-3 * z, 3.0], abs=1e-12
    )


def test_deploy_lcb_prefers_the_well_measured_policy():
    post = _independent([1.0, 1.4], [0.05, 1.0])
    assert post.deploy("mean") == 1 and post.deploy("lcb", confidence=0.9) == 0
    assert post.deploy("lcb", confidence=0.6) == 1  # a narrow bound: the mean decides


@pytest.mark.parametrize(("m", "s", "v"), [(1.0, 0.5, 0.2), (0.0, 2.0, 1.5)])
def test_must_beat_one_policy_regret_is_the_closed_form(m, s, v):
    post = _independent([m], [s])
    gen = torch.Generator().manual_seed(0)
    decision = post.must_beat(v, 0.5, num_samples=400_000, generator=gen)
    p_above = 1 - _N.cdf((v - m) / s)
    assert decision.probability_above.tolist() == pytest.approx([p_above], abs=1e-12)
    assert decision.qualifies == (p_above >= 0.5)

    def partial(d):  # E[(X - v)+] for X ~ N(v + d, s^2)
        return d * _N.cdf(d / s) + s * _N.pdf(d / s)

    # Deployed: E[max(mu, v) - mu] = E[(v - mu)+]; refused: E[max(mu, v) - v] = E[(mu - v)+].
    expected = partial(v - m) if decision.qualifies else partial(m - v)
    assert decision.expected_regret == pytest.approx(expected, abs=4 * s / 400_000**0.5)


def test_must_beat_two_independent_policies_against_clarks_formula():
    m1, s1, m2, s2 = 2.0, 0.3, 1.8, 1.2
    post = _independent([m1, m2], [s1, s2])
    # A bar far below both: the regret is E[max(mu1, mu2)] - m1 (Clark, 1961).
    theta = (s1**2 + s2**2) ** 0.5
    alpha = (m1 - m2) / theta
    e_max = m1 * _N.cdf(alpha) + m2 * _N.cdf(-alpha) + theta * _N.pdf(alpha)
    gen = torch.Generator().manual_seed(1)
    decision = post.must_beat(-1e6, 0.99, num_samples=400_000, generator=gen)
    assert isinstance(decision, DeployDecision) and decision.candidate == 0
    assert decision.expected_regret == pytest.approx(e_max - m1, abs=0.01)


def test_must_beat_picks_among_those_that_qualify_or_none():
    post = _independent([1.0, 2.0, 1.5], [0.1, 3.0, 0.2])
    # P(mu > 1.2): ~0.02, ~0.62, ~0.99: only policy 2 clears 0.9, though 1 has the top mean.
    decision = post.must_beat(1.2, 0.9)
    assert decision.candidate == 2 and decision.rule == "mean" and decision.qualifies
    assert post.must_beat(-5.0, 0.9, rule="mean").candidate == 1  # all qualify: top mean
    assert post.must_beat(-5.0, 0.9, rule="lcb").candidate == 2  # top lower bound
    none = post.must_beat(1.6, 0.95)
    assert none.candidate is None and not none.qualifies
    assert none.value == 1.6 and none.confidence == 0.95 and none.expected_regret > 0


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"value": float("nan"), "confidence": 0.9}, ValueError, "`value` to be a finite number"),
        ({"value": 0.0, "confidence": 1.0}, ValueError, r"`confidence` in \(0, 1\), got 1.0"),
        ({"value": 0.0, "confidence": "high"}, TypeError, "`confidence` to be a float"),
        ({"value": 0.0, "confidence": 0.9, "rule": "max"}, ValueError, "`rule` in"),
        ({"value": 0.0, "confidence": 0.9, "num_samples": 0}, ValueError, "`num_samples`"),
    ],
)
def test_must_beat_refuses_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        _independent([0.0], [1.0]).must_beat(**kwargs)


def test_stop_reason_reads_the_deploy_rule_and_the_bar():
    # Policy 1 is clearly best but noisy; policy 0 is known exactly and second.
    post = PolicyPosterior(
        torch.tensor([1.0, 3.0, -5.0], dtype=torch.float64),
        torch.diag(torch.tensor([1e-6, 4.0, 1e-6], dtype=torch.float64)),
    )
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    stop = lambda p, **kw: post.stop_reason(p, tolerance=0.0, generator=gen(), **kw)  # noqa: E731
    # The mean rule deploys 1, which is best with P ~ Phi(1) ~ 0.84.
    assert stop(0.8) == "confident"
    assert stop(0.9) is None
    # The cautious rule deploys 0 (its lower bound 1 beats 3 - 1.64 * 2), best with P ~ 0.16.
    assert post.deploy("lcb") == 0
    assert stop(0.5, rule="lcb") is None
    assert stop(0.1, rule="lcb") == "confident"
    # A bar only 1 may clear, not yet with 0.95 (P(mu_1 > 2) ~ 0.69): go on ...
    assert stop(0.5, must_beat=2.0) is None
    # ... a bar nobody can clear (P(mu_1 > 12) ~ 3e-6): stop, none qualifies ...
    assert stop(0.99, must_beat=12.0) == "none_qualifies"
    # ... a bar 0 and 1 clear: the mean rule picks 1 among them, P(best) 0.84.
    assert stop(0.8, must_beat=-4.0, confidence=0.6) == "confident"
    with pytest.raises(ValueError, match=r"`threshold` in \(0, 1\], got 0.0"):
        post.stop_reason(0.0)
    with pytest.raises(ValueError, match="`rule` in"):
        post.stop_reason(0.5, rule="max")


def test_stop_reason_reads_the_tolerance():
    # Policy 1 is best by 1 with P ~ 0.84; within 1 of the best, P ~ Phi(2) ~ 0.98.
    post = PolicyPosterior(
        torch.tensor([1.0, 3.0, -5.0], dtype=torch.float64),
        torch.diag(torch.tensor([1e-6, 4.0, 1e-6], dtype=torch.float64)),
    )
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    # P(mu_0 - mu_1 <= tol) = Phi((2 + tol) / 2).
    assert post.probability_good(1, 0.0, generator=gen()) == pytest.approx(0.841, abs=0.02)
    assert post.probability_good(1, 2.0, generator=gen()) == pytest.approx(0.977, abs=0.01)
    assert post.stop_reason(0.95, tolerance=0.0, generator=gen()) is None
    assert post.stop_reason(0.95, tolerance=2.0, generator=gen()) == "confident"
    # The default tolerance: a fifth of the spread of the means (1.6 here), P ~ Phi(1.8) ~ 0.96.
    assert post.default_tolerance() == pytest.approx(1.6)
    assert post.probability_good(1, generator=gen()) == pytest.approx(0.964, abs=0.015)
    assert post.stop_reason(0.95, generator=gen()) == "confident"
    assert post.stop_reason(0.98, generator=gen()) is None
    for bad in (-1.0, math.nan, math.inf, "1", True):
        with pytest.raises(ValueError, match="`tolerance` to be a finite number >= 0"):
            post.stop_reason(0.9, tolerance=bad)


# deploy_decision: the deploy rule on a selector's posterior, against closed forms.


def _decision_selector() -> ActivePolicySelector:
    d = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]])
    sel = ActivePolicySelector(d, ope=[1.0, 2.0, 1.5], names=["a", "b", "c"], seed=0)
    for k, r in [(0, 1.0), (1, 2.2), (2, 1.4), (1, 1.9)]:
        sel.observe(k, r)
    return sel


def test_the_paper_rule_is_the_posterior_means_arg_max():
    sel = _decision_selector()
    d = deploy_decision(sel)
    assert d["rule"] == "mean" and d["must_beat"] is None and d["probability_above"] is None
    assert d["candidate"] == sel.recommend() and d["name"] == sel.names[d["candidate"]]
    assert d["qualifies"] is True and d["expected_regret"] == pytest.approx(sel.expected_regret())


def test_lcb_and_a_bar_against_their_closed_forms():
    sel = _decision_selector()
    mean, std = sel.posterior()
    lcb = deploy_decision(sel, rule="lcb", seed=0)  # the highest mean - z(0.95) * std
    assert lcb["candidate"] == int((mean - 1.6448536 * std).argmax())
    assert lcb["expected_regret"] >= 0.0
    bar = float(mean.median())
    d = deploy_decision(sel, must_beat=bar, confidence=0.6, seed=0)
    hand = torch.special.ndtr((mean - bar) / std).tolist()  # P(value > bar)
    assert d["probability_above"] == pytest.approx(hand)
    assert d["candidate"] == int(mean.argmax()) and d["qualifies"] is True


def test_a_bar_nobody_clears_deploys_nothing_and_the_seed_fixes_the_regret():
    sel = _decision_selector()
    none = deploy_decision(sel, must_beat=1e6, seed=0)
    assert none["candidate"] is None and none["name"] is None and none["qualifies"] is False
    assert max(none["probability_above"]) < 1e-6
    again = deploy_decision(sel, must_beat=1e6, seed=0)
    assert again["expected_regret"] == none["expected_regret"]
