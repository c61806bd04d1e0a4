"""Each run setting is declared once: its field of `RunSettings` or `RunOptions`.

Every flag of `select`, every argument of `select_checkpoints` and of the Trainer hook
that sets a run setting has the field's default, read from the field rather than copied
(no literal in the source where the field can be read). The checks are plain functions
run first on planted mismatches, so a check that cannot fail fails its own test (as
`tests/test_architecture.py` does for the layout).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import click
import typer.main

from torchrl_aops.workflow.cli import SETTING_FLAGS, app
from torchrl_aops.workflow.cli import _options as cli_options
from torchrl_aops.workflow.hook import _HOOK_NAMES, ActivePolicySelectorHook
from torchrl_aops.workflow.run.front import select_checkpoints
from torchrl_aops.workflow.settings import DEFAULT_BUDGET, RunOptions, RunSettings

REQUIRED: Any = dataclasses.MISSING

# `select_checkpoints`' names of the mapping settings (its names from before RunSettings).
FRONT_NAMES = {"fqe": "fqe_kwargs", "selector": "selector_kwargs", "model": "model_kwargs"}
# The command line's defaults of the fields a Python caller must give.
CLI_DEFAULTS = {"budget": DEFAULT_BUDGET}
# Flags that set part of a setting whose flag in SETTING_FLAGS is another one.
CLI_PARTS = {"backend_options": ("--episode-timeout", "--connect-timeout")}
# The hook's arguments without a default though the field has one, and why.
HOOK_REQUIRED = {"selector": "`selector_config` is the first positional argument; None: defaults"}
# Mapping settings: a flag or an argument that says "none given" with None (or `{}`), a literal.
NOTHING_GIVEN = frozenset({"fqe", "selector", "model", "backend_options", "ope_options"})
# Options of `select` that set no run setting: the run's inputs, outputs and gates.
NOT_SETTINGS = frozenset({
    "--policy-factory", "--dataset", "--dataset-option", "--dataset-download", "--mcap-spec",
    "--strict", "--record-mcap", "--overwrite", "--logger", "--logger-dir", "--exp-name",
    "--out", "--resume", "--fail-below", "--trust-pickles", "--follow-symlinks", "--top",
})  # fmt: skip


def field_defaults(*classes: type) -> dict[str, Any]:
    """Each field's default (a `default_factory`'s value), `REQUIRED` where there is none."""
    out: dict[str, Any] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                out[f.name] = f.default_factory()
            else:
                out[f.name] = REQUIRED
    return out


def _nothing(default: Any) -> bool:
    """An empty mapping, or the default SelectorConfig (`RunSettings.selector`'s default)."""
    from torchrl_aops.selection.config import SelectorConfig

    return (isinstance(default, Mapping) and not default) or default == SelectorConfig()


def _same(expected: Any, given: Any) -> bool:
    """The same default, type included; `None` (or `{}`) stands for nothing given: an empty
    mapping (`fqe_kwargs=None`) or the default selector config."""
    if given is None and _nothing(expected):
        return True
    if isinstance(given, Mapping) and not given and _nothing(expected):
        return True
    return type(expected) is type(given) and expected == given


def _show(default: Any) -> str:
    return "(required)" if default is REQUIRED else repr(default)


def _differs(name: str, where: str, expected: Any, given: Any) -> str | None:
    if (expected is REQUIRED) != (given is REQUIRED) or (
        expected is not REQUIRED and not _same(expected, given)
    ):
        return f"{name}: {where} defaults to {_show(given)}, the field to {_show(expected)}"
    return None


def argument_mismatches(
    fields: Mapping[str, Any],
    function: Callable[..., Any],
    names: Mapping[str, str],
    *,
    every: bool,
    required: Mapping[str, str] | None = None,
) -> list[str]:
    """Where `function`'s arguments differ from the fields' defaults.

    `names` maps a field to its argument where the names differ; with `every`, each field
    must have an argument; a field in `required` may have an argument without a default.
    """
    params = inspect.signature(function).parameters
    out = []
    for name, expected in fields.items():
        arg = names.get(name, name)
        if arg not in params:
            if every:
                out.append(f"{name}: no argument `{arg}`")
            continue
        given = params[arg].default
        given = REQUIRED if given is inspect.Parameter.empty else given
        if given is REQUIRED and name in (required or {}):
            continue
        problem = _differs(name, f"`{arg}`", expected, given)
        if problem:
            out.append(problem)
    return out


def _cli_form(default: Any) -> Any:
    """A field's default as its flag's: names comma-joined (`--ope fqe`), LOW,HIGH for a pair,
    `None` for nothing given (an empty mapping: no KEY=VALUE)."""
    if isinstance(default, tuple) and all(isinstance(v, str) for v in default):
        return ",".join(default)
    if isinstance(default, tuple):
        return "{:g},{:g}".format(*default)
    if _nothing(default):
        return None
    return default


def flag_mismatches(
    fields: Mapping[str, Any],
    command: click.Command,
    flags_of: Mapping[str, str],
    *,
    defaults: Mapping[str, Any],
    parts: Mapping[str, tuple[str, ...]],
    not_settings: frozenset[str],
) -> list[str]:
    """Where `command`'s flags and the fields disagree.

    Each field has one entry in `flags_of` (the CLI's table; `"--a or --b"` where each of two
    flags sets a key of a mapping), each flag it names is an option of `command` with the
    field's default (`defaults` for a field a Python caller must give), no flag sets two
    fields, and every option of `command` is a setting's or in `not_settings`.
    """
    options = {  # Typer's own copy of click's classes: told by their kind, not their class
        opt: p for p in command.params if p.param_type_name == "option" for opt in p.opts
    }
    out = []
    claimed: dict[str, str] = {}
    for name, default in fields.items():
        if name not in flags_of:
            out.append(f"{name}: no flag sets it")
            continue
        for flag in (*flags_of[name].split(" or "), *parts.get(name, ())):
            if flag in claimed:
                out.append(f"{name}: {flag} sets `{claimed[flag]}` too")
                continue
            claimed[flag] = name
            param = options.get(flag)
            if param is None:
                out.append(f"{name}: {flag} is no option of `{command.name}`")
                continue
            given = REQUIRED if param.required else param.default
            problem = _differs(name, flag, defaults.get(name, _cli_form(default)), given)
            if problem:
                out.append(problem)
    out += [f"{name}: a flag for no field" for name in flags_of if name not in fields]
    out += [
        f"{flag}: sets no field and is not known to set none"
        for flag in options
        if flag not in claimed and flag not in not_settings
    ]
    return out


def _literal(node: ast.expr) -> bool:
    try:
        ast.literal_eval(node)
    except ValueError:
        return False
    return True


def copied_defaults(source: str, arguments: Mapping[str, str], where: str) -> list[str]:
    """Defaults written as literals in `source` where the setting's field could be read.

    `arguments` maps an argument's name (of a function defined in `source`), or a flag of a
    `typer.Option(default, "--flag", ...)`, to its field. A literal is allowed for a field
    in `NOTHING_GIVEN` (None: none given), and `...` (required) for any: whether a field is
    required where it should be is the default checks'.
    """
    found: dict[str, ast.expr] = {}
    for node in ast.walk(ast.parse(textwrap.dedent(source))):
        if isinstance(node, ast.FunctionDef):
            a = node.args
            positional = [*a.posonlyargs, *a.args]
            for arg, default in zip(
                positional[len(positional) - len(a.defaults) :], a.defaults, strict=True
            ):
                found[arg.arg] = default
            for arg, default in zip(a.kwonlyargs, a.kw_defaults, strict=True):
                if default is not None:
                    found[arg.arg] = default
        elif (
            isinstance(node, ast.Call)
            and ast.unparse(node.func) == "typer.Option"
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
        ):
            found[str(node.args[1].value).split("/")[0]] = node.args[0]
    out = []
    for name, node in found.items():
        field = arguments.get(name)
        if field is None or not _literal(node) or field in NOTHING_GIVEN:
            continue
        if ast.literal_eval(node) is Ellipsis:
            continue
        out.append(f"{field}: {where} writes `{name}`'s default as {ast.unparse(node)}")
    return out


# ----------------------------------------------------------------- planted mismatches


@dataclasses.dataclass(frozen=True)
class _Planted:
    budget: int
    gamma: float = 0.99
    ope: tuple[str, ...] = ("fqe",)
    fqe: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def _planted_front(*, budget: int, gamma: float = 0.9, fqe_kwargs: Any = None) -> None:
    """`gamma`'s default is not the field's; `ope` is missing."""


def _planted_hook(*, budget: int = 5, gamma: int = 0, ope: tuple = ("fqe",)) -> None:
    """`budget` has a default where the field has none; `gamma` is an int 0."""


def test_the_argument_check_sees_planted_mismatches():
    fields = field_defaults(_Planted)
    assert fields == {"budget": REQUIRED, "gamma": 0.99, "ope": ("fqe",), "fqe": {}}
    assert argument_mismatches(fields, _planted_front, {"fqe": "fqe_kwargs"}, every=True) == [
        "gamma: `gamma` defaults to 0.9, the field to 0.99",
        "ope: no argument `ope`",
    ]
    assert argument_mismatches(fields, _planted_hook, {}, every=False) == [
        "budget: `budget` defaults to 5, the field to (required)",
        "gamma: `gamma` defaults to 0, the field to 0.99",
    ]


def test_the_flag_check_sees_planted_mismatches():
    command = click.Command(
        "select",
        params=[
            click.Option(["--budget"], default=7),
            click.Option(["--gamma"], default=0.9),
            click.Option(["--ope"], default="fqe"),
            click.Option(["--stray"], default=1),
            click.Option(["--out"], required=True),
        ],
    )
    flags_of = {"budget": "--budget", "gamma": "--gamma", "ope": "--gamma", "seed": "--seed"}
    found = flag_mismatches(
        field_defaults(_Planted), command, flags_of,
        defaults={"budget": 100}, parts={}, not_settings=frozenset({"--out"}),
    )  # fmt: skip
    assert found == [
        "budget: --budget defaults to 7, the field to 100",
        "gamma: --gamma defaults to 0.9, the field to 0.99",
        "ope: --gamma sets `gamma` too",
        "fqe: no flag sets it",
        "seed: a flag for no field",
        "--ope: sets no field and is not known to set none",
        "--stray: sets no field and is not known to set none",
    ]


def test_the_copy_check_sees_planted_literals():
    source = """
        def f(*, gamma=0.99, seed=RunSettings.seed, fqe_kwargs=None, env=...):
            pass
        Budget = typer.Option(100, "--budget", help="...")
        Progress = typer.Option(RunOptions.progress, "--progress/--no-progress")
        Steps = typer.Option(None, "--max-steps")
    """
    arguments = {"gamma": "gamma", "seed": "seed", "fqe_kwargs": "fqe", "env": "env"}
    arguments |= {"--budget": "budget", "--progress": "progress", "--max-steps": "max_steps"}
    assert copied_defaults(source, arguments, "f") == [
        "gamma: f writes `gamma`'s default as 0.99",
        "budget: f writes `--budget`'s default as 100",
        "max_steps: f writes `--max-steps`'s default as None",
    ]


# ------------------------------------------------------------------ the real ones

FIELDS = field_defaults(RunSettings, RunOptions)


def test_the_two_types_share_no_field_name():
    settings = {f.name for f in dataclasses.fields(RunSettings)}
    assert not settings & {f.name for f in dataclasses.fields(RunOptions)}
    assert set(CLI_DEFAULTS) <= {n for n, d in FIELDS.items() if d is REQUIRED}


def test_every_setting_has_one_flag_of_select_with_its_default():
    command = typer.main.get_command(app).commands["select"]  # type: ignore[attr-defined]
    found = flag_mismatches(
        FIELDS, command, SETTING_FLAGS,
        defaults=CLI_DEFAULTS, parts=CLI_PARTS, not_settings=NOT_SETTINGS,
    )  # fmt: skip
    assert found == []


def test_select_checkpoints_takes_every_setting_with_its_default():
    assert argument_mismatches(FIELDS, select_checkpoints, FRONT_NAMES, every=True) == []


def test_the_hook_takes_the_settings_it_has_with_their_defaults():
    hook = ActivePolicySelectorHook.__init__
    assert argument_mismatches(FIELDS, hook, _HOOK_NAMES, every=False, required=HOOK_REQUIRED) == []
    params = inspect.signature(hook).parameters
    taken = {name for name in FIELDS if _HOOK_NAMES.get(name, name) in params}
    # The deploy and stop rules, and what gives a return its meaning; not how a run spends
    # (nor `ope_wait`: the hook estimates each snapshot when it is added).
    assert FIELDS.keys() - taken == {"budget", "workers", "backend", "backend_options",
                                     "progress", "ope_wait"}  # fmt: skip


def test_no_entry_point_copies_a_default_it_could_read():
    def source(obj: Any) -> str:
        return inspect.getsource(obj)

    flags = {flag: name for name, f in SETTING_FLAGS.items() for flag in f.split(" or ")}
    found = [
        *copied_defaults(source(select_checkpoints), {FRONT_NAMES.get(n, n): n for n in FIELDS},
                         "select_checkpoints"),
        *copied_defaults(source(ActivePolicySelectorHook.__init__),
                         {_HOOK_NAMES.get(n, n): n for n in FIELDS}, "the hook"),
        *copied_defaults(Path(cli_options.__file__).read_text(), flags, "the CLI"),
    ]  # fmt: skip
    assert found == []
