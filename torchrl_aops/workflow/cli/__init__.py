"""`torchrl-aops`: pick the checkpoint to deploy from the command line.

A thin Typer layer over :mod:`torchrl_aops.workflow.run` and
:mod:`torchrl_aops.workflow.report`; every command's docstring is its help. Needs the
`cli` extra (`pip install torchrl_aops[cli]`).

Exit codes (the same for every command, set in one place, `_errors.py`):
0 success, 1 a gate failed (`select --fail-below`), 2 a usage or data error
(one line on stderr naming the argument or file), 3 an internal error, 4 no candidate
clears `select --must-beat` (nothing to deploy; `report` of such a run too). A
traceback is printed only with `torchrl-aops --debug ...` (or
`TORCHRL_AOPS_DEBUG=1`). stdout carries only each command's result (the
recommended path for `select`); logs and progress go to stderr, without
colour codes unless stderr is a terminal.

The package, one file per part: :mod:`~torchrl_aops.workflow.cli.app` (the Typer app,
its root options, :func:`main`), `_errors.py` (exit codes, the error -> exit code rule),
`_options.py` (every option and argument, declared once), `_parse.py` (flags to the
library's values; :data:`SETTING_FLAGS`), `_output.py` (the report's table, the CI
summary), and the commands: `_select.py` (`select`), `_offline.py` (`fqe`,
`fingerprint`), `_report.py` (`report`), `_operator.py` (`suggest`, `observe`,
`status`, `retract`, `release`).
"""

from __future__ import annotations

# torch, torchrl and GPyTorch are imported only by the commands that use them: `--help`,
# `--version` and the operator's `observe`, `retract`, `release` import none of them, and
# `suggest` and `status` only the selector's torch and GPyTorch (benchmarks/cli_startup.py).
# The command modules register their commands on `app` when imported, in this order (the
# order of `--help`).
# isort: off
from . import _select, _offline, _report, _operator  # noqa: F401

# isort: on
from ._errors import EXIT_DATA as EXIT_DATA
from ._errors import EXIT_GATE as EXIT_GATE
from ._errors import EXIT_INTERNAL as EXIT_INTERNAL
from ._errors import EXIT_NONE_QUALIFIES as EXIT_NONE_QUALIFIES
from ._errors import EXIT_OK as EXIT_OK
from ._parse import SETTING_FLAGS as SETTING_FLAGS
from .app import app as app
from .app import main as main
from .app import quiet_host_logs as quiet_host_logs

__all__ = [
    "EXIT_DATA",
    "EXIT_GATE",
    "EXIT_INTERNAL",
    "EXIT_NONE_QUALIFIES",
    "EXIT_OK",
    "SETTING_FLAGS",
    "app",
    "main",
    "quiet_host_logs",
]
