"""What the commands print: the report's table, and the CI job's summary page."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from ...errors import AopsError
from ..settings import REPORT_TOP
from ._errors import _one_line


def _print_table(report_path: Path, top: int) -> None:
    from ..report import summary_table

    if top:
        typer.echo(summary_table(json.loads(Path(report_path).read_text()), top=top), err=True)


def _step_summary_target() -> Path | None:
    """`$GITHUB_STEP_SUMMARY`, checked before any work; `None` (and a warning) if unwritable.

    The summary is a courtesy to the CI page: a file that cannot be written is a warning,
    never a change to the gate's answer (the exit code and the pick on stdout).
    """
    target = os.environ.get("GITHUB_STEP_SUMMARY")
    if not target:
        return None
    from ..files import check_output_file

    try:
        return check_output_file(target, option="GITHUB_STEP_SUMMARY", overwrite=True)
    except AopsError as err:
        _warn_summary(target, err)
        return None


def _warn_summary(target: str | Path, err: BaseException) -> None:
    typer.echo(
        f"Warning: the job summary GITHUB_STEP_SUMMARY={str(target)!r} cannot be written "
        f"({_one_line(err)}); it is skipped, the result stands.",
        err=True,
    )


def _write_step_summary(target: Path | None, report_path: Path, top: int) -> None:
    """Append the markdown summary to the CI job's page (`$GITHUB_STEP_SUMMARY`), if any."""
    if target is None:
        return
    from ..report import markdown_summary

    text = markdown_summary(json.loads(Path(report_path).read_text()), top=top or REPORT_TOP)
    try:
        with open(target, "a", encoding="utf-8") as f:
            f.write(text + "\n")
    except OSError as err:  # it changed since the check: still only a warning
        _warn_summary(target, err)
