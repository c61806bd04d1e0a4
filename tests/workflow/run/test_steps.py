"""SelectionRun's steps end to end on CartPole (in one call, `select_checkpoints`): caches,
batch mode, early stop, resume, the OPE sources."""

from __future__ import annotations

import json

import pytest
import torch
from aops_helpers import (
    FAST_FQE,
    cartpole_run,
    write_dataset,
    write_run_inputs,
)

from torchrl_aops.offline import fqe as fqe_module
from torchrl_aops.workflow.run.front import load_selector, select_checkpoints
from torchrl_aops.workflow.state.store import SelectionStore, read_state

torch.set_num_threads(1)
FACTORY = "tests/aops_helpers.py:make_policy"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_run_inputs(tmp_path_factory.mktemp("inputs"))


def _common(inputs, out):
    return cartpole_run(inputs, out, policy_factory=FACTORY)


def _select(inputs, out, **kwargs):
    args = _common(inputs, out)
    args.update(kwargs)
    return select_checkpoints(inputs / "ckpt", **args)


def test_select_end_to_end_then_resume_reuses_caches(inputs, tmp_path, monkeypatch):
    out = tmp_path / "out"
    result = _select(inputs, out)
    assert len(result.candidates) == 4 and result.num_rollouts == 6
    assert len(result.skipped) == 1 and "checkpoint-000000099999" in result.skipped[0]
    assert result.recommended_path.is_dir()
    assert result.recommended == result.candidates[result.recommended_index].id
    report = json.loads((out / "report.json").read_text())
    assert report["num_candidates"] == 4 and report["num_rollouts"] == 6
    assert sum(c["num_rollouts"] for c in report["candidates"]) == 6
    assert all(c["ope"] is not None for c in report["candidates"])
    assert report["metadata"]["skipped"] == list(result.skipped)
    assert (out / "report.png").stat().st_size > 0
    # The selector rebuilt from the snapshot matches the live one exactly.
    restored, _ = load_selector(out)
    for a, b in zip(restored.posterior(), result.selector.posterior(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)

    # A resumed run with a larger budget recomputes neither FQE nor fingerprints.
    def boom(*args, **kwargs):
        raise AssertionError("FQE refitted despite the cache")

    monkeypatch.setattr(fqe_module.FQE, "fit", boom)
    more = _select(inputs, out, budget=9, resume=True)
    assert more.num_rollouts == 9
    with SelectionStore(out / "state.db") as store:
        obs = store.observations
    assert len(obs) == 9 and len({o.id for o in obs}) == 9 and len({o.seed for o in obs}) == 9


def test_batch_mode_with_two_workers(inputs, tmp_path):
    result = _select(inputs, tmp_path / "out", budget=5, workers=2)
    assert result.num_rollouts == 5
    with SelectionStore(tmp_path / "out" / "state.db") as store:
        assert len({o.seed for o in store.observations}) == 5


def test_stop_when_confident(inputs, tmp_path):
    result = _select(inputs, tmp_path / "out", budget=20, stop_when_confident=0.01)
    assert result.stopped_early and result.num_rollouts == 1
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["metadata"]["stopped_early"] is True and report["num_rollouts"] == 1


def test_refuses_to_overwrite_or_change_settings(inputs, tmp_path):
    out = tmp_path / "out"
    _select(inputs, out, budget=1)
    with pytest.raises(ValueError, match="already holds a selection run .* pass resume=True"):
        _select(inputs, out, budget=1)
    with pytest.raises(ValueError, match="Expected `gamma` of the resumed run to be 0.9"):
        _select(inputs, out, budget=1, gamma=0.5, resume=True)
    with pytest.raises(ValueError, match="Expected `env` of the resumed run to be 'gymnasium:Cart"):
        _select(inputs, out, budget=1, env="tests/aops_helpers.py:make_env", resume=True)
    with pytest.raises(ValueError, match="Expected `selector_kwargs` of the resumed run"):
        _select(inputs, out, budget=1, selector_kwargs={"sqrt_beta": 3.0}, resume=True)


def test_resume_refuses_settings_that_change_what_returns_mean(inputs, tmp_path):
    # Failed before the fix: a different dataset, max_steps or FQE option was accepted and
    # mixed into the old run; a lower budget reported "budget 1" beside 3 rollouts.
    out = tmp_path / "out"
    _select(inputs, out, budget=3)
    before = _plain_state(out)
    other = tmp_path / "other_data"
    write_dataset(other, frames=300, seed=1)
    with pytest.raises(ValueError, match="Expected dataset content of the resumed run"):
        _select(inputs, out, budget=4, dataset=other, resume=True)
    with pytest.raises(ValueError, match="Expected `max_steps` of the resumed run to be 25"):
        _select(inputs, out, budget=4, max_steps=50, resume=True)
    with pytest.raises(ValueError, match="Expected `fqe_kwargs` of the resumed run"):
        _select(inputs, out, budget=4, fqe_kwargs={**FAST_FQE, "num_steps": 151}, resume=True)
    with pytest.raises(ValueError, match="`budget` of the resumed run to be at least the 3"):
        _select(inputs, out, budget=1, resume=True)
    assert _plain_state(out) == before  # refused calls changed nothing
    # The same data under another path is the same dataset: the resume goes on.
    import shutil

    shutil.copytree(inputs / "data", tmp_path / "copy")
    assert _select(inputs, out, budget=4, dataset=tmp_path / "copy", resume=True).num_rollouts == 4


def test_run_that_failed_before_its_first_return_restarts_in_place(inputs, tmp_path, monkeypatch):
    # Failed before the fix: a rerun was refused ("already holds a selection run").
    from torchrl_aops.workflow.rollouts import RolloutRunner

    out = tmp_path / "out"

    def crash(*args, **kwargs):
        raise RuntimeError("the env went away")

    monkeypatch.setattr(RolloutRunner, "run_many", crash)
    with pytest.raises(RuntimeError, match="went away"):
        _select(inputs, out, budget=2)
    monkeypatch.undo()
    fqe_mtime = (out / "fqe.json").stat().st_mtime_ns
    result = _select(inputs, out, budget=2)  # no --resume needed, the caches are kept
    assert result.num_rollouts == 2
    assert (out / "fqe.json").stat().st_mtime_ns == fqe_mtime


@pytest.mark.parametrize("name", ["fqe.json", "fingerprints.pt", "selector.pt"])
def test_corrupt_cache_is_rebuilt_and_named(inputs, tmp_path, name):
    # Failed before the fix: a JSON error naming no file, or an unpickling error.
    out = tmp_path / "out"
    first = _select(inputs, out, budget=2)
    (out / name).write_bytes(b"\x00garbage{")
    with pytest.warns(RuntimeWarning, match=name):
        again = _select(inputs, out, budget=3, resume=True)
    assert again.num_rollouts == 3
    assert [c.id for c in again.candidates] == [c.id for c in first.candidates]


def test_resume_adds_new_checkpoints_as_candidates(inputs, tmp_path):
    import shutil

    from aops_helpers import make_policy
    from torchrl.checkpoint import Checkpoint

    ckpt = tmp_path / "ckpt"
    shutil.copytree(inputs / "ckpt", ckpt)
    out = tmp_path / "out"
    first = select_checkpoints(ckpt, **{**_common(inputs, out), "budget": 4})
    torch.manual_seed(7)
    Checkpoint(policy=make_policy()).save(ckpt / "checkpoint-000000000500")
    second = select_checkpoints(ckpt, **{**_common(inputs, out), "budget": 8, "resume": True})
    assert len(first.candidates) == 4 and len(second.candidates) == 5
    assert second.candidates[:4] == first.candidates
    assert second.selector.names[:4] == first.selector.names
    assert second.selector.history[:4] == first.selector.history
    report = json.loads((out / "report.json").read_text())
    assert report["num_candidates"] == 5 and report["num_rollouts"] == 8
    assert report["candidates"][4]["ope"] is not None
    restored, _ = load_selector(out)
    torch.testing.assert_close(restored.posterior()[0], second.selector.posterior()[0])


# ------------------------------------------------------- the offline dataset


def test_select_with_a_truncated_dataset_is_an_error(inputs, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(inputs / "data", data)
    victim = data / "storage" / "observation.memmap"
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(ValueError, match="observation.memmap is 100 bytes"):
        _select(inputs, tmp_path / "out", dataset=data)
    assert victim.stat().st_size == 100


def test_a_real_run_leaves_every_input_file_unchanged(inputs, tmp_path):
    def snapshot(root):
        return {
            p: (p.read_bytes(), p.stat().st_mtime_ns, p.stat().st_mode)
            for p in sorted(root.rglob("*"))
            if p.is_file()
        }

    before = snapshot(inputs / "ckpt") | snapshot(inputs / "data")
    _select(inputs, tmp_path / "out", budget=3)
    assert snapshot(inputs / "ckpt") | snapshot(inputs / "data") == before


def _plain_state(out):
    """The whole recorded state, comparable with `==` (distances as lists)."""
    state = read_state(out / "state.db")
    d = state.pop("distances")
    return {**state, "distances": None if d is None else d.tolist()}


@pytest.mark.parametrize("feature", ["excess", "action"])
def test_a_support_trust_reads_its_feature_and_resumes(inputs, tmp_path, feature):
    out = tmp_path / "out"
    trust = {"ope_trust": "support+outlier"}
    result = _select(inputs, out, budget=3, selector_kwargs=trust, trust_feature=feature)
    records = read_state(out / "state.db")["candidates"]
    support = [r["ope_support"] for r in records]
    assert len(support) == 4 and all(v >= 0.0 for v in support)
    if feature == "action":  # four different policies: their actions differ from the data's
        assert all(v > 0.0 for v in support)
    trust = result.selector.state_dict()["trust"]
    assert trust["kind"] == "support+outlier"
    assert trust["support"].tolist() == pytest.approx(support)
    trust = {"ope_trust": "support+outlier"}
    more = _select(inputs, out, budget=4, selector_kwargs=trust, trust_feature=feature, resume=True)
    assert more.num_rollouts == 4
    other = "action" if feature == "excess" else "excess"
    with pytest.raises(ValueError, match="Expected `trust_feature` of the resumed run"):
        _select(inputs, out, budget=5, selector_kwargs=trust, trust_feature=other, resume=True)


def test_fqe_cache_keyed_before_fqeconfig_is_still_read(tmp_path):
    # compute_fqe keyed its cache by the caller's FQE keyword arguments; FQEConfig keys it by
    # the settings that differ from the defaults, which is the same JSON for the same call.
    import hashlib

    from torchrl_aops.workflow._cache import compute_fqe
    from torchrl_aops.workflow.rundir import FQE_FILE

    old = {"gamma": 0.9, "seed": 0, "fqe": FAST_FQE, "data": "d"}
    key = hashlib.sha256(json.dumps(old, sort_keys=True, default=str).encode()).hexdigest()[:16]
    entry = {"value": 1.5, "stderr": 0.25, "message": "cached"}
    payload = {"key": key, "gamma": 0.9, "values": {"a": entry}}
    (tmp_path / FQE_FILE).write_text(json.dumps(payload))
    # `None` is no policy: any FQE fit here would fail, so the values come from the cache.
    common = dict(gamma=0.9, seed=0, data_id="d")
    values, errs, diagnostics = compute_fqe(
        ["a"], [None], None, tmp_path, fqe_kwargs=FAST_FQE, **common
    )
    assert values.tolist() == [1.5] and errs.tolist() == [0.25]
    assert diagnostics == {}  # cached before they were kept: the report shows them as null
    # A setting passed at its default value is the same setting (failed before: a refit).
    same = {**FAST_FQE, "eval_every": 100, "progress": True}
    values, _, _ = compute_fqe(["a"], [None], None, tmp_path, fqe_kwargs=same, **common)
    assert values.tolist() == [1.5]
    with pytest.raises(ValueError, match="Expected `num_steps` to be an integer >= 1, got 0"):
        compute_fqe(["a"], [None], None, tmp_path, fqe_kwargs={"num_steps": 0}, **common)


FAST_MODEL = {"num_steps": 60, "hidden_sizes": (16,), "num_members": 2, "max_horizon": 20}


def test_fqe_and_the_model_based_estimate_are_two_sources_of_the_run(inputs, tmp_path):
    out = tmp_path / "out"
    common = dict(ope=("fqe", "model"), model_kwargs=FAST_MODEL, budget=2)
    result = _select(inputs, out, **common)
    assert result.selector.observations.num_sources == 2
    rows = result.report["candidates"]
    assert all(isinstance(r["ope"], list) and len(r["ope"]) == 2 for r in rows)
    records = read_state(out / "state.db")["candidates"]
    keys = {"ope", "ope_model", "ope_model_stderr", "model_disagreement", "model_diverged"}
    assert all(keys <= set(r) for r in records)
    for row, rec in zip(rows, records, strict=True):  # the report's view of both sources
        model = row["estimates"]["model"]
        assert model["value"] == row["ope"][1] == pytest.approx(rec["ope_model"])
        assert model["disagreement"] == rec["model_disagreement"] and model["diverged"] is False
        assert row["estimates"]["fqe"]["td_error"] == rec["fqe_td_error"]
        assert set(row["leaned_on"]) == {"returns", "other_returns", "fqe", "model"}
    assert (out / "model_based.json").is_file() and "model_s" in result.timings
    # Resumed with the same sources: the caches serve; with other sources: refused.
    more = _select(inputs, out, **{**common, "budget": 3}, resume=True)
    assert more.num_rollouts == 3
    with pytest.raises(ValueError, match="Expected `ope` of the resumed run to be"):
        _select(inputs, out, budget=4, resume=True)
    # The model alone, with its disagreement as the support feature of the trust model.
    trust = {"ope_trust": "support"}
    alone = _select(inputs, tmp_path / "alone", ope=("model",), model_kwargs=FAST_MODEL,
                    budget=2, selector_kwargs=trust, trust_feature="disagreement")  # fmt: skip
    assert alone.selector.observations.num_sources == 1
    assert alone.selector.state_dict()["trust"]["kind"] == "support"


def test_candidates_added_later_are_rolled_out_in_the_cached_ensemble(tmp_path, monkeypatch):
    from aops_helpers import make_policy

    import torchrl_aops.offline.model_based as mb
    from torchrl_aops.workflow._cache import compute_model_based

    rb = write_dataset(tmp_path / "data", frames=300)
    torch.manual_seed(7)
    policies = [make_policy() for _ in range(3)]
    common = dict(gamma=0.9, seed=0, model_kwargs=FAST_MODEL, data_id="d")
    out = tmp_path / "out"
    first = compute_model_based(["a", "b"], policies[:2], rb, out, **common)
    assert (out / "model_ensemble.pt").is_file()

    def no_training(*args, **kwargs):
        raise AssertionError("the ensemble was trained again")

    with monkeypatch.context() as m:
        m.setattr(mb, "train_ensemble", no_training)
        later = compute_model_based(["a", "b", "c"], policies, rb, out, **common)
    torch.testing.assert_close(later.value[:2], first.value)  # from the values cache
    # "c" alone, rolled out in the cached ensemble: what one fit of all three gives it.
    every = compute_model_based(["a", "b", "c"], policies, rb, tmp_path / "every", **common)
    torch.testing.assert_close(later.value, every.value)
    # A damaged ensemble is trained again, with a warning naming the file.
    (tmp_path / "every" / "model_based.json").unlink()
    torch.save({"key": "x", "model": {"params": {}}}, tmp_path / "every" / "model_ensemble.pt")
    again = compute_model_based(["a", "b", "c"], policies, rb, tmp_path / "every", **common)
    torch.testing.assert_close(again.value, every.value)  # another key: simply retrained
    torch.save({"key": torch.load(out / "model_ensemble.pt", weights_only=True)["key"],
                "model": {"params": {}}}, out / "model_ensemble.pt")  # fmt: skip
    (out / "model_based.json").unlink()
    with pytest.warns(RuntimeWarning, match="model_ensemble.pt does not fit"):
        damaged = compute_model_based(["a", "b", "c"], policies, rb, out, **common)
    torch.testing.assert_close(damaged.value, every.value)


def test_stop_when_confident_that_none_qualifies(inputs, tmp_path):
    # Returns here are at most ~10 (gamma 0.9): with a bar of 1e6 every candidate is below it
    # for sure after one return, so the run stops instead of spending the budget.
    out = tmp_path / "out"
    result = _select(inputs, out, budget=20, stop_when_confident=0.9, must_beat=1e6, confidence=0.9)
    assert result.recommended is None and result.decision["qualifies"] is False
    assert result.stop_reason == "none_qualifies" and result.num_rollouts < 20
    meta = json.loads((out / "report.json").read_text())["metadata"]
    assert meta["stop_reason"] == "none_qualifies" and meta["stopped_early"] is True


def test_a_diverged_fqe_estimate_keeps_its_candidate_without_ope(tmp_path, monkeypatch):
    """Pendulum, one candidate acting 1e4 times beyond the data: FQE diverges on it (a real
    path); the candidate stays, with no OPE, and the report says why, after a cache hit and
    a resume too."""
    from aops_helpers import make_pendulum_env, make_pendulum_policy, write_pendulum_run_inputs
    from torchrl_aops.fqe import FQEDivergenceWarning

    from torchrl_aops.workflow.report import report_data, summary_table
    from torchrl_aops.workflow.rundir import load_run

    write_pendulum_run_inputs(tmp_path, num=3, wild=1)
    args = dict(policy_factory=make_pendulum_policy, env=make_pendulum_env,
                dataset=tmp_path / "data", budget=3, gamma=0.9, num_states=30, progress=False,
                fqe_kwargs=FAST_FQE, max_steps=10)  # fmt: skip
    out = tmp_path / "out"
    with pytest.warns(FQEDivergenceWarning, match=r"policies \[1\]"):
        result = select_checkpoints(tmp_path / "ckpt", out_dir=out, **args)
    rows = result.report["candidates"]
    assert len(rows) == 3 and not result.skipped  # kept, not dropped
    wild = rows[1]["estimates"]["fqe"]
    assert rows[1]["ope"] is None and wild["value"] is None and wild["stderr"] is None
    assert wild["diverged"] is True and wild["stopped_early"] is False
    assert torch.isnan(result.selector.observations.ope[0, 1])
    for r in (rows[0], rows[2]):
        fqe = r["estimates"]["fqe"]
        assert fqe["value"] == r["ope"] and fqe["stderr"] == r["ope_stderr"] > 0
        assert fqe["diverged"] is False and isinstance(fqe["stopped_early"], bool)
        assert fqe["td_error"] > 0 and 0 < fqe["steps"] <= FAST_FQE["num_steps"]
        assert fqe["stopped_early"] == (fqe["steps"] < FAST_FQE["num_steps"])
    for r in rows:
        assert set(r["leaned_on"]) == {"returns", "other_returns", "fqe"}
        assert sum(r["leaned_on"].values()) == pytest.approx(1.0)
    table = summary_table(result.report)
    (line,) = [ln for ln in table.splitlines() if ln[2:].startswith(rows[1]["name"])]
    assert "fqe:div" in line and "TD err" in table and "OPE share" in table
    assert table.splitlines()[-1].startswith("fqe diverged for 1 candidate(s)")

    def boom(*a, **k):
        raise AssertionError("FQE refitted despite the cache")

    monkeypatch.setattr(fqe_module.FQE, "fit", boom)
    # A cache hit: a new run directory holding the first one's FQE cache.
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "fqe.json").write_bytes((out / "fqe.json").read_bytes())
    again = select_checkpoints(tmp_path / "ckpt", out_dir=fresh, **args)
    assert [r["estimates"] for r in again.report["candidates"]] == [r["estimates"] for r in rows]
    # A resume, and the report rebuilt from the saved state, keep them too.
    more = select_checkpoints(tmp_path / "ckpt", out_dir=out, **{**args, "budget": 4}, resume=True)
    assert [r["estimates"] for r in more.report["candidates"]] == [r["estimates"] for r in rows]
    run = load_run(out)
    rebuilt = report_data(run.selector, candidates=run.candidates)["candidates"]
    assert rebuilt == more.report["candidates"]
