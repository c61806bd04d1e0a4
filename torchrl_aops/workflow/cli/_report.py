"""`report`: the report written again from a run's saved state, finished or not."""

from __future__ import annotations

from pathlib import Path

import typer

from ._errors import EXIT_NONE_QUALIFIES
from ._options import ReportOut, Top, _choice
from ._output import _print_table
from .app import app


@app.command()
def report(
    out: Path = ReportOut,
    top: int = Top,
    fmt: str = typer.Option(
        "text",
        "--format",
        callback=lambda v: _choice(v, ("text", "markdown", "json"), "--format"),
        help="stdout: text (the recommended path; the table on stderr), markdown (the summary, "
        "e.g. >> $GITHUB_STEP_SUMMARY) or json (report.json).",
    ),
) -> None:
    """Rewrite OUT/report.json and OUT/report.png from the saved state of a run, finished or not.

    Prints the path of the checkpoint to deploy (--format text), the markdown
    summary (--format markdown) or the report's JSON (--format json). The deploy
    rule, --must-beat and --confidence are those the run recorded in report.json;
    with text, when no candidate clears the bar it prints no path and exits with
    code 4, as `select` did.
    """
    from ..report import markdown_summary
    from ..run.rewrite import rewrite_report
    from ..rundir import RunDir

    run, data = rewrite_report(out)
    path = RunDir(out).report_file
    if fmt == "json":
        typer.echo(path.read_text().rstrip("\n"))
        return
    if fmt == "markdown":
        typer.echo(markdown_summary(data, top=top), nl=False)
        return
    _print_table(path, top)
    typer.echo(f"report: {path} ({len(run.selector.history)} rollouts)", err=True)
    rec = data["recommendation"]
    if not rec.get("qualifies", True):
        typer.echo("NONE QUALIFIES: nothing to deploy.", err=True)
        raise typer.Exit(EXIT_NONE_QUALIFIES)
    typer.echo(run.recommended_path(int(rec["index"])))
