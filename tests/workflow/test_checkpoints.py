"""Tests for torchrl_aops.workflow.checkpoints: discovery of candidates written by TorchRL."""

from __future__ import annotations

import os
import shutil
import textwrap

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.checkpoint import Checkpoint, CheckpointRotation

from torchrl_aops.workflow.checkpoints import (
    Candidate,
    CandidateSet,
    CheckpointSkippedWarning,
    policy_weights_hash,
    resolve_factory,
)

torch.set_num_threads(1)


def make_policy(hidden: int = 8) -> TensorDictModule:
    return TensorDictModule(
        nn.Sequential(nn.Linear(4, hidden), nn.Tanh(), nn.Linear(hidden, 2)),
        in_keys=["observation"],
        out_keys=["action"],
    )


def seeded_policy(seed: int, hidden: int = 8) -> TensorDictModule:
    torch.manual_seed(seed)
    return make_policy(hidden)


def same_weights(a: nn.Module, b: nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def save_rotated(rotation: CheckpointRotation, policy: nn.Module, step: int) -> None:
    # What a Trainer with checkpoint_rotation writes, minus the big components.
    optim = torch.optim.Adam(policy.parameters())
    rotation.save(
        Checkpoint(policy=policy, optimizer=optim, trainer_state={"step": step}), step=step
    )


def test_rotation_scan_adds_only_new_and_reports_deleted_as_missing(tmp_path):
    rotation = CheckpointRotation(tmp_path, keep_last=2)
    policies = {step: seeded_policy(step) for step in (100, 200, 300)}
    save_rotated(rotation, policies[100], 100)
    save_rotated(rotation, policies[200], 200)

    cands = CandidateSet(tmp_path, make_policy)
    assert [c.step for c in cands] == [100, 200]
    assert all(c.kind == "torchrl" and c.status == "present" for c in cands)
    assert cands[0].id == f"checkpoint-000000000100@100:{cands[0].weights_hash[:12]}"
    first_ids = cands.ids

    again = cands.scan()
    assert not again.changed and again.skipped == ()

    save_rotated(rotation, policies[300], 300)  # rotation deletes step 100
    assert not (tmp_path / "checkpoint-000000000100").exists()
    result = cands.scan()
    assert [c.step for c in result.added] == [300]
    assert [c.id for c in result.removed] == [first_ids[0]]
    assert cands.ids[:2] == first_ids  # history and indices kept
    assert [c.status for c in cands] == ["missing", "present", "present"]
    assert [c.step for c in cands.present] == [200, 300]
    assert cands.index(result.added[0].id) == 2

    for step, idx in ((200, 1), (300, 2)):
        assert same_weights(cands.load(idx), policies[step])
    with pytest.raises(FileNotFoundError, match="deleted by checkpoint rotation"):
        cands.load(first_ids[0])


def test_rescan_does_not_reload_known_checkpoints(tmp_path):
    rotation = CheckpointRotation(tmp_path, keep_last=5)
    for step in (1, 2):
        save_rotated(rotation, seeded_policy(step), step)
    calls = []

    def counting_factory():
        calls.append(1)
        return make_policy()

    cands = CandidateSet(tmp_path, counting_factory)
    assert len(calls) == 2
    cands.scan()
    assert len(calls) == 2


def test_corrupt_and_incompatible_checkpoints_are_skipped_with_reason(tmp_path):
    rotation = CheckpointRotation(tmp_path, keep_last=10)
    good = seeded_policy(0)
    save_rotated(rotation, good, 10)
    save_rotated(rotation, seeded_policy(1), 20)
    save_rotated(rotation, seeded_policy(2), 30)
    # 1. manifest that is not JSON
    (tmp_path / "checkpoint-000000000020" / "manifest.json").write_text("{not json")
    # 2. policy payload destroyed: the manifest is fine, the tensors are gone
    comp = next((tmp_path / "checkpoint-000000000030" / "components").glob("*-policy"))
    shutil.rmtree(comp / "state")
    # 3. garbage bytes in a .pt file
    (tmp_path / "garbage.pt").write_bytes(b"\x00not a torch file" * 10)
    # 4. state dict with the wrong shapes
    torch.save(seeded_policy(3, hidden=16).state_dict(), tmp_path / "wide_policy.pth")
    # 5. torchrl checkpoint of a wider policy
    Checkpoint(policy=seeded_policy(4, hidden=16)).save(
        tmp_path / "wide" / "checkpoint-000000000040"
    )
    # 6. torchrl checkpoint without a policy component
    Checkpoint(stats={"a": 1}).save(tmp_path / "checkpoint-000000000050")

    with pytest.warns(CheckpointSkippedWarning) as record:
        cands = CandidateSet(tmp_path, make_policy, scan=False)
        result = cands.scan()
    reasons = {s.path: s.reason for s in result.skipped}
    assert set(reasons) == {
        "checkpoint-000000000020",
        "checkpoint-000000000030",
        "checkpoint-000000000050",
        "garbage.pt",
        "wide/checkpoint-000000000040",
        "wide_policy.pth",
    }
    assert "invalid torchrl checkpoint manifest" in reasons["checkpoint-000000000020"]
    assert "could not load the 'policy' component" in reasons["checkpoint-000000000030"]
    assert "No state-dict payload" in reasons["checkpoint-000000000030"]
    assert "no 'policy' component" in reasons["checkpoint-000000000050"]
    assert "torch.load failed" in reasons["garbage.pt"]
    assert "does not fit the policy" in reasons["wide_policy.pth"]
    assert "size mismatch" in reasons["wide_policy.pth"]
    assert "size mismatch" in reasons["wide/checkpoint-000000000040"]
    messages = [str(w.message) for w in record]
    assert len(messages) == 6
    assert any("garbage.pt" in m and "torch.load failed" in m for m in messages)
    # the good one still works
    assert [c.step for c in cands] == [10]
    assert same_weights(cands.load(0), good)
    # a broken file is reported once, not at every poll
    assert cands.scan().skipped == ()
    assert len(cands.skipped) == 6
    # ...until it is fixed
    torch.save(seeded_policy(5).state_dict(), tmp_path / "wide_policy.pth")
    fixed = cands.scan()
    assert [c.path for c in fixed.added] == ["wide_policy.pth"]
    assert len(cands.skipped) == 5


def test_legacy_trainer_file_and_plain_state_dicts(tmp_path):
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import DDPGLoss

    actor = seeded_policy(7)
    qnet = ValueOperator(
        MLP(in_features=6, out_features=1, num_cells=[8]), in_keys=["observation", "action"]
    )
    loss = DDPGLoss(actor, qnet)
    # The layout of Trainer.state_dict() written by the legacy torch backend.
    trainer_state = {
        "collector": {},
        "loss_module": loss.state_dict(),
        "state": {"collected_frames": 500, "_last_log": 0, "_last_save": 0, "_optim_count": 3},
        "optimizer": torch.optim.Adam(loss.parameters()).state_dict(),
    }
    torch.save(trainer_state, tmp_path / "trainer.pt")
    torch.save(actor.state_dict(), tmp_path / "policy_700.pt")
    torch.save({"policy": seeded_policy(8).state_dict(), "step": 900}, tmp_path / "snapshot.pth")
    torch.save(actor.state_dict(), tmp_path / "notes.txt")  # not matched by the patterns

    cands = CandidateSet(tmp_path, make_policy)
    by_path = {c.path: c for c in cands}
    assert set(by_path) == {"policy_700.pt", "snapshot.pth", "trainer.pt"}
    trainer = by_path["trainer.pt"]
    assert (trainer.kind, trainer.step, trainer.source_key) == (
        "trainer",
        500,
        "actor_network_params.",
    )
    assert same_weights(cands.load(trainer.id), actor)
    assert (by_path["policy_700.pt"].kind, by_path["policy_700.pt"].step) == ("state_dict", 700)
    assert by_path["snapshot.pth"].step == 900
    # same weights, same hash, whatever the container; the path keeps the ids apart
    assert trainer.weights_hash == by_path["policy_700.pt"].weights_hash
    assert trainer.id != by_path["policy_700.pt"].id
    assert trainer.weights_hash == policy_weights_hash(actor.state_dict())

    with pytest.warns(
        CheckpointSkippedWarning, match="trainer.pt: trainer file has no policy weights"
    ):
        CandidateSet(tmp_path, make_policy, legacy_prefix="nope.")


def test_overwritten_file_is_a_new_candidate_and_load_checks_the_hash(tmp_path):
    path = tmp_path / "latest.pt"
    torch.save(seeded_policy(0).state_dict(), path)
    cands = CandidateSet(tmp_path, make_policy)
    old = cands[0]
    assert old.step is None and old.id == f"latest.pt:{old.weights_hash[:12]}"

    new_policy = seeded_policy(1)
    torch.save(new_policy.state_dict(), path)
    with pytest.raises(ValueError, match="changed since it was scanned"):
        cands.load(old.id)
    result = cands.scan()
    assert [c.id for c in result.removed] == [old.id]
    assert len(result.added) == 1 and result.added[0].id != old.id
    assert same_weights(cands.load(1), new_policy)

    os.remove(path)
    torch.save(seeded_policy(0).state_dict(), path)  # the old weights come back
    result = cands.scan()
    assert [c.id for c in result.restored] == [old.id] and result.added == ()


def test_state_dict_round_trip_and_archive_checkpoints(tmp_path):
    rotation = CheckpointRotation(tmp_path, keep_last=3)
    policy = seeded_policy(3)
    rotation.save(Checkpoint(policy=policy, format="archive"), step=42)
    cands = CandidateSet(tmp_path, make_policy)
    assert [(c.path, c.step, c.kind) for c in cands] == [
        ("checkpoint-000000000042.torchrl", 42, "torchrl")
    ]
    assert same_weights(cands.load(0), policy)

    restored = CandidateSet(tmp_path, make_policy, scan=False)
    restored.load_state_dict(cands.state_dict())
    assert restored.candidates == cands.candidates
    assert not restored.scan().changed
    assert Candidate.from_dict(cands[0].to_dict()) == cands[0]


def test_empty_or_missing_directory_and_bad_arguments(tmp_path):
    assert len(CandidateSet(tmp_path / "not-yet", make_policy)) == 0
    with pytest.raises(TypeError, match="Expected `policy_factory` to be a callable"):
        CandidateSet(tmp_path, 3)
    with pytest.raises(TypeError, match="Expected `patterns` to be a sequence"):
        CandidateSet(tmp_path, make_policy, patterns="*.pt")
    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError, match="Expected `directory` to be a directory"):
        CandidateSet(tmp_path / "f", make_policy)
    cands = CandidateSet(tmp_path, make_policy)
    with pytest.raises(KeyError, match="No candidate with id 'x'"):
        cands.index("x")
    with pytest.raises(IndexError, match=r"Expected a candidate index in \[0, 0\), got 0"):
        cands.index(0)


