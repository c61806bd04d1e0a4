"""Selection runs logged to real TorchRL loggers, read back and compared with report.json."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from aops_helpers import cartpole_cli, cartpole_run, write_checkpoints, write_dataset
from typer.testing import CliRunner

from torchrl_aops import ActivePolicySelector
from torchrl_aops.workflow import loggers
from torchrl_aops.workflow.cli import app
from torchrl_aops.workflow.loggers import (
    TRACE_SCALARS,
    SelectionLogger,
    check_logger_kind,
    logger_kinds,
    trace_entry,
)
from torchrl_aops.workflow.run.front import select_checkpoints
from torchrl_aops.workflow.state.store import SelectionStore

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
FACTORY = str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    write_checkpoints(root / "ckpt", num=4)
    write_dataset(root / "data", frames=300)
    return root


def _select(inputs, out, **kwargs):
    return select_checkpoints(
        inputs / "ckpt", **cartpole_run(inputs, out, **{"budget": 4, **kwargs})
    )


def _trace(out: Path) -> list[dict]:
    return json.loads((out / "report.json").read_text())["trace"]


def _expected(trace: list[dict], key: str) -> list[tuple[int, float]]:
    return [(t["step"], float(t[key])) for t in trace]


def _csv_scalars(directory: Path, key: str) -> list[tuple[int, float]]:
    rows = (directory / "scalars" / "aops" / f"{key}.csv").read_text().splitlines()
    return [(int(s), float(v)) for s, v in (row.split(",") for row in rows)]


def _logged(trace: list[dict]) -> list[str]:
    """The scalars a run with the paper's deploy rule logs: all but `qualifies`."""
    keys = [k for k in TRACE_SCALARS if k != "qualifies"]
    assert all(set(keys) <= set(t) and "qualifies" not in t for t in trace)
    return keys


def _check_trace(trace: list[dict], budget: int, num_candidates: int) -> None:
    assert [t["step"] for t in trace] == list(range(1, budget + 1))
    _logged(trace)
    for t in trace:
        assert t["budget_used"] == t["step"]
        assert 0 <= t["recommended_index"] < num_candidates
        assert 0.0 <= t["probability_best"] <= 1.0 and t["expected_regret"] >= 0.0


