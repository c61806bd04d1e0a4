"""The selection report: `report.json` (every number) and `report.png` (the paper's plot).

The plot follows the qualitative figure of A-OPS (Konyushova et al., 2021):
for each candidate, its OPE estimate, the returns observed online, and the
posterior mean with one standard deviation; the recommendation is marked.

A sweep of hundreds or thousands of checkpoints does not fit in one row of
error bars: above `max_candidates_plotted` candidates the plot shows the top
candidates (by posterior mean and by probability of being the best) and,
beside them, the distribution of everyone's posterior mean and OPE value;
:func:`summary_table` prints the same top rows and a line for the rest.
`report.json` keeps every candidate either way.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ..errors import ArgumentError
from ._report_plot import MAX_CANDIDATES_PLOTTED, _decision, _plot, _qualifies, top_candidates
from .files import atomic_write_text
from .ope_sources import SOURCES
from .rundir import RunDir
from .settings import REPORT_TOP

__all__ = [
    "markdown_summary",
    "report_data",
    "save_report",
    "summary_table",
    "top_candidates",
    "write_report",
]

FORMAT = "torchrl_aops.workflow.report"
FORMAT_VERSION = 1


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _record(candidate: Any) -> dict[str, Any]:
    if candidate is None:
        return {}
    if hasattr(candidate, "to_dict"):
        return dict(candidate.to_dict())
    return dict(candidate)


def _source_names(records: Sequence[Mapping[str, Any]] | None, m: int) -> list[str]:
    """The names of the selector's `m` OPE rows: `fqe`, `model` in a run, else `ope`, `ope_0`..."""
    if records is not None:
        names = [
            s.name for s in SOURCES.values() if any(r.get(s.value_key) is not None for r in records)
        ]
        if len(names) == m:
            return names
    return ["ope"] if m == 1 else [f"ope_{i}" for i in range(m)]


def _estimates(
    info: Mapping[str, Any], sources: Sequence[str], ope: list, stderr: list | None
) -> dict[str, dict[str, Any]]:
    """Each OPE source's value, stderr and diagnostics for one candidate (`None`: none).

    A source the run recorded but that no candidate kept an estimate of (all diverged)
    is there too, with its diagnostics, so a candidate without OPE says why.
    """
    out = {
        name: {"value": ope[m], "stderr": None if stderr is None or ope[m] is None else stderr[m]}
        for m, name in enumerate(sources)
    }
    for source in SOURCES.values():
        name = source.name
        if name not in out and source.value_key in info:
            out[name] = {"value": None, "stderr": None}
        if name in out:
            out[name].update({d: info.get(f"{name}_{d}") for d in source.diagnostics})
    return out


def _leaned_on(selector: Any, sources: Sequence[str]) -> list[dict[str, float] | None]:
    """Per candidate, the share of its posterior mean from each kind of observation.

    `None` for all with a model that cannot say (a custom model without
    `observation_influence`), and for a candidate whose mean no observation moves.
    """
    model = getattr(selector, "model", None)
    if getattr(model, "observation_influence", None) is None:
        return [None] * selector.num_policies
    return [
        None if row is None else {k: float(v) for k, v in row.items()}
        for row in selector.observation_influence().leaned_on(sources)
    ]


