"""Recorders are found by name through entry points and checked by protocol, not imported."""

from __future__ import annotations

import pytest

from torchrl_aops.workflow.recording import EpisodeRecorder, SelectionRecorder, make_recorder


class Episodes:
    def __init__(self) -> None:
        self.seen = []

    def record_episode(self, trajectory, result, *, policy) -> None:
        self.seen.append((trajectory, result, policy))


def test_protocols_are_structural():
    assert isinstance(Episodes(), EpisodeRecorder)
    assert not isinstance(Episodes(), SelectionRecorder)
    assert not isinstance(object(), EpisodeRecorder)


def test_mcap_recorder_by_entry_point(tmp_path):
    rec = make_recorder("mcap", tmp_path / "r.mcap")
    assert isinstance(rec, SelectionRecorder)
    rec.close()
    assert (tmp_path / "r.mcap").is_file()


def test_unknown_recorder():
    with pytest.raises(
        ValueError, match="recorder 'nope' registered under 'torchrl_aops.recorders'"
    ):
        make_recorder("nope", "x")
