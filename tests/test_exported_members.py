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


def _eager_names(source: str) -> dict[str, str]:
    """`name -> module` of the `from .module import name as name` lines under TYPE_CHECKING."""
    import ast

    tree = ast.parse(source)
    out: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                if isinstance(imp, ast.ImportFrom) and imp.level == 1:
                    for alias in imp.names:
                        out[alias.asname or alias.name] = imp.module or ""
    return out


def _mismatches(eager: dict[str, str], lazy: dict[str, str]) -> list[str]:
    names = sorted(set(eager) | set(lazy))
    return [n for n in names if eager.get(n) != lazy.get(n)]


def test_the_type_checkers_names_are_the_lazy_table():
    from pathlib import Path

    source = Path(torchrl_aops.__file__).read_text()
    # The check sees a planted difference (a name only one side lists, or at another module).
    planted = {"FQE": "offline.fqe", "Extra": "offline.fqe"}
    assert _mismatches(planted, {"FQE": "offline.model_based"}) == ["Extra", "FQE"]
    assert _mismatches(_eager_names(source), torchrl_aops._LAZY) == []
    assert torchrl_aops.__all__ == sorted(torchrl_aops._LAZY)
