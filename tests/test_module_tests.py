"""Every public module has its own test file, which imports it.

The rule (simple on purpose, so a new module's author knows where its tests go):

- a public module is a `.py` file under `torchrl_aops/` or `integrations/` none of
  whose path parts starts with `_` (so not `__init__.py`, `_compat.py`, `_fqe_train.py`
  or anything inside a private package);
- `torchrl_aops/<wing>/<mod>.py` is tested by `tests/<wing>/test_<mod>.py`;
- a module of a sub-package, `torchrl_aops/<wing>/<sub>/<mod>.py` (e.g.
  `selection/models/gp.py`), by `tests/<wing>/<sub>/test_<mod>.py`,
  `tests/<wing>/test_<mod>.py`, `tests/<wing>/<sub>/test_<sub>_<mod>.py` (where
  `test_<mod>.py` would clash with another test module's name, as pytest imports test
  files by their base name), or `tests/<wing>/test_<sub>.py` (one file for a small
  adapter package such as `integrations/ray/`);
- `integrations/<mod>.py` (installed as `torchrl_aops.integrations.<mod>`) by
  `tests/integrations/test_<mod>.py`;
- a module at the top, `torchrl_aops/<mod>.py`, by `tests/test_<mod>.py`;
- the test file defines at least one test (a `test_*` function, or a method of a
  `Test*` class), so an empty placeholder does not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"


def public_modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted name -> source file of every public module of the package."""
    found: dict[str, Path] = {}
    roots = {"torchrl_aops": ("torchrl_aops",), "integrations": ("torchrl_aops", "integrations")}
    for top, prefix in roots.items():
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root / top)
            if any(part.startswith("_") for part in rel.parts):
                continue
            found[".".join((*prefix, *rel.with_suffix("").parts))] = path
    return found


def expected_test_files(dotted: str, tests: Path = TESTS) -> list[Path]:
    """Where the tests of `dotted` may live, the preferred place first."""
    parts = dotted.split(".")[1:]  # drop "torchrl_aops"
    *package, mod = parts
    name = f"test_{mod}.py"
    if not package:
        return [tests / name]
    places = [tests.joinpath(*package, name)]
    if len(package) > 1:
        places.append(tests / package[0] / name)
        places.append(tests.joinpath(*package, f"test_{package[-1]}_{mod}.py"))
        places.append(tests.joinpath(*package[:-1], f"test_{package[-1]}.py"))
    return places


def defines_tests(path: Path) -> bool:
    """Whether the file defines a `test_*` function or a `Test*` class with one."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith(
            "test_"
        ):
            return True
        if isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
            if any(
                isinstance(n, ast.FunctionDef) and n.name.startswith("test_") for n in node.body
            ):
                return True
    return False


def missing_test_files(root: Path = ROOT) -> list[str]:
    problems: list[str] = []
    for dotted, source in public_modules(root).items():
        places = expected_test_files(dotted, root / "tests")
        found = [p for p in places if p.is_file()]
        if not found:
            problems.append(
                f"{source.relative_to(root)} ({dotted}): no "
                + " or ".join(str(p.relative_to(root)) for p in places)
            )
        elif not any(defines_tests(p) for p in found):
            problems.append(f"{found[0].relative_to(root)} ({dotted}): defines no test")
    return problems


def test_every_public_module_has_its_test_file():
    problems = missing_test_files()
    assert not problems, "Public modules without their test file:\n" + "\n".join(problems)


def test_the_rule_finds_a_module_without_tests(tmp_path):
    # A planted module without tests, a tested one, private ones and a sub-package.
    for rel, text in {
        "torchrl_aops/__init__.py": "",
        "torchrl_aops/_compat.py": "",
        "torchrl_aops/selection/__init__.py": "",
        "torchrl_aops/selection/selector.py": "",
        "torchrl_aops/selection/untested.py": "",
        "torchrl_aops/selection/_private.py": "",
        "torchrl_aops/selection/models/gp.py": "",
        "torchrl_aops/selection/_hidden/visible.py": "",
        "integrations/ray/__init__.py": "",
        "integrations/ray/launcher.py": "",
        "tests/integrations/test_ray.py": "def test_launch(): ...\n",
        "integrations/__init__.py": "",
        "integrations/mcap.py": "",
        "tests/selection/test_selector.py": "def test_suggest():\n    assert True\n",
        "tests/selection/test_gp.py": "class TestGP:\n    def test_fit(self): ...\n",
        "tests/integrations/test_mcap.py": "import pytest\n\n\ndef helper(): ...\n",
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert sorted(public_modules(tmp_path)) == [
        "torchrl_aops.integrations.mcap",
        "torchrl_aops.integrations.ray.launcher",
        "torchrl_aops.selection.models.gp",
        "torchrl_aops.selection.selector",
        "torchrl_aops.selection.untested",
    ]
    assert sorted(missing_test_files(tmp_path)) == [
        "tests/integrations/test_mcap.py (torchrl_aops.integrations.mcap): defines no test",
        "torchrl_aops/selection/untested.py (torchrl_aops.selection.untested): no "
        "tests/selection/test_untested.py",
    ]
    assert expected_test_files("torchrl_aops.selection.models.gp", tmp_path / "tests") == [
        tmp_path / "tests/selection/models/test_gp.py",
        tmp_path / "tests/selection/test_gp.py",
        tmp_path / "tests/selection/models/test_models_gp.py",
        tmp_path / "tests/selection/test_models.py",
    ]
    assert expected_test_files("torchrl_aops.cli", tmp_path / "tests") == [
        tmp_path / "tests/test_cli.py"
    ]
