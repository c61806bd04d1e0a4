"""A run's report written again from its saved state (`torchrl-aops report`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ...selection.posterior import deploy_decision
from ..rundir import LoadedRun, RunDir, load_run
from ..settings import RunOptions, RunSettings
from ._say import say

__all__ = ["rewrite_report"]


def rewrite_report(out_dir: str | os.PathLike) -> tuple[LoadedRun, dict[str, Any]]:
    """Rewrite `report.json` and `report.png` from the saved state of a run (`torchrl-aops report`).

    The deploy rule, bar and confidence are those the run recorded (`report.json`'s
    `metadata.deploy`; the paper's rule when there is none) and the decision is made
    again on the posterior of the saved state, with the run's seed: on a finished run it
    is the run's own. The run's `metadata` and `timings` are carried over.

    Returns:
        The run (:func:`load_run`) and the report's content.

    Raises:
        ValueError: `out_dir` holds no selection state, or one without distances yet.
    """
    from ..report import report_data, save_report

    run = load_run(out_dir)
    previous = _previous_report(RunDir(out_dir).report_file)
    metadata = dict(previous.get("metadata") or {})
    rule = metadata.get("deploy") or {}
    decision = deploy_decision(
        run.selector,
        rule=rule.get("rule", "mean"),
        must_beat=rule.get("must_beat"),
        confidence=rule.get("confidence", RunOptions.confidence),
        seed=int(run.config.get("seed", RunSettings.seed)),
    )
    data = report_data(
        run.selector,
        candidates=run.candidates,
        timings=previous.get("timings"),
        metadata={
            **metadata,
            "retractions": run.retractions,
            **({"deploy": decision} if rule else {}),
        },
        trace=run.trace,
        decision=decision,
    )
    save_report(data, out_dir)
    return run, data


def _previous_report(path: Path) -> dict[str, Any]:
    """The content of the `report.json` a run wrote (`{}`: none, or not one we can read)."""
    if not path.is_file():
        return {}
    from .._safe_read import read_json

    try:
        data = read_json(path)
    except ValueError as err:
        say(f"{err} Rewriting it with the paper's deploy rule.")
        return {}
    return data if isinstance(data, dict) else {}
