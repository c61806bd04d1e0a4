"""The selector's scale benchmarks (`step_time.py`, `fit_subset_regret.py`) on tiny problems."""

from __future__ import annotations

import numpy as np
from conftest import load_benchmark

from torchrl_aops import action_distances
from torchrl_aops.selection.synthetic import make_policy_set

fit_subset_regret = load_benchmark("fit_subset_regret")
step_time = load_benchmark("step_time")


def test_agreement_of_a_subset_as_large_as_the_set_is_exact():
    ps = make_policy_set(30, num_states=10, seed=3)
    d = action_distances(ps.actions)
    history = [(int(k), float(ps.true_values[k])) for k in np.arange(0, 30, 3)]
    same = fit_subset_regret.agreement(ps, d, history, fit_policies=30)
    assert same["same_recommendation"] == 1.0
    assert same["max_mean_shift_in_std"] == 0.0
    assert same["regret_subset"] == same["regret_exact"]
    smaller = fit_subset_regret.agreement(ps, d, history, fit_policies=5)
    assert smaller["max_mean_shift_in_std"] > 0.0  # the subset fit is a different fit


def test_fit_subset_regret_prints_each_size_and_the_paired_difference(capsys):
    fit_subset_regret.main(
        ["-K", "40", "--seeds", "0,1", "--sizes", "none", "10", "--budgets", "3", "6"]
    )
    out = capsys.readouterr().out
    assert "fit_policies=None: regret 3:" in out and "fit_policies=10: regret 3:" in out
    assert "fit_policies=10 - exact at 6:" in out


def test_step_time_prints_every_figure(capsys):
    step_time.main(["--policies", "30", "--steps", "5", "--repeats", "2", "--states", "10"])
    out = capsys.readouterr().out
    for figure in ("first fit + suggest", "mean", "max", "median", "suggest(32)", "peak RSS"):
        assert figure in out
