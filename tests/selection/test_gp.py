"""The GP posterior and likelihood against a dense GP over every single observation."""

from __future__ import annotations

import gp_reference as ref
import numpy as np
import pytest
import torch
from conftest import random_problem

from torchrl_aops.selection.models._gp_objective import evaluate
from torchrl_aops.selection.models.gp import GPPriors, PolicyGP
from torchrl_aops.selection.models.kernels import scaled_distance_kernel
from torchrl_aops.selection.observations import PolicyObservations


def _observations(ope, returns, stderr=None):
    obs = PolicyObservations.empty(ope.shape[1], ope=ope.clone(), ope_stderr=stderr)
    for k, v in returns:
        obs.add_return(k, v)
    return obs


def _set_hypers(gp, seed):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(8, generator=g, dtype=torch.float64)
    with torch.no_grad():
        gp.mean_module.constant.fill_(float(u[0] - 0.5))
        gp.covar_module.kernels[0].outputscale = 0.5 + u[1]
        gp.distance_kernel.lengthscale = 0.5 + u[2]
        gp.covar_module.kernels[1].constant = 0.05 + u[3]
        gp.variance_alpha.fill_(0.5 + float(u[4]))
    gp._set("raw_ope_noise", 0.2 + u[5 : 5 + gp.raw_ope_noise.numel()])
    gp._set("raw_return_noise", 0.3 + float(u[7]))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("noise", ["homoscedastic", "heteroscedastic", "pooled"])
@pytest.mark.parametrize("kernel", ["matern12+52", "matern12", "matern32", "matern52", "rbf"])
def test_posterior_equals_dense_gp(seed, noise, kernel):
    d, ope, returns = random_problem(6, seed, num_returns=15, sources=2)
    ope[1, 2] = float("nan")
    stderr = torch.full_like(ope, 0.7) if seed == 2 else None
    obs = _observations(ope, returns, stderr)
    nugget = (0.3, 2.0) if seed == 1 else None  # one seed of each with a nugget
    bias = (0.3, 2.0) if seed != 0 else None  # and two with correlated OPE errors
    priors = GPPriors(nugget=nugget, ope_bias=bias)
    gp = PolicyGP(d, num_ope_sources=2, noise=noise, kernel=kernel, priors=priors)
    _set_hypers(gp, seed)
    gp._set("raw_ope_bias", torch.tensor([0.4, 0.25], dtype=torch.float64))
    mean, cov, lml = ref.dense(gp, obs, returns)
    post = gp.posterior(obs)
    torch.testing.assert_close(post.mean, mean, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(post.covariance, cov, rtol=1e-8, atol=1e-10)
    expect = lml + ref.log_prior(gp, obs)
    assert gp.log_posterior(obs) == pytest.approx(expect, rel=1e-8)
    ope_var, ret_var = gp.noise_variances(obs)
    ref_ope_var, ref_ret_var = ref.noise_variances(gp, obs)
    torch.testing.assert_close(ope_var, ref_ope_var, rtol=1e-12, atol=0)
    torch.testing.assert_close(ret_var, ref_ret_var, rtol=1e-12, atol=0)


def test_posterior_without_any_observation_is_the_prior():
    d, _, _ = random_problem(4, 0)
    obs = PolicyObservations.empty(4)
    gp = PolicyGP(d)
    post = gp.posterior(obs)
    with torch.no_grad():
        prior = gp.covariance()
    torch.testing.assert_close(post.covariance, prior)
    torch.testing.assert_close(
        post.mean, torch.full((4,), float(gp.mean_module.constant.detach()), dtype=torch.float64)
    )


@pytest.mark.parametrize("bias", [None, (0.3, 2.0)])
@pytest.mark.parametrize("nugget", [None, (0.3, 2.0)])
@pytest.mark.parametrize("tie", [False, True])
@pytest.mark.parametrize("noise", ["homoscedastic", "heteroscedastic", "pooled"])
def test_analytic_objective_matches_the_reference_and_finite_differences(tie, noise, nugget, bias):
    d, ope, returns = random_problem(7, 3, num_returns=25, sources=2)
    ope[0, 4] = float("nan")
    obs = _observations(ope, returns)
    gp = PolicyGP(
        d, num_ope_sources=2, noise=noise, tie_noise=tie, mean="constant",
        priors=GPPriors(nugget=nugget, ope_bias=bias),
    )  # fmt: skip
    _set_hypers(gp, 3)
    if nugget is not None:
        gp._set("raw_nugget", 0.17)
    gp._set("raw_ope_bias", torch.tensor([0.4, 0.25], dtype=torch.float64))
    data = gp._objective_data(obs)
    theta, fixed = gp._theta(data)
    f, grad = evaluate(theta, data, fixed)
    assert f == pytest.approx(-ref.log_posterior(gp, obs, returns), rel=1e-8)
    eps = 1e-6
    num = np.array(
        [
            (
                evaluate(theta + eps * e, data, fixed, False)[0]
                - evaluate(theta - eps * e, data, fixed, False)[0]
            )
            / (2 * eps)
            for e in np.eye(len(theta))
        ]
    )
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mean", ["pessimistic", "constant"])
def test_map_fit_raises_log_posterior(mean):
    d, ope, returns = random_problem(8, 4, num_returns=30)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, num_ope_sources=1, mean=mean)
    _, scale = obs.location_scale()
    gp.reset_hyperparameters(scale)
    before = ref.log_posterior(gp, obs, returns)
    after = gp.fit(obs)
    assert after > before + 1.0
    assert ref.log_posterior(gp, obs, returns) == pytest.approx(after, rel=1e-8)


