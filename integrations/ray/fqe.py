"""FQE of many candidates in shards: on Ray workers, or one shard at a time here.

:func:`fit_fqe_sharded` splits the policies of an
:class:`~torchrl_aops.offline.fqe.FQE` into contiguous shards and runs the
existing batched fit on each, then concatenates the results in policy order.
FQE's random streams (split, minibatches, bootstrap weights, initial critic
weights) depend on its `seed` and never on `K` or on a policy's position, so
each policy gets the value it gets in one fit of all policies (up to
floating-point summation order in batched matrix products).

Memory: a fit keeps every policy's actions on every next state (`(K, N)`
indices, or `(K, N, action_dim)` floats) and the `K * num_bootstrap`
critics' parameters and optimiser state; activations are bounded by
`critics_per_block`. Sharding bounds the rest: `backend="local"` holds one
shard at a time (`benchmarks/fqe_memory.py`), `backend="ray"` one shard per
worker.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase

from torchrl_aops.errors import ArgumentError
from torchrl_aops.offline.fqe import FQE, FQEResult

__all__ = ["fit_fqe_sharded", "shard_slices"]


def shard_slices(
    k: int, *, shards: int | None = None, shard_size: int | None = None
) -> list[slice]:
    """Contiguous slices of `range(k)`: `shards` of near-equal size, or of `shard_size` each.

    Examples:
        >>> shard_slices(5, shards=2)
        [slice(0, 2, None), slice(2, 5, None)]
        >>> shard_slices(5, shard_size=2)
        [slice(0, 2, None), slice(2, 4, None), slice(4, 5, None)]
    """
    if (shards is None) == (shard_size is None):
        raise ArgumentError(
            f"Expected exactly one of `shards` and `shard_size`, got shards={shards!r}, "
            f"shard_size={shard_size!r}."
        )
    if shards is not None:
        if isinstance(shards, bool) or not isinstance(shards, int) or shards < 1:
            raise ArgumentError(f"Expected `shards` to be a positive int, got {shards!r}.")
        n = min(shards, k)
        bounds = [round(i * k / n) for i in range(n + 1)]
        return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
        raise ArgumentError(f"Expected `shard_size` to be a positive int, got {shard_size!r}.")
    return [slice(a, min(a + shard_size, k)) for a in range(0, k, shard_size)]


def _shard(fqe: FQE, sl: slice) -> FQE:
    part = copy.copy(fqe)
    part.policies = list(fqe.policies[sl])
    stochastic = fqe.config.stochastic
    part.config = fqe.config.replace(
        stochastic=stochastic if isinstance(stochastic, bool) else stochastic[sl], progress=False
    )
    return part


def _fit(fqe: FQE, data: TensorDictBase, initial_states: Any, torch_threads: int | None):
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    return fqe.fit(data, initial_states=initial_states)


def _merge(results: Sequence[FQEResult]) -> FQEResult:
    norm = results[0].normalization
    for r in results[1:]:
        if not all(torch.equal(norm[k], r.normalization[k]) for k in norm.keys()):
            raise RuntimeError("Expected every shard to normalise the data the same way; got two.")
    return FQEResult(
        value=torch.cat([r.value for r in results]),
        stderr=torch.cat([r.stderr for r in results]),
        diverged=torch.cat([r.diverged for r in results]),
        messages=[m for r in results for m in r.messages],
        member_values=torch.cat([r.member_values for r in results]),
        num_steps=torch.cat([r.num_steps for r in results]),
        td_error=torch.cat([r.td_error for r in results]),
        # torch.cat takes TensorDicts (`__torch_function__`); its stubs name tensors only.
        critic=torch.cat([r.critic for r in results], 0),  # type: ignore[arg-type]
        normalization=norm,
    )


def fit_fqe_sharded(
    fqe: FQE,
    data: Any,
    *,
    shards: int | None = None,
    shard_size: int | None = None,
    backend: Literal["ray", "local"] = "ray",
    initial_states: TensorDictBase | torch.Tensor | None = None,
    num_cpus: float = 1,
    torch_threads: int | None = 1,
) -> FQEResult:
    """`fqe.fit(data)` with the policies split in shards, each the usual batched fit.

    Args:
        fqe: the configured FQE of all `K` policies (it is not modified).
        data: a TorchRL `ReplayBuffer` (read once, with its transforms) or a
            TensorDict of transitions.

    Keyword Args:
        shards: number of shards (near-equal, contiguous); or
        shard_size: policies per shard.
        backend: `"ray"`: one Ray task per shard (`ray.init` must have been
            called, or is called with defaults), the transitions put in the
            object store once; `"local"`: the shards one after the other in
            this process, so that only one shard's actions and critics are in
            memory at a time.
        initial_states: as in :meth:`FQE.fit`.
        num_cpus: CPUs Ray reserves per shard.
        torch_threads: `torch.set_num_threads` for each shard's fit (`None`:
            leave it; with `backend="local"` this process's setting is changed).

    Returns:
        One :class:`FQEResult` over the `K` policies, in `fqe.policies` order.

    Raises:
        ValueError: bad shard arguments or an empty policy list.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> n = 200
        >>> s = torch.rand(n, 1)
        >>> data = TensorDict({"observation": s, "action": s.clone(),
        ...     ("next", "observation"): s, ("next", "reward"): -s,
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ...     ("next", "done"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        >>> policies = [TensorDictModule(torch.nn.Linear(1, 1), ["observation"], ["action"])
        ...             for _ in range(3)]
        >>> fqe = FQE(policies, gamma=0.5, num_steps=20, hidden_sizes=(8,), num_bootstrap=2,
        ...           progress=False)
        >>> res = fit_fqe_sharded(fqe, data, shards=2, backend="local",
        ...                       initial_states=s[:10], torch_threads=None)
        >>> res.value.shape, res.member_values.shape
        (torch.Size([3]), torch.Size([3, 2]))
    """
    from torchrl.data import ReplayBuffer

    k = len(fqe.policies)
    if k == 0:
        raise ArgumentError("Expected at least one policy in `fqe.policies`, got an empty list.")
    slices = shard_slices(k, shards=shards, shard_size=shard_size)
    if backend not in ("ray", "local"):
        raise ArgumentError(f"Expected `backend` to be 'ray' or 'local', got {backend!r}.")
    td = data[:] if isinstance(data, ReplayBuffer) else data
    parts = [_shard(fqe, sl) for sl in slices]
    if backend == "local":
        return _merge([_fit(p, td, initial_states, torch_threads) for p in parts])
    from ._connect import _ray

    ray = _ray()
    if not ray.is_initialized():
        ray.init(log_to_driver=False)
    fit = ray.remote(num_cpus=num_cpus)(_fit)
    data_ref = ray.put(td)
    init_ref = ray.put(initial_states)
    return _merge(ray.get([fit.remote(p, data_ref, init_ref, torch_threads) for p in parts]))
