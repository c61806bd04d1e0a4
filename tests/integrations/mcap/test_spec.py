"""McapSpec: the TOML form of the issue, its round trips, and errors naming the key."""

from __future__ import annotations

import pytest
from mcap_fixtures import SPEC, SPEC_TOML, write_fixture
from torchrl_aops.integrations.mcap import FieldSpec, McapSpec, read_transitions


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("mcap") / "run.mcap")


def test_toml_spec_of_the_issue(log, tmp_path):
    file = tmp_path / "spec.toml"
    file.write_text(SPEC_TOML)
    spec = McapSpec.from_toml(file)
    assert spec.clock_topic == "/robot/command" and spec.max_age is None
    td = read_transitions(log, spec)
    assert td.shape == (7,) and td["next", "terminated"][:, 0].tolist()[3]
    assert McapSpec.from_dict(spec.to_dict()) == spec


def test_to_toml_round_trip(tmp_path):
    spec = McapSpec.from_dict(dict(SPEC, clock="/robot/command", timestamp="header"))
    (tmp_path / "s.toml").write_text(spec.to_toml())
    assert McapSpec.from_toml(tmp_path / "s.toml") == spec
    assert spec.topics == ("/robot/state", "/robot/command", "/rl/reward", "/rl/episode")
    assert spec.fingerprint() != McapSpec.from_dict(SPEC).fingerprint()
    assert FieldSpec.from_dict({"topic": "/a", "field": ["x", "y"]}, "observation").field == (
        "x",
        "y",
    )


def test_spec_errors_name_the_key(tmp_path):
    with pytest.raises(ValueError, match="Expected an `\\[action\\]` table"):
        McapSpec.from_dict({"observation": {"topic": "/a"}})
    with pytest.raises(ValueError, match="Unknown key\\(s\\) \\['colour'\\]"):
        McapSpec.from_dict(dict(SPEC, colour=1))
    with pytest.raises(ValueError, match="`max_age` to be a positive number"):
        McapSpec.from_dict(dict(SPEC, max_age=-1))
    bad = tmp_path / "bad.toml"
    bad.write_text("[observation\n")
    with pytest.raises(ValueError, match="bad.toml.*not valid TOML"):
        McapSpec.from_toml(bad)
