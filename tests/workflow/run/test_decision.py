"""`deploy_decision`: the deploy rule on a posterior, checked against closed forms."""

from __future__ import annotations

import pytest
import torch

from torchrl_aops import ActivePolicySelector
from torchrl_aops.workflow.run.decision import deploy_decision


def _selector() -> ActivePolicySelector:
    d = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]])
    sel = ActivePolicySelector(d, ope=[1.0, 2.0, 1.5], names=["a", "b", "c"], seed=0)
    for k, r in [(0, 1.0), (1, 2.2), (2, 1.4), (1, 1.9)]:
        sel.observe(k, r)
    return sel


def test_the_paper_rule_is_the_posterior_means_arg_max():
    sel = _selector()
    d = deploy_decision(sel)
    assert d["rule"] == "mean" and d["must_beat"] is None and d["probability_above"] is None
    assert d["candidate"] == sel.recommend() and d["name"] == sel.names[d["candidate"]]
    assert d["qualifies"] is True and d["expected_regret"] == pytest.approx(sel.expected_regret())


def test_lcb_and_a_bar_against_their_closed_forms():
    sel = _selector()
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
    sel = _selector()
    none = deploy_decision(sel, must_beat=1e6, seed=0)
    assert none["candidate"] is None and none["name"] is None and none["qualifies"] is False
    assert max(none["probability_above"]) < 1e-6
    again = deploy_decision(sel, must_beat=1e6, seed=0)
    assert again["expected_regret"] == none["expected_regret"]
