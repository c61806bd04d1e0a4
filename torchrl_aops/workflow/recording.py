"""What a recorder of a selection run implements, and how the CLI finds one by name.

A recorder is handed in by the caller (`RolloutRunner(recorder=...)`,
`select_checkpoints(recorder=...)`); this wing never imports one. The
`--record-mcap PATH` option of the CLI builds the recorder registered as
`mcap` under the entry-point group `torchrl_aops.recorders`
(`torchrl_aops.integrations.mcap.McapRecorder`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import Any, Protocol, runtime_checkable

from ..errors import ArgumentError

__all__ = ["RECORDER_ENTRY_POINT_GROUP", "EpisodeRecorder", "SelectionRecorder", "make_recorder"]

RECORDER_ENTRY_POINT_GROUP = "torchrl_aops.recorders"


@runtime_checkable
class EpisodeRecorder(Protocol):
    """Receives every finished online episode of a `RolloutRunner`."""

    def record_episode(self, trajectory: Any, result: Any, *, policy: Any) -> None:
        """Record one episode: its `(T,)` TensorDict trajectory and its `EpisodeResult`."""


@runtime_checkable
class SelectionRecorder(EpisodeRecorder, Protocol):
    """An :class:`EpisodeRecorder` that also sees the candidates and the selector's posterior."""

    def add_candidate(self, policy: Any, *, name: str, checkpoint: str | None = None) -> None:
        """Name the candidate that `policy` (the object the runner gets) stands for."""

    def record_posterior(
        self,
        *,
        names: Sequence[str],
        mean: Sequence[float],
        std: Sequence[float],
        probability_best: Sequence[float],
        num_observations: int,
    ) -> None:
        """Record the posterior after an observation."""

    def attach(self, name: str, path: str | os.PathLike, media_type: str | None = None) -> None:
        """Attach a file (e.g. `report.png`)."""

    def close(self) -> None:
        """Finish the recording."""


def make_recorder(kind: str, path: str | os.PathLike, **options: Any) -> SelectionRecorder:
    """The recorder registered as `kind` under `torchrl_aops.recorders`, writing to `path`.

    Keyword Args:
        options: passed to the recorder's factory (for `mcap`: `overwrite`).

    Raises:
        ValueError: no recorder of that kind is installed.
    """
    found = {ep.name.lower(): ep for ep in entry_points(group=RECORDER_ENTRY_POINT_GROUP)}
    if kind.lower() not in found:
        raise ArgumentError(
            f"Expected a recorder {kind!r} registered under {RECORDER_ENTRY_POINT_GROUP!r}, "
            f"found {sorted(found) or 'none'}; install torchrl_aops[{kind}]."
        )
    return found[kind.lower()].load()(path, **options)
