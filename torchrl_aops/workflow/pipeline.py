"""Deprecated: the end-to-end run moved to :mod:`torchrl_aops.workflow.run` (0.2).

Every name of this module is read from its new place, with a `DeprecationWarning`; the
alias goes in 0.3. :class:`~torchrl_aops.workflow.run.steps.SelectionRun` and
:class:`~torchrl_aops.workflow.run.steps.SelectionResult` are in `workflow.run.steps`,
:func:`~torchrl_aops.workflow.run.front.select_checkpoints`, `load_candidates` and
`load_selector` in `workflow.run.front`, :func:`~torchrl_aops.selection.posterior.deploy_decision`
in `selection.posterior`, :func:`~torchrl_aops.workflow.run.rewrite.rewrite_report` in
`workflow.run.rewrite`; `RunDir`, `LoadedRun` and `load_run` in `workflow.rundir`,
`RunSettings` and `RunOptions` in `workflow.settings` (most also in `torchrl_aops`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._moved import moved

if TYPE_CHECKING:  # for type checkers and IDEs: the names at their new place
    from ..selection.posterior import deploy_decision as deploy_decision
    from .run.front import load_candidates as load_candidates
    from .run.front import load_selector as load_selector
    from .run.front import select_checkpoints as select_checkpoints
    from .run.rewrite import rewrite_report as rewrite_report
    from .run.steps import SelectionResult as SelectionResult
    from .run.steps import SelectionRun as SelectionRun
    from .rundir import LoadedRun as LoadedRun
    from .rundir import RunDir as RunDir
    from .rundir import load_run as load_run
    from .settings import RunOptions as RunOptions
    from .settings import RunSettings as RunSettings


__all__ = [
    "LoadedRun",
    "RunDir",
    "RunOptions",
    "RunSettings",
    "SelectionResult",
    "SelectionRun",
    "deploy_decision",
    "load_candidates",
    "load_run",
    "load_selector",
    "rewrite_report",
    "select_checkpoints",
]

__getattr__, __dir__ = moved(
    __name__,
    {
        "LoadedRun": "rundir",
        "RunDir": "rundir",
        "RunOptions": "settings",
        "RunSettings": "settings",
        "SelectionResult": "run.steps",
        "SelectionRun": "run.steps",
        "deploy_decision": "torchrl_aops.selection.posterior",
        "load_candidates": "run.front",
        "load_run": "rundir",
        "load_selector": "run.front",
        "rewrite_report": "run.rewrite",
        "select_checkpoints": "run.front",
    },
)
