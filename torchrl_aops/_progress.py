"""The one progress bar of the package: rich, on stderr, or nothing at all.

Long work (FQE, the model-based estimate, a run's rollouts, reading MCAP files, training a
zoo) shows its progress through :func:`progress_bar`. It sits on the floor of the package
with the error tree (`tests/test_architecture.py`): it imports nothing of the package, and
rich only when a bar is shown, so every wing and adapter may use it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Literal

Columns = Literal["time_left", "count", "bytes"]

# Where every bar's state also goes, shown or not (a background process's estimates tell
# their parent how far they are): `None`, or a callable given a dict per advance.
_SINK: Callable[[dict[str, Any]], None] | None = None


def set_progress_sink(
    sink: Callable[[dict[str, Any]], None] | None,
) -> Callable[[dict[str, Any]], None] | None:
    """Send every bar's state to `sink` from now on (`None`: stop); returns the previous one.

    The sink gets `{"description", "completed", "total", "started"}` (`started`: the bar's
    `time.time()` at its start) after each advance, shown bar or not.
    """
    global _SINK
    previous, _SINK = _SINK, sink
    return previous


def throttled(
    sink: Callable[[dict[str, Any]], None], every: float = 1.0
) -> Callable[[dict[str, Any]], None]:
    """`sink`, called at most every `every` seconds, and always at a bar's end."""
    last = [0.0]

    def call(state: dict[str, Any]) -> None:
        now = time.time()
        if now - last[0] < every and state["completed"] < state["total"]:
            return
        last[0] = now
        sink(state)

    return call


def _columns(kind: Columns) -> tuple:
    from rich.progress import (
        BarColumn,
        DownloadColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    if kind == "time_left":  # rich's own: description, bar, percentage, time remaining
        return tuple(Progress.get_default_columns())
    if kind == "count":
        return (
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
        )
    if kind == "bytes":
        return (
            TextColumn("{task.description}"),
            BarColumn(),
            DownloadColumn(),
            TimeRemainingColumn(),
        )
    raise ValueError(f"Expected `columns` among 'time_left', 'count', 'bytes', got {kind!r}.")


@contextmanager
def progress_bar(
    enabled: bool,
    total: float,
    description: str,
    *,
    completed: float = 0,
    columns: Columns = "time_left",
    transient: bool = True,
) -> Iterator[Callable[..., None]]:
    """A progress bar of `total` steps on stderr while the block runs (stdout is for results).

    Args:
        enabled: show it; when `False` nothing is shown (and rich is not imported).
        total: the steps (items, bytes, frames) of the whole work.
        description: what the bar says at first.

    Keyword Args:
        completed: the steps already done (a resumed run).
        columns: `"time_left"` (percentage, time remaining), `"count"` (`done/total`,
            time elapsed) or `"bytes"` (sizes, time remaining).
        transient: remove the bar when the block ends (`False`: leave the last line).

    Yields:
        `advance(n=1, description=None)`: `n` more steps done, and the bar's new
        description if given.

    Examples:
        >>> with progress_bar(False, 10, "FQE") as advance:
        ...     advance(3, "FQE 3 policies training")
    """
    sink = _SINK
    state: dict[str, Any] = {"description": description, "completed": float(completed),
                             "total": float(total), "started": time.time()}  # fmt: skip

    def report(n: float, description: str | None) -> None:
        if sink is not None:
            state["completed"] = float(state["completed"]) + n
            if description is not None:
                state["description"] = description
            sink(dict(state))

    if not enabled:
        yield lambda n=1, description=None: report(n, description)
        return
    from rich.console import Console
    from rich.progress import Progress

    with Progress(*_columns(columns), transient=transient, console=Console(stderr=True)) as bar:
        task = bar.add_task(description, total=total, completed=int(completed))

        def advance(n: float = 1, description: str | None = None) -> None:
            if description is None:
                bar.update(task, advance=n)
            else:
                bar.update(task, advance=n, description=description)
            report(n, description)

        yield advance
