"""Tests for torchrl_aops.workflow.files: the one atomic, durable file writer."""

from __future__ import annotations

import os
import stat

import pytest
import torch

from torchrl_aops.workflow import files
from torchrl_aops.workflow.files import atomic_torch_save, atomic_write_bytes, atomic_write_text


def test_writes_creating_parents_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "a" / "b" / "state.json"
    atomic_write_text(path, '{"x": "é"}')
    assert path.read_text(encoding="utf-8") == '{"x": "é"}'
    atomic_write_bytes(path, b"second")
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["state.json"]


def test_permissions_are_those_of_a_plain_open(tmp_path):
    umask = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "x", b"1")
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "x").stat().st_mode) == 0o644


def test_a_failed_write_keeps_the_old_file_and_cleans_up(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    atomic_write_text(path, "old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(files.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(path, "new")
    assert path.read_text() == "old"  # never torn, never half-new
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_the_data_is_flushed_before_the_rename(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(files.os, "fsync", lambda fd: (events.append("fsync"), real_fsync(fd)))
    monkeypatch.setattr(
        files.os, "replace", lambda a, b: (events.append("replace"), real_replace(a, b))
    )
    atomic_write_bytes(tmp_path / "x", b"data")
    # the file's contents, then the rename, then the directory entry
    assert events == ["fsync", "replace", "fsync"]


def test_torch_save_round_trips_with_weights_only(tmp_path):
    state = {"mean": torch.arange(3.0), "names": ["a", "b"], "step": 4}
    path = tmp_path / "snap" / "selector.pt"
    atomic_torch_save(state, path)
    loaded = torch.load(path, weights_only=True)
    assert torch.equal(loaded["mean"], state["mean"])
    assert loaded["names"] == ["a", "b"] and loaded["step"] == 4
