"""The offline-zoo benchmark's hardness summary and its uniform allocation, on hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("offline_zoo")


def test_hardness_reports_the_gap_fqe_and_the_spread_of_one_episode(bench):
    returns = np.array([[9.0, 11.0], [7.0, 9.0], [0.0, 4.0], [1.0, 1.0]])
    truth = returns.mean(1)  # 10, 8, 2, 1: gap 9
    ope = np.array([1.0, 2.0, 9.0, 0.0])  # FQE picks the third (true 2)
    h = bench.hardness(truth, ope, returns)
    assert h["gap"] == 9.0 and h["within_10pct"] == 1
    assert h["fqe_pick"] == 2 and h["fqe_regret"] == pytest.approx(8.0 / 9.0)
    # ranks of ope 2 3 4 1 against truth 4 3 2 1
    assert h["fqe_spearman"] == pytest.approx(np.corrcoef([2, 3, 4, 1], [4, 3, 2, 1])[0, 1])
    sd = np.sqrt(2.0)  # sd of (9, 11) and of (7, 9)
    assert h["return_sd_best"] == pytest.approx(sd)
    assert h["return_sd_min"] == 0.0 and h["return_sd_max"] == pytest.approx(2 * sd)
    assert h["best_minus_second"] == 2.0 and h["best_minus_fifth"] == 9.0
    assert h["return_sd_top3"] == pytest.approx((sd + sd + 2 * sd) / 3)  # the best three's
    assert h["best_minus_second_z"] == np.inf  # the paired differences (2, 2) do not vary
    assert "return_sd_median" not in bench.hardness(truth, ope)


def test_best_minus_second_z_is_over_its_paired_standard_error(bench):
    # Episode j of every candidate shares seed j: the seeds' own spread cancels in the pairs.
    returns = np.array([[10.0, 20.0, 30.0, 44.0], [9.0, 19.0, 31.0, 41.0], [0.0, 0.0, 0.0, 0.0]])
    # true values 26, 25, 0
    diff = returns[0] - returns[1]  # 1, 1, -1, 3
    z = 1.0 / (diff.std(ddof=1) / 2.0)
    assert bench.best_minus_second_z(returns) == pytest.approx(z)
    assert z > 1.0 > 1.0 / (np.sqrt(returns[0].var(ddof=1) + returns[1].var(ddof=1)) / 2.0)


def test_uniform_allocation_spreads_the_episodes_in_the_given_order(bench):
    returns = np.array([[0.0, 10.0], [5.0, 5.0], [1.0, 1.0]])
    truth = returns.mean(1)  # 5, 5, 1
    draws = np.array([[0, 1, 0], [0, 1, 0], [0, 1, 0]])
    order = np.array([2, 0, 1])
    # 1 episode: only policy 2 seen -> regret (5 - 1) / 4; 2: policy 0 returns 0, policy 2
    # wins again; 3: policy 1 (5) wins, regret 0.
    assert bench.uniform_curve(returns, draws, order, truth, [1, 2, 3]) == [1.0, 1.0, 0.0]


@pytest.mark.parametrize("ope", ["fqe,mdl", "", "model,model"])
def test_a_bad_ope_list_is_refused_before_any_work(bench, ope):
    with pytest.raises(SystemExit, match=r"--ope: expected distinct names from \('fqe', 'model'\)"):
        bench.main(["--ope", ope, "--fast"])
