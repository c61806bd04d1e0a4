"""Per-policy return variances: kernel pooling and the empirical-Bayes variance prior."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_aops import ActivePolicySelector
from torchrl_aops.selection.models.gp import PolicyGP
from torchrl_aops.selection.models.noise import pooled_variances, pooling_weights
from torchrl_aops.selection.observations import PolicyObservations


def test_pooled_variances_by_hand():
    d = np.array(
        [[0.0, 0.2, 3.0, 3.0], [0.2, 0.0, 3.0, 3.0], [3.0, 3.0, 0.0, 0.5], [3.0, 3.0, 0.5, 0.0]]
    )
    count = np.array([3, 5, 1, 0])
    m2 = np.array([0.02, 40.0, 0.0, 0.0])
    plug_in = pooled_variances(pooling_weights(d, 0.5), count, m2, max_inflation=1.0)
    w = np.exp(-d / 0.5)
    np.fill_diagonal(w, 1.0)
    dof = np.array([2.0, 4.0, 0.0, 0.0])
    expect = (w @ m2) / (w @ dof)  # own and similar policies' scatter
    others = w - np.eye(4)
    floor = (others @ m2) / (others @ dof)  # without each policy's own returns
    assert (others @ dof)[:2].min() >= 1
    np.testing.assert_allclose(plug_in[:2], np.maximum(expect, floor)[:2], rtol=1e-12)
    # policy 0's two steady returns do not make it steadier than policy 1, its only neighbour
    assert plug_in[0] == pytest.approx(40.0 / 4.0, rel=1e-12)
    assert plug_in[1] == pytest.approx(expect[1])
    # policies 2 and 3 have no scatter of their own and only far-away scatter: nan
    assert (w @ dof)[2] < 1 and np.isnan(plug_in[2]) and np.isnan(plug_in[3])
    assert math.isclose(
        pooled_variances(pooling_weights(d, 0.5), count, m2, min_dof=0.0, max_inflation=1.0)[2],
        expect[2],
        rel_tol=1e-12,
    )
    # The Student-t variance of the pooled estimate: nu / (nu - 2), nu its weighted dof.
    nu = w @ dof
    factor = nu[:2] / (nu[:2] - 2)
    assert 1.5 < factor[1] < factor[0] < 2.0
    v = pooled_variances(pooling_weights(d, 0.5), count, m2)  # max_inflation=2 by default
    np.testing.assert_allclose(v[:2], plug_in[:2] * factor, rtol=1e-12)
    capped = pooled_variances(pooling_weights(d, 0.5), count, m2, max_inflation=1.5)
    np.testing.assert_allclose(capped[:2], 1.5 * plug_in[:2], rtol=1e-12)
    with pytest.raises(ValueError, match="Expected a positive `bandwidth`, got -1"):
        pooling_weights(d, -1.0)
    with pytest.raises(ValueError, match="Expected `max_inflation` >= 1, got 0.5"):
        pooled_variances(w, count, m2, max_inflation=0.5)


def test_lucky_returns_of_an_erratic_family_stay_uncertain():
    """Three steady returns of a policy whose similar policies fail now and then."""
    rng = np.random.default_rng(0)
    k = 6  # policies 0-4: one erratic family; policy 5: a steady policy far from them
    d = np.full((k, k), 2.0)
    d[:5, :5] = 0.1
    np.fill_diagonal(d, 0.0)
    returns = {0: [31.7, 31.8, 31.75]}  # lucky: no failure yet
    for j in range(1, 5):
        returns[j] = list(np.where(rng.random(6) < 0.3, 18.0, 31.8) + rng.normal(0, 0.1, 6))
    returns[5] = [31.0, 31.02, 30.98]
    obs = PolicyObservations.empty(k)
    for j, rs in returns.items():
        for r in rs:
            obs.add_return(j, float(r))
    v = pooled_variances(
        pooling_weights(d, 0.1), obs.count.numpy(), obs.m2.numpy(), max_inflation=1.0
    )
    own = obs.m2.numpy() / np.maximum(obs.count.numpy() - 1, 1)
    assert own[0] < 0.01 and v[0] > 100 * own[0]  # borrows its family's failures
    assert v[5] == pytest.approx(own[5], rel=1e-2)  # the steady, distant policy keeps its own
    gp = PolicyGP(torch.as_tensor(d), noise="pooled")  # bandwidth 0.2 x mean distance: 0.15
    _, ret_var = gp.noise_variances(obs)
    assert float(ret_var[0].detach()) > 100 * float(ret_var[5].detach())


def test_far_policies_scatter_does_not_swamp_an_isolated_steady_policy():
    """Many erratic policies, each far away, against one policy's two close returns."""
    k = 41  # policy 0: steady and isolated; 1-40: erratic, 7 bandwidths from policy 0
    d = np.full((k, k), 0.5)
    d[0, 1:] = d[1:, 0] = 7.0
    np.fill_diagonal(d, 0.0)
    count = np.full(k, 3)
    m2 = np.full(k, 50.0)  # variance 25 each
    m2[0] = 2e-4  # two returns 0.01 either side of their mean, plus one on it
    near = pooled_variances(pooling_weights(d, 1.0), count, m2, max_inflation=1.0)
    leaky = pooled_variances(pooling_weights(d, 1.0, cutoff=np.inf), count, m2, max_inflation=1.0)
    assert near[0] == pytest.approx(1e-4, rel=1e-9)  # its own variance only
    # without the cutoff, 40 weights of exp(-7) carry 0.07 dof and all the scatter
    assert leaky[0] > 1e3 * near[0]
    np.testing.assert_allclose(near[1:], leaky[1:], rtol=1e-3)  # the family is unchanged
    w = pooling_weights(d, 1.0, cutoff=7.0)  # at the cutoff itself a weight is kept
    assert w[0, 1] == pytest.approx(math.exp(-7.0))
    with pytest.raises(ValueError, match="Expected a positive `cutoff`, got 0"):
        pooling_weights(d, 1.0, cutoff=0)


