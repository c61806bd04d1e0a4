"""Ray: rollouts on actors refilled as they finish, FQE of many candidates in shards.

Behind the `ray` extra (`pip install torchrl_aops[ray]`). Start a cluster
with `ray start --head` on one machine (and `ray start --address HEAD:6379`
on the others), then run `torchrl-aops select ... --backend ray --address auto
--workers N`; see docs/scale.md.

- :class:`RayRolloutBackend`: `RolloutRunner(env, backend="ray", ...)`.
- :func:`fit_fqe_sharded`: FQE of K policies, shards of them on Ray workers.
"""

from __future__ import annotations

from .fqe import fit_fqe_sharded as fit_fqe_sharded
from .fqe import shard_slices as shard_slices
from .rollouts import RayRolloutBackend as RayRolloutBackend

__all__ = ["RayRolloutBackend", "fit_fqe_sharded", "shard_slices"]
