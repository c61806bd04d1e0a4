"""`report.png`, and which candidates a report shows (the plot and the tables alike).

matplotlib is imported when a plot is drawn (the `plot` extra), and without pyplot: no
global figure state.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .files import atomic_write_bytes
from .settings import REPORT_TOP


def top_candidates(data: Mapping[str, Any], top: int = REPORT_TOP) -> list[int]:
    """Indices of the `top` best candidates by posterior mean and by P(best), merged.

    The union, ordered by posterior mean (best first); the recommendation is
    always in it.

    Examples:
        >>> rows = [{"index": i, "posterior_mean": m, "probability_best": p}
        ...         for i, (m, p) in enumerate([(1.0, 0.1), (3.0, 0.2), (2.0, 0.7)])]
        >>> top_candidates({"candidates": rows, "recommendation": {"index": 1}}, top=1)
        [1, 2]
    """
    rows = data["candidates"]
    by_mean = sorted(range(len(rows)), key=lambda i: -rows[i]["posterior_mean"])[:top]
    by_pbest = sorted(range(len(rows)), key=lambda i: -rows[i]["probability_best"])[:top]
    chosen = set(by_mean) | set(by_pbest) | {int(data["recommendation"]["index"])}
    return sorted(chosen, key=lambda i: -rows[i]["posterior_mean"])


def _decision(data: Mapping[str, Any]) -> Mapping[str, Any] | None:
    """The deploy rule's decision the report records (`metadata.deploy`), or `None`."""
    d = (data.get("metadata") or {}).get("deploy")
    return d if isinstance(d, Mapping) else None


def _qualifies(data: Mapping[str, Any]) -> bool:
    """Whether the recommendation is deployed (`False`: none clears the bar)."""
    return bool(data["recommendation"].get("qualifies", True))


MAX_CANDIDATES_PLOTTED = 40


def _plot(
    data: dict[str, Any], path: Path, *, max_candidates: int = MAX_CANDIDATES_PLOTTED
) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # no pyplot: no global figure state

    every = data["candidates"]
    if len(every) <= max_candidates:
        fig = Figure(figsize=(max(6.0, 0.45 * len(every) + 2), 4.2), dpi=110)
        _plot_candidates(fig.subplots(), data, list(range(len(every))))
    else:
        shown = top_candidates(data, max(1, max_candidates // 4))
        fig = Figure(figsize=(max(9.0, 0.45 * len(shown) + 6), 4.6), dpi=110)
        ax, hist = fig.subplots(1, 2, gridspec_kw={"width_ratios": [max(3, len(shown) // 3), 2]})
        _plot_candidates(ax, data, shown)
        ax.set_title(
            f"A-OPS: top {len(shown)} of {len(every)} candidates (by posterior mean and "
            f"P(best)), {data['num_rollouts']} rollouts",
            fontsize=9,
        )
        means = [r["posterior_mean"] for r in every]
        hist.hist(means, bins=40, color="tab:blue", alpha=0.6, label="posterior mean")
        for source, values in _plotted_sources(every).items():
            hist.hist(
                [v for _, v, _ in values],
                bins=40,
                color=_SOURCE_MARKERS.get(source, ("D", "tab:brown"))[1],
                alpha=0.5,
                label=f"OPE ({source})",
            )
        for i in shown:
            hist.axvline(every[i]["posterior_mean"], color="tab:blue", lw=0.5, alpha=0.6)
        hist.axvline(
            every[data["recommendation"]["index"]]["posterior_mean"],
            color="tab:green",
            lw=2,
            label="recommended",
        )
        hist.set_xlabel("discounted return")
        hist.set_ylabel("candidates")
        hist.set_title(f"all {len(every)} candidates", fontsize=9)
        hist.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())


_SOURCE_MARKERS = {"fqe": ("s", "tab:gray"), "model": ("^", "tab:purple"), "ope": ("s", "tab:gray")}


def _plotted_sources(
    rows: Sequence[Mapping[str, Any]],
) -> dict[str, list[tuple[int, float, float]]]:
    """Per OPE source, `(position in rows, value, stderr or 0)` of the rows that have a value.

    From each row's `estimates`; a row without them (a report of before them) gives its
    `ope` as source `ope`.
    """
    out: dict[str, list[tuple[int, float, float]]] = {}
    for x, r in enumerate(rows):
        estimates = r.get("estimates")
        if estimates is None:
            estimates = {"ope": {"value": r.get("ope"), "stderr": r.get("ope_stderr")}}
        for source, est in estimates.items():
            value, err = (est or {}).get("value"), (est or {}).get("stderr")
            if isinstance(value, (int, float)):
                out.setdefault(source, []).append(
                    (x, float(value), float(err) if isinstance(err, (int, float)) else 0.0)
                )
    return out


def _plot_candidates(ax: Any, data: dict[str, Any], shown: list[int]) -> None:
    """Error bars of the candidates `shown` (indices into `data["candidates"]`), in that order."""
    rows = [data["candidates"][i] for i in shown]
    k_total = len(rows)
    xs = list(range(k_total))
    mean = [r["posterior_mean"] for r in rows]
    std = [r["posterior_std"] for r in rows]
    ax.errorbar(
        xs, mean, yerr=std, fmt="o", color="tab:blue", capsize=3, label="posterior mean ± std"
    )
    sources = _plotted_sources(rows)
    for n, (source, values) in enumerate(sources.items()):
        shift = -0.2 - 0.12 * n if len(sources) > 1 else -0.2
        ax.errorbar(
            [xs[x] + shift for x, _, _ in values],
            [v for _, v, _ in values],
            yerr=[e for _, _, e in values],
            fmt=_SOURCE_MARKERS.get(source, ("D", "tab:brown"))[0],
            color=_SOURCE_MARKERS.get(source, ("D", "tab:brown"))[1],
            capsize=2,
            markersize=4,
            label=f"OPE ({source}) ± stderr",
        )
    ret_x = [x + 0.2 for x, r in zip(xs, rows, strict=True) for _ in r["returns"]]
    ret_y = [v for r in rows for v in r["returns"]]
    if ret_y:
        ax.scatter(ret_x, ret_y, s=10, color="tab:orange", alpha=0.7, label="observed returns")
    if any("true_value" in r for r in rows):
        ax.scatter(
            xs,
            [r.get("true_value", float("nan")) for r in rows],
            marker="_",
            s=200,
            color="black",
            label="true value",
        )
    bar = (_decision(data) or {}).get("must_beat")
    if isinstance(bar, (int, float)):
        ax.axhline(bar, color="tab:red", lw=1, ls="--", label=f"must beat {bar:g}")
    rec = shown.index(data["recommendation"]["index"])
    if _qualifies(data):
        ax.axvspan(rec - 0.45, rec + 0.45, color="tab:green", alpha=0.15, label="recommended")
    ax.set_xlabel("candidate")
    ax.set_ylabel("discounted return")
    ax.set_title(f"A-OPS: {data['num_rollouts']} rollouts over {k_total} candidates")
    ax.set_xticks(xs)
    if k_total <= MAX_CANDIDATES_PLOTTED:
        labels = [str(r["step"]) if r.get("step") is not None else str(r["index"]) for r in rows]
        ax.set_xticklabels(labels, rotation=60 if k_total > 10 else 0, fontsize=8)
    ax.legend(fontsize=8, loc="best")
