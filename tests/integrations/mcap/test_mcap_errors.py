"""One error base class, a ValueError, whose message names file, topic and log_time."""

from __future__ import annotations

import pytest
from torchrl_aops.integrations.mcap import (
    EmptyEpisodeError,
    FieldMismatchError,
    McapError,
    NotMcapError,
    StaleObservationError,
    TopicMissingError,
    TruncatedMcapError,
)


@pytest.mark.parametrize(
    "cls",
    [
        EmptyEpisodeError,
        FieldMismatchError,
        NotMcapError,
        StaleObservationError,
        TopicMissingError,
        TruncatedMcapError,
    ],
)
def test_every_error_is_an_mcap_value_error(cls):
    assert issubclass(cls, McapError) and issubclass(cls, ValueError)


def test_message_names_path_topic_and_log_time(tmp_path):
    err = McapError("something is off.", path=tmp_path / "a.mcap", topic="/s", log_time=12)
    assert (
        str(err) == f"file {str(tmp_path / 'a.mcap')!r}, topic '/s', log_time 12: something is off."
    )
    assert (err.path, err.topic, err.log_time) == (tmp_path / "a.mcap", "/s", 12)
    assert str(McapError("bare.")) == "bare."
    trunc = TruncatedMcapError("cut.", path="x.mcap", offset=10, last_log_time=None)
    assert trunc.offset == 10 and trunc.last_log_time is None
    missing = TopicMissingError("no.", topics={"/a": 3}, topic="/b")
    assert missing.topics == {"/a": 3}
