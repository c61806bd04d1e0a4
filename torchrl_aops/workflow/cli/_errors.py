"""The command line's exit codes, and the one place where an error becomes one.

0 success, 1 a gate failed (`select --fail-below`), 2 a usage or data error (one line on
stderr naming the argument or file), 3 an internal error, 4 no candidate clears
`select --must-beat`. The error tree (:mod:`torchrl_aops.errors`) and what the system
says of a file it names are the user's to fix (exit 2); anything else is a bug (exit 3),
even a bare `ValueError` or `KeyError`.
"""

from __future__ import annotations

import os
import traceback
from typing import Any

import typer
from typer.core import TyperGroup

from ...errors import AopsError
from ._parse import _FLAG_OF

EXIT_OK, EXIT_GATE, EXIT_DATA, EXIT_INTERNAL, EXIT_NONE_QUALIFIES = 0, 1, 2, 3, 4

# What is the user's to fix (exit 2, one line): the error tree, and what the system says
# of a file it names (permissions, a full disk, a missing path). Anything else is a bug of
# ours or of a library we call (exit 3), even a bare ValueError or KeyError. Commands that
# clean up first catch these (`_fail` re-raises an OSError that names no file).
_LIBRARY_ERRORS = (AopsError, OSError)


def _is_users(err: BaseException) -> bool:
    if isinstance(err, AopsError):
        return True
    return isinstance(err, OSError) and err.filename is not None


def _fail(err: BaseException) -> BaseException:
    """One `Error: ...` line on stderr and exit 2 for the user's errors; others go on as bugs.

    Commands that catch errors to clean up first end with `raise _fail(err) from None`.
    """
    if not _is_users(err):
        return err  # re-raised: `_Commands` reports it as an internal error (exit 3)
    typer.echo(f"Error: {_user_message(err)}", err=True)
    return typer.Exit(EXIT_DATA)


def _user_message(err: BaseException) -> str:
    """The error on one line, the argument it names written as its flag (`seed` -> --seed)."""
    message = _one_line(err)
    name = getattr(err, "argument", None)
    flag = _FLAG_OF.get(name) if isinstance(name, str) else None
    return message.replace(f"`{name}`", flag) if flag else message


def _one_line(err: BaseException) -> str:
    message = err.args[0] if isinstance(err, KeyError) and err.args else err
    return " ".join(str(message).split())


def _is_cli_exception(err: BaseException) -> bool:
    # click's (or typer's vendored click's) UsageError and kin carry their own exit code.
    return hasattr(err, "exit_code") and type(err).__module__.startswith(("click", "typer"))


class _Commands(TyperGroup):
    """Every command runs through here: the one place where errors become exit codes."""

    # typer types `ctx` as its vendored click's Context (typer.Context's base, not exported).
    def invoke(self, ctx: typer.Context) -> Any:  # type: ignore[override]
        debug = bool(os.environ.get("TORCHRL_AOPS_DEBUG"))
        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort):
            raise
        except Exception as err:
            if _is_cli_exception(err):  # usage errors: typer prints them and exits 2
                raise
            self._exit_for(err, debug or bool((ctx.obj or {}).get("debug")))
        except KeyboardInterrupt:
            typer.echo("Interrupted.", err=True)
            raise typer.Exit(130) from None

    @staticmethod
    def _exit_for(err: Exception, debug: bool) -> None:
        if debug:
            traceback.print_exc()
        if _is_users(err):
            raise _fail(err) from None
        typer.echo(
            f"Internal error: {type(err).__name__}: {_one_line(err)[:500]}. This is a bug in "
            "torchrl-aops or a library it uses; rerun with `torchrl-aops --debug ...` for the "
            "traceback and report it.",
            err=True,
        )
        raise typer.Exit(EXIT_INTERNAL) from None
