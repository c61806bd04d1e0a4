"""Candidate policies discovered in a directory of TorchRL checkpoints.

A-OPS chooses among the checkpoints a training run left behind. This module
finds them where TorchRL writes them and loads only the policy weights:

- `torchrl.checkpoint` directories and archives (`Checkpoint.save`,
  `CheckpointRotation`: `checkpoint-<step>/manifest.json` + components);
  only the `policy` component is read;
- legacy trainer files (`Trainer(save_trainer_file=...)` with the `torch`
  backend): a `torch.save` dict whose `loss_module` entry holds the actor
  weights under a prefix such as `actor_network_params.`;
- plain policy `state_dict` files (`*.pt`, `*.pth`).

Each candidate has a stable identity, `"<relative path>@<step>:<hash>"`, where
the hash is a SHA-256 of the policy weights as loaded, so a re-scan adds only
new checkpoints, a checkpoint that rotation deleted is kept in the history
as `"missing"`, and a file overwritten with new weights becomes a new
candidate. Files that cannot be read or do not fit the policy are skipped with
a :class:`CheckpointSkippedWarning` naming the file and the reason.
"""

from __future__ import annotations

import fnmatch
import os
import re
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from ..errors import (
    ArgumentError,
    ArgumentTypeError,
    MissingFileError,
    NotFoundError,
    OutOfRangeError,
)
from ..offline.weights import policy_weights_hash
from ._checkpoint_files import CandidateKind, CheckpointReader, _Skip
from .factories import resolve_factory, user_function

__all__ = [
    "Candidate",
    "CandidateSet",
    "CheckpointSkippedWarning",
    "ScanResult",
    "SkippedCheckpoint",
    "policy_weights_hash",
    "resolve_factory",
]

CandidateStatus = Literal["present", "missing"]

_HASH_CHARS = 12
# Keys under which a legacy trainer file or a user dict keeps the policy weights.
_TRAILING_STEP = re.compile(r"(\d+)$")


class CheckpointSkippedWarning(UserWarning):
    """A checkpoint was skipped because it is corrupt or does not fit the policy."""