def test_ope_noise_does_not_collapse_with_one_ope_value_per_policy(paper_data):
    ope = torch.tensor(paper_data["fqe"][:40], dtype=torch.float64).unsqueeze(0)
    from torchrl_aops import action_distances

    d = action_distances(paper_data["actions"][:40])
    obs = PolicyObservations.empty(40, ope=ope)
    gp = PolicyGP(d, num_ope_sources=1)
    _, scale = obs.location_scale()
    gp.reset_hyperparameters(scale)
    gp.fit(obs, max_iter=200)
    assert gp.hyperparameters()["ope_noise"][0] > 0.05  # standardised units (prior mode 0.1)
    no_prior = PolicyGP(d, num_ope_sources=1, priors=GPPriors(ope_noise=(1e-4, 1e-3)))
    no_prior.reset_hyperparameters(scale)
    no_prior.fit(obs, max_iter=200)
    assert no_prior.hyperparameters()["ope_noise"][0] < gp.hyperparameters()["ope_noise"][0]


def test_duplicate_policies_and_single_policy():
    d = torch.zeros(3, 3, dtype=torch.float64)  # three identical fingerprints
    obs = PolicyObservations.empty(3, ope=torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64))
    obs.add_return(0, 2.5)
    # Without a nugget (the default), policies at distance 0 share one value.
    gp = PolicyGP(d, num_ope_sources=1)
    gp.fit(obs)
    post = gp.posterior(obs)
    assert torch.isfinite(post.mean).all() and torch.isfinite(post.covariance).all()
    assert float(post.mean.max() - post.mean.min()) < 1e-6
    # With one, each keeps its own part: the two without returns ordered as
    # their OPE values say, the one with a return pulled towards it from its OPE value.
    gp = PolicyGP(d, num_ope_sources=1, priors=GPPriors(nugget=(0.3, 2.0)))
    gp.fit(obs)
    post = gp.posterior(obs)
    assert torch.isfinite(post.mean).all() and torch.isfinite(post.covariance).all()
    assert post.mean[1] < post.mean[2] and 1.0 < post.mean[0] < 2.5
    one = PolicyGP(torch.zeros(1, 1), num_ope_sources=0)
    o1 = PolicyObservations.empty(1)
    o1.add_return(0, 4.0)
    o1.add_return(0, 6.0)
    one.fit(o1)
    assert float(one.posterior(o1).mean[0]) == pytest.approx(5.0, abs=1.0)


def test_load_state_dict_renews_what_was_derived_from_the_distances():
    d_a, ope, returns = random_problem(6, 1)
    d_b, _, _ = random_problem(6, 2)
    obs = _observations(ope, returns + [(0, 9.0), (0, 9.5), (1, 7.0), (1, 8.0)])
    gp_b = PolicyGP(d_b, num_ope_sources=1)
    gp_b.fit(obs)
    gp_a = PolicyGP(d_a, num_ope_sources=1)
    gp_a.fit(obs)  # builds gp_a's pooling weights and caches from d_a
    gp_a.load_state_dict(gp_b.state_dict())
    assert torch.equal(gp_a.distance_kernel.distances, gp_b.distance_kernel.distances)
    pa, pb = gp_a.posterior(obs), gp_b.posterior(obs)
    assert torch.equal(pa.mean, pb.mean) and torch.equal(pa.variance, pb.variance)
    assert gp_a.fit(obs) == pytest.approx(gp_b.fit(obs), rel=1e-12)