def test_tensorboard_events_equal_the_reports_trace_across_a_resume(inputs, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "out"
    _select(inputs, out, budget=3, logger="tensorboard")
    _select(inputs, out, budget=5, logger="tensorboard", resume=True)  # the same series
    trace = _trace(out)
    _check_trace(trace, 5, 4)
    events = EventAccumulator(str(out / "logs" / "select"), size_guidance={"scalars": 0})
    events.Reload()
    for key in _logged(trace):
        got = [(e.step, e.value) for e in events.Scalars(f"aops/{key}")]
        want = _expected(trace, key)
        assert [s for s, _ in got] == [s for s, _ in want], key
        # TensorBoard keeps float32.
        assert [v for _, v in got] == pytest.approx([v for _, v in want], rel=1e-6), key
    tags = events.Tags()
    assert "aops/report" in tags["images"]  # report.png, once per finished call
    assert "aops/report/text_summary" in tags["tensors"]


def test_csv_logger_object_gets_every_step_even_after_a_kill_before_its_trace(
    inputs, tmp_path, monkeypatch
):
    from torchrl.record.loggers import CSVLogger

    out, logs = tmp_path / "out", tmp_path / "logs"
    calls = []
    add_trace = SelectionStore.add_trace

    def killed_at_the_third(self, observation_id, record):
        calls.append(observation_id)
        if len(calls) == 3:  # the return is in the log, its trace entry is not
            raise KeyboardInterrupt
        return add_trace(self, observation_id, record)

    monkeypatch.setattr(SelectionStore, "add_trace", killed_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        _select(inputs, out, budget=5, logger=CSVLogger("first", log_dir=str(logs)))
    with SelectionStore(out / "state.db") as store:
        assert len(store.observations) == 3 and len(store.trace) == 2
    logger = CSVLogger("second", log_dir=str(logs))
    result = _select(inputs, out, budget=5, logger=logger, resume=True)
    trace = _trace(out)
    _check_trace(trace, 5, 4)
    assert trace == result.report["trace"]
    for key in _logged(trace):  # the first run logged steps 1-2, the resumed one 3-5
        got = _csv_scalars(logs / "first", key) + _csv_scalars(logs / "second", key)
        assert got == _expected(trace, key), key
    assert (logs / "second" / "texts" / "aops" / "report5.txt").read_text().startswith("### ")
    assert (logs / "second" / "images" / "aops" / "report.png").stat().st_size > 1000
    logger.log_scalar("after", 1.0, step=0)  # the caller's logger is left open


def test_cli_logger_csv_and_refusals(inputs, tmp_path, monkeypatch):
    out, logs = tmp_path / "out", tmp_path / "logs"
    args = cartpole_cli(inputs, out, budget=3)
    runner = CliRunner()
    bad = runner.invoke(app, [*args, "--logger", "nope"])
    assert bad.exit_code == 2 and "--logger" in bad.stderr
    assert "expected one of csv, tensorboard" in bad.stderr and "'nope'" in bad.stderr
    alone = runner.invoke(app, [*args, "--exp-name", "e"])
    assert (
        alone.exit_code == 2 and "--exp-name" in alone.stderr and "needs --logger" in alone.stderr
    )
    monkeypatch.setitem(loggers.LOGGER_PACKAGES, "mlflow", "no_such_package_here")
    missing = runner.invoke(app, [*args, "--logger", "mlflow"])
    assert missing.exit_code == 2 and "pip install no_such_package_here" in missing.stderr
    assert not out.exists() and not logs.exists()  # refused before any work

    mcap = tmp_path / "run.mcap"  # with a recorder too: both get every step
    flags = ["--logger", "csv", "--logger-dir", str(logs), "--exp-name", "e"]
    res = runner.invoke(app, [*args, *flags, "--record-mcap", str(mcap)])
    assert res.exit_code == 0, res.output
    assert mcap.stat().st_size > 1000
    trace = _trace(out)
    _check_trace(trace, 3, 4)
    for key in _logged(trace):
        assert _csv_scalars(logs / "e", key) == _expected(trace, key), key
    rep = runner.invoke(app, ["report", str(out)])  # rewritten from the state: the same trace
    assert rep.exit_code == 0 and _trace(out) == trace


def test_the_trace_follows_the_deploy_rule_and_says_when_none_qualifies(inputs, tmp_path):
    from torchrl.record.loggers import CSVLogger

    from torchrl_aops.selection.posterior import deploy_decision

    # Failed before the fix: with --deploy lcb (or a bar) the trace and the logger named
    # the posterior mean's arg-max, not the candidate the run would deploy.
    out, logs = tmp_path / "lcb", tmp_path / "logs"
    result = _select(inputs, out, budget=4, deploy="lcb", logger=CSVLogger("l", str(logs)))
    trace = _trace(out)
    last, decision = trace[-1], result.report["metadata"]["deploy"]
    assert last["recommended"] == decision["name"] == result.recommended
    assert last["expected_regret"] == pytest.approx(decision["expected_regret"])
    assert all(t["deploy_rule"] == "lcb" and t["qualifies"] for t in trace)
    sel = result.selector  # the lcb arg-max, read off the final posterior
    want = deploy_decision(sel, rule="lcb")
    assert last["recommended_index"] == want["candidate"]
    assert _csv_scalars(logs / "l", "qualifies") == [(t["step"], 1.0) for t in trace]

    out = tmp_path / "bar"
    result = _select(inputs, out, budget=3, must_beat=1e6, logger=CSVLogger("b", str(logs)))
    trace = _trace(out)
    assert result.recommended is None
    for t in trace:  # nobody to recommend, and the logger is told so at every step
        assert t["recommended"] is None and t["recommended_index"] is None
        assert t["posterior_mean"] is None and t["qualifies"] is False
    assert _csv_scalars(logs / "b", "qualifies") == [(1, 0.0), (2, 0.0), (3, 0.0)]
    assert not (logs / "b" / "scalars" / "aops" / "recommended_index.csv").exists()
    assert [s for s, _ in _csv_scalars(logs / "b", "expected_regret")] == [1, 2, 3]


def test_wandb_offline(inputs, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    from torchrl.record.loggers import WandbLogger

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = WandbLogger("aops", offline=True, save_dir=str(tmp_path / "wandb"))
    try:
        _select(inputs, tmp_path / "out", budget=2, logger=logger)
    finally:
        logger.close()
    _check_trace(_trace(tmp_path / "out"), 2, 4)
    assert list((tmp_path / "wandb").rglob("*.wandb"))  # the offline run's log


def test_python_refusals_change_nothing(inputs, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="Expected `logger` to be one of csv, tensorboard"):
        _select(inputs, out, logger="nope")
    with pytest.raises(ValueError, match="Expected `logger` .* with `logger_dir`"):
        _select(inputs, out, logger_dir=tmp_path / "logs")
    with pytest.raises(TypeError, match="Expected `logger` to be a TorchRL Logger"):
        _select(inputs, out, logger=object())
    assert not out.exists()


def test_selection_logger_units(tmp_path):
    from torchrl.record.loggers import CSVLogger

    assert {"csv", "tensorboard"} <= set(logger_kinds())
    assert check_logger_kind("csv") == "csv"
    sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0], seed=0)
    sel.observe(0, 3.0)
    entry = trace_entry(sel, step=1)
    mean, std = sel.posterior()
    k = sel.recommend()
    assert entry["recommended_index"] == k and "budget" not in entry
    assert entry["posterior_mean"] == float(mean[k]) and entry["posterior_std"] == float(std[k])
    assert entry["probability_best"] == float(sel.probability_best()[k])
    assert entry["expected_regret"] == sel.expected_regret()

    class Scalars:  # a logger with scalars only: the report's text and image are skipped
        def __init__(self):
            self.seen = []

        def log_scalar(self, name, value, step=None):
            self.seen.append((name, value, step))

    plain = Scalars()
    log = SelectionLogger(plain, prefix="x")
    log.log_step(entry)
    assert ("x/posterior_mean", entry["posterior_mean"], 1) in plain.seen
    log.log_report(_tiny_report(sel), tmp_path / "missing.png")
    log.close()
    csv = CSVLogger("u", log_dir=str(tmp_path))
    SelectionLogger(csv.with_prefix("view")).log_step(entry)  # through a PrefixLogger
    assert (
        tmp_path / "u" / "scalars" / "view" / "aops" / "budget_used.csv"
    ).read_text() == "1,1.0\n"


def _tiny_report(sel):
    from torchrl_aops.workflow.report import report_data

    return report_data(sel)