@dataclass(frozen=True)
class Candidate:
    """One candidate policy: where its weights live and what they are.

    Attributes:
        id: stable identity `"<path>@<step>:<hash>"` (`"<path>:<hash>"` when
            the step is unknown).
        path: checkpoint path relative to the scanned directory, POSIX style.
        step: training step (frames) of the checkpoint, or `None` if unknown.
        weights_hash: SHA-256 hex digest of the policy weights, see
            :func:`policy_weights_hash`.
        kind: `"torchrl"` (`torchrl.checkpoint`), `"trainer"` (legacy trainer
            file) or `"state_dict"` (plain policy state dict).
        status: `"present"`, or `"missing"` once the checkpoint is gone from
            disk (for instance deleted by `CheckpointRotation`).
        source_key: where the weights sit inside the file: the component name
            for `"torchrl"`, the key prefix for `"trainer"`, the dict key or
            `""` for `"state_dict"`.
    """

    id: str
    path: str
    step: int | None
    weights_hash: str
    kind: CandidateKind
    status: CandidateStatus = "present"
    source_key: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record of this candidate."""
        return asdict(self)

    @classmethod
    def from_dict(cls, record: Mapping[str, Any]) -> Candidate:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: record[k] for k in cls.__dataclass_fields__ if k in record})


@dataclass(frozen=True)
class SkippedCheckpoint:
    """A checkpoint that could not be used, and why."""

    path: str
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass(frozen=True)
class ScanResult:
    """What changed in a :meth:`CandidateSet.scan`.

    Attributes:
        added: candidates seen for the first time, in index order.
        removed: candidates that were present and are now missing.
        restored: candidates that were missing and are back on disk.
        skipped: checkpoints newly found unusable in this scan (a file that
            stays broken is reported once, until it changes).
    """

    added: tuple[Candidate, ...] = ()
    removed: tuple[Candidate, ...] = ()
    restored: tuple[Candidate, ...] = ()
    skipped: tuple[SkippedCheckpoint, ...] = ()

    @property
    def changed(self) -> bool:
        """Whether the set of present candidates changed."""
        return bool(self.added or self.removed or self.restored)


class CandidateSet(CheckpointReader):
    """Candidate policies found in a checkpoint directory, with their history.

    Indices are positions in the history: a new checkpoint gets the next
    index, and a missing one keeps its index, so they line up with the
    policies of an `ActivePolicySelector` grown by `add_policy`.

    Args:
        directory: directory to scan (recursively).
        policy_factory: `() -> nn.Module` building a fresh policy with the
            architecture of the checkpoints; called for every load.

    Keyword Args:
        policy_component: name of the policy component in `torchrl.checkpoint`
            manifests.
        patterns: file-name globs of `torch.save` files to consider.
        legacy_prefix: key prefix of the policy weights inside a legacy trainer
            file's `loss_module` state dict; `None` tries
            `actor_network_params.` and a few others, then any prefix that
            covers every key of the policy.
        weights_only: passed to `torch.load` of plain `.pt` files; keep `True`
            unless you trust the files and they hold pickled objects.
        trust_pickles: read files that need unpickling: `torch.load(...,
            weights_only=False)` and TorchRL's own checkpoint loader (which
            unpickles non-tensor leaves). By default a `torchrl.checkpoint`'s
            policy is read as tensors and JSON only (memmaps opened read-only,
            sizes checked against `meta.json`), and a checkpoint that holds a
            pickle is skipped with the file named. See `docs/security.md`.
        follow_symlinks: read checkpoints and files whose real path (through a
            symlink) lies outside `directory`; skipped with the link named otherwise.
        scan: scan once at construction.

    Examples:
        >>> import tempfile, torch
        >>> from torch import nn
        >>> from torchrl.checkpoint import Checkpoint, CheckpointRotation
        >>> make = lambda: nn.Linear(2, 1)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     rotation = CheckpointRotation(d, keep_last=2)
        ...     for step in (10, 20):
        ...         _ = rotation.save(Checkpoint(policy=make()), step=step)
        ...     cands = CandidateSet(d, make)
        ...     [c.step for c in cands]
        [10, 20]
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        policy_factory: Callable[[], nn.Module] | str,
        *,
        policy_component: str = "policy",
        patterns: Sequence[str] = ("*.pt", "*.pth"),
        legacy_prefix: str | None = None,
        weights_only: bool = True,
        trust_pickles: bool = False,
        follow_symlinks: bool = False,
        scan: bool = True,
    ) -> None:
        if isinstance(policy_factory, str):
            policy_factory = user_function(policy_factory, option="--policy-factory")
        if not callable(policy_factory):
            raise ArgumentTypeError(
                "Expected `policy_factory` to be a callable returning a fresh policy "
                f"(or a 'module:function' string), got {type(policy_factory).__name__}."
            )
        if isinstance(patterns, str):
            raise ArgumentTypeError(
                f"Expected `patterns` to be a sequence of globs, got the string {patterns!r}."
            )
        self.directory = Path(directory).expanduser().absolute()
        self.policy_factory = policy_factory
        self.policy_component = policy_component
        self.patterns = tuple(patterns)
        self.legacy_prefix = legacy_prefix
        self.weights_only = weights_only and not trust_pickles
        self.trust_pickles = bool(trust_pickles)
        self.follow_symlinks = bool(follow_symlinks)
        self._candidates: list[Candidate] = []
        self._index: dict[str, int] = {}
        # relative path -> (fingerprint, candidate id or None when skipped)
        self._seen: dict[str, tuple[Any, str | None]] = {}
        self._skipped: dict[str, SkippedCheckpoint] = {}
        if scan:
            self.scan()

    # ------------------------------------------------------------------ access

    @property
    def candidates(self) -> tuple[Candidate, ...]:
        """Every candidate ever seen, present or missing, in index order."""
        return tuple(self._candidates)

    @property
    def present(self) -> tuple[Candidate, ...]:
        """Candidates whose checkpoint is on disk as of the last scan."""
        return tuple(c for c in self._candidates if c.status == "present")

    @property
    def ids(self) -> list[str]:
        """Candidate ids in index order."""
        return [c.id for c in self._candidates]

    @property
    def skipped(self) -> tuple[SkippedCheckpoint, ...]:
        """Checkpoints currently on disk that could not be used."""
        return tuple(self._skipped.values())

    def __len__(self) -> int:
        return len(self._candidates)

    def __iter__(self) -> Iterator[Candidate]:
        return iter(tuple(self._candidates))

    def __getitem__(self, key: int | str) -> Candidate:
        return self._candidates[self.index(key)]

    def __contains__(self, key: object) -> bool:
        return key in self._index

    def index(self, key: int | str | Candidate) -> int:
        """Index of a candidate given its index, id or :class:`Candidate`."""
        if isinstance(key, Candidate):
            key = key.id
        if isinstance(key, bool) or not isinstance(key, (int, str)):
            raise ArgumentTypeError(f"Expected a candidate index or id, got {type(key).__name__}.")
        if isinstance(key, str):
            if key not in self._index:
                raise NotFoundError(
                    f"No candidate with id {key!r}; known ids: "
                    f"{self.ids[:5]}{'...' if len(self) > 5 else ''}."
                )
            return self._index[key]
        if not -len(self) <= key < len(self):
            raise OutOfRangeError(f"Expected a candidate index in [0, {len(self)}), got {key}.")
        return key % len(self)

    # -------------------------------------------------------------------- scan

    def scan(self) -> ScanResult:
        """Look at the directory again and update the candidates.

        Only new or changed checkpoints are loaded; checkpoints already known
        by their fingerprint (manifest id, or file size and mtime) are not.

        Returns:
            A :class:`ScanResult` with the added, removed (now missing),
            restored and newly skipped checkpoints.

        Raises:
            NotADirectoryError: `directory` exists and is not a directory.
        """
        if self.directory.exists() and not self.directory.is_dir():
            raise NotADirectoryError(
                f"Expected `directory` to be a directory, got the file {self.directory}."
            )
        found = dict(self._discover())  # rel path -> (abs path, kind)
        added: list[Candidate] = []
        restored: list[Candidate] = []
        skipped: list[SkippedCheckpoint] = []
        present_ids: set[str] = set()
        for rel, (path, kind) in found.items():
            try:
                fingerprint = self._fingerprint(path, kind)
            except OSError:
                continue  # vanished between listing and reading (rotation)
            previous = self._seen.get(rel)
            if previous is not None and previous[0] == fingerprint:
                if previous[1] is not None:
                    present_ids.add(previous[1])
                continue
            self._skipped.pop(rel, None)
            try:
                candidate = self._inspect(rel, path, kind)
            except _Skip as skip:
                if not path.exists():
                    self._seen.pop(rel, None)
                    continue  # deleted while we read it: not corrupt
                record = SkippedCheckpoint(rel, str(skip))
                self._seen[rel] = (fingerprint, None)
                self._skipped[rel] = record
                skipped.append(record)
                warnings.warn(
                    f"Skipping checkpoint {record}", CheckpointSkippedWarning, stacklevel=2
                )
                continue
            self._seen[rel] = (fingerprint, candidate.id)
            present_ids.add(candidate.id)
            if candidate.id not in self._index:
                self._index[candidate.id] = len(self._candidates)
                self._candidates.append(candidate)
                added.append(candidate)
        for rel in list(self._seen):
            if rel not in found:
                del self._seen[rel]
                self._skipped.pop(rel, None)
        removed: list[Candidate] = []
        for i, cand in enumerate(self._candidates):
            if cand.id in present_ids and cand.status == "missing":
                self._candidates[i] = replace(cand, status="present")
                restored.append(self._candidates[i])
            elif cand.id not in present_ids and cand.status == "present":
                self._candidates[i] = replace(cand, status="missing")
                removed.append(self._candidates[i])
        return ScanResult(tuple(added), tuple(removed), tuple(restored), tuple(skipped))

    def _discover(self) -> Iterator[tuple[str, tuple[Path, CandidateKind | Literal["file"]]]]:
        if not self.directory.is_dir():
            return
        for root, dirnames, filenames in os.walk(self.directory):
            root_path = Path(root)
            # Hidden entries are TorchRL's staging dirs and rotation tombstones.
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            keep = []
            for d in dirnames:
                if (root_path / d / "manifest.json").is_file():
                    yield (
                        (root_path / d).relative_to(self.directory).as_posix(),
                        (root_path / d, "torchrl"),
                    )
                else:
                    keep.append(d)
            dirnames[:] = keep
            for name in sorted(filenames):
                if name.startswith("."):
                    continue
                path = root_path / name
                rel = path.relative_to(self.directory).as_posix()
                if name.endswith(".torchrl"):
                    yield rel, (path, "torchrl")
                elif any(fnmatch.fnmatch(name, p) for p in self.patterns):
                    yield rel, (path, "file")

    @staticmethod
    def _fingerprint(path: Path, kind: str) -> Any:
        if kind == "torchrl" and path.is_dir():
            manifest = path / "manifest.json"
            st = manifest.stat()
            return ("manifest", st.st_size, st.st_mtime_ns, st.st_ino)
        st = path.stat()
        return ("file", st.st_size, st.st_mtime_ns, st.st_ino)

    def _inspect(self, rel: str, path: Path, kind: str) -> Candidate:
        policy, found_kind, source_key, step = self._load_into_fresh(path, kind)
        state = policy.state_dict()
        bad = [
            k
            for k, v in state.items()
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not v.isfinite().all()
        ]
        if bad:
            raise _Skip(
                f"the policy weights hold nan/inf values (in {bad[:3]}); the file is corrupt or "
                "the training diverged"
            )
        digest = policy_weights_hash(state)
        if step is None:
            match = _TRAILING_STEP.search(Path(rel).name.split(".")[0])
            step = int(match.group(1)) if match else None
        tag = digest[:_HASH_CHARS]
        cid = f"{rel}@{step}:{tag}" if step is not None else f"{rel}:{tag}"
        return Candidate(cid, rel, step, digest, found_kind, "present", source_key)

    # -------------------------------------------------------------------- load

    def _fresh_policy(self) -> nn.Module:
        policy = self.policy_factory()
        if not (
            callable(getattr(policy, "state_dict", None))
            and callable(getattr(policy, "load_state_dict", None))
        ):
            raise ArgumentTypeError(
                "Expected `policy_factory` to return a module with `state_dict`/`load_state_dict`, "
                f"got {type(policy).__name__}."
            )
        return policy

    def load(self, key: int | str | Candidate) -> nn.Module:
        """Build a policy with `policy_factory` and load a candidate's weights into it.

        Args:
            key: candidate index, id or :class:`Candidate`.

        Returns:
            The fresh policy with the candidate's weights.

        Raises:
            FileNotFoundError: the checkpoint is missing (deleted by rotation?).
            ValueError: the checkpoint no longer holds the weights it had when
                scanned (hash mismatch), or became unreadable.
        """
        cand = self[self.index(key)]
        path = self.directory / cand.path
        if not path.exists():
            raise MissingFileError(
                f"Checkpoint of candidate {cand.id!r} is missing at {path}; it was probably "
                "deleted by "
                "checkpoint rotation. Raise `keep_last` or pick a present candidate."
            )
        kind = "torchrl" if cand.kind == "torchrl" else "file"
        try:
            policy, *_ = self._load_into_fresh(path, kind)
        except _Skip as err:
            raise ArgumentError(
                f"Could not load candidate {cand.id!r} from {path}: {err}."
            ) from err
        digest = policy_weights_hash(policy.state_dict())
        if digest != cand.weights_hash:
            raise ArgumentError(
                f"Checkpoint {path} changed since it was scanned: expected weights hash "
                f"{cand.weights_hash[:_HASH_CHARS]}, got {digest[:_HASH_CHARS]}. Call `scan()` "
                "again."
            )
        return policy

    # ------------------------------------------------------------------- state

    def state_dict(self) -> dict[str, Any]:
        """JSON-compatible history of candidates (not the weights)."""
        return {
            "directory": str(self.directory),
            "candidates": [c.to_dict() for c in self._candidates],
        }

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore the candidate history; call :meth:`scan` afterwards to refresh statuses."""
        records = state_dict.get("candidates")
        if not isinstance(records, list):
            raise ArgumentError(
                f"Expected `state_dict['candidates']` to be a list, got {type(records).__name__}."
            )
        candidates = [Candidate.from_dict(r) for r in records]
        ids = [c.id for c in candidates]
        if len(set(ids)) != len(ids):
            raise ArgumentError("Expected unique candidate ids in `state_dict`, got duplicates.")
        self._candidates = candidates
        self._index = {c.id: i for i, c in enumerate(candidates)}
        self._seen = {}
        self._skipped = {}
