"""The Typer app of `torchrl-aops`: its root options, the host libraries' logs, the entry point.

Every command's docstring is its help. Exit codes, the same for every command: 0
success, 1 a gate failed (`select --fail-below`), 2 a usage or data error (one line on
stderr naming the argument or file), 3 an internal error, 4 no candidate clears
`select --must-beat` (nothing to deploy; `report` of such a run too). A traceback is
printed only with `torchrl-aops --debug ...` (or `TORCHRL_AOPS_DEBUG=1`). stdout carries
only each command's result (the recommended path for `select`); logs and progress go to
stderr, without colour codes unless stderr is a terminal.

The commands are registered by the modules beside this one (`_select.py`, `_offline.py`,
`_report.py`, `_operator.py`), imported by the package in the order `--help` lists them.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings

import typer

from ._errors import _Commands

__all__ = ["app", "main", "quiet_host_logs"]


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is at the time (a test runner may swap it)."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


# Commands that never import torchrl (an operator runs them once per episode; they start fast).
_LIGHT_COMMANDS = frozenset({"suggest", "observe", "status", "retract", "release"})


def quiet_host_logs(verbose: bool, *, import_torchrl: bool = True) -> None:
    """Host libraries' logs to stderr, plain unless it is a terminal; INFO only with --verbose.

    torchrl replaces every handler of its logger when it is imported (and writes INFO lines,
    in colour, to stdout), so it is imported first; processes started by this one (episode
    workers) get the same settings through torchrl's own environment variables.
    """
    os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
    if not verbose:
        os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    if import_torchrl:
        import torchrl  # noqa: F401  (its import-time logging set-up, before ours)
    logger = logging.getLogger("torchrl")
    for handler in list(logger.handlers):
        if type(handler) is logging.StreamHandler or isinstance(handler, _StderrHandler):
            logger.removeHandler(handler)  # torchrl's own handler writes to stdout
    handler = _StderrHandler()
    if not sys.stderr.isatty():
        handler.setFormatter(logging.Formatter("%(name)s %(levelname)s: %(message)s"))
    level = logging.INFO if verbose else logging.WARNING
    handler.setLevel(level)
    logger.setLevel(level)
    logger.addHandler(handler)
    # dm_control imports glfw, which warns on a machine without a display; episodes
    # are not rendered, so it is harmless (set MUJOCO_GL=egl to render headless).
    warnings.filterwarnings("ignore", message=r".*DISPLAY environment variable is missing")


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"torchrl-aops {version('torchrl_aops')}")
        raise typer.Exit()


app = typer.Typer(
    name="torchrl-aops",
    help="Active offline policy selection: pick the best checkpoint with few online rollouts.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    cls=_Commands,
)


@app.callback()
def _root(
    ctx: typer.Context,
    debug: bool = typer.Option(
        False, "--debug", help="Print tracebacks and the host libraries' INFO logs (stderr)."
    ),
    verbose: bool = typer.Option(
        False, "--verbose", help="Show the host libraries' INFO logs (torchrl's; stderr)."
    ),
    version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """Active offline policy selection: pick the best checkpoint with few online rollouts.

    Exit codes: 0 ok, 1 gate failed (--fail-below), 2 usage or data error, 3 internal error,
    4 no candidate clears --must-beat.
    """
    ctx.obj = {"debug": debug or bool(os.environ.get("TORCHRL_AOPS_DEBUG"))}
    quiet_host_logs(
        verbose or ctx.obj["debug"], import_torchrl=ctx.invoked_subcommand not in _LIGHT_COMMANDS
    )


def main() -> None:
    """Console entry point `torchrl-aops` (exit codes: see the module docstring)."""
    app()
