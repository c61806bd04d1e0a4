"""Tests for torchrl_aops.integrations.ray.fqe: sharded FQE equals one fit of every policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl_aops.integrations.ray.fqe import fit_fqe_sharded, shard_slices

from torchrl_aops.offline.fqe import FQE

torch.set_num_threads(1)
pytestmark = pytest.mark.serial  # a Ray cluster of its own
KW = dict(num_steps=120, hidden_sizes=(16, 16), num_bootstrap=2, progress=False, eval_every=40)
KW.update(min_steps=40, seed=5, critics_per_block=3)


def policy(kappa):
    """a = clamp(-kappa * s), built from torch modules only (Ray workers unpickle it)."""
    linear = nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        linear.weight.fill_(-kappa)
    net = nn.Sequential(linear, nn.Hardtanh(-1.3, 1.3))
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def data(n=600, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = (torch.rand(n, 1, generator=g) * 2 - 1) * 1.3
    a = (torch.rand(n, 1, generator=g) * 2 - 1) * 1.3
    s2 = 0.9 * s + 0.5 * a + 0.1 * torch.randn(n, 1, generator=g)
    zeros = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": s,
            "action": a,
            ("next", "observation"): s2,
            ("next", "reward"): -(s**2 + 0.5 * a**2),
            ("next", "terminated"): zeros,
            ("next", "done"): zeros,
        },
        [n],
    )


KAPPAS = [0.1, 0.3, 0.5, 0.7, 0.9]
S0 = torch.linspace(-1, 1, 11).unsqueeze(-1)


@pytest.fixture(scope="module")
def whole():
    return FQE([policy(k) for k in KAPPAS], gamma=0.8, **KW).fit(data(), initial_states=S0)


def close(a, b):
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_value_does_not_depend_on_position_or_company(whole):
    order = [3, 0, 4, 1, 2]
    shuffled = FQE([policy(KAPPAS[i]) for i in order], gamma=0.8, **KW).fit(
        data(), initial_states=S0
    )
    close(shuffled.member_values, whole.member_values[order])
    assert shuffled.num_steps.tolist() == whole.num_steps[order].tolist()
    alone = FQE([policy(KAPPAS[2])], gamma=0.8, **KW).fit(data(), initial_states=S0)
    close(alone.member_values[0], whole.member_values[2])


def test_local_shards_equal_one_fit(whole):
    fqe = FQE([policy(k) for k in KAPPAS], gamma=0.8, **KW)
    res = fit_fqe_sharded(
        fqe, data(), shard_size=2, backend="local", initial_states=S0, torch_threads=None
    )
    close(res.member_values, whole.member_values)
    close(res.value, whole.value)
    assert res.num_steps.tolist() == whole.num_steps.tolist()
    assert res.critic.shape == whole.critic.shape and len(res.messages) == len(KAPPAS)
    assert len(fqe.policies) == len(KAPPAS)  # the caller's FQE is untouched
    with pytest.raises(ValueError, match="Expected exactly one of `shards` and `shard_size`"):
        fit_fqe_sharded(fqe, data(), backend="local")
    with pytest.raises(ValueError, match="Expected `backend` to be 'ray' or 'local'"):
        fit_fqe_sharded(fqe, data(), shards=2, backend="dask")
    assert shard_slices(1000, shards=3) == [slice(0, 333), slice(333, 667), slice(667, 1000)]


def test_ray_shards_equal_local_shards_and_one_fit(whole):
    ray = pytest.importorskip("ray", reason="the `ray` extra is not installed")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        fqe = FQE([policy(k) for k in KAPPAS], gamma=0.8, **KW)
        remote = fit_fqe_sharded(fqe, data(), shards=2, backend="ray", initial_states=S0)
        local = fit_fqe_sharded(fqe, data(), shards=2, backend="local", initial_states=S0)
    finally:
        if started:
            ray.shutdown()
    assert torch.equal(remote.member_values, local.member_values)  # the same computation
    close(remote.member_values, whole.member_values)
    assert remote.num_steps.tolist() == whole.num_steps.tolist()
