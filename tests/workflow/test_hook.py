"""ActivePolicySelectorHook inside a real torchrl Trainer on CartPole."""

from __future__ import annotations

import copy

import pytest
import torch
from aops_helpers import FAST_FQE, make_env, make_policy, write_dataset

from torchrl_aops.workflow.hook import ActivePolicySelectorHook, Recommendation
from torchrl_aops.workflow.settings import SettingError

torch.set_num_threads(1)
FAST_MODEL = {"num_steps": 60, "hidden_sizes": [16, 16], "num_members": 3, "eval_every": 20}
pytestmark = pytest.mark.filterwarnings(
    "ignore:The 'optimizer' hook stage:FutureWarning"  # torchrl Trainer(optimizer=...) itself
)


def _trainer(policy, total_frames=300, **kwargs):
    from torchrl.collectors import Collector
    from torchrl.objectives import DQNLoss
    from torchrl.trainers import Trainer

    collector = Collector(
        make_env,
        policy,
        frames_per_batch=50,
        total_frames=total_frames,
        auto_register_policy_transforms=False,
    )
    loss = DQNLoss(policy, action_space="one-hot", delay_value=False)
    loss.make_value_estimator(gamma=0.99)  # built up front so that checkpoints round-trip
    return Trainer(
        collector=collector,
        total_frames=total_frames,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=1e-3),
        progress_bar=False,
        **kwargs,
    )


def _hook(rb, policy, selector_config=None, **kwargs):
    return ActivePolicySelectorHook(
        selector_config or {"seed": 0},
        make_env,
        rb,
        every=2,
        policy_getter=lambda trainer: policy,
        episodes_per_round=2,
        gamma=0.9,
        max_steps=25,
        num_states=50,
        fqe_kwargs=FAST_FQE,
        **kwargs,
    )


