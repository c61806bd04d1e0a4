"""MCAP logs in: exact transitions from real files written by the `mcap` writer, and errors."""

from __future__ import annotations

import shutil

import pytest
import torch
from mcap_fixtures import EXPECTED, MS, SPEC, write_fixture
from torchrl_aops.integrations.mcap import (
    EmptyEpisodeError,
    FieldMismatchError,
    McapError,
    McapSpec,
    NotMcapError,
    StaleObservationError,
    TopicMissingError,
    TruncatedMcapError,
    TruncatedMcapWarning,
    dataset_key,
    read_mcap,
    read_transitions,
)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("mcap") / "run.mcap")


def _check_expected(td, n=None):
    n = n or len(EXPECTED["action"])
    f = lambda x: torch.tensor(x[:n], dtype=torch.float32)  # noqa: E731
    torch.testing.assert_close(td["observation"][:n], f(EXPECTED["observation"]))
    torch.testing.assert_close(td["next", "observation"][:n], f(EXPECTED["next_observation"]))
    torch.testing.assert_close(td["action"][:n], f(EXPECTED["action"]))
    torch.testing.assert_close(td["next", "reward"][:n, 0], f(EXPECTED["reward"]))
    for key in ("terminated", "truncated"):
        assert td["next", key][:n, 0].tolist() == EXPECTED[key][:n]
    assert td["is_init"][:n, 0].tolist() == EXPECTED["is_init"][:n]
    assert td["log_time"][:n, 0].tolist() == EXPECTED["log_time"][:n]


def test_exact_transitions(log):
    td = read_transitions(log, McapSpec.from_dict(SPEC))
    assert td.shape == (7,)
    _check_expected(td)
    assert td["next", "done"][:, 0].tolist() == [False, False, False, True, False, False, True]
    assert td["episode"][:, 0].tolist() == [0, 0, 0, 0, 1, 1, 1]
    assert td["step_count"][:, 0].tolist() == [0, 1, 2, 3, 0, 1, 2]


def test_replay_buffer_memory_and_memmap(log, tmp_path):
    for storage in ("memory", "memmap"):
        rb = read_mcap(log, SPEC, storage=storage, scratch_dir=tmp_path / storage)
        assert len(rb) == 7
        _check_expected(rb[:])
    assert any((tmp_path / "memmap").iterdir())


def test_many_files_glob_and_directory(log, tmp_path):
    d = tmp_path / "logs"
    d.mkdir()
    shutil.copy(log, d / "a.mcap")
    shutil.copy(log, d / "b.mcap")
    for source in (d, str(d / "*.mcap"), [d / "a.mcap", d / "b.mcap"]):
        td = read_transitions(source, SPEC)
        assert td.shape == (14,)
        assert td["episode"][:, 0].tolist() == [0] * 4 + [1] * 3 + [2] * 4 + [3] * 3
    td = read_transitions(d, SPEC, progress=True)
    assert td.shape == (14,)


def test_reward_fn_when_no_reward_topic(log):
    spec = {k: v for k, v in SPEC.items() if k != "reward"}
    td = read_transitions(log, spec, reward_fn=lambda o, a, o2: (o2 - o)[:, 0] + a[:, 0])
    want = (
        torch.tensor(EXPECTED["next_observation"])[:, 0]
        - torch.tensor(EXPECTED["observation"])[:, 0]
        + torch.tensor(EXPECTED["action"])[:, 0]
    )
    torch.testing.assert_close(td["next", "reward"][:, 0], want.float())
    with pytest.raises(McapError, match="no \\[reward\\] table and no `reward_fn`"):
        read_transitions(log, spec)


def test_without_markers_one_truncated_episode_per_file(log):
    spec = {k: v for k, v in SPEC.items() if k != "episodes"}
    td = read_transitions(log, spec)
    assert td.shape == (7,)
    assert td["next", "truncated"][:, 0].tolist() == [False] * 6 + [True]
    assert not td["next", "terminated"].any()
    # the last step's next observation is the file's last one; its reward runs to the file's end
    assert td["next", "observation"][-1].tolist() == pytest.approx([1.4, -1.4])
    # step 3 now runs to the next action at 1010 ms: 1.0 + 2.0 (at 400 ms)
    assert td["next", "reward"][:, 0].tolist() == [1.0, 1.5, 1.0, 3.0, 1.0, 1.0, 1.0]


