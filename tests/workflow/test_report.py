"""report.json content and report.png, checked against the selector's own state by hand."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_aops import ActivePolicySelector
from torchrl_aops.workflow.report import report_data, write_report

torch.set_num_threads(1)


def _selector():
    d = torch.tensor([[0.0, 0.3, 1.0], [0.3, 0.0, 1.0], [1.0, 1.0, 0.0]])
    sel = ActivePolicySelector(
        d, ope=[1.0, 2.0, float("nan")], ope_stderr=[0.1, 0.2, 0.0], names=["a", "b", "c"], seed=0
    )
    for k, v in [(1, 2.5), (1, 2.7), (2, 0.5)]:
        sel.observe(k, v)
    return sel


def test_report_json_and_png(tmp_path):
    sel = _selector()
    cands = [{"id": n, "path": f"ckpt-{i}", "step": 10 * i} for i, n in enumerate("abc")]
    path = write_report(
        sel,
        tmp_path,
        candidates=cands,
        timings={"fqe_s": 1.5},
        true_values=[1.0, 3.0, 0.0],
        metadata={"budget": 3},
    )
    data = json.loads(path.read_text())
    assert data["num_candidates"] == 3 and data["num_rollouts"] == 3
    rows = data["candidates"]
    assert [r["num_rollouts"] for r in rows] == [0, 2, 1]
    assert rows[1]["returns"] == [2.5, 2.7]
    assert rows[1]["mean_return"] == pytest.approx(2.6)
    assert rows[0]["ope"] == 1.0 and rows[0]["ope_stderr"] == pytest.approx(0.1)
    assert rows[2]["ope"] is None  # missing OPE is null, not nan
    assert rows[2]["path"] == "ckpt-2" and rows[2]["step"] == 20
    mean, std = sel.posterior()
    assert [r["posterior_mean"] for r in rows] == pytest.approx(mean.tolist())
    assert [r["posterior_std"] for r in rows] == pytest.approx(std.tolist())
    assert sum(r["probability_best"] for r in rows) == pytest.approx(1.0)
    rec = data["recommendation"]
    assert rec["index"] == int(mean.argmax()) and rec["name"] == "abc"[rec["index"]]
    assert rec["regret"] == pytest.approx(3.0 - [1.0, 3.0, 0.0][rec["index"]])
    assert data["timings"] == {"fqe_s": 1.5} and data["metadata"] == {"budget": 3}
    png = tmp_path / "report.png"
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_without_ope_or_rollouts(tmp_path):
    sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    data = report_data(sel)
    assert data["num_rollouts"] == 0
    assert all(r["ope"] is None and r["returns"] == [] for r in data["candidates"])
    write_report(sel, tmp_path)
    assert (tmp_path / "report.png").stat().st_size > 0


def test_report_checks_lengths(tmp_path):
    sel = _selector()
    with pytest.raises(ValueError, match="one `candidates` record per policy"):
        write_report(sel, tmp_path, candidates=[{}])
    with pytest.raises(ValueError, match="3 `true_values`"):
        write_report(sel, tmp_path, true_values=[1.0])


def test_report_at_sweep_scale_shows_the_top_and_the_rest(tmp_path):
    """Many candidates: the plot and table show the top ones; report.json keeps all."""
    from torchrl_aops.workflow.report import summary_table, top_candidates

    k = 400
    x = torch.linspace(0, 1, k, dtype=torch.float64).unsqueeze(-1)
    true = torch.sin(6 * x.squeeze(-1))
    sel = ActivePolicySelector(torch.cdist(x, x), ope=true + 0.1, seed=0)
    for i in (10, 50, 120, 390, 50):
        sel.observe(i, float(true[i]))
    path = write_report(sel, tmp_path, max_candidates_plotted=40)
    data = json.loads(path.read_text())
    assert len(data["candidates"]) == k and data["candidates"][50]["num_rollouts"] == 2
    png = (tmp_path / "report.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
    assert width < 3000 and height < 1000, (width, height)  # not one bar per candidate
    shown = top_candidates(data, 10)
    rows = data["candidates"]
    by_mean = sorted(range(k), key=lambda i: -rows[i]["posterior_mean"])[:10]
    by_pbest = sorted(range(k), key=lambda i: -rows[i]["probability_best"])[:10]
    assert set(shown) == set(by_mean) | set(by_pbest) | {data["recommendation"]["index"]}
    table = summary_table(data, top=10).splitlines()
    assert len(table) == 1 + len(shown) + 1
    assert [line[:2] for line in table[1:-1]].count("* ") == 1  # the recommendation, marked
    others = k - len(shown)
    assert table[-1].strip().startswith(f"... {others} others: posterior mean")
    assert f"rollouts {5 - sum(rows[i]['num_rollouts'] for i in shown)}" in table[-1]


def test_markdown_summary_by_hand():
    from torchrl_aops.workflow.report import markdown_summary

    rows = [
        {"index": 0, "name": "a|b", "posterior_mean": 1.0, "posterior_std": 0.5,
         "probability_best": 0.25, "ope": 0.9, "num_rollouts": 2, "mean_return": 1.25},
        {"index": 1, "name": "c", "posterior_mean": 2.0, "posterior_std": 0.25,
         "probability_best": 0.75, "ope": None, "num_rollouts": 0, "mean_return": None},
    ]  # fmt: skip
    data = {
        "num_candidates": 2,
        "num_rollouts": 2,
        "candidates": rows,
        "recommendation": {"index": 1, "name": "c", "path": "ckpt/c", "posterior_mean": 2.0,
                           "posterior_std": 0.25, "probability_best": 0.75,
                           "expected_regret": 0.125},
    }  # fmt: skip
    assert markdown_summary(data).splitlines() == [
        "### torchrl-aops: deploy `c`",
        "",
        "Posterior mean **2** ± 0.25, P(best) 0.75, expected regret 0.125; 2 rollouts over 2 "
        "candidates. Checkpoint: `ckpt/c`.",
        "",
        "| | candidate | posterior mean | ± std | P(best) | OPE | rollouts | mean return |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        "| **→** | c | 2 | 0.25 | 0.750 | – | 0 | – |",
        "|  | a\\|b | 1 | 0.5 | 0.250 | 0.9 | 2 | 1.25 |",
    ]
    assert markdown_summary(data, top=0).count("\n") == 3


def test_rows_hold_each_estimate_and_what_the_posterior_leaned_on():
    sel = _selector()
    records = [
        {"id": "a", "ope": 1.0, "ope_stderr": 0.1, "fqe_td_error": 0.5, "fqe_diverged": False,
         "fqe_stopped_early": True, "fqe_steps": 40},
        {"id": "b", "ope": 2.0, "ope_stderr": 0.2},  # cached before the diagnostics were kept
        {"id": "c", "ope": None, "ope_stderr": None, "fqe_td_error": None, "fqe_diverged": True,
         "fqe_stopped_early": False, "fqe_steps": 10},
    ]  # fmt: skip
    rows = report_data(sel, candidates=records)["candidates"]
    assert rows[0]["estimates"] == {"fqe": {"value": 1.0, "stderr": pytest.approx(0.1),
                                            "td_error": 0.5, "diverged": False,
                                            "stopped_early": True, "steps": 40}}  # fmt: skip
    assert rows[1]["estimates"]["fqe"]["td_error"] is None
    assert rows[2]["estimates"]["fqe"] == {"value": None, "stderr": None, "td_error": None,
                                           "diverged": True, "stopped_early": False,
                                           "steps": 10}  # fmt: skip
    expect = sel.observation_influence().leaned_on(["fqe"])
    assert [r["leaned_on"] for r in rows] == expect
    # a: no return of its own, so all its weight is b's returns and OPE; c: mostly its return.
    assert rows[0]["leaned_on"]["returns"] == 0.0 and rows[2]["leaned_on"]["returns"] > 0.5
    # Without records the one source is "ope" and has no diagnostics.
    plain = report_data(sel)["candidates"]
    assert plain[0]["estimates"] == {"ope": {"value": 1.0, "stderr": pytest.approx(0.1)}}
    assert set(plain[0]["leaned_on"]) == {"returns", "other_returns", "ope"}


def test_tables_show_the_diagnostics_by_hand():
    from torchrl_aops.workflow.report import markdown_summary, summary_table

    fqe = {"value": 0.9, "stderr": 0.1, "td_error": 0.25, "diverged": False,
           "stopped_early": True, "steps": 40}  # fmt: skip
    div = {"value": None, "stderr": None, "td_error": None, "diverged": True,
           "stopped_early": False, "steps": 10}  # fmt: skip
    rows = [
        {"index": 0, "name": "a", "posterior_mean": 1.0, "posterior_std": 0.5,
         "probability_best": 0.25, "ope": 0.9, "num_rollouts": 2, "mean_return": 1.25,
         "estimates": {"fqe": fqe},
         "leaned_on": {"returns": 0.6, "other_returns": 0.1, "fqe": 0.3}},
        {"index": 1, "name": "c", "posterior_mean": 2.0, "posterior_std": 0.25,
         "probability_best": 0.75, "ope": None, "num_rollouts": 1, "mean_return": 2.0,
         "estimates": {"fqe": div},
         "leaned_on": {"returns": 0.9, "other_returns": 0.05, "fqe": 0.05}},
    ]  # fmt: skip
    data = {
        "num_candidates": 2,
        "num_rollouts": 3,
        "candidates": rows,
        "recommendation": {"index": 1, "name": "c", "path": None, "posterior_mean": 2.0,
                           "posterior_std": 0.25, "probability_best": 0.75,
                           "expected_regret": 0.125},
    }  # fmt: skip
    note = "fqe diverged for 1 candidate(s) (c): kept, with no fqe estimate (fqe:div)."
    assert markdown_summary(data).splitlines()[4:] == [
        "| | candidate | posterior mean | ± std | P(best) | OPE | TD err | OPE share | flags | "
        "rollouts | mean return |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        "| **→** | c | 2 | 0.25 | 0.750 | – | – | 5% | fqe:div | 1 | 2 |",
        "|  | a | 1 | 0.5 | 0.250 | 0.9 | 0.25 | 30% | fqe:early | 2 | 1.25 |",
        "",
        note,
    ]
    assert summary_table(data).splitlines() == [
        "  candidate          posterior  P(best)        OPE  TD err  OPE share      flags  "
        "rollouts  mean return",
        "* c                  2 ± 0.25      0.750          -       -         5%    fqe:div  "
        "       1            2",
        "  a                  1 ± 0.5       0.250        0.9    0.25        30%  fqe:early  "
        "       2         1.25",
        note,
    ]


def test_report_data_follows_the_deploy_decision():
    from torchrl_aops.selection.posterior import deploy_decision

    sel = _selector()
    mean, std = sel.posterior()
    bar = float(mean.median())
    d = deploy_decision(sel, must_beat=bar, confidence=0.6, seed=0)
    data = report_data(sel, metadata={"deploy": d}, decision=d)
    hand = torch.special.ndtr((mean - bar) / std).tolist()  # P(value > bar), closed form
    assert [r["probability_above"] for r in data["candidates"]] == pytest.approx(hand)
    assert d["probability_above"] == pytest.approx(hand)
    assert data["recommendation"]["index"] == d["candidate"] == int(mean.argmax())
    assert data["recommendation"]["qualifies"] is True
    # lcb, no bar: the highest mean - z(0.95) * std, by hand; no P(> bar) anywhere.
    lcb = deploy_decision(sel, rule="lcb", seed=0)
    k = int((mean - 1.6448536 * std).argmax())
    data = report_data(sel, decision=lcb)
    assert data["recommendation"]["index"] == lcb["candidate"] == k
    assert lcb["probability_above"] is None
    assert all(r["probability_above"] is None for r in data["candidates"])
    assert data["recommendation"]["expected_regret"] >= 0.0
    # A bar nobody clears: nothing to deploy; the recommendation is the highest mean.
    none = deploy_decision(sel, must_beat=1e6, seed=0)
    data = report_data(sel, decision=none)
    assert none["candidate"] is None and none["name"] is None
    assert data["recommendation"]["index"] == int(mean.argmax())
    assert data["recommendation"]["qualifies"] is False
    with pytest.raises(ValueError, match=r"one `decision\['probability_above'\]` per policy \(3\)"):
        report_data(sel, decision={**none, "probability_above": [0.1]})
    with pytest.raises(ValueError, match=r"`decision\['candidate'\]` in \[0, 3\) or None, got 7"):
        report_data(sel, decision={**none, "candidate": 7})


def _deploy_data(qualifies):
    rows = [
        {"index": 0, "name": "a", "posterior_mean": 13.0, "posterior_std": 0.5,
         "probability_best": 0.75, "probability_above": 0.841, "ope": 12.0, "num_rollouts": 2,
         "mean_return": 13.25},
        {"index": 1, "name": "c", "posterior_mean": 12.0, "posterior_std": 0.25,
         "probability_best": 0.25, "probability_above": 0.023, "ope": None, "num_rollouts": 1,
         "mean_return": 12.0},
    ]  # fmt: skip
    deploy = {"rule": "lcb", "must_beat": 12.5, "confidence": 0.8,
              "candidate": 0 if qualifies else None, "name": "a" if qualifies else None,
              "qualifies": qualifies, "expected_regret": 0.0625,
              "probability_above": [0.841, 0.023]}  # fmt: skip
    return {
        "num_candidates": 2,
        "num_rollouts": 3,
        "candidates": rows,
        "recommendation": {"index": 0, "name": "a", "path": "ckpt/a", "posterior_mean": 13.0,
                           "posterior_std": 0.5, "probability_best": 0.75,
                           "expected_regret": 0.125, "qualifies": qualifies},
        "metadata": {"deploy": deploy},
    }  # fmt: skip


def test_tables_show_the_bar_and_the_decision_by_hand():
    from torchrl_aops.workflow.report import markdown_summary, summary_table

    data = _deploy_data(qualifies=True)
    decided = (
        "Decision: rule `lcb` at confidence 0.8, must beat 12.5 with P >= 0.8: deploy `a` "
        "(P(>12.5) 0.841); expected regret 0.0625."
    )
    assert markdown_summary(data).splitlines() == [
        "### torchrl-aops: deploy `a`",
        "",
        "Posterior mean **13** ± 0.5, P(best) 0.75, expected regret 0.125; 3 rollouts over 2 "
        "candidates. Checkpoint: `ckpt/a`.",
        "",
        decided,
        "",
        "| | candidate | posterior mean | ± std | P(best) | OPE | P(>12.5) | rollouts | "
        "mean return |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        "| **→** | a | 13 | 0.5 | 0.750 | 12 | 0.841 | 2 | 13.25 |",
        "|  | c | 12 | 0.25 | 0.250 | – | 0.023 | 1 | 12 |",
    ]
    assert summary_table(data).splitlines() == [
        "  candidate          posterior  P(best)        OPE  P(>12.5)  rollouts  mean return",
        "* a                 13 ± 0.5       0.750         12     0.841         2        13.25",
        "  c                 12 ± 0.25      0.250          -     0.023         1           12",
        decided.replace("`", ""),
    ]
    # None clears the bar: the heading says so and no row is marked.
    data = _deploy_data(qualifies=False)
    md = markdown_summary(data).splitlines()
    assert md[:5] == [
        "### torchrl-aops: none qualifies (P(value > 12.5) >= 0.8)",
        "",
        "Nothing to deploy. The highest posterior mean is `a`'s: posterior mean **13** ± 0.5, "
        "P(best) 0.75; 3 rollouts over 2 candidates.",
        "",
        "Decision: rule `lcb` at confidence 0.8, must beat 12.5 with P >= 0.8: none qualifies "
        "(the highest P(>12.5) is 0.841): nothing to deploy; expected regret 0.0625.",
    ]
    assert not any("**→**" in line for line in md)
    table = summary_table(data).splitlines()
    assert not any(line.startswith("*") for line in table)
    assert table[-1].startswith("Decision: rule lcb at confidence 0.8, must beat 12.5")


def test_plot_shows_every_ope_source():
    from matplotlib.figure import Figure

    from torchrl_aops.workflow._report_plot import _plot_candidates

    records = [
        {"id": "a", "ope": 1.0, "ope_stderr": 0.1, "ope_model": 1.5, "ope_model_stderr": 0.3},
        {"id": "b", "ope": 2.0, "ope_stderr": 0.2, "ope_model": None, "ope_model_stderr": None},
        {"id": "c", "ope": None, "ope_stderr": None, "ope_model": 0.2, "ope_model_stderr": 0.1},
    ]
    nan = float("nan")
    sel = ActivePolicySelector(
        [[0.0, 0.3, 1.0], [0.3, 0.0, 1.0], [1.0, 1.0, 0.0]],
        ope=[[1.0, 2.0, nan], [1.5, nan, 0.2]],
        names=["a", "b", "c"],
        seed=0,
    )
    data = report_data(sel, candidates=records)
    assert isinstance(data["candidates"][0]["ope"], list)  # two sources: no single `ope`
    ax = Figure().subplots()
    _plot_candidates(ax, data, [0, 1, 2])
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "OPE (fqe) ± stderr" in labels and "OPE (model) ± stderr" in labels
    by_label = dict(zip(*reversed(ax.get_legend_handles_labels()), strict=True))
    fqe, model = by_label["OPE (fqe) ± stderr"], by_label["OPE (model) ± stderr"]
    assert fqe.lines[0].get_marker() != model.lines[0].get_marker()
    assert list(model.lines[0].get_ydata()) == [1.5, 0.2]  # a and c; b has no model value