def test_gp_rejects_bad_options():
    d, _, _ = random_problem(3, 0)
    with pytest.raises(ValueError, match="noise"):
        PolicyGP(d, noise="loud")
    with pytest.raises(ValueError, match="mean"):
        PolicyGP(d, mean="median")
    with pytest.raises(ValueError, match="Expected a positive `variance_bandwidth`, got 0"):
        PolicyGP(d, noise="pooled", variance_bandwidth=0)
    with pytest.raises(ValueError, match="kernel"):
        PolicyGP(d, kernel="cosine")


def test_distances_are_kept_at_full_precision():
    """The kernel is built at torch's default dtype; the GP keeps the float64 distances given."""
    d = np.array([[0.0, 0.1, 0.3], [0.1, 0.0, 0.7], [0.3, 0.7, 0.0]])
    gp = PolicyGP(torch.as_tensor(d))
    assert gp.distance_kernel.distances.dtype == torch.float64
    np.testing.assert_array_equal(gp.distance_kernel.distances.numpy(), d)
    assert gp._mean_distance == pytest.approx((0.1 + 0.3 + 0.7) / 3, rel=1e-15)


def test_log_posterior_uses_the_renewed_lengthscale_prior():
    """After new distances (add_policy, load_state_dict) both objectives see the new prior."""
    d, ope, returns = random_problem(6, 4, num_returns=20)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, num_ope_sources=1, mean="constant")
    _set_hypers(gp, 2)
    gp.set_distances(torch.as_tensor(d) * 3.0)  # median x 3: a different length-scale prior
    prior = dict((name, p) for name, _, p, _, _ in gp.named_priors())
    registered = prior["covar_module.kernels.0.base_kernel.lengthscale_prior"]
    assert registered is gp.distance_kernel.lengthscale_prior
    data = gp._objective_data(obs)
    theta, fixed = gp._theta(data)
    f, _ = evaluate(theta, data, fixed, False)
    assert f == pytest.approx(-ref.log_posterior(gp, obs, returns), rel=1e-8)


# ---------------------------------------------------------------------- custom GPyTorch kernels
def _set_noise(gp, seed):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(8, generator=g, dtype=torch.float64)
    with torch.no_grad():
        gp.mean_module.constant.fill_(float(u[0] - 0.5))
        gp.covar_module.kernels[1].constant = 0.05 + u[3]
        gp.variance_alpha.fill_(0.5 + float(u[4]))
    gp._set("raw_ope_noise", 0.2 + u[5 : 5 + gp.raw_ope_noise.numel()])
    gp._set("raw_return_noise", 0.3 + float(u[7]))


def _combined_kernel(d, seed):
    """Fingerprint-like distance plus a second (training-step-like) distance, non-default values."""
    steps = torch.arange(d.shape[0], dtype=torch.float64) * (1.0 + seed)
    k = scaled_distance_kernel(d) + scaled_distance_kernel(
        (steps[:, None] - steps[None, :]).abs(), "matern12"
    )
    with torch.no_grad():
        k.kernels[0].outputscale = 0.7
        k.kernels[0].base_kernel.lengthscale = 0.9
        k.kernels[1].outputscale = 0.4
        k.kernels[1].base_kernel.lengthscale = 2.5
    return k


@pytest.mark.parametrize("noise", ["homoscedastic", "heteroscedastic", "pooled"])
def test_custom_kernel_equals_the_dense_gp_with_its_covariance(noise):
    d, ope, returns = random_problem(6, 5, num_returns=15, sources=2)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, kernel=_combined_kernel(d, 0), num_ope_sources=2, noise=noise)
    _set_noise(gp, 5)
    mean, cov, _ = ref.dense(gp, obs, returns)
    post = gp.posterior(obs)
    torch.testing.assert_close(post.mean, mean, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(post.covariance, cov, rtol=1e-8, atol=1e-10)
    assert gp.log_posterior(obs) == pytest.approx(ref.log_posterior(gp, obs, returns), rel=1e-8)
    # The autograd gradient (kernel parameters) and the analytic one (the rest) are exact.
    data = gp._objective_data(obs)
    theta, fixed = gp._theta(data)
    assert len(theta) == 1 + 4 + 1 + 2 + 2 + 1  # mean, 4 raw kernel parameters, bias, OPE
    # bias shares, noises
    _, grad = evaluate(theta, data, fixed)
    eps = 1e-6
    num = np.array(
        [
            (
                evaluate(theta + eps * e, data, fixed, False)[0]
                - evaluate(theta - eps * e, data, fixed, False)[0]
            )
            / (2 * eps)
            for e in np.eye(len(theta))
        ]
    )
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-6)