def test_header_and_list_of_fields(tmp_path):
    import json

    from mcap.writer import Writer

    path = tmp_path / "h.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/s", "json", 0)
        for k in range(5):  # header stamps 1 s after the log time
            msg = {"header": {"stamp": {"sec": 1 + k, "nanosec": 0}}, "p": k, "q": [k, -k]}
            w.add_message(ch, k * 10**9, json.dumps(msg).encode(), k * 10**9)
        w.finish()
    spec = McapSpec.from_dict(
        {
            "observation": {"topic": "/s", "field": ["p", "q"]},
            "action": {"topic": "/s", "field": "q.1"},
            "timestamp": "header",
        }
    )
    td = read_transitions(path, spec, reward_fn=lambda o, a, n: torch.zeros(len(o)))
    assert td["observation"].tolist() == [[k, k, -k] for k in range(5)]
    assert td["action"][:, 0].tolist() == [-k for k in range(5)]
    assert td["log_time"][:, 0].tolist() == [(1 + k) * 10**9 for k in range(5)]


# --------------------------------------------------------------------- errors


def test_truncated_file_reads_what_is_readable(log, tmp_path):
    full = write_fixture(tmp_path / "small-chunks.mcap", chunk_size=2048)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.warns(TruncatedMcapWarning, match="stops at byte"):
        td = read_transitions(cut, SPEC)
    _check_expected(td, n=4)  # the first episode is whole
    assert 4 <= td.shape[0] <= 7
    assert td["next", "truncated"][-1, 0]
    with pytest.warns(TruncatedMcapWarning, match="stops at byte") as record:
        read_mcap(cut, SPEC)
    assert record[0].filename == __file__  # the warning points at the caller's line
    with pytest.raises(TruncatedMcapError, match="cut.mcap.*stops at byte") as info:
        read_transitions(cut, SPEC, strict=True)
    assert info.value.offset > 0 and info.value.last_log_time is not None
    # a recording without its summary (writer never finished) reads the same way
    unfinished = write_fixture(tmp_path / "unfinished.mcap", finish=False)
    with pytest.raises(TruncatedMcapError):
        read_transitions(unfinished, SPEC, strict=True)


def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    with pytest.raises(NotMcapError, match="notes.mcap.*not an MCAP file"):
        read_transitions(bad, SPEC)
    assert issubclass(NotMcapError, ValueError)


def test_topic_missing_lists_topics_with_counts(log):
    spec = dict(SPEC, observation={"topic": "/robot/nope", "field": "position"})
    with pytest.raises(TopicMissingError, match=r"/robot/nope.*/robot/state \(71\)") as info:
        read_transitions(log, spec)
    assert info.value.topics["/robot/command"] == 7
    assert info.value.topic == "/robot/nope"


def test_field_mismatch_names_topic_and_log_time(log):
    spec = dict(SPEC, action={"topic": "/robot/command", "field": "torque"})
    with pytest.raises(FieldMismatchError, match=r"'/robot/command', log_time 10000000.*'torque'"):
        read_transitions(log, spec)


def test_observation_too_old(log):
    spec = dict(SPEC, max_age=0.005)  # observations are 10 ms old at each command
    with pytest.raises(StaleObservationError, match=r"log_time 10000000.*max_age 0.005") as info:
        read_transitions(log, spec)
    assert info.value.log_time == 10 * MS and info.value.topic == "/robot/state"


def test_episode_without_actions(tmp_path):
    path = write_fixture(tmp_path / "empty.mcap", empty_episode=True)
    with pytest.raises(EmptyEpisodeError, match="log_time 500000000.*holds no action"):
        read_transitions(path, SPEC)


def test_no_scratch_left_behind_on_error(tmp_path):
    path = write_fixture(tmp_path / "empty.mcap", empty_episode=True)
    scratch = tmp_path / "scratch"
    with pytest.raises(EmptyEpisodeError):
        read_mcap(path, SPEC, storage="memmap", scratch_dir=scratch)
    assert not scratch.exists()


def test_cache_key_is_content_and_spec_not_path(log, tmp_path):
    moved = tmp_path / "elsewhere.mcap"
    shutil.copy(log, moved)
    assert dataset_key(log, SPEC) == dataset_key(moved, SPEC)
    assert dataset_key(log, SPEC) != dataset_key(log, dict(SPEC, max_age=0.04))
    data = bytearray(moved.read_bytes())
    data[-20] ^= 1
    moved.write_bytes(bytes(data))
    assert dataset_key(log, SPEC) != dataset_key(moved, SPEC)