def summary_table(data: Mapping[str, Any], *, top: int = REPORT_TOP) -> str:
    """A text table of the top candidates (see :func:`top_candidates`) and a line for the rest.

    With a deploy rule (`metadata.deploy`) and a bar, a `P(>bar)` column, and a last line
    with the decision; `*` marks the candidate to deploy (none when none qualifies).

    Args:
        data: the content of `report.json` (:func:`report_data`).
        top: candidates taken by posterior mean and by probability of being best.

    Examples:
        >>> import torch
        >>> from torchrl_aops import ActivePolicySelector
        >>> x = torch.linspace(0, 1, 50).unsqueeze(-1)
        >>> sel = ActivePolicySelector(torch.cdist(x, x), ope=torch.linspace(0, 1, 50), seed=0)
        >>> lines = summary_table(report_data(sel), top=2).splitlines()
        >>> len(lines) <= 1 + 5 + 1, lines[-1].split()[2]  # header, top rows, the rest
        (True, 'others:')
    """
    rows = data["candidates"]
    shown = top_candidates(data, top)
    rec = int(data["recommendation"]["index"]) if _qualifies(data) else -1
    name_w = max([9] + [len(str(rows[i]["name"])) for i in shown])
    extra = [(head, [cell(rows[i], "-") for i in shown]) for head, cell in _columns(data)]
    widths = [max([len(head)] + [len(c) for c in cells]) for head, cells in extra]
    lines = [
        f"{'':2}{'candidate':<{name_w}}  {'posterior':>17}  {'P(best)':>7}  {'OPE':>9}  "
        + "".join(f"{head:>{w}}  " for (head, _), w in zip(extra, widths, strict=True))
        + f"{'rollouts':>8}  {'mean return':>11}"
    ]
    for n, i in enumerate(shown):
        r = rows[i]
        mean_ret = r["mean_return"]
        lines.append(
            f"{'*' if i == rec else ' ':2}{str(r['name']):<{name_w}}  "
            f"{r['posterior_mean']:>9.4g} ± {r['posterior_std']:<6.3g}  "
            f"{r['probability_best']:>7.3f}  {_ope_text(r['ope'], '-'):>9}  "
            + "".join(f"{cells[n]:>{w}}  " for (_, cells), w in zip(extra, widths, strict=True))
            + f"{r['num_rollouts']:>8d}  {'-' if mean_ret is None else f'{mean_ret:.4g}':>11}"
        )
    rest = [rows[i] for i in range(len(rows)) if i not in set(shown)]
    if rest:
        means = sorted(r["posterior_mean"] for r in rest)
        lines.append(
            f"{'':2}... {len(rest)} others: posterior mean {means[0]:.4g} .. "
            f"{means[len(means) // 2]:.4g} (median) .. {means[-1]:.4g}, P(best) "
            f"{sum(r['probability_best'] for r in rest):.3f} in all, rollouts "
            f"{sum(r['num_rollouts'] for r in rest)}"
        )
    decided = _decision_line(data, code=False)
    return "\n".join(lines + _run_notes(data) + ([decided] if decided else []))


def _diagnostic(row: Mapping[str, Any], source: str, name: str) -> Any:
    """One OPE source's diagnostic in a report row (`None` when it has none)."""
    return ((row.get("estimates") or {}).get(source) or {}).get(name)


def _ope_share(row: Mapping[str, Any]) -> float | None:
    """The share of the row's posterior mean that came from OPE (`None`: no OPE in the run)."""
    leaned = row.get("leaned_on")
    if not leaned:
        return None
    shares = [v for k, v in leaned.items() if k not in ("returns", "other_returns")]
    return float(sum(shares)) if shares else None


def _flags(row: Mapping[str, Any]) -> str:
    """`fqe:div` (diverged: no estimate) and `fqe:early` (early stopping) of a row's sources."""
    out = []
    for source, est in (row.get("estimates") or {}).items():
        if (est or {}).get("diverged"):
            out.append(f"{source}:div")
        elif (est or {}).get("stopped_early"):
            out.append(f"{source}:early")
    return ",".join(out)


def _ope_text(ope: Any, missing: str) -> str:
    """A row's OPE value, or its sources' values joined by `/` (`missing` for none)."""
    if isinstance(ope, list):
        return "/".join(_cell(v, ".4g", missing) for v in ope)
    return _cell(ope, ".4g", missing)


def _cell(value: Any, fmt: str, missing: str) -> str:
    return format(value, fmt) if isinstance(value, (int, float)) else missing


def _diagnostic_columns(rows: Sequence[Mapping[str, Any]]) -> list[tuple[str, Any]]:
    """The tables' diagnostic columns that some row fills: `(header, cell(row, missing))`."""
    columns = [
        ("TD err", lambda r, m: _cell(_diagnostic(r, "fqe", "td_error"), ".3g", m)),
        ("disagr.", lambda r, m: _cell(_diagnostic(r, "model", "disagreement"), ".3g", m)),
        ("OPE share", lambda r, m: _cell(_ope_share(r), ".0%", m)),
        ("flags", lambda r, m: _flags(r) or m),
    ]
    return [(head, cell) for head, cell in columns if any(cell(r, None) for r in rows)]


def _run_notes(data: Mapping[str, Any]) -> list[str]:
    """The run's warnings (`metadata.warnings`) and OPE sources that diverged, a line each."""
    meta = data.get("metadata") or {}
    lines = [f"warning: {w}" for w in meta.get("warnings") or ()]
    if meta.get("retractions"):
        lines.append(
            f"{meta['retractions']} return(s) retracted: not in the posterior, marked "
            "`retracted` in the trace"
        )
    return lines + _diverged_notes(data["candidates"])


