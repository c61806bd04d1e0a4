"""The public API is exactly the intended names."""

from __future__ import annotations

import torchrl_aops


def test_exported_members():
    exported = set(torchrl_aops.__all__)
    assert exported == {n for n in dir(torchrl_aops) if not n.startswith("_")} - {
        m for m in dir(torchrl_aops) if type(getattr(torchrl_aops, m)).__name__ == "module"
    }
    assert torchrl_aops.__all__ == sorted(torchrl_aops.__all__)
    for name in exported:
        assert getattr(torchrl_aops, name) is not None
