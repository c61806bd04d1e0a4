"""The anytime-valid confidence sequences and the stop that reads them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_aops.selection.anytime import (
    anytime_stop_reason,
    check_bounds,
    confidence_sequences,
)
from torchrl_aops.selection.selector import ActivePolicySelector


def test_every_mean_stays_inside_at_all_times_with_the_promised_probability():
    # 300 runs of 5 arms, looked at after every 10 returns: a run fails when any arm's mean
    # leaves its interval at any look. The union bound promises at most 1 - 0.8 of them.
    rng = np.random.default_rng(0)
    failed = 0
    for _ in range(300):
        means = rng.uniform(0.1, 0.9, 5)
        history, bad = [], False
        for t in range(200):
            k = int(rng.integers(5))
            history.append((k, float(rng.random() < means[k])))  # Bernoulli: the widest case
            if t % 10 == 9:
                lo, hi = confidence_sequences(history, 5, (0.0, 1.0), 0.8)
                bad |= bool(((torch.from_numpy(means) < lo) | (torch.from_numpy(means) > hi)).any())
        failed += bad
    assert failed / 300 <= 0.2


def test_intervals_shrink_with_returns_and_are_in_return_units():
    rng = np.random.default_rng(1)
    few = [(0, float(v)) for v in rng.uniform(400, 600, 5)]
    many = few + [(0, float(v)) for v in rng.uniform(400, 600, 200)]
    lo_few, hi_few = confidence_sequences(few, 2, (0.0, 1000.0), 0.9)
    lo_many, hi_many = confidence_sequences(many, 2, (0.0, 1000.0), 0.9)
    assert hi_many[0] - lo_many[0] < 0.5 * (hi_few[0] - lo_few[0])
    assert lo_many[0] < 500.0 < hi_many[0]
    # A candidate without returns knows only the bounds.
    assert (lo_many[1].item(), hi_many[1].item()) == (0.0, 1000.0)


@pytest.mark.parametrize(
    "bounds,match",
    [
        ((1.0, 1.0), "low < high"),
        ((0.0, float("inf")), "finite number"),
        ("0,1", r"as \(low, high\)"),
        ((0.0,), r"as \(low, high\)"),
    ],
)
def test_bad_bounds_are_refused_by_name(bounds, match):
    with pytest.raises(ValueError, match=f"`return_bounds`.*{match}|{match}.*`return_bounds`"):
        check_bounds(bounds)


def test_a_return_outside_the_bounds_is_refused():
    with pytest.raises(ValueError, match=r"inside `return_bounds` \(0.0, 1.0\), got 2.0 for "):
        confidence_sequences([(0, 0.5), (1, 2.0)], 2, (0.0, 1.0), 0.9)


def test_the_stop_needs_every_other_upper_end_within_the_tolerance():
    lo = torch.tensor([5.0, 0.0, 1.0])
    hi = torch.tensor([6.0, 5.5, 4.0])
    assert anytime_stop_reason(0, lo, hi, 0.5) == "confident"
    assert anytime_stop_reason(0, lo, hi, 0.49) is None
    assert anytime_stop_reason(0, lo, hi, 0.5, must_beat=4.9) == "confident"
    assert anytime_stop_reason(0, lo, hi, 0.5, must_beat=5.0) is None  # not surely above
    assert anytime_stop_reason(0, lo, hi, 0.5, must_beat=6.5) == "none_qualifies"


def test_the_selector_stops_on_the_anytime_rule_only_once_the_returns_say_so():
    d = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    sel = ActivePolicySelector(d, ope=[0.8, 0.2], seed=0)
    # No return yet: every interval is the bounds, whatever the OPE values say.
    assert sel.stop_reason(0.9, tolerance=0.1, stop_rule="anytime", return_bounds=(0, 1)) is None
    for _ in range(150):
        sel.observe(0, 0.8)
        sel.observe(1, 0.2)
    assert sel.stop_reason(0.9, tolerance=0.1, stop_rule="anytime", return_bounds=(0, 1)) == (
        "confident"
    )
    with pytest.raises(ValueError, match="Expected `return_bounds`"):
        sel.stop_reason(0.9, stop_rule="anytime")
    with pytest.raises(ValueError, match="`stop_rule` in"):
        sel.stop_reason(0.9, stop_rule="frequentist")