def _diverged_notes(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """A line per OPE source that diverged for some candidate: kept, with no estimate."""
    notes = []
    for source in dict.fromkeys(s for r in rows for s in r.get("estimates") or {}):
        bad = [str(r["name"]) for r in rows if _diagnostic(r, source, "diverged")]
        if bad:
            names = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
            notes.append(
                f"{source} diverged for {len(bad)} candidate(s) ({names}): kept, with no "
                f"{source} estimate ({source}:div)."
            )
    return notes


def _columns(data: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """The tables' optional columns: `P(>bar)` with a bar, then the diagnostics."""
    rows = data["candidates"]
    bar = (_decision(data) or {}).get("must_beat")
    above = []
    if isinstance(bar, (int, float)) and any(r.get("probability_above") is not None for r in rows):
        above = [(f"P(>{bar:g})", lambda r, m: _cell(r.get("probability_above"), ".3f", m))]
    return above + _diagnostic_columns(rows)


def _decision_line(data: Mapping[str, Any], *, code: bool) -> str | None:
    """One line with the deploy rule, its bar and confidence, what it decided and its regret.

    `None` for the paper's rule without a bar (no `metadata.deploy`); `code`: names in
    backticks (markdown).
    """
    d = _decision(data)
    if d is None:
        return None
    rule, conf, bar = d.get("rule", "mean"), d.get("confidence"), d.get("must_beat")
    how = f"`{rule}`" if code else rule
    if rule == "lcb":
        how += f" at confidence {_num(conf, 'g')}"
    if isinstance(bar, (int, float)):
        how += f", must beat {bar:g} with P >= {_num(conf, 'g')}"
    rows = data["candidates"]
    if d.get("qualifies", True):
        k = int(data["recommendation"]["index"])
        name = _md(rows[k]["name"]) if code else str(rows[k]["name"])
        what = f"deploy `{name}`" if code else f"deploy {name}"
        if rows[k].get("probability_above") is not None:
            what += f" (P(>{bar:g}) {rows[k]['probability_above']:.3f})"
    else:
        top = max((r.get("probability_above") or 0.0 for r in rows), default=0.0)
        what = f"none qualifies (the highest P(>{bar:g}) is {top:.3f}): nothing to deploy"
    return f"Decision: rule {how}: {what}; expected regret {_num(d.get('expected_regret'), '.3g')}."


def _md(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _num(value: Any, fmt: str = ".4g") -> str:
    return "–" if not isinstance(value, (int, float)) else format(value, fmt)


def markdown_summary(data: Mapping[str, Any], *, top: int = REPORT_TOP) -> str:
    """The report as GitHub-flavoured markdown, for a CI job's summary (`$GITHUB_STEP_SUMMARY`).

    A heading with the candidate to deploy (or "none qualifies" when none clears the
    bar), one line with its posterior, P(best), expected regret and the rollouts
    spent, with a deploy rule one line with its decision, and the table of
    :func:`summary_table` (the top candidates, a line for the rest).

    Args:
        data: the content of `report.json` (:func:`report_data`).
        top: candidates taken by posterior mean and by probability of being best.

    Examples:
        >>> import torch
        >>> from torchrl_aops import ActivePolicySelector
        >>> sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0],
        ...                            names=["a", "b|c"])
        >>> print(markdown_summary(report_data(sel)).splitlines()[0])
        ### torchrl-aops: deploy `b\|c`
    """
    rows = data["candidates"]
    rec, qualifies = data["recommendation"], _qualifies(data)
    posterior = (
        f"Posterior mean **{_num(rec['posterior_mean'])}** ± {_num(rec['posterior_std'], '.3g')}, "
        f"P(best) {_num(rec['probability_best'], '.2f')}"
    )
    if qualifies:
        lines = [
            f"### torchrl-aops: deploy `{_md(rec['name'])}`",
            "",
            f"{posterior}, expected regret {_num(rec.get('expected_regret'), '.3g')}; "
            f"{data['num_rollouts']} rollouts over {data['num_candidates']} candidates."
            + (f" Checkpoint: `{_md(rec['path'])}`." if rec.get("path") else ""),
        ]
    else:
        d = _decision(data) or {}
        lines = [
            f"### torchrl-aops: none qualifies (P(value > {_num(d.get('must_beat'), 'g')}) >= "
            f"{_num(d.get('confidence'), 'g')})",
            "",
            f"Nothing to deploy. The highest posterior mean is `{_md(rec['name'])}`'s: "
            f"{posterior[0].lower()}{posterior[1:]}; {data['num_rollouts']} rollouts over "
            f"{data['num_candidates']} candidates.",
        ]
    decided = _decision_line(data, code=True)
    if decided:
        lines += ["", decided]
    if top <= 0:
        return "\n".join(lines) + "\n"
    shown = top_candidates(data, top)
    extra = _columns(data)
    lines += [
        "",
        "| | candidate | posterior mean | ± std | P(best) | OPE | "
        + "".join(f"{_md(head)} | " for head, _ in extra)
        + "rollouts | mean return |",
        "|---|---|---:|---:|---:|---:|" + "---:|" * len(extra) + "---:|---:|",
    ]
    for i in shown:
        r = rows[i]
        lines.append(
            f"| {'**→**' if qualifies and i == rec['index'] else ''} | {_md(r['name'])} | "
            f"{_num(r['posterior_mean'])} | {_num(r['posterior_std'], '.3g')} | "
            f"{_num(r['probability_best'], '.3f')} | {_ope_text(r['ope'], '–')} | "
            + "".join(f"{_md(cell(r, '–'))} | " for _, cell in extra)
            + f"{r['num_rollouts']} | {_num(r['mean_return'])} |"
        )
    rest = len(rows) - len(shown)
    if rest:
        lines += ["", f"… and {rest} other candidates (all in `report.json`)."]
    notes = _run_notes(data)
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def report_data(
    selector: Any,
    *,
    candidates: Sequence[Any] | None = None,
    timings: Mapping[str, float] | None = None,
    true_values: Sequence[float] | None = None,
    metadata: Mapping[str, Any] | None = None,
    trace: Sequence[Mapping[str, Any]] | None = None,
    decision: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON-compatible content of `report.json` (see :func:`write_report`).

    With a deploy rule's `decision` (:func:`~torchrl_aops.selection.posterior.deploy_decision`)
    the recommendation is the candidate it deploys (the posterior mean's arg-max, with
    `qualifies: false`, when none clears its bar) and each row holds its
    `probability_above` the bar (`None` without one).

    Examples:
        >>> import torch
        >>> from torchrl_aops import ActivePolicySelector
        >>> sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0])
        >>> sel.observe(1, 2.5)
        >>> data = report_data(sel)
        >>> data["num_candidates"], data["num_rollouts"], data["candidates"][1]["returns"]
        (2, 1, [2.5])
    """
    k_total = selector.num_policies
    if candidates is not None and len(candidates) != k_total:
        raise ArgumentError(
            f"Expected one `candidates` record per policy ({k_total}), got {len(candidates)}."
        )
    if true_values is not None and len(true_values) != k_total:
        raise ArgumentError(f"Expected {k_total} `true_values`, got {len(true_values)}.")
    above = _check_decision(decision, k_total)
    obs = selector.observations
    ope = obs.ope  # (M, K)
    stderr = obs.ope_stderr
    mean, std = selector.posterior()
    pbest = selector.probability_best()
    returns: list[list[float]] = [[] for _ in range(k_total)]
    for k, v in selector.history:
        returns[k].append(float(v))
    rec = selector.recommend()
    qualifies = decision is None or bool(decision["qualifies"])
    if decision is not None and decision["candidate"] is not None:
        rec = int(decision["candidate"])
    records = [_record(c) for c in candidates] if candidates is not None else None
    sources = _source_names(records, ope.shape[0])
    leaned = _leaned_on(selector, sources)
    rows = []
    for k in range(k_total):
        info = records[k] if records is not None else {}
        ope_k = [_finite(v) for v in ope[:, k].tolist()]
        err_k = None if stderr is None else [_finite(v) for v in stderr[:, k].tolist()]
        row = {
            "index": k,
            "name": selector.names[k],
            "path": info.get("path"),
            "step": info.get("step"),
            "ope": ope_k[0] if len(ope_k) == 1 else (ope_k or None),
            "ope_stderr": (err_k[0] if len(err_k) == 1 else err_k) if err_k is not None else None,
            "posterior_mean": float(mean[k]),
            "posterior_std": float(std[k]),
            "probability_best": float(pbest[k]),
            "probability_above": None if above is None else float(above[k]),
            "num_rollouts": len(returns[k]),
            "returns": returns[k],
            "mean_return": sum(returns[k]) / len(returns[k]) if returns[k] else None,
            "estimates": _estimates(info, sources, ope_k, err_k),
            "leaned_on": leaned[k],
        }
        if true_values is not None:
            row["true_value"] = float(true_values[k])
        rows.append(row)
    recommendation = _recommendation(selector, rows, rec, qualifies, true_values)
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "num_candidates": k_total,
        "num_rollouts": len(selector.history),
        "recommendation": recommendation,
        "candidates": rows,
        "timings": {str(k): float(v) for k, v in (timings or {}).items()},
        "metadata": dict(metadata or {}),
        "trace": [dict(t) for t in trace or ()],
    }


_RECOMMENDATION_KEYS = ("index", "name", "path", "step", "posterior_mean", "posterior_std",
                        "probability_best")  # fmt: skip


def _recommendation(
    selector: Any,
    rows: Sequence[Mapping[str, Any]],
    rec: int,
    qualifies: bool,
    true_values: Sequence[float] | None,
) -> dict[str, Any]:
    """The report's `recommendation`: row `rec`'s posterior, its expected regret (and regret)."""
    out = {key: rows[rec][key] for key in _RECOMMENDATION_KEYS}
    out["qualifies"] = qualifies
    out["expected_regret"] = (
        float(selector.expected_regret())
        if rec == selector.recommend()  # the selector's own stream, as `status` shows it
        else selector.joint_posterior().expected_regret(
            rec, generator=torch.Generator().manual_seed(0)
        )
    )
    if true_values is not None:
        out["regret"] = max(float(v) for v in true_values) - float(true_values[rec])
    return out


def _check_decision(decision: Mapping[str, Any] | None, k_total: int) -> list[float] | None:
    """A decision's `probability_above` (`None`: no bar), after checking it fits the selector."""
    if decision is None:
        return None
    missing = {"candidate", "qualifies", "probability_above"} - set(decision)
    if missing:
        raise ArgumentError(
            f"Expected `decision` to hold {sorted(missing)} (see `deploy_decision`), got "
            f"keys {sorted(decision)}."
        )
    k = decision["candidate"]
    if k is not None and not (isinstance(k, int) and 0 <= k < k_total):
        raise ArgumentError(
            f"Expected `decision['candidate']` in [0, {k_total}) or None, got {k!r}."
        )
    above = decision["probability_above"]
    if above is not None and len(above) != k_total:
        raise ArgumentError(
            f"Expected one `decision['probability_above']` per policy ({k_total}), got "
            f"{len(above)}."
        )
    return None if above is None else [float(p) for p in above]


def write_report(
    selector: Any,
    out_dir: str | os.PathLike,
    *,
    candidates: Sequence[Any] | None = None,
    timings: Mapping[str, float] | None = None,
    true_values: Sequence[float] | None = None,
    metadata: Mapping[str, Any] | None = None,
    trace: Sequence[Mapping[str, Any]] | None = None,
    plot: bool = True,
    max_candidates_plotted: int = MAX_CANDIDATES_PLOTTED,
) -> Path:
    """Write `out_dir/report.json` and (with matplotlib) `out_dir/report.png`.

    Args:
        selector: an :class:`~torchrl_aops.ActivePolicySelector` with its returns observed.
        out_dir: output directory (created if needed).

    Keyword Args:
        candidates: one record per policy (a `checkpoints.Candidate` or a
            mapping with `path`, `step`), for paths and steps in the report.
        timings: seconds per stage, copied to the report.
        true_values: known values of the candidates (benchmarks), for regret.
        metadata: extra JSON-compatible fields under `"metadata"`.
        trace: the posterior after each return, in order (the run's trace entries,
            :func:`~torchrl_aops.workflow.loggers.trace_entry`), under `"trace"`.
        plot: also write `report.png`.
        max_candidates_plotted: above this many candidates the plot shows
            the top ones and the distribution of all (`report.json` keeps all).

    Returns:
        The path of `report.json`. Per candidate it holds the OPE value and
        error, posterior mean and std, probability of being best, number of
        rollouts and their returns; plus the recommendation, timings and the trace.

    Examples:
        >>> import json, tempfile, torch
        >>> from torchrl_aops import ActivePolicySelector
        >>> sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = write_report(sel, d, plot=False)
        ...     json.loads(path.read_text())["num_candidates"]
        2
    """
    data = report_data(
        selector,
        candidates=candidates,
        timings=timings,
        true_values=true_values,
        metadata=metadata,
        trace=trace,
    )
    return save_report(data, out_dir, plot=plot, max_candidates_plotted=max_candidates_plotted)


def save_report(
    data: Mapping[str, Any],
    out_dir: str | os.PathLike,
    *,
    plot: bool = True,
    max_candidates_plotted: int = MAX_CANDIDATES_PLOTTED,
) -> Path:
    """Write report content (:func:`report_data`) as `out_dir/report.json` and `report.png`.

    Returns:
        The path of `report.json`.
    """
    run_dir = RunDir(out_dir)
    run_dir.path.mkdir(parents=True, exist_ok=True)
    path = run_dir.report_file
    atomic_write_text(path, json.dumps(data, indent=1, default=str) + "\n")
    if plot:
        _plot(dict(data), run_dir.report_plot_file, max_candidates=max_candidates_plotted)
    return path