def test_custom_kernel_fit_raises_the_reference_log_posterior():
    d, ope, returns = random_problem(7, 6, num_returns=20)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, kernel=_combined_kernel(d, 1), num_ope_sources=1, mean="constant")
    before = ref.log_posterior(gp, obs, returns)
    after = gp.fit(obs, warm_start=False, max_iter=200)
    assert after > before + 1.0
    assert ref.log_posterior(gp, obs, returns) == pytest.approx(after, rel=1e-8)
    h = gp.hyperparameters()
    assert set(h) >= {
        "kernel.kernels.0.outputscale",
        "kernel.kernels.0.base_kernel.lengthscale",
        "kernel.kernels.1.outputscale",
        "kernel.kernels.1.base_kernel.lengthscale",
        "bias",
    }
    assert h["kernel.kernels.1.base_kernel.lengthscale"] != [2.5]  # fitted, not ignored
    gp.reset_hyperparameters()
    assert gp.hyperparameters()["kernel.kernels.1.base_kernel.lengthscale"] == pytest.approx([2.5])


@pytest.mark.parametrize("kernel", ["matern12+52", "matern12", "rbf"])
def test_autograd_path_reproduces_the_analytic_path(kernel):
    """The built-in kernel given as a GPyTorch object fits to the same MAP as the fast path.

    Without the OPE bias, whose share trades off against the kernel's variance on these few
    observations: the two parameterisations then stop at different points of a flat ridge
    (their objective and gradient agree: test_custom_kernel_equals_the_dense_gp...).
    """
    d, ope, returns = random_problem(8, 7, num_returns=25)
    obs = _observations(ope, returns)
    p = GPPriors(ope_bias=None)
    fast = PolicyGP(d, kernel=kernel, num_ope_sources=1, priors=p)
    slow = PolicyGP(d, kernel=scaled_distance_kernel(d, kernel), num_ope_sources=1, priors=p)
    assert fast.log_posterior(obs) == pytest.approx(slow.log_posterior(obs), rel=1e-6)
    lp_fast = fast.fit(obs, warm_start=False, max_iter=200, ftol=1e-12, tolerance=1e-9)
    lp_slow = slow.fit(obs, warm_start=False, max_iter=200, ftol=1e-12, tolerance=1e-9)
    assert lp_slow == pytest.approx(lp_fast, rel=1e-5)
    torch.testing.assert_close(
        slow.posterior(obs).mean, fast.posterior(obs).mean, rtol=0, atol=1e-3
    )


def test_custom_kernel_cannot_change_the_number_of_policies():
    d, _, _ = random_problem(4, 0)
    gp = PolicyGP(d, kernel=_combined_kernel(d, 0))
    gp.set_distances(d * 2.0)  # same policies: fine
    with pytest.raises(ValueError, match="custom GPyTorch kernel"):
        gp.set_distances(torch.zeros(5, 5))
    with pytest.raises(TypeError, match="kernel"):
        PolicyGP(d, kernel=3)


@pytest.mark.parametrize("noise", ["pooled", "heteroscedastic", "homoscedastic"])
def test_posterior_between_refits_is_the_dense_gp_as_returns_arrive(noise):
    # One fit, then returns one at a time: each posterior is the OPE-only posterior (cached)
    # conditioned on the return means, and must equal the dense GP in the fit's units.
    d, ope, returns = random_problem(9, 3, num_returns=25)
    ope[0, 4] = float("nan")  # a policy known from its returns only
    ope[0, 7] = float("nan")  # and one never observed
    obs = _observations(ope, returns[:3])
    gp = PolicyGP(d, num_ope_sources=1, noise=noise)
    gp.fit(obs)
    units = gp.units(obs)
    seen = list(returns[:3])
    for k, v in returns[3:] + [(4, 8.0), (4, 11.0)]:
        if k == 7:
            continue
        obs.add_return(k, v)
        seen.append((k, v))
        assert gp.units(obs) == units  # the fit's, not the new observations'
        mean, cov, _ = ref.dense(gp, obs, seen)
        post = gp.posterior(obs)
        torch.testing.assert_close(post.mean, mean, rtol=1e-8, atol=1e-9)
        torch.testing.assert_close(post.variance, cov.diagonal(), rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(post.covariance, cov, rtol=1e-7, atol=1e-9)


def test_units_are_the_last_fits_and_a_reset_forgets_them():
    d, ope, returns = random_problem(6, 0, num_returns=10)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, num_ope_sources=1)
    assert gp.units(obs) == obs.location_scale()
    gp.fit(obs)
    fitted = obs.location_scale()
    obs.add_return(0, 1e3)
    assert gp.units(obs) == fitted != obs.location_scale()
    clone = PolicyGP(d, num_ope_sources=1)
    clone.load_state_dict(gp.state_dict())
    torch.testing.assert_close(clone.posterior(obs).mean, gp.posterior(obs).mean)
    gp.reset_hyperparameters()
    assert gp.units(obs) == obs.location_scale()


