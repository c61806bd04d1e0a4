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


@pytest.mark.parametrize("shown", [False, True])
def test_a_sink_gets_every_bars_state_shown_or_not(monkeypatch, shown):
    console = Console(file=io.StringIO(), force_terminal=False, width=120)
    monkeypatch.setattr("rich.console.Console", lambda **kwargs: console)
    got: list[dict] = []
    previous = _progress.set_progress_sink(got.append)
    try:
        with progress_bar(shown, 10, "FQE", completed=1) as advance:
            advance(4, "FQE 3/4 policies training")
            advance(5)
    finally:
        assert _progress.set_progress_sink(previous) == got.append
    assert [(s["completed"], s["description"]) for s in got] == [
        (5.0, "FQE 3/4 policies training"), (10.0, "FQE 3/4 policies training")
    ]  # fmt: skip
    assert all(s["total"] == 10.0 and s["started"] > 0 for s in got)
    with progress_bar(shown, 3, "after") as advance:  # no sink: nothing is sent
        advance()
    assert len(got) == 2


def test_a_throttled_sink_drops_states_within_its_interval_but_never_the_end():
    from torchrl_aops._progress import throttled

    got = []
    sink = throttled(got.append, every=3600.0)
    for done in range(5):
        sink({"completed": done, "total": 4})
    assert [s["completed"] for s in got] == [0, 4]  # the first, then only the bar's end
