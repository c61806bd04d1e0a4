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

How far the task is travels back too: its progress bars' states go to a small actor (a
relay), which a thread of the run reads about once a second and hands to the run's
progress sink (its `ope_progress.json`), so the rollouts bar and `torchrl-aops status` show
the task's share done and its time left as they do a local child's.
"""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ._connect import DEFAULT_CONNECT_TIMEOUT, _ray, connect

__all__ = ["RayEstimates"]


RELAY_EVERY = 1.0  # seconds between the task's progress reports, and the run's reads of them


class _Relay:
    """The latest progress state of a task (a Ray actor: the task puts, the run gets)."""

    def __init__(self) -> None:
        self.state: dict[str, Any] | None = None

    def put(self, state: dict[str, Any]) -> None:
        self.state = state

    def get(self) -> dict[str, Any] | None:
        return self.state


def _relayed(relay: Any) -> Callable[[dict[str, Any]], None]:
    """A progress sink sending a bar's state to `relay` at most every `RELAY_EVERY`
    seconds (and at each bar's end), without waiting for it."""
    from torchrl_aops._progress import throttled

    return throttled(lambda state: relay.put.remote(dict(state)), RELAY_EVERY)


def estimate_in_scratch(
    payload: bytes, caches: dict[str, bytes], relay: Any = None
) -> dict[str, bytes]:
    """The task's body: the caches `caches` in a scratch run directory, the payload's
    estimates written there, and the caches sent back, by file name; the progress bars'
    states go to `relay` (a :class:`_Relay` actor) when there is one."""
    from torchrl_aops._progress import set_progress_sink
    from torchrl_aops.workflow.run.remote import cache_files, estimate_payload

    if relay is not None:
        set_progress_sink(_relayed(relay))
    with tempfile.TemporaryDirectory(prefix="aops-ope-") as tmp:
        scratch = Path(tmp)
        for name, content in caches.items():
            if name in cache_files():
                (scratch / name).write_bytes(content)
        estimate_payload(payload, str(scratch))
        return {n: (scratch / n).read_bytes() for n in cache_files() if (scratch / n).is_file()}


class RayEstimates:
    """One Ray task estimating a run's candidates; :meth:`done`, :meth:`result`, :meth:`cancel`.

    Args:
        payload: the run's pickled inputs (the background's payload).
        caches: the run directory's cache files, by name.

    Keyword Args:
        progress: called with each progress state the task reports (in a thread of this
            process, about once a second; `None`: not relayed).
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
        progress: Callable[[dict[str, Any]], None] | None = None,
        address: str | None = None,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
        num_cpus: float = 1,
        **_episodes: Any,
    ) -> None:
        ray = _ray()
        if not ray.is_initialized():
            connect(ray, address, timeout=connect_timeout, log_to_driver=False)
        task = ray.remote(num_cpus=num_cpus, max_retries=0)(estimate_in_scratch)
        self._relay: Any = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        if progress is None:
            self._ref = task.remote(payload, caches)
            return
        self._relay = ray.remote(num_cpus=0)(_Relay).remote()
        self._ref = task.remote(payload, caches, self._relay)
        self._reader = threading.Thread(
            target=self._read, args=(progress,), name="aops-ope-relay", daemon=True
        )
        self._reader.start()

    def _read(self, progress: Callable[[dict[str, Any]], None]) -> None:
        """Hand the relay's newest state to `progress` until the task ends."""
        ray, last = _ray(), None
        while not self._stop.wait(RELAY_EVERY):
            try:
                state = ray.get(self._relay.get.remote(), timeout=10)
            except Exception:  # noqa: BLE001 - the cluster is gone: the task's end says why
                return
            if state is not None and state != last:
                last = state
                progress(state)
            if self.done():
                return

    def done(self) -> bool:
        """Whether the task has ended (:meth:`result` says how)."""
        ready, _ = _ray().wait([self._ref], timeout=0)
        return bool(ready)

    def result(self) -> dict[str, bytes]:
        """The caches the task wrote, waiting for it (its error, if it failed)."""
        try:
            return _ray().get(self._ref)
        finally:
            self._end_relay()

    def cancel(self) -> None:
        """Stop the task if it still runs (a run that ends without its estimates)."""
        try:
            _ray().cancel(self._ref, force=True)
        except Exception:  # noqa: BLE001 - finished, or the cluster is gone: nothing to stop
            pass
        self._end_relay()

    def _end_relay(self) -> None:
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=15)
            self._reader = None
        if self._relay is not None:
            try:
                _ray().kill(self._relay)
            except Exception:  # noqa: BLE001 - the cluster is gone: so is the actor
                pass
            self._relay = None