def test_state_saved_before_units_loads_with_the_observations_units():
    d, ope, returns = random_problem(5, 1, num_returns=6)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, num_ope_sources=1)
    gp.fit(obs)
    old = {k: v for k, v in gp.state_dict().items() if k != "fit_units"}
    other = PolicyGP(d, num_ope_sources=1)
    other.load_state_dict(old)
    assert other.units(obs) == obs.location_scale()


def test_fit_reads_a_fixed_subset_plus_every_policy_with_returns():
    d, ope, returns = random_problem(40, 5, num_returns=12)
    obs = _observations(ope, returns)
    gp = PolicyGP(d, num_ope_sources=1, fit_policies=10)
    subset = gp.fit_subset(obs)
    with_returns = {k for k, _ in returns}
    assert with_returns <= set(subset.tolist())
    assert len(subset) <= 10 + len(with_returns)
    np.testing.assert_array_equal(gp.fit_subset(obs), subset)  # the same at every refit
    assert PolicyGP(d, num_ope_sources=1, fit_policies=40).fit_subset(obs) is None
    assert PolicyGP(d, num_ope_sources=1, fit_policies=None).fit_subset(obs) is None

    members = set(subset.tolist())
    out_a, out_b = [k for k in range(40) if k not in members][:2]
    inside = next(k for k in subset.tolist() if k not in with_returns)

    def fitted(a, b):
        # Swapping two OPE values keeps the standardisation (the same values, elsewhere).
        o = obs.clone()
        o.ope[0, [a, b]] = o.ope[0, [b, a]].clone()
        g = PolicyGP(d, num_ope_sources=1, fit_policies=10)
        g.fit(o)
        h = g.hyperparameters()
        return [h["outputscale"], h["lengthscale"], h["bias"], *h["ope_noise"]], g.posterior(o)

    base, post = fitted(out_a, out_a)
    swapped, post_swapped = fitted(out_a, out_b)
    assert swapped == base  # values outside the subset do not move the hyper-parameters
    assert fitted(inside, out_a)[0] != pytest.approx(base, rel=1e-4)  # inside ones do
    # ... while the posterior conditions on them.
    assert float((post_swapped.mean - post.mean).abs().max()) > 0.1


def test_fit_policies_is_validated():
    d, _, _ = random_problem(4, 0)
    for bad in (1, 0, 2.5, True, "10"):
        with pytest.raises(ValueError, match="fit_policies"):
            PolicyGP(d, fit_policies=bad)


def test_precise_ope_estimates_keep_the_posterior_accurate_and_positive():
    # OPE errors of 1e-4 (learned excess off): the OPE-only covariance nearly cancels in
    # `K - K S B⁻¹ S K`; the columns must come from the stable form so that conditioning on
    # the returns neither fails nor loses the variance.
    d, ope, returns = random_problem(120, 7, num_returns=30)
    stderr = torch.full_like(ope, 1e-4)
    obs = _observations(ope, returns, stderr)
    gp = PolicyGP(d, num_ope_sources=1, learn_ope_noise=False)
    gp.fit(obs)
    post = gp.posterior(obs)
    mean, cov, _ = ref.dense(gp, obs, returns)
    torch.testing.assert_close(post.mean, mean, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(post.variance, cov.diagonal(), rtol=1e-4, atol=1e-12)
    assert bool((post.variance > 0).all())


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"nugget": 0.3}, "nugget"),  # a mode without its alpha: failed deep in the fit before
        ({"outputscale": (0.0, 2.0)}, "outputscale"),
        ({"ope_noise": (1.0, float("nan"))}, "ope_noise"),
        ({"bias": (0.1, 2.0, 3.0)}, "bias"),
        ({"mean_std": -1.0}, "mean_std"),
    ],
)
def test_priors_refuse_what_is_not_a_pair_of_positive_numbers_naming_it(kwargs, name):
    from torchrl_aops.errors import ArgumentError
    from torchrl_aops.selection.models.gp import GPPriors

    with pytest.raises(ArgumentError, match=f"`{name}`") as info:
        GPPriors(**kwargs)
    assert info.value.argument == name
    assert GPPriors(nugget=[0.3, 2.0]).nugget == (0.3, 2.0)  # lists (JSON) are taken