def test_pooled_gp_uses_the_shared_variance_where_nothing_is_pooled():
    d = torch.tensor([[0.0, 5.0], [5.0, 0.0]], dtype=torch.float64)
    obs = PolicyObservations.empty(2)
    obs.add_return(0, 1.0)
    obs.add_return(0, 2.0)
    obs.add_return(1, 3.0)
    gp = PolicyGP(d, noise="pooled", variance_bandwidth=0.1)
    gp._set("raw_return_noise", 0.7)
    _, ret_var = gp.noise_variances(obs)
    _, scale = obs.location_scale()
    # its own scatter (one dof), standardised, times the capped Student-t factor 2
    assert float(ret_var[0]) == pytest.approx(2 * 0.5 / scale**2)
    assert float(ret_var[1]) == pytest.approx(0.7)  # the shared sigma_r^2


def test_selector_validates_the_bandwidth_and_keeps_it_in_its_state():
    d = [[0.0, 1.0], [1.0, 0.0]]
    with pytest.raises(ValueError, match="Expected a positive `variance_bandwidth`, got -0.5"):
        ActivePolicySelector(d, ope=[1.0, 2.0], variance_bandwidth=-0.5)
    sel = ActivePolicySelector(d, ope=[1.0, 2.0], variance_bandwidth=0.5)
    for k, r in ((0, 1.0), (0, 1.5), (1, 2.0)):
        sel.observe(k, r)
    other = ActivePolicySelector(d, ope=[1.0, 2.0])
    other.load_state_dict(sel.state_dict())
    assert other.config.variance_bandwidth == 0.5
    torch.testing.assert_close(other.posterior()[0], sel.posterior()[0])


def test_gp_pools_at_a_fraction_of_the_mean_distance():
    """The bandwidth scale is the mean distance, not the median, which jumps with clusters."""
    k = 9  # one family of 8 close policies and an outsider: the median is a within-family distance
    d = np.full((k, k), 0.25)
    d[8, :] = d[:, 8] = 1.0
    np.fill_diagonal(d, 0.0)
    off = d[np.triu_indices(k, 1)]
    assert np.median(off) == 0.25 and off.mean() == pytest.approx(0.4167, abs=1e-4)
    rng = np.random.default_rng(1)
    obs = PolicyObservations.empty(k)
    for j in range(k):
        for r in rng.normal(10.0, 1.0 + j, size=3):
            obs.add_return(j, float(r))
    gp = PolicyGP(torch.as_tensor(d), noise="pooled", variance_bandwidth=0.5)
    _, ret_var = gp.noise_variances(obs)
    _, scale = obs.location_scale()
    expect = pooled_variances(
        pooling_weights(d, 0.5 * off.mean()), obs.count.numpy(), obs.m2.numpy() / scale**2
    )
    np.testing.assert_allclose(ret_var.detach().numpy(), expect, rtol=1e-12)
    at_median = pooled_variances(
        pooling_weights(d, 0.5 * np.median(off)), obs.count.numpy(), obs.m2.numpy() / scale**2
    )
    assert np.abs(at_median - expect).max() > 1e-3 * expect.max()
    # the state-dict round trip renews the scale with the distances
    other = PolicyGP(torch.as_tensor(d * 2.0), noise="pooled", variance_bandwidth=0.5)
    other.load_state_dict(gp.state_dict())
    np.testing.assert_allclose(other.noise_variances(obs)[1].detach().numpy(), expect, rtol=1e-12)
    assert ActivePolicySelector(d, ope=np.zeros(k)).config.variance_bandwidth == 0.2


def test_pooled_variances_of_some_rows_are_those_of_the_full_computation():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(30, 2))
    w = pooling_weights(np.linalg.norm(pts[:, None] - pts[None], axis=-1), bandwidth=0.5)
    count = rng.integers(0, 4, size=30)
    m2 = np.where(count > 1, rng.uniform(0.1, 5.0, size=30), 0.0)
    full = pooled_variances(w, count, m2)
    rows = np.flatnonzero(count > 0)
    some = pooled_variances(w, count, m2, rows=rows)
    np.testing.assert_allclose(some[rows], full[rows], rtol=1e-12)
    assert np.isnan(np.delete(some, rows)).all()
