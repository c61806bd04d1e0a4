"""The torch replay of the authors' released A-OPS recipe (benchmarks/reference_aops.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, load_benchmark


@pytest.fixture(scope="module")
def ref():
    return load_benchmark("reference_aops")


def _problem(ref, seed, b=3, k=5, returns=4):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(b, k, 2, generator=g, dtype=torch.float64)
    d = torch.cdist(pts, pts)
    ope = torch.randn(b, k, generator=g, dtype=torch.float64) * 5 + 20
    gp = ref.ReleasedGP(d, ope)
    obs = [[(i, float(ope[e, i])) for i in range(k)] for e in range(b)]
    for _ in range(returns):
        arm = torch.randint(0, k, (b,), generator=g)
        val = torch.randn(b, generator=g, dtype=torch.float64) * 3 + 18
        gp.add(arm, val)
        for e in range(b):
            obs[e].append((int(arm[e]), float(val[e])))
    theta = {
        key: v + 0.5 * torch.randn(v.shape, generator=g, dtype=torch.float64)
        for key, v in gp.theta.items()
    }
    return gp, d, theta, obs


def _dense(d, theta, obs, e):
    """Every OPE value and return as its own row of one dense GP (experiment `e`)."""
    var, ls, bias = (theta[k][e].exp().item() for k in ("log_var", "log_len", "log_bias"))
    noise, c = theta["log_noise"][e].exp().item(), theta["offset"][e].item()
    kern = var * np.exp(-d[e].numpy() / ls) + bias
    idx = np.array([i for i, _ in obs[e]])
    y = np.array([v for _, v in obs[e]]) - c
    cov = kern[np.ix_(idx, idx)] + noise * np.eye(len(idx))
    sign, logdet = np.linalg.slogdet(cov)
    loglik = -0.5 * (y @ np.linalg.solve(cov, y) + logdet + len(y) * math.log(2 * math.pi))
    cross = kern[:, idx]
    mean = c + cross @ np.linalg.solve(cov, y)
    std = np.sqrt(np.diag(kern - cross @ np.linalg.solve(cov, cross.T)))
    return loglik, mean, std


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_marginal_and_posterior_equal_a_dense_gp_of_every_observation(ref, seed):
    gp, d, theta, obs = _problem(ref, seed)
    gp.theta = theta
    value = gp.log_marginal(theta)
    gp.stale = False  # keep these hyper-parameters
    mean, std = gp.posterior()
    for e in range(len(obs)):
        loglik, m, s = _dense(d, theta, obs, e)
        assert value[e].item() == pytest.approx(loglik, rel=1e-10)
        np.testing.assert_allclose(mean[e].numpy(), m, rtol=1e-9)
        np.testing.assert_allclose(std[e].numpy(), s, rtol=1e-7)


@pytest.mark.parametrize("seed", [0, 1])
def test_analytic_gradient_equals_autograd(ref, seed):
    gp, _, theta, _ = _problem(ref, seed)
    leaf = {k: v.clone().requires_grad_(True) for k, v in theta.items()}
    gp.log_marginal(leaf).sum().backward()
    value, grad = gp.value_and_grad(theta)
    torch.testing.assert_close(value, gp.log_marginal(theta), rtol=1e-12, atol=1e-10)
    for key, g in grad.items():
        torch.testing.assert_close(g, leaf[key].grad, rtol=1e-9, atol=1e-12, msg=key)


def test_adam_refit_climbs_the_marginal_likelihood_and_only_when_something_is_new(ref):
    gp, *_ = _problem(ref, 3)
    gp.adam_steps = 50
    before = gp.log_marginal(gp.theta).clone()
    gp.refit()
    after = gp.log_marginal(gp.theta)
    assert bool((after > before).all())
    frozen = {k: v.clone() for k, v in gp.theta.items()}
    gp.posterior()  # nothing new: no Adam step
    for key in frozen:
        assert torch.equal(frozen[key], gp.theta[key])
    assert gp.t == 50


def test_tiny_run_on_the_released_data(ref, paper_data, tmp_path):
    summary = ref.main(
        ["--data", str(SHARED_DATA), "--experiments", "2", "--steps", "3", "--adam-steps", "5",
         "--out", str(tmp_path)]
    )  # fmt: skip
    saved = json.loads((tmp_path / "reference_aops_K50_s805_n2.json").read_text())
    true = paper_data["returns"].mean(1)
    gap = float(true.max() - true.min())
    assert set(saved["regret"]) == set(summary) == {"A-OPS (GP+UCB+OPE)", "GP+Uniform+OPE"}
    for s in saved["regret"].values():
        curves = np.asarray(s["curves"])
        assert curves.shape == (2, 3)
        assert (curves >= 0).all() and (curves <= gap).all()
        np.testing.assert_allclose(curves.mean(0), s["mean"], atol=1e-3)


def test_unknown_methods_and_acquisitions_name_the_argument(ref, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        ref.main(["--methods", "thompson", "--experiments", "1", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "--methods" in capsys.readouterr().err
    with pytest.raises(ValueError, match="acquisition"):
        ref.run_released(
            np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros((1, 2, 3)),
            np.zeros((1, 2, 3), dtype=int), np.zeros((1, 2)), 1, acquisition="ei",
        )  # fmt: skip
