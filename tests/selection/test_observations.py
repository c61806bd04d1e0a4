"""Tests for torchrl_aops.selection.observations: per-policy sufficient statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_aops.selection.observations import PolicyObservations


def fed(k: int, returns: dict[int, list[float]], ope=None) -> PolicyObservations:
    obs = PolicyObservations.empty(k, ope=ope)
    # interleave the policies, as a selector would
    longest = max((len(v) for v in returns.values()), default=0)
    for i in range(longest):
        for p, values in returns.items():
            if i < len(values):
                obs.add_return(p, values[i])
    return obs


def test_empty_has_no_sources_and_no_returns():
    obs = PolicyObservations.empty(4)
    assert obs.num_policies == 4 and obs.num_sources == 0 and obs.num_returns == 0
    assert obs.ope.shape == (0, 4) and obs.ope.dtype == torch.float64
    assert obs.ope_stderr is None
    for t in (obs.count, obs.mean, obs.m2):
        assert t.shape == (4,) and t.dtype == torch.float64 and not bool(t.any())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_welford_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    returns = {p: list(rng.normal(10 * p, 1 + p, size=n)) for p, n in [(0, 1), (1, 7), (3, 50)]}
    obs = fed(5, returns)
    assert obs.num_returns == 58
    assert obs.count.tolist() == [1, 7, 0, 50, 0]
    for p, values in returns.items():
        v = np.asarray(values)
        assert float(obs.mean[p]) == pytest.approx(v.mean(), rel=1e-12, abs=1e-12)
        assert float(obs.m2[p]) == pytest.approx(((v - v.mean()) ** 2).sum(), rel=1e-10, abs=1e-12)
    # policies without returns stay at zero
    assert float(obs.mean[2]) == float(obs.m2[2]) == 0.0


def test_welford_is_stable_for_a_large_offset():
    # the naive sum-of-squares formula loses every digit here
    values = [1e9 + d for d in (0.1, 0.2, 0.3, 0.4)]
    obs = fed(1, {0: values})
    assert float(obs.m2[0]) == pytest.approx(0.05, rel=1e-6)


def test_clone_is_independent():
    obs = fed(2, {0: [1.0, 2.0]}, ope=torch.tensor([[0.5, 1.5]], dtype=torch.float64))
    obs.ope_stderr = torch.tensor([[0.1, 0.2]], dtype=torch.float64)
    copy = obs.clone()
    copy.add_return(1, 5.0)
    copy.ope[0, 0] = 99.0
    copy.ope_stderr[0, 0] = 9.0
    assert obs.count.tolist() == [2.0, 0.0] and float(obs.ope[0, 0]) == 0.5
    assert float(obs.ope_stderr[0, 0]) == pytest.approx(0.1)
    assert copy.count.tolist() == [2.0, 1.0]


def test_extend_appends_a_policy_without_returns():
    ope = torch.tensor([[1.0, 2.0], [3.0, float("nan")]], dtype=torch.float64)
    obs = fed(2, {0: [4.0]}, ope=ope)
    obs.ope_stderr = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=torch.float64)
    obs.extend(torch.tensor([7.0, float("nan")]), None)
    assert obs.num_policies == 3 and obs.num_sources == 2
    assert obs.ope[:, 2].tolist()[0] == 7.0 and torch.isnan(obs.ope[1, 2])
    assert obs.ope.dtype == torch.float64
    # no standard error given: marked unknown (nan), the others kept
    assert torch.isnan(obs.ope_stderr[:, 2]).all()
    assert obs.ope_stderr[:, :2].tolist() == [[0.1, 0.2], [0.3, 0.4]]
    assert obs.count.tolist() == [1.0, 0.0, 0.0] and obs.mean.tolist() == [4.0, 0.0, 0.0]
    obs.extend(torch.tensor([8.0, 9.0]), torch.tensor([0.5, 0.6]))
    assert obs.ope_stderr[:, 3].tolist() == pytest.approx([0.5, 0.6])
    obs.add_return(3, 2.0)
    assert obs.count.tolist() == [1.0, 0.0, 0.0, 1.0]


def test_location_scale_of_ope_and_means():
    ope = torch.tensor([[1.0, 3.0, float("nan")]], dtype=torch.float64)
    obs = fed(3, {2: [8.0, 10.0]}, ope=ope)
    centre, scale = obs.location_scale()
    values = np.array([1.0, 3.0, 9.0])  # the OPE values and policy 2's mean return
    assert centre == pytest.approx(values.mean())
    assert scale == pytest.approx(values.std(ddof=1))


def test_location_scale_fallbacks():
    # nothing observed
    assert PolicyObservations.empty(3).location_scale() == (0.0, 1.0)
    # one policy's returns only: the spread of its returns
    obs = fed(3, {1: [4.0, 6.0, 8.0]})
    centre, scale = obs.location_scale()
    assert centre == pytest.approx(6.0) and scale == pytest.approx(2.0)
    # one value and no spread at all: the magnitude of the centre, at least 1
    assert fed(2, {0: [50.0]}).location_scale() == (50.0, 50.0)
    assert fed(2, {0: [0.25]}).location_scale() == (0.25, 1.0)
