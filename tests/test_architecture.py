"""The layout is the architecture: imports go one way between the wings, and nothing is cyclic.

Wings, bottom up: `selection` < `offline` < `workflow` < `integrations`; the
package's top-level modules (`torchrl_aops/__init__.py`, `_compat.py`) sit
above them all, except the floor below every wing, which imports nothing of the
package: the error tree (`torchrl_aops/errors.py`) and the one progress bar
(`torchrl_aops/_progress.py`). A module may import its own
wing and the wings below it, never one above; `selection` imports no torchrl or tensordict and no
file-handling module; a private module (`_x.py`) is imported only from its own
wing (or is the floor's); there is no import cycle among the package's modules, nor among
the benchmark scripts. Inside the workflow wing, the run's state (`workflow/state/`)
stores and never imports the selector or a model (the selector is built from it
elsewhere). No module of the package or of its integrations is longer than `MAX_MODULE_LINES`.
The checker is run on a planted tree first, so a checker that cannot fail would fail this file.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "torchrl_aops"
WINGS = ("selection", "offline", "workflow", "integrations")
TOP = len(WINGS)  # rank of the package's own top-level modules
# Below every wing: each may raise the error tree and show the one progress bar.
FLOOR = (f"{PACKAGE}.errors", f"{PACKAGE}._progress")
# What the pure selection wing may not import (third-party and file handling).
SELECTION_FORBIDDEN = ("torchrl", "tensordict", "pathlib", "shutil", "tempfile", "glob", "pickle")
# The state stores: it never builds or drives a selector (the model lives in the selection wing).
STATE = f"{PACKAGE}.workflow.state"
STATE_FORBIDDEN = (f"{PACKAGE}.selection.selector", f"{PACKAGE}.selection.models")
# "Split a module before it grows past a few hundred lines": the limit of every module.
MAX_MODULE_LINES = 600


def module_files(package_dir: Path, integrations_dir: Path | None) -> dict[str, Path]:
    """Dotted module name -> file, for the package and (mapped in) its integrations."""
    mods: dict[str, Path] = {}
    roots = [(package_dir, PACKAGE)]
    if integrations_dir is not None:
        roots.append((integrations_dir, f"{PACKAGE}.integrations"))
    for base, prefix in roots:
        for f in sorted(base.rglob("*.py")):
            rel = f.relative_to(base).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([prefix, *parts])] = f
    return mods


def _is_package(name: str, mods: dict[str, Path]) -> bool:
    return mods[name].name == "__init__.py"


def imports_of(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Modules of `mods` (and outside names, as given) imported anywhere in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    pkg = name if _is_package(name, mods) else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            for alias in node.names:  # `from . import x` imports the module x
                if f"{target}.{alias.name}" in mods:
                    found.add(f"{target}.{alias.name}")
    return found


def rank(name: str) -> int:
    if name in FLOOR:
        return -1
    parts = name.split(".")
    if len(parts) >= 2 and parts[1] in WINGS:
        return WINGS.index(parts[1])
    return TOP


def check_layout(package_dir: Path, integrations_dir: Path | None) -> list[str]:
    """Every violation of the layout rules, one line each (empty when the layout holds)."""
    mods = module_files(package_dir, integrations_dir)
    graph: dict[str, set[str]] = {}
    problems: list[str] = []
    for name, path in mods.items():
        targets = imports_of(name, path, mods)
        internal = {t for t in targets if t in mods and t != name}
        graph[name] = internal
        for t in sorted(internal):
            if rank(t) > rank(name):
                problems.append(f"upward import: {name} imports {t}")
            leaf = t.rpartition(".")[2]
            private = leaf.startswith("_") and not leaf.startswith("__")
            if private and rank(t) not in (rank(name), -1):  # the floor's are everyone's
                problems.append(f"private module of another wing: {name} imports {t}")
        if rank(name) == WINGS.index("selection"):
            for t in sorted(targets):
                if t.split(".")[0] in SELECTION_FORBIDDEN:
                    problems.append(f"selection wing imports {t}: {name}")
        if name == STATE or name.startswith(f"{STATE}."):
            for t in sorted(targets):
                if any(t == f or t.startswith(f"{f}.") for f in STATE_FORBIDDEN):
                    problems.append(
                        f"the state imports the selector or a model: {name} imports {t}"
                    )
    problems += [f"import cycle: {' -> '.join(c)}" for c in cycles(graph)]
    return problems


def long_modules(*folders: Path, limit: int = MAX_MODULE_LINES) -> list[str]:
    """`"path (N lines)"` of every module under `folders` (the package, its integrations)
    longer than `limit` lines."""
    found = []
    for folder in folders:
        for f in sorted(folder.rglob("*.py")):
            n = len(f.read_text().splitlines())
            if n > limit:
                found.append(f"{f.relative_to(folder.parent)} ({n} lines)")
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _plant(tmp_path: Path, files: dict[str, str]) -> tuple[Path, Path]:
    pkg, integ = tmp_path / PACKAGE, tmp_path / "integrations"
    for rel, text in files.items():
        f = tmp_path / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    for d in [pkg, *(pkg / w for w in WINGS[:3]), integ]:
        d.mkdir(parents=True, exist_ok=True)
        (d / "__init__.py").touch()
    return pkg, integ


def test_checker_sees_a_planted_upward_import_private_import_and_cycle(tmp_path):
    pkg, integ = _plant(
        tmp_path,
        {
            f"{PACKAGE}/selection/selector.py": "from ..workflow import store\n",
            f"{PACKAGE}/workflow/store.py": "def f():\n    from ..integrations import zoo\n",
            f"{PACKAGE}/offline/fqe.py": "from ..workflow._cache import x\nimport torchrl\n",
            f"{PACKAGE}/workflow/_cache.py": "from .pipeline import y\n",
            f"{PACKAGE}/workflow/pipeline.py": "from ._cache import x\n",
            f"{PACKAGE}/selection/gp.py": "from tensordict import TensorDict\n",
            f"{PACKAGE}/errors.py": "from .selection import gp\n",
            "integrations/zoo.py": "from torchrl_aops.selection import selector\n",
            f"{PACKAGE}/workflow/state/__init__.py": "",
            f"{PACKAGE}/workflow/state/store.py": "from ...selection.selector import S\n",
            f"{PACKAGE}/workflow/state/_replay.py": "def f():\n"
            "    from ...selection.models import gp\n",
            f"{PACKAGE}/workflow/run/__init__.py": "",
            f"{PACKAGE}/workflow/run/_restore.py": "from ...selection.selector import S\n"
            "from ..state import store\n",
        },
    )
    problems = check_layout(pkg, integ)
    expected = [
        "upward import: torchrl_aops.selection.selector imports torchrl_aops.workflow.store",
        "upward import: torchrl_aops.workflow.store imports torchrl_aops.integrations.zoo",
        "upward import: torchrl_aops.offline.fqe imports torchrl_aops.workflow._cache",
        "private module of another wing: torchrl_aops.offline.fqe imports "
        "torchrl_aops.workflow._cache",
        "selection wing imports tensordict: torchrl_aops.selection.gp",
        "upward import: torchrl_aops.errors imports torchrl_aops.selection.gp",
        "import cycle: torchrl_aops.workflow._cache -> torchrl_aops.workflow.pipeline",
        "the state imports the selector or a model: torchrl_aops.workflow.state.store imports "
        "torchrl_aops.selection.selector",
        "the state imports the selector or a model: torchrl_aops.workflow.state._replay imports "
        "torchrl_aops.selection.models",
    ]
    for line in expected:
        assert line in problems
    assert not [p for p in problems if "workflow.run._restore" in p]  # run/ may build one
    # A clean tree passes: the checker does not flag what the rules allow.
    pkg, integ = _plant(
        tmp_path / "clean",
        {
            f"{PACKAGE}/workflow/pipeline.py": "from ..selection import selector\nimport torchrl\n",
            f"{PACKAGE}/selection/selector.py": "import torch\nfrom .models import gp\n"
            "from ..errors import ArgumentError\n",
            f"{PACKAGE}/errors.py": "import re\n",
            f"{PACKAGE}/_progress.py": "import contextlib\n",
            f"{PACKAGE}/workflow/_cache.py": "from .._progress import progress_bar\n",
            "integrations/snapshots.py": "from torchrl_aops._progress import progress_bar\n",
            f"{PACKAGE}/selection/models/__init__.py": "",
            f"{PACKAGE}/selection/models/gp.py": "import numpy\n",
            "integrations/zoo.py": "from torchrl_aops.workflow import pipeline\n",
        },
    )
    assert check_layout(pkg, integ) == []


def test_the_line_limit_sees_a_planted_long_module_in_any_wing(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "workflow" / "run").mkdir(parents=True)
    (pkg / "workflow" / "run" / "steps.py").write_text("x = 1\n" * (MAX_MODULE_LINES + 1))
    (pkg / "workflow" / "short.py").write_text("x = 1\n" * MAX_MODULE_LINES)
    (pkg / "selection" / "models").mkdir(parents=True)
    (pkg / "selection" / "models" / "_gp.py").write_text("x = 1\n" * (2 * MAX_MODULE_LINES))
    (pkg / "offline").mkdir()
    (pkg / "offline" / "fqe.py").write_text("x = 1\n" * MAX_MODULE_LINES)
    (pkg / "errors.py").write_text("x = 1\n" * (MAX_MODULE_LINES + 2))
    # The integrations wing lives beside the package, in its own folder.
    integ = tmp_path / "integrations"
    (integ / "zoo").mkdir(parents=True)
    (integ / "zoo" / "suite.py").write_text("x = 1\n" * (MAX_MODULE_LINES + 3))
    (integ / "zoo" / "_suite_build.py").write_text("x = 1\n" * MAX_MODULE_LINES)
    (integ / "mcap").mkdir()
    (integ / "mcap" / "_align.py").write_text("x = 1\n" * (MAX_MODULE_LINES + 4))
    assert long_modules(pkg) == [
        f"{PACKAGE}/errors.py ({MAX_MODULE_LINES + 2} lines)",
        f"{PACKAGE}/selection/models/_gp.py ({2 * MAX_MODULE_LINES} lines)",
        f"{PACKAGE}/workflow/run/steps.py ({MAX_MODULE_LINES + 1} lines)",
    ]
    assert long_modules(pkg, integ) == [
        *long_modules(pkg),
        f"integrations/mcap/_align.py ({MAX_MODULE_LINES + 4} lines)",
        f"integrations/zoo/suite.py ({MAX_MODULE_LINES + 3} lines)",
    ]


def test_no_module_is_longer_than_the_limit():
    assert long_modules(ROOT / PACKAGE, ROOT / "integrations") == []


def test_the_package_keeps_its_layout():
    problems = check_layout(ROOT / PACKAGE, ROOT / "integrations")
    assert problems == [], "\n".join(problems)


@pytest.mark.parametrize("wing", WINGS)
def test_each_wing_is_a_folder(wing):
    folder = ROOT / ("integrations" if wing == "integrations" else f"{PACKAGE}/{wing}")
    assert (folder / "__init__.py").is_file()


def test_no_flat_modules_left_beside_the_wings():
    flat = sorted(p.name for p in (ROOT / PACKAGE).glob("*.py"))
    assert flat == [
        "__init__.py",
        "_compat.py",
        "_progress.py",
        "errors.py",
    ]  # the floor: errors, _progress


def test_benchmark_scripts_do_not_import_each_other_in_a_cycle():
    scripts = {p.stem: p for p in (ROOT / "benchmarks").glob("*.py")}
    graph = {
        name: {
            t
            for t in imports_of(name, path, {n: p for n, p in scripts.items()})
            if t in scripts and t != name
        }
        for name, path in scripts.items()
    }
    assert cycles(graph) == []


def test_the_package_and_the_operator_commands_do_not_import_torchrl():
    """`import torchrl_aops` is lazy (PEP 562): an operator's `suggest` / `observe` / `status`
    and the selection wing start without torchrl; every public name still resolves."""
    from aops_helpers import fresh_python

    code = (
        "import sys\n"
        "import torchrl_aops\n"
        "from torchrl_aops import ActivePolicySelector\n"
        "import torchrl_aops.workflow.cli, torchrl_aops.workflow.operator\n"
        "assert 'torchrl' not in sys.modules\n"
        "missing = [n for n in torchrl_aops.__all__ if getattr(torchrl_aops, n, None) is None]\n"
        "assert not missing, missing\n"
        "assert set(torchrl_aops.__all__) <= set(dir(torchrl_aops))\n"
        "print('ok')\n"
    )
    assert fresh_python(code) == "ok"
