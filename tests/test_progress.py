"""The one progress bar (`torchrl_aops/_progress.py`): nothing when off, rich on stderr when on."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from rich.console import Console

from torchrl_aops import _progress
from torchrl_aops._progress import progress_bar


def test_an_off_bar_shows_nothing_and_imports_no_rich():
    code = (
        "import sys\n"
        "from torchrl_aops._progress import progress_bar\n"
        "with progress_bar(False, 10, 'FQE') as advance:\n"
        "    advance(3, 'FQE 3 policies training')\n"
        "    advance()\n"
        "print('rich' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False" and out.stderr == ""


@pytest.mark.parametrize("columns", ["time_left", "count", "bytes"])
def test_a_bar_counts_its_steps_and_takes_the_new_description(monkeypatch, columns):
    console = Console(file=io.StringIO(), force_terminal=False, width=120)
    monkeypatch.setattr("rich.console.Console", lambda **kwargs: console)
    with progress_bar(True, 10, "rollouts", completed=2, columns=columns, transient=False) as bar:
        bar(3)
        bar(1, "rollouts (best: a)")
    text = console.file.getvalue()
    assert "rollouts (best: a)" in text
    if columns == "count":
        assert "6/10" in text


def test_an_unknown_kind_of_columns_is_refused():
    with pytest.raises(ValueError, match="Expected `columns` among"):
        _progress._columns("percent")  # type: ignore[arg-type]
