"""Protobuf MCAP logs (the `mcap-protobuf` extra) read through the same spec."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("mcap_protobuf")

from torchrl_aops.integrations.mcap import FieldMismatchError, read_transitions  # noqa: E402


def _write(path):
    from google.protobuf.duration_pb2 import Duration
    from mcap_protobuf.writer import Writer

    with path.open("wb") as f, Writer(f) as w:
        for k in range(6):
            t = k * 100_000_000
            w.write_message("/state", Duration(seconds=k, nanos=10 * k), log_time=t, publish_time=t)
            w.write_message(
                "/command", Duration(seconds=-k, nanos=0), log_time=t + 1, publish_time=t + 1
            )
    return path


def test_protobuf_messages_decode_by_attribute(tmp_path):
    path = _write(tmp_path / "pb.mcap")
    spec = {
        "observation": {"topic": "/state", "field": ["seconds", "nanos"]},
        "action": {"topic": "/command", "field": "seconds"},
    }
    td = read_transitions(path, spec, reward_fn=lambda o, a, n: -a[:, 0])
    assert td["observation"].tolist() == [[k, 10 * k] for k in range(6)]
    assert td["next", "observation"][:-1].tolist() == [[k, 10 * k] for k in range(1, 6)]
    assert td["action"][:, 0].tolist() == [-k for k in range(6)]
    torch.testing.assert_close(td["next", "reward"][:, 0], torch.arange(6.0))
    bad = dict(spec, action={"topic": "/command", "field": "minutes"})
    with pytest.raises(FieldMismatchError, match=r"'/command', log_time 1.*'minutes'.*'nanos'"):
        read_transitions(path, bad, reward_fn=lambda o, a, n: a[:, 0])
