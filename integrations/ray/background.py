"""The off-policy estimates of a `select --backend ray` run, trained as one Ray task.

With `--backend ray` and `--ope-wait` above 0, the run's background estimates
(`torchrl_aops.workflow.run.remote` says what such a place is given) go to the cluster
the episodes go to (`--address`), as one task: it is sent the pickled inputs (the
policies, the offline data, the estimators' settings) and the run directory's caches,
estimates in a scratch directory of its worker exactly as a local child would, and sends
the caches back (FQE's and the model's JSON, the model's ensemble as tensors), which the
run writes into its directory and reads as it reads any cache. Registered under
`torchrl_aops.estimate_backends` as `ray`; the run finds it by name, so nothing in the
workflow wing imports Ray.

A task that fails (a worker that cannot import the policies' classes, a lost node) is
followed by the same work in the run's own process, with a warning naming the reason.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from ._connect import DEFAULT_CONNECT_TIMEOUT, _ray, connect

__all__ = ["RayEstimates"]


def estimate_in_scratch(payload: bytes, caches: dict[str, bytes]) -> dict[str, bytes]:
    """The task's body: the caches `caches` in a scratch run directory, the payload's
    estimates written there, and the caches sent back, by file name."""
    from torchrl_aops.workflow.run.remote import CACHE_FILES, estimate_payload

    with tempfile.TemporaryDirectory(prefix="aops-ope-") as tmp:
        scratch = Path(tmp)
        for name, content in caches.items():
            if name in CACHE_FILES:
                (scratch / name).write_bytes(content)
        estimate_payload(payload, str(scratch))
        return {n: (scratch / n).read_bytes() for n in CACHE_FILES if (scratch / n).is_file()}


class RayEstimates:
    """One Ray task estimating a run's candidates; :meth:`done`, :meth:`result`, :meth:`cancel`.

    Args:
        payload: the run's pickled inputs (the background's payload).
        caches: the run directory's cache files, by name.

    Keyword Args:
        address: the cluster (as `select --address`): `None` starts a local Ray when none
            is running in this process.
        connect_timeout: seconds to wait for the cluster at `address`.
        num_cpus: CPUs the task reserves.
        **_episodes: the episodes' options of `--backend ray` (`episode_timeout`, ...),
            not the task's.
    """

    def __init__(
        self,
        payload: bytes,
        caches: dict[str, bytes],
        *,
        address: str | None = None,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
        num_cpus: float = 1,
        **_episodes: Any,
    ) -> None:
        ray = _ray()
        if not ray.is_initialized():
            connect(ray, address, timeout=connect_timeout, log_to_driver=False)
        task = ray.remote(num_cpus=num_cpus, max_retries=0)(estimate_in_scratch)
        self._ref = task.remote(payload, caches)

    def done(self) -> bool:
        """Whether the task has ended (:meth:`result` says how)."""
        ready, _ = _ray().wait([self._ref], timeout=0)
        return bool(ready)

    def result(self) -> dict[str, bytes]:
        """The caches the task wrote, waiting for it (its error, if it failed)."""
        return _ray().get(self._ref)

    def cancel(self) -> None:
        """Stop the task if it still runs (a run that ends without its estimates)."""
        try:
            _ray().cancel(self._ref, force=True)
        except Exception:  # noqa: BLE001 - finished, or the cluster is gone: nothing to stop
            pass
