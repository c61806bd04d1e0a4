"""The output directory of a selection run, and the one object that knows its layout.

A run's directory holds the state (:data:`STATE_FILE`, a
:class:`~torchrl_aops.workflow.state.store.SelectionStore`), the selector snapshot
(:data:`SNAPSHOT_FILE`), the offline caches (:data:`FQE_FILE`, :data:`MODEL_FILE`,
:data:`MODEL_ENSEMBLE_FILE`, :data:`FINGERPRINT_FILE`), the report (:data:`REPORT_FILE`,
`report.png`) and, by default, the logs of a `--logger` (:data:`LOG_DIR`).
:class:`RunDir` owns all of it: the path is expanded and made absolute once, in its
constructor; the run, the operator verbs, the report and the CLI ask it for
file paths, the store (with the lock and its wait), the selector and a candidate's
checkpoint path, and nobody else joins paths inside the directory.

Examples:
    >>> import tempfile, torch
    >>> run = RunDir(tempfile.mkdtemp())
    >>> run.has_state()
    False
    >>> with run.open_store() as store:
    ...     _ = store.add_candidates([{"id": "a", "ope": 1.0, "path": "a.pt"}, {"id": "b"}])
    ...     store.set_distances(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    ...     store.update_config(checkpoint_dir="/ckpts", seed=0)
    ...     run.checkpoint_path(store, store.candidates[0])
    '/ckpts/a.pt'
    >>> run.load_run().selector.names
    ['a', 'b']
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ArgumentError, ArgumentTypeError
from .state.store import LEGACY_STATE_FILE, STATE_FILE, SelectionStore, StateLockedError

if TYPE_CHECKING:
    from ..selection.selector import ActivePolicySelector

# The selector (torch, GPyTorch) is imported by the methods that build one, so that the
# operator verbs that only touch the log (`observe`, `retract`, `release`) start without it.

__all__ = [
    "FINGERPRINT_FILE",
    "FQE_FILE",
    "LEGACY_STATE_FILE",
    "LOG_DIR",
    "MODEL_ENSEMBLE_FILE",
    "MODEL_FILE",
    "REPORT_FILE",
    "SNAPSHOT_FILE",
    "STATE_FILE",
    "LoadedRun",
    "RunDir",
    "load_run",
]

SNAPSHOT_FILE = "selector.pt"
FQE_FILE = "fqe.json"
MODEL_FILE = "model_based.json"
MODEL_ENSEMBLE_FILE = "model_ensemble.pt"  # the trained ensemble: later candidates reuse it
FINGERPRINT_FILE = "fingerprints.pt"
OPE_PROGRESS_FILE = "ope_progress.json"  # how far the background estimates are (JSON)
REPORT_FILE = "report.json"
REPORT_PLOT_FILE = "report.png"
LOG_DIR = "logs"  # a logger's files when the run names no other directory


@dataclass
class LoadedRun:
    """A finished or interrupted run read back from its output directory (:func:`load_run`).

    Attributes:
        selector: the selector (last snapshot plus the returns recorded after it).
        candidates: the store's candidate records (`id`, `path`, `ope`, ...), in selector order.
        config: the run's recorded settings (`checkpoint_dir`, `gamma`, `seed`, `budget`, ...).
        trace: the posterior after each return `select` recorded (the store's trace; a
            retracted return's entry is marked `"retracted": True`).
        retractions: how many returns were retracted.
    """

    selector: ActivePolicySelector
    candidates: list[dict[str, Any]]
    config: dict[str, Any]
    trace: list[dict[str, Any]] = field(default_factory=list)
    retractions: int = 0

    def recommended_path(self, index: int | None = None) -> str:
        """The recommended checkpoint's absolute path (its id when the run recorded no path).

        Args:
            index: the candidate a deploy rule picked; `None`: the posterior mean's arg-max.
        """
        rec = self.candidates[self.selector.recommend() if index is None else index]
        return checkpoint_path(self.config, rec) or str(rec["id"])


def checkpoint_path(config: Mapping[str, Any], record: Mapping[str, Any]) -> str | None:
    """A candidate record's checkpoint as an absolute path (`None` when it has none)."""
    rel = record.get("path")
    if rel is None:
        return None
    root = config.get("checkpoint_dir")
    return str(Path(root) / rel) if root else str(rel)


class RunDir:
    """The output directory of one selection run.

    Args:
        path: the directory (`~` is expanded and the path made absolute here, once).
    """

    path: Path  # absolute

    def __init__(self, path: str | os.PathLike | RunDir) -> None:
        if isinstance(path, RunDir):
            path = path.path
        if not isinstance(path, (str, os.PathLike)):
            raise ArgumentTypeError(
                f"Expected the output directory to be a path, got {type(path).__name__}."
            )
        self.path = Path(path).expanduser().absolute()

    def __fspath__(self) -> str:
        return str(self.path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RunDir) and other.path == self.path

    def __hash__(self) -> int:
        return hash(self.path)

    # ------------------------------------------------------------------ files

    @property
    def state_file(self) -> Path:
        """The run's state database."""
        return self.path / STATE_FILE

    @property
    def legacy_state_file(self) -> Path:
        """The JSON state of torchrl_aops 0.1 (migrated when the store is opened)."""
        return self.path / LEGACY_STATE_FILE

    @property
    def snapshot_file(self) -> Path:
        """The selector snapshot written after every return."""
        return self.path / SNAPSHOT_FILE

    @property
    def fqe_file(self) -> Path:
        """The FQE cache."""
        return self.path / FQE_FILE

    @property
    def model_file(self) -> Path:
        """The model-based estimate's cache."""
        return self.path / MODEL_FILE

    @property
    def model_ensemble_file(self) -> Path:
        """The model-based estimate's trained ensemble (tensors only, read with
        `weights_only=True`): candidates added later are rolled out in it, not retrained."""
        return self.path / MODEL_ENSEMBLE_FILE

    @property
    def fingerprint_file(self) -> Path:
        """The fingerprint cache."""
        return self.path / FINGERPRINT_FILE

    @property
    def ope_progress_file(self) -> Path:
        """How far the off-policy estimates training in the background are (JSON, written
        by their process about once a second; removed when they join)."""
        return self.path / OPE_PROGRESS_FILE

    @property
    def report_file(self) -> Path:
        """`report.json`."""
        return self.path / REPORT_FILE

    @property
    def report_plot_file(self) -> Path:
        """`report.png`."""
        return self.path / REPORT_PLOT_FILE

    @property
    def log_dir(self) -> Path:
        """Where a logger made by kind writes when the run names no directory."""
        return self.path / LOG_DIR

    def has_state(self) -> bool:
        """Whether the directory holds a run's state (either format)."""
        return self.state_file.is_file() or self.legacy_state_file.is_file()

    def holds_legacy_state_only(self) -> bool:
        """Whether the directory holds a 0.1 state that has not been migrated yet."""
        return self.legacy_state_file.is_file() and not self.state_file.is_file()

    def require_state(self, hint: str = "run `select` first") -> None:
        """Raise `ValueError` unless the directory holds a run's state."""
        if not self.has_state():
            raise ArgumentError(f"Expected a selection state at {str(self.state_file)!r}; {hint}.")

    def check_writable(self) -> bool:
        """Create the directory if needed and check it can be written, before any work.

        Returns:
            Whether the directory was created by this call.

        Raises:
            ValueError: the path or one of its parents is a file, or it cannot be written.
        """
        for parent in (self.path, *self.path.parents):
            if parent.exists():
                if not parent.is_dir():
                    raise ArgumentError(
                        f"Expected `out_dir` {str(self.path)!r} to be a directory, but "
                        f"{str(parent)!r} is a file."
                    )
                break
        created = not self.path.exists()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            probe = tempfile.NamedTemporaryFile(dir=self.path, prefix=".write-test-", delete=True)
            probe.close()
        except OSError as err:
            raise ArgumentError(
                f"Expected `out_dir` {str(self.path)!r} to be a writable directory; "
                f"{type(err).__name__}: {err.strerror or err}."
            ) from err
        return created

    def remove_if_empty(self) -> None:
        """Remove the directory if it is empty (a refused call leaves nothing behind)."""
        if self.path.is_dir() and not any(self.path.iterdir()):
            self.path.rmdir()

    # ------------------------------------------------------------- the state

    def open_store(self, *, timeout: float = 0.0) -> SelectionStore:
        """The run's store, taking its lock (waiting up to `timeout` seconds for another holder).

        A 0.1 `state.json` is migrated the first time.

        Raises:
            StateLockedError: the lock stayed held for `timeout` seconds.
        """
        deadline = time.monotonic() + float(timeout)
        delay = 0.01
        while True:
            try:
                return SelectionStore(self.state_file, migrate_from=self.legacy_state_file)
            except StateLockedError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, 0.2)

    def selector(self, store: SelectionStore, *, hint: str = "run `select` first") -> Any:
        """The run's selector: the last snapshot, brought up to date with the log.

        Raises:
            ValueError: the state has no distances yet (it was never prepared).
        """
        if store.distances is None:
            raise ArgumentError(
                f"The selection state in {str(self.path)!r} has no distances yet; {hint}."
            )
        from .run._restore import open_selector
        from .settings import recorded_selector

        config = store.config
        selector = recorded_selector(config.get("selector_kwargs"), config.get("seed", 0))
        return open_selector(self.snapshot_file, store, selector)

    def save_snapshot(self, store: SelectionStore, selector: ActivePolicySelector) -> None:
        """Write the selector's snapshot beside the log it reflects."""
        from .state._snapshot import save_snapshot

        save_snapshot(self.snapshot_file, store, selector)

    def checkpoint_path(self, store: SelectionStore, record: Mapping[str, Any]) -> str | None:
        """A candidate record's checkpoint as an absolute path (`None` when it has none)."""
        return checkpoint_path(store.config, record)

    def candidate_id(self, store: SelectionStore, name: str) -> str:
        """The id of a candidate named by its id or its checkpoint path (relative or absolute).

        A name that matches nothing (or several) is returned as it came, for the caller's
        "unknown candidate" error.
        """
        records = store.candidates
        if any(r["id"] == name for r in records):
            return name
        wanted = name.rstrip("/")
        matches = {
            r["id"]
            for r in records
            if r.get("path") is not None
            and wanted in (str(r["path"]).rstrip("/"), self.checkpoint_path(store, r))
        }
        return matches.pop() if len(matches) == 1 else name

    def load_run(self) -> LoadedRun:
        """Read back the run recorded here.

        Raises:
            ValueError: the directory holds no selection state, or one without distances yet.
        """
        self.require_state()
        if self.state_file.is_file():
            # Read without the lock: a `select` still running holds it (report reads a
            # run finished or not).
            return self._loaded(SelectionStore.read_only(self.state_file))
        with self.open_store() as store:  # a state of 0.1: migrated first
            return self._loaded(store)

    def _loaded(self, store: SelectionStore) -> LoadedRun:
        return LoadedRun(
            selector=self.selector(store),
            candidates=list(store.candidates),
            config=store.config,
            trace=list(store.trace),
            retractions=len(store.retractions),
        )


def load_run(out_dir: str | os.PathLike | RunDir) -> LoadedRun:
    """Read back the run recorded in `out_dir` (:meth:`RunDir.load_run`).

    Raises:
        ValueError: `out_dir` holds no selection state, or one without distances yet.
    """
    return RunDir(out_dir).load_run()
