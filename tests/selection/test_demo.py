"""Tests for torchrl_aops.selection.demo: the synthetic selection benchmark."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_aops.selection import demo
from torchrl_aops.selection.synthetic import make_policy_set


@pytest.fixture(scope="module")
def result():
    return demo.run(experiments=2, policies=6, budget=6, seed=0)


def test_run_gives_every_method_a_regret_curve(result):
    assert list(result) == [*demo.METHODS, "OPE alone"]
    for name, curves in result.items():
        assert curves.shape == (2, 6), name
        assert np.all((curves >= 0) & (curves <= 1)), name  # normalised by the value gap


def test_ope_alone_is_the_fqe_argmax_regret(result):
    for e in range(2):
        ps = make_policy_set(6, seed=e)
        gap = ps.true_values.max() - ps.true_values.min()
        expected = (ps.true_values.max() - ps.true_values[np.argmax(ps.ope)]) / gap
        assert np.allclose(result["OPE alone"][e], expected)


def test_run_is_reproducible(result):
    again = demo.run(experiments=2, policies=6, budget=6, seed=0)
    for name in result:
        assert np.array_equal(result[name], again[name])


def test_main_prints_a_table(capsys):
    demo.main(["--experiments", "1", "--policies", "5", "--budget", "5", "--seed", "1"])
    out = capsys.readouterr().out
    assert "synthetic set of 5 policies" in out and "over 1 experiments" in out
    header = next(line for line in out.splitlines() if line.startswith("method"))
    assert header.split()[1:] == ["1", "5"]  # the budgets up to --budget
    for name in [*demo.METHODS, "OPE alone"]:
        assert name in out
