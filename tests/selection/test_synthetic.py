"""Tests for torchrl_aops.selection.synthetic: the built-in synthetic policy set."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_aops.selection.distances import action_distances
from torchrl_aops.selection.synthetic import SyntheticPolicySet, make_policy_set


def test_shapes_dtypes_and_ranges():
    ps = make_policy_set(12, num_states=30, action_dim=3, latent_dim=2, seed=4)
    assert isinstance(ps, SyntheticPolicySet) and ps.num_policies == 12 and ps.seed == 4
    assert ps.actions.shape == (12, 30, 3) and ps.actions.dtype == np.float32
    assert np.all(np.abs(ps.actions) < 1.0)  # tanh actions, like a bounded action space
    assert ps.true_values.shape == ps.ope.shape == ps.return_std.shape == (12,)
    # values standardised to mean 50 and standard deviation 30
    assert ps.true_values.mean() == pytest.approx(50.0)
    assert ps.true_values.std() == pytest.approx(30.0, rel=1e-6)
    assert np.all((ps.return_std >= 2.0) & (ps.return_std <= 15.0))


def test_seeded():
    a, b, c = make_policy_set(10, seed=1), make_policy_set(10, seed=1), make_policy_set(10, seed=2)
    for field in ("actions", "true_values", "ope", "return_std"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
        assert not np.array_equal(getattr(a, field), getattr(c, field))


def test_ope_noise_scales_the_error():
    exact = make_policy_set(20, ope_noise=0.0, seed=0)
    assert np.allclose(exact.ope, exact.true_values)
    errors = [
        np.abs(make_policy_set(20, ope_noise=noise, seed=0).ope - exact.true_values).mean()
        for noise in (0.1, 1.0)
    ]
    assert errors[1] == pytest.approx(10 * errors[0])  # the same draws, scaled


def test_rollouts_are_the_value_plus_the_policys_noise():
    ps = make_policy_set(5, seed=3)
    rng = np.random.default_rng(0)
    returns = np.array([ps.rollout(2, rng) for _ in range(20_000)])
    assert returns.mean() == pytest.approx(ps.true_values[2], abs=4 * ps.return_std[2] / 141)
    assert returns.std() == pytest.approx(ps.return_std[2], rel=0.03)
    assert isinstance(ps.rollout(0, rng), float)
    first = [ps.rollout(1, np.random.default_rng(7)) for _ in range(2)]
    assert first[0] == first[1]  # the generator decides, nothing global


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_policies_that_act_alike_have_similar_values(seed):
    # the structure A-OPS exploits: the closest 10% of pairs in action space differ
    # in value by well under the average pair
    ps = make_policy_set(40, seed=seed)
    d = action_distances(ps.actions).numpy()
    iu = np.triu_indices(40, 1)
    gaps = np.abs(ps.true_values[:, None] - ps.true_values[None])[iu]
    close = d[iu] <= np.quantile(d[iu], 0.1)
    assert gaps[close].mean() < 0.5 * gaps.mean()
