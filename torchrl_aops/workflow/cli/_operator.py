"""The operator in the loop: `suggest`, `observe`, `status`, `retract`, `release`.

Episodes run outside this process (a robot, a lab's scheduler) on a run prepared by
`select --budget 0`. These commands import no torchrl; `observe`, `retract` and
`release` no torch either: an operator runs them once per episode.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ._errors import _LIBRARY_ERRORS, _fail
from ._options import LockTimeout, OperatorOut, ReleaseSlots, ToleranceOption
from .app import app


@app.command()
def suggest(
    out: Path = OperatorOut,
    n: int = typer.Option(
        1,
        "--n",
        min=1,
        help="Number of slots to reserve: at most the budget left, or 1000 in a run without one.",
    ),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per line."),
    timeout: float = LockTimeout,
) -> None:
    """Reserve the next candidate(s) to run, each with its episode seed.

    Prints one line per slot: candidate, seed and checkpoint (with --json: an
    object with at least `candidate`, `checkpoint` and `seed`). Run each and
    report its return with `observe OUT CANDIDATE RETURN --seed SEED`.
    """
    from .. import operator

    try:
        slots = operator.suggest(out, n, timeout=timeout)
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    for slot in slots:
        if as_json:
            typer.echo(json.dumps(slot.to_dict()))
        else:
            typer.echo(f"{slot.candidate}\t{slot.seed}\t{slot.checkpoint}")


@app.command(context_settings={"ignore_unknown_options": True})
def observe(
    out: Path = OperatorOut,
    candidate: str = typer.Argument(..., help="Candidate id, as `suggest` prints it."),
    value: str = typer.Argument(..., metavar="RETURN", help="The episode's return (e.g. -141.7)."),
    seed: int | None = typer.Option(None, "--seed", min=0, help="Seed of the reserved slot."),
    observation_id: str | None = typer.Option(
        None, "--id", help="Unique id of the episode (default: episode-SEED); retries are no-ops."
    ),
    unplanned: bool = typer.Option(
        False, "--unplanned", help="Accept an episode that was not reserved by `suggest`."
    ),
    timeout: float = LockTimeout,
) -> None:
    """Record the return of an episode run elsewhere (idempotent by observation id).

    Refuses an unknown candidate, a non-finite return or one beyond 1e100 in
    magnitude, or a seed that was not reserved (unless --unplanned) with one
    line on stderr and exit code 2, leaving the state unchanged.
    """
    from .. import operator

    try:
        obs = operator.observe(
            out,
            candidate,
            value,
            seed=seed,
            observation_id=observation_id,
            unplanned=unplanned,
            timeout=timeout,
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    typer.echo(f"recorded {obs.id}: {obs.candidate} {obs.value:.6g} (seed {obs.seed})", err=True)


@app.command()
def status(
    out: Path = OperatorOut,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    timeout: float = LockTimeout,
    tolerance: float | None = ToleranceOption,
) -> None:
    """Show the recommendation, P(best), P(within the tolerance of the best), expected
    regret, rollouts and pending reservations."""
    from .. import operator

    try:
        st = operator.status(out, timeout=timeout, tolerance=tolerance)
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    if as_json:
        typer.echo(json.dumps(st.to_dict()))
        return
    budget = "" if st.budget is None else f" of budget {st.budget}"
    typer.echo(
        f"recommended {st.recommended} (posterior mean {st.posterior_mean:.4g} "
        f"± {st.posterior_std:.3g}, P(best) {st.probability_best:.2f}, P(within "
        f"{st.tolerance:.3g} of the best) {st.probability_good:.2f}, expected regret "
        f"{st.expected_regret:.3g}) after {st.num_rollouts} rollouts{budget}"
    )
    typer.echo(f"checkpoint: {st.checkpoint}")
    if st.ope_progress is not None:  # a `select` trains them beside its first episodes
        typer.echo(f"off-policy estimates: {st.ope_progress}")
    for cid, count in st.rollouts.items():
        typer.echo(f"  {cid}\t{count} rollouts")
    typer.echo(f"pending reservations: {len(st.pending)}")
    for p in st.pending:
        typer.echo(
            f"  {p['candidate']}\tseed {p['seed']}\treserved {_age(p['age_s'])} ago "
            f"({p['timestamp']})"
        )
    if st.retracted:
        typer.echo(f"retracted: {len(st.retracted)} ({', '.join(st.retracted[:5])}"
                   f"{', ...' if len(st.retracted) > 5 else ''})")  # fmt: skip


def _age(seconds: float) -> str:
    """`42s`, `7m05s`, `3h02m`, `2d04h`."""
    s = max(0, int(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


@app.command()
def retract(
    out: Path = OperatorOut,
    observation_id: str = typer.Argument(
        ..., metavar="ID", help="Id of the recorded return, as `observe` printed it."
    ),
    reason: str | None = typer.Option(None, "--reason", help="Why, kept with the retraction."),
    timeout: float = LockTimeout,
) -> None:
    """Withdraw a recorded return: kept in the log, marked, and no longer used.

    The retraction is an entry of the log (nothing is deleted), so `status`,
    `report` and `select --resume` read the run as if the return had never
    been observed. The id stays taken and the slot stays used: record the
    episode again under a new --id (or run a new one). Works on a run whose
    log holds a return the selector refuses.
    """
    from .. import operator

    try:
        obs = operator.retract(out, observation_id, reason=reason, timeout=timeout)
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    typer.echo(f"retracted {obs.id}: {obs.candidate} {obs.value:.6g} (seed {obs.seed})", err=True)


@app.command()
def release(
    out: Path = OperatorOut,
    seeds: list[int] | None = ReleaseSlots,
    all_unreported: bool = typer.Option(
        False, "--all-unreported", help="Release every pending slot."
    ),
    timeout: float = LockTimeout,
) -> None:
    """Free reserved slots that will never be run: no longer pending, nor counted in the budget.

    Prints one line per slot released now (candidate, seed); a slot released before is
    counted apart, unchanged. A slot that has a return cannot be released (retract the
    return instead).
    """
    from .. import operator

    try:
        released = operator.release(
            out, list(seeds or ()), all_unreported=all_unreported, timeout=timeout
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    before = [r for r in released if r["already_released"]]
    for r in released:
        if not r["already_released"]:
            typer.echo(f"{r['candidate']}\t{r['seed']}")
    again = f"; {len(before)} released before, unchanged" if before else ""
    typer.echo(f"released {len(released) - len(before)} slot(s){again}", err=True)