@pytest.fixture(scope="module")
def rb(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data"), frames=300)


def test_hook_in_trainer(rb):
    torch.manual_seed(0)
    policy = make_policy()
    trainer = _trainer(policy)
    hook = _hook(rb, policy)
    hook.register(trainer)
    assert trainer._modules["aops"] is hook
    trainer.train()
    # 300 frames / 50 per batch = 6 calls, a snapshot every 2 calls.
    assert hook.selector.num_policies == 3
    assert len(hook.selector.history) == 6
    logged = trainer._log_dict
    assert logged["aops/num_candidates"] == [1.0, 2.0, 3.0]
    assert 0 <= logged["aops/recommended"][-1] < 3
    rec = hook.recommendation()
    assert isinstance(rec, Recommendation)
    assert rec.frames in (100, 200, 300) and rec.name == f"frames-{rec.frames}"
    # The snapshots are copies: training did not change them afterwards.
    assert rec.policy is not policy
    assert 0.0 <= rec.probability_best <= 1.0
    hook.close()


def test_state_dict_roundtrip_through_trainer_state(rb):
    torch.manual_seed(1)
    policy = make_policy()
    hook = _hook(rb, policy)
    for frames in (10, 20):
        hook.step(copy.deepcopy(policy), frames=frames)
        with torch.no_grad():
            next(policy.parameters()).add_(0.5)
    state = copy.deepcopy(hook.state_dict())
    other = _hook(rb, policy)
    other.load_state_dict(state)
    other.step(policy, frames=30)  # rebuilds the snapshots, then adds a third
    hook.step(policy, frames=30)
    assert other.selector.names == hook.selector.names == ["frames-10", "frames-20", "frames-30"]
    torch.testing.assert_close(other.selector.posterior()[0], hook.selector.posterior()[0])
    for a, b in zip(other.snapshots, hook.snapshots, strict=True):
        for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(pa, pb)
    hook.close()
    other.close()


@pytest.mark.parametrize(
    ("changed", "field"),
    [({"gamma": 0.8}, "gamma"), ({"seed": 3}, "seed"), ({"ope": ("fqe", "model")}, "ope")],
)
def test_load_state_dict_refuses_a_state_of_other_settings_and_changes_nothing(rb, changed, field):
    # Failed before the fix (issue 34, 4): the state was taken, then training failed with
    # "Expected `ope` with 2 finite value(s)"; `select --resume` refuses it.
    from torchrl_aops.errors import StateMismatchError

    torch.manual_seed(2)
    policy = make_policy()
    hook = _hook(rb, policy)
    hook.step(copy.deepcopy(policy), frames=10)
    state = copy.deepcopy(hook.state_dict())
    args = dict(every=2, policy_getter=lambda trainer: policy, episodes_per_round=2,
                gamma=0.9, max_steps=25, num_states=50, fqe_kwargs=FAST_FQE)  # fmt: skip
    other = ActivePolicySelectorHook({"seed": 0}, make_env, rb, **{**args, **changed})
    before = copy.deepcopy(other.state_dict())
    with pytest.raises(StateMismatchError, match=f"Expected `{field}` of the resumed run"):
        other.load_state_dict(state)
    assert str(other.state_dict()) == str(before)  # refused: nothing changed
    other.load_state_dict(copy.deepcopy(before))  # its own state still loads
    hook.close()
    other.close()


def test_hook_refuses_a_seed_whose_episode_seeds_would_not_fit(rb):
    # Failed before the fix (issue 34, 3): seed=2**64 failed inside trainer.train().
    with pytest.raises(SettingError, match=r"`seed` to be an int in \[0, 42947\]") as info:
        _hook(rb, make_policy(), seed=2**64)
    assert info.value.field == "seed"


def test_hook_validates_arguments(rb):
    with pytest.raises(ValueError, match="`every`"):
        ActivePolicySelectorHook({}, make_env, rb, every=0)
    with pytest.raises(ValueError, match="`dest`"):
        ActivePolicySelectorHook({}, make_env, rb, every=1, dest="nowhere")
    hook = ActivePolicySelectorHook({}, make_env, rb, every=1)
    assert hook.recommendation() is None and hook.logs() == {}
    with pytest.raises(ValueError, match="version"):
        hook.load_state_dict({"version": -1})


@pytest.mark.parametrize(
    ("kwargs", "field", "message"),
    [
        ({"gamma": 5.0}, "gamma", r"Expected `gamma` in \[0, 1\), got 5.0"),
        ({"gamma": "0.9"}, "gamma", r"got '0.9'"),
        ({"seed": -1}, "seed", r"Expected `seed` to be an int in \[0, 42947\], got -1"),
        ({"num_states": 0}, "num_states", "Expected `num_states` to be a positive int, got 0"),
        ({"max_steps": -3}, "max_steps", "positive int or None, got -3"),
        ({"env_factory": 3}, "env_factory", "Expected `env_factory` to be an env name"),
        ({"fqe_kwargs": {"num_stepz": 3}}, "fqe_kwargs", "Expected `fqe_kwargs` settings that FQE"),
        ({"selector_config": {"model": "bogus"}}, "selector_config", r"`model` in \('gp'"),
        ({"selector_config": {"names": ["a"]}}, "selector_config", "unexpected keyword.*'names'"),
        ({"selector_config": [1]}, "selector_config", "a mapping of SelectorConfig fields"),
        ({"trust_feature": "disagreement"}, "trust_feature", "Expected `ope` to include 'model'"),
        ({"ope": "fqe,model"}, "ope", "Expected `ope` to be distinct names among"),
        ({"stop_when_confident": True}, "stop_when_confident", r"in \(0, 1\], got True"),
    ],
)
def test_hook_refuses_a_bad_setting_before_training_naming_it(rb, kwargs, field, message):
    """Refused at construction with the run's own checks, not at the first snapshot (which may
    come hours into training)."""
    args = {"selector_config": {}, "env_factory": make_env, "replay_buffer": rb, **kwargs}
    with pytest.raises(SettingError, match=message) as info:
        ActivePolicySelectorHook(
            args.pop("selector_config"), args.pop("env_factory"), args.pop("replay_buffer"),
            every=1, **args,
        )  # fmt: skip
    assert info.value.field == field


@pytest.mark.parametrize(
    ("trust", "feature"), [("support", "excess"), ("support+outlier", "action")]
)
def test_hook_reaches_the_support_trust_models_and_resumes_them(rb, trust, feature):
    from torchrl_aops.offline.support import behaviour_actions, support_distances, value_excess

    torch.manual_seed(5)
    policy = make_policy()
    hook = _hook(rb, policy, selector_config={"seed": 0, "ope_trust": trust},
                 trust_feature=feature)  # fmt: skip
    for frames in (10, 20, 30):
        hook.step(copy.deepcopy(policy), frames=frames)
        with torch.no_grad():
            next(policy.parameters()).add_(0.5)
    assert hook.selector.config.ope_trust == trust
    # Each snapshot's distance from the data, as `select --trust-feature` computes it.
    if feature == "excess":
        ope = hook.selector.state_dict()["ope"].reshape(-1)  # one source: FQE
        want = value_excess(ope, rb, gamma=0.9)
    else:
        behaviour = behaviour_actions(hook._fingerprint, rb)
        scale = hook._fingerprint.action_scale
        want = support_distances(torch.stack(hook._actions), behaviour, scale=scale)
    torch.testing.assert_close(hook.selector.state_dict()["trust"]["support"], want.double())
    other = _hook(rb, policy, selector_config={"seed": 0, "ope_trust": trust},
                  trust_feature=feature)  # fmt: skip
    other.load_state_dict(copy.deepcopy(hook.state_dict()))
    other.step(copy.deepcopy(policy), frames=40)
    hook.step(copy.deepcopy(policy), frames=40)
    torch.testing.assert_close(other.selector.state_dict()["trust"]["support"],
                               hook.selector.state_dict()["trust"]["support"])  # fmt: skip
    assert other.selector.history == hook.selector.history
    hook.close()
    other.close()


# The default hook, and one whose state also holds a model ensemble and the data's actions.
WITH_MODEL = {"selector_config": {"seed": 0, "ope_trust": "support"}, "trust_feature": "action",
              "ope": ("fqe", "model"), "model_kwargs": FAST_MODEL}  # fmt: skip


@pytest.mark.parametrize("kwargs", [{}, WITH_MODEL], ids=["fqe", "fqe+model+support"])
def test_state_survives_a_trainer_checkpoint(rb, tmp_path, kwargs):
    from torchrl.checkpoint import Checkpoint, CheckpointRotation

    torch.manual_seed(2)
    policy = make_policy()
    trainer = _trainer(
        policy,
        total_frames=200,
        checkpoint=Checkpoint(),
        checkpoint_rotation=CheckpointRotation(tmp_path / "ck", keep_last=2),
        save_trainer_interval=100,
    )
    hook = _hook(rb, policy, **kwargs)
    hook.register(trainer)
    trainer.train()
    last = sorted((tmp_path / "ck").iterdir())[-1]
    assert "trainer_module.aops" in Checkpoint.manifest(last)["components"]

    policy2 = make_policy()
    trainer2 = _trainer(
        policy2,
        total_frames=200,
        checkpoint=Checkpoint(),
        checkpoint_rotation=CheckpointRotation(tmp_path / "ck2", keep_last=2),
    )
    hook2 = _hook(rb, policy2, **kwargs)
    hook2.register(trainer2)
    trainer2.load_from_file(last)
    if kwargs:  # the ensemble and the data's actions came back with the trainer's state
        assert (hook2._ensemble == hook._ensemble).all()
        torch.testing.assert_close(hook2._behaviour, hook._behaviour)
    assert hook2.selector.names == hook.selector.names == ["frames-100", "frames-200"]
    torch.testing.assert_close(hook2.selector.posterior()[0], hook.selector.posterior()[0])
    rec, rec2 = hook.recommendation(), hook2.recommendation()
    assert rec2.index == rec.index
    for a, b in zip(rec.policy.parameters(), rec2.policy.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    logs = hook2.step(policy2, frames=300)  # warm-started FQE from the restored critic
    assert logs["aops/num_candidates"] == 3.0
    hook.close()
    hook2.close()


def test_hook_logs_every_return_through_the_trainers_logger(rb, tmp_path):
    from torchrl.record.loggers import CSVLogger

    torch.manual_seed(0)
    policy = make_policy()
    trainer = _trainer(policy, total_frames=200, logger=CSVLogger("hook", log_dir=str(tmp_path)))
    # Waiting for each snapshot's estimate: the last row is then the posterior that the
    # recommendation reads (in the background, the last estimate joins after that row).
    hook = _hook(rb, policy, estimate_in_background=False)
    hook.register(trainer)
    trainer.train()
    # 200 frames / 50 per batch = 4 calls: 2 snapshots, 2 returns after each.
    scalars = tmp_path / "hook" / "scalars" / "aops" / "per_return"

    def rows(key):
        return [line.split(",") for line in (scalars / f"{key}.csv").read_text().splitlines()]

    assert [int(step) for step, _ in rows("posterior_mean")] == [1, 2, 3, 4]
    rec = hook.recommendation()  # the last row is the posterior after the last return
    assert float(rows("posterior_mean")[-1][1]) == rec.posterior_mean
    assert float(rows("posterior_std")[-1][1]) == rec.posterior_std
    assert float(rows("expected_regret")[-1][1]) == rec.expected_regret
    assert float(rows("recommended_index")[-1][1]) == rec.index
    assert not (scalars / "budget.csv").exists()  # a hook has no budget
    logged = trainer._log_dict
    assert logged["aops/posterior_std"][-1] == rec.posterior_std
    assert logged["aops/expected_regret"][-1] == rec.expected_regret
    hook.close()


def test_hook_deploys_by_the_rule_and_can_say_none_qualifies(rb):
    with pytest.raises(ValueError, match="Expected `deploy` to be one of"):
        ActivePolicySelectorHook({}, make_env, rb, every=1, deploy="best")
    with pytest.raises(ValueError, match="Expected `confidence` in"):
        ActivePolicySelectorHook({}, make_env, rb, every=1, deploy="lcb", confidence=1.0)
    torch.manual_seed(3)
    policy = make_policy()
    lcb, bar = _hook(rb, policy, deploy="lcb", confidence=0.9), _hook(rb, policy, must_beat=1e6)
    for frames in (10, 20, 30):
        for hook in (lcb, bar):
            hook.step(copy.deepcopy(policy), frames=frames)
        with torch.no_grad():
            next(policy.parameters()).add_(0.5)
    want = lcb.selector.joint_posterior().deploy("lcb", confidence=0.9)
    rec = lcb.recommendation()
    assert rec.index == want and lcb.logs()["aops/recommended"] == float(want)
    assert lcb.logs()["aops/qualifies"] == 1.0
    # Nobody clears a bar of 1e6: no snapshot to deploy, and the logs say so.
    assert bar.recommendation() is None
    logs = bar.logs()
    assert logs["aops/qualifies"] == 0.0 and "aops/recommended" not in logs
    # Deploying none costs nothing against a bar no candidate can reach.
    assert logs["aops/num_candidates"] == 3.0 and logs["aops/expected_regret"] == 0.0
    lcb.close()
    bar.close()


def test_hook_stops_a_round_when_confident_as_select_does(rb):
    with pytest.raises(ValueError, match=r"Expected `stop_when_confident` in \(0, 1\]"):
        ActivePolicySelectorHook({}, make_env, rb, every=1, stop_when_confident=1.5)
    torch.manual_seed(4)
    policy = make_policy()
    plain = _hook(rb, policy)
    assert "aops/stopped" not in plain.step(copy.deepcopy(policy), frames=10)
    assert len(plain.selector.history) == 2  # a lone snapshot still gets its round
    plain.close()
    # The snapshots are near-ties (their returns differ by less than their noise): being
    # within 1 of the best is what can be certified in a round, exactly the best is not.
    hook = _hook(rb, policy, stop_when_confident=0.9, tolerance=1.0)
    hook.episodes_per_round = 4
    logs = hook.step(copy.deepcopy(policy), frames=10)
    # One snapshot is the best for sure: the round spends nothing, and says why.
    assert hook.stop_reason == "confident" and len(hook.selector.history) == 0
    assert logs["aops/stopped"] == 1.0 and logs["aops/num_rollouts"] == 0.0
    early = 0
    for frames in (20, 30, 40):
        with torch.no_grad():
            next(policy.parameters()).add_(0.5)
        before = len(hook.selector.history)
        logs = hook.step(copy.deepcopy(policy), frames=frames)
        spent = len(hook.selector.history) - before
        if hook.stop_reason is None:
            assert spent == 4 and logs["aops/stopped"] == 0.0
        else:  # ended early, and the rule still holds on the state it left
            assert spent < 4 and logs["aops/stopped"] == 1.0
            assert hook.selector.stop_reason(0.9, tolerance=1.0) == hook.stop_reason
            assert logs["aops/tolerance"] == 1.0 and logs["aops/probability_good"] >= 0.9
            early += 1
    assert early  # the rule ended a round of several snapshots, not only the first one
    hook.close()
    # Against a bar nobody can reach, no episode is spent: "deploy none" is already known.
    bar = _hook(rb, policy, must_beat=1e6, stop_when_confident=0.9)
    bar.step(copy.deepcopy(policy), frames=10)
    assert bar.stop_reason == "none_qualifies" and len(bar.selector.history) == 0
    assert bar.recommendation() is None
    bar.close()


def test_hook_fuses_the_model_based_estimate_trained_once(rb):
    from torchrl_aops.offline.model_based import ModelBasedOPE

    with pytest.raises(SettingError, match="Expected `ope` to include 'model'") as info:
        ActivePolicySelectorHook({"ope_trust": "support"}, make_env, rb, every=1,
                                 trust_feature="disagreement")  # fmt: skip
    assert info.value.field == "trust_feature"
    with pytest.raises(SettingError, match="`model_kwargs` settings that ModelBasedOPE") as info:
        ActivePolicySelectorHook({}, make_env, rb, every=1, ope="model",
                                 model_kwargs={"num_stepz": 1})  # fmt: skip
    torch.manual_seed(6)
    policy = make_policy()
    config = {"seed": 0, "ope_trust": "support"}

    def hook_():
        return _hook(rb, policy, selector_config=config, ope=("fqe", "model"),
                     model_kwargs=FAST_MODEL, trust_feature="disagreement")  # fmt: skip

    hook, snapshots = hook_(), []
    for frames in (10, 20):
        snapshots.append(copy.deepcopy(policy))
        hook.step(copy.deepcopy(policy), frames=frames)
        with torch.no_grad():
            next(policy.parameters()).add_(0.5)
    ope = hook.selector.state_dict()["ope"]
    assert ope.shape == (2, 2)  # (sources, candidates): FQE, then the model
    # The ensemble is trained once (it reads no policy): the snapshots' values are those of
    # one fit of every snapshot, and the disagreement is the support of `trust_feature`.
    both = ModelBasedOPE(snapshots, gamma=0.9, seed=0, progress=False, **FAST_MODEL).fit(rb)
    torch.testing.assert_close(ope[1], both.value)
    torch.testing.assert_close(hook.selector.state_dict()["trust"]["support"], both.disagreement)
    other = hook_()
    other.load_state_dict(copy.deepcopy(hook.state_dict()))
    for h in (hook, other):
        h.step(copy.deepcopy(policy), frames=30)
    torch.testing.assert_close(
        other.selector.state_dict()["ope"], hook.selector.state_dict()["ope"]
    )
    assert other.selector.history == hook.selector.history
    hook.close()
    other.close()


def test_hook_refuses_a_handful_of_transitions_at_construction(tmp_path):
    # Issue 34, 2: refused before training, not at the first snapshot's FQE.
    from torchrl_aops.errors import TooLittleDataError

    tiny = write_dataset(tmp_path / "tiny", frames=5)
    with pytest.raises(TooLittleDataError, match="at least 32 transitions.*got 5"):
        _hook(tiny, make_policy())


def test_estimates_in_background_join_at_the_next_step(rb):
    torch.manual_seed(4)
    policy = make_policy()
    snapshots = []
    for _ in range(3):
        snapshots.append(copy.deepcopy(policy))
        with torch.no_grad():
            next(policy.parameters()).add_(0.3)
    waits = _hook(rb, policy, estimate_in_background=False)
    later = _hook(rb, policy)  # the default: in the background
    for i, snap in enumerate(snapshots):
        waits.step(copy.deepcopy(snap), frames=10 * (i + 1))
        later.step(copy.deepcopy(snap), frames=10 * (i + 1))
        ope = later.selector.observations.ope[0]
        # The first snapshot's estimate starts the selector; a later one's trains while its
        # round's episodes run (chosen without it), and joins at the next step.
        assert bool(torch.isnan(ope[i])) == (i > 0)
        assert bool(torch.isfinite(ope[:i]).all())
    assert later.recommendation() is not None  # joins the last one first
    # The same estimates as the hook that waited (the same warm-start chain, in a thread).
    torch.testing.assert_close(
        later.selector.observations.ope, waits.selector.observations.ope, rtol=1e-6, atol=1e-6
    )
    state = later.state_dict()
    assert state["selector"]["ope"].isfinite().all()
    with pytest.raises(ValueError, match="estimate_in_background"):
        _hook(rb, policy, estimate_in_background="yes")
    waits.close()
    later.close()
