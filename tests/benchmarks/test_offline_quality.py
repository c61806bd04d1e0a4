"""The OPE-selection metrics of the offline quality benchmark, on hand-worked cases.

True values [10, 8, 6, 4, 2]; the estimate ranks them 1, 3, 4, 2, 0 (true 8, 4, 2, 6, 10).
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import load_benchmark
from tensordict import TensorDict

TRUTH = [10.0, 8.0, 6.0, 4.0, 2.0]
ESTIMATE = [1.0, 5.0, 2.0, 4.0, 3.0]


@pytest.fixture(scope="module")
def oq():
    return load_benchmark("offline_quality")


def test_top_k_regret_by_hand(oq):
    assert oq.regret_at_k(ESTIMATE, TRUTH, 1, normalize=False) == 2.0  # picks 8, best is 10
    assert oq.regret_at_k(ESTIMATE, TRUTH, 3, normalize=False) == 2.0  # 8, 4, 2
    assert oq.regret_at_k(ESTIMATE, TRUTH, 4, normalize=False) == 2.0  # ... and 6
    assert oq.regret_at_k(ESTIMATE, TRUTH, 5) == 0.0  # everyone, so the best too
    assert oq.regret_at_k(ESTIMATE, TRUTH, 1) == 2.0 / 8.0  # over the range 10 - 2
    assert oq.regret_at_k(ESTIMATE, TRUTH, 1) == oq.quality(ESTIMATE, TRUTH)["regret@1"]
    with pytest.raises(ValueError, match=r"k in \[1, 5\]"):
        oq.regret_at_k(ESTIMATE, TRUTH, 6)


def test_sharpe_ratio_at_k_by_hand(oq):
    # k = 2: top two true values 8, 4: std (ddof=1) sqrt(8); (8 - 5) / sqrt(8).
    assert oq.sharpe_ratio_at_k(ESTIMATE, TRUTH, 2, baseline=5.0) == pytest.approx(
        3.0 / math.sqrt(8.0)
    )
    # k = 3: 8, 4, 2: mean 14/3, sum of squares 56/3, std sqrt(28/3); (8 - 5) / std.
    assert oq.sharpe_ratio_at_k(ESTIMATE, TRUTH, 3, baseline=5.0) == pytest.approx(
        3.0 / math.sqrt(28.0 / 3.0)
    )
    # A baseline above the shortlist's best: no gain.
    assert oq.sharpe_ratio_at_k(ESTIMATE, TRUTH, 3, baseline=9.0) == 0.0
    # k = 1: one value has no std (SCOPE-RL reports nan there).
    assert math.isnan(oq.sharpe_ratio_at_k(ESTIMATE, TRUTH, 1, baseline=5.0))
    # Equal true values in the shortlist: gain / 0 is clipped to 100, 0 / 0 is 0.
    assert oq.sharpe_ratio_at_k([2.0, 1.0, 0.0], [3.0, 3.0, 1.0], 2, baseline=1.0) == 100.0
    assert oq.sharpe_ratio_at_k([2.0, 1.0, 0.0], [3.0, 3.0, 1.0], 2, baseline=4.0) == 0.0
    unclipped = oq.sharpe_ratio_at_k([2.0, 1.0, 0.0], [3.0, 3.0, 1.0], 2, 1.0, clip=False)
    assert unclipped == math.inf


def test_behaviour_value_and_the_metrics_table(oq):
    td = TensorDict(
        {
            "is_init": torch.tensor([1, 0, 0, 1, 0], dtype=torch.bool).unsqueeze(-1),
            "next": {"reward": torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0]).unsqueeze(-1)},
        },
        [5],
    )
    # Episodes 1 + 0.5 + 0.25 and 2 + 1 at gamma 0.5.
    assert oq.behaviour_value(td, 0.5) == pytest.approx((1.75 + 3.0) / 2)
    table = oq.selection_metrics(ESTIMATE, TRUTH, baseline=5.0)
    assert set(table) == {"regret@1", "sharpe@1", "regret@3", "sharpe@3", "regret@5", "sharpe@5"}
    assert table["regret@5"] == 0.0 and table["sharpe@3"] == pytest.approx(0.98198, abs=1e-5)
    assert set(oq.selection_metrics([1.0, 2.0], [1.0, 2.0], 0.0)) == {"regret@1", "sharpe@1"}