def test_resolve_factory(tmp_path, monkeypatch):
    module = tmp_path / "my_policies.py"
    module.write_text(
        textwrap.dedent(
            """
            from torch import nn
            def make():
                return nn.Linear(2, 1)
            class Builders:
                small = staticmethod(make)
            NOT_CALLABLE = 3
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert isinstance(resolve_factory("my_policies:make")(), nn.Linear)
    assert isinstance(resolve_factory("my_policies:Builders.small")(), nn.Linear)
    assert isinstance(resolve_factory(f"{module}:make")(), nn.Linear)
    cands = CandidateSet(tmp_path / "none", "my_policies:make")
    # the user's function, wrapped so that its own errors are reported as its own (issue 26)
    assert cands.policy_factory.function is resolve_factory("my_policies:make")
    assert cands.policy_factory.option == "--policy-factory"
    with pytest.raises(ValueError, match="Expected `factory` as 'module:function'"):
        resolve_factory("my_policies.make")
    with pytest.raises(ValueError, match="Could not import module 'no_such_mod_xyz'"):
        resolve_factory("no_such_mod_xyz:make")
    with pytest.raises(ValueError, match="has no attribute 'missing'"):
        resolve_factory("my_policies:missing")
    with pytest.raises(TypeError, match="to name a callable, got int"):
        resolve_factory("my_policies:NOT_CALLABLE")
    with pytest.raises(ValueError, match="module file .* to exist"):
        resolve_factory(f"{tmp_path}/nope.py:make")


# ------------------------------------------------ hostile and damaged inputs


class _Marker:
    """Unpickling this creates `path`: proof that a pickle ran."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.path),))


def _plant_pickle_leaf(state_dir, marker) -> None:
    """Add a pickled `NonTensorData` leaf to a checkpoint's `state/` as tensordict writes it."""
    import json

    from tensordict import NonTensorData, TensorDict

    scratch = state_dir.parent / "_scratch"
    TensorDict({"evil": NonTensorData(data=_Marker(str(marker)))}, []).memmap(scratch)
    shutil.copytree(scratch / "evil", state_dir / "evil")
    shutil.rmtree(scratch)
    meta = json.loads((state_dir / "meta.json").read_text())
    meta["evil"] = {"type": "NonTensorData"}
    (state_dir / "meta.json").write_text(json.dumps(meta))


def _state_dir(ckpt):
    return next((ckpt / "components").glob("*-policy")) / "state"


def _snapshot_files(root):
    return {
        p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_pickled_leaf_in_checkpoint_state_is_never_unpickled(tmp_path):
    # Failed before the fix: the scan unpickled `evil/other.pickle` (the marker appeared).
    Checkpoint(policy=seeded_policy(0)).save(tmp_path / "ckpt" / "checkpoint-000000000010")
    marker = tmp_path / "PWNED"
    _plant_pickle_leaf(_state_dir(tmp_path / "ckpt" / "checkpoint-000000000010"), marker)
    with pytest.warns(CheckpointSkippedWarning, match="other.pickle"):
        cands = CandidateSet(tmp_path / "ckpt", make_policy)
    assert not marker.exists()
    assert len(cands) == 0
    (skip,) = cands.skipped
    assert "evil/other.pickle" in skip.reason and "trust_pickles" in skip.reason
    # An explicit trust loads it the way TorchRL does (and the pickle runs).
    trusted = CandidateSet(tmp_path / "ckpt", make_policy, trust_pickles=True)
    assert len(trusted) == 1 and marker.exists()


def test_pickled_pt_file_is_refused_unless_trusted(tmp_path):
    marker = tmp_path / "PWNED"
    torch.save(
        {"policy": seeded_policy(0).state_dict(), "x": _Marker(str(marker))}, tmp_path / "p.pt"
    )
    with pytest.warns(CheckpointSkippedWarning, match="trust_pickles"):
        cands = CandidateSet(tmp_path, make_policy)
    assert len(cands) == 0 and not marker.exists()


def test_truncated_checkpoint_memmap_is_skipped_and_not_rewritten(tmp_path):
    # Failed before the fix: accepted with ~all-zero weights, and the file grew back on disk.
    Checkpoint(policy=seeded_policy(0)).save(tmp_path / "checkpoint-000000000010")
    Checkpoint(policy=seeded_policy(1)).save(tmp_path / "checkpoint-000000000020")
    victim = sorted(_state_dir(tmp_path / "checkpoint-000000000010").glob("*.memmap"))[0]
    victim.write_bytes(victim.read_bytes()[:10])
    before = _snapshot_files(tmp_path)
    with pytest.warns(CheckpointSkippedWarning, match="truncated"):
        cands = CandidateSet(tmp_path, make_policy)
    assert [c.step for c in cands] == [20]
    (skip,) = cands.skipped
    assert skip.path == "checkpoint-000000000010" and victim.name in skip.reason
    assert "10 bytes" in skip.reason
    assert _snapshot_files(tmp_path) == before  # bytes and mtimes of every input unchanged


def test_checkpoint_with_random_byte_weights_is_skipped(tmp_path):
    # Failed before the fix: accepted, and the run later aborted on nan/inf actions.
    Checkpoint(policy=seeded_policy(0)).save(tmp_path / "checkpoint-000000000010")
    Checkpoint(policy=seeded_policy(1)).save(tmp_path / "checkpoint-000000000020")
    for f in _state_dir(tmp_path / "checkpoint-000000000020").glob("*.memmap"):
        f.write_bytes(b"\xff" * f.stat().st_size)  # same size, every float a nan
    with pytest.warns(CheckpointSkippedWarning, match="nan/inf"):
        cands = CandidateSet(tmp_path, make_policy)
    assert [c.step for c in cands] == [10]
    assert cands.skipped[0].path == "checkpoint-000000000020"


def test_symlink_outside_the_directory_is_refused_unless_followed(tmp_path):
    # Failed before the fix: the link was followed silently.
    Checkpoint(policy=seeded_policy(0)).save(tmp_path / "elsewhere" / "checkpoint-000000000010")
    Checkpoint(policy=seeded_policy(1)).save(tmp_path / "ckpt" / "checkpoint-000000000020")
    os.symlink(
        tmp_path / "elsewhere" / "checkpoint-000000000010",
        tmp_path / "ckpt" / "checkpoint-000000000010",
    )
    torch.save(seeded_policy(2).state_dict(), tmp_path / "elsewhere" / "p.pt")
    os.symlink(tmp_path / "elsewhere" / "p.pt", tmp_path / "ckpt" / "p.pt")
    with pytest.warns(CheckpointSkippedWarning, match="outside"):
        cands = CandidateSet(tmp_path / "ckpt", make_policy)
    assert [c.step for c in cands] == [20]
    assert {s.path for s in cands.skipped} == {"checkpoint-000000000010", "p.pt"}
    followed = CandidateSet(tmp_path / "ckpt", make_policy, follow_symlinks=True)
    assert sorted(c.path for c in followed) == sorted(
        ["checkpoint-000000000010", "checkpoint-000000000020", "p.pt"]
    )


def test_archive_checkpoint_is_read_safely(tmp_path):
    policy = seeded_policy(5)
    Checkpoint(policy=policy).save(tmp_path / "checkpoint-000000000070.torchrl", format="archive")
    cands = CandidateSet(tmp_path, make_policy)
    assert [c.step for c in cands] == [70]
    assert same_weights(cands.load(0), policy)
