"""No function in the package or its adapters is longer than a screen or two.

A long process is an object with steps (`SelectionRun`, FQE's `BatchedFit`), not one long
function (`../shared/STYLE.md`, "Inside a room"). The checker is run on a planted file
first, so a checker that cannot fail would fail this file.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 100  # counting the signature, the docstring and the body


def long_functions(paths: list[Path], limit: int = MAX_LINES) -> list[str]:
    """`"file:line name (N lines)"` of every function or method longer than `limit` lines."""
    found = []
    for path in paths:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    return found


def test_the_checker_sees_a_planted_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    planted = ROOT / "tests" / "_planted_long.py"
    try:
        planted.write_text(f"def short():\n    return 1\n\n\ndef long():\n{body}\n")
        assert long_functions([planted]) == [
            f"tests/_planted_long.py:5 long ({MAX_LINES + 1} lines)"
        ]
    finally:
        planted.unlink()


def test_no_function_in_the_package_or_the_adapters_is_longer_than_the_limit():
    paths = sorted((ROOT / "torchrl_aops").rglob("*.py")) + sorted(
        (ROOT / "integrations").rglob("*.py")
    )
    assert long_functions(paths) == []
