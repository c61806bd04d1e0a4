"""The run's settings: each field's default and check once; the split is the resume rule."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchrl_aops.workflow.settings import (
    BACKENDS,
    RunOptions,
    RunSettings,
    SettingError,
    split_overrides,
)


@pytest.mark.parametrize(
    ("kwargs", "field", "message"),
    [
        ({"gamma": 1.0}, "gamma", r"Expected `gamma` in \[0, 1\), got 1.0"),
        ({"gamma": "0.9"}, "gamma", r"Expected `gamma` in \[0, 1\), got '0.9'"),
        ({"seed": -1}, "seed", r"Expected `seed` to be an int in \[0, 42947\], got -1"),
        ({"num_states": 0}, "num_states", "Expected `num_states` to be a positive int, got 0"),
        ({"max_steps": 0}, "max_steps", "positive int or None, got 0"),
        ({"fqe": [1]}, "fqe", "Expected `fqe` settings to be a mapping, got list"),
        ({"env": 3}, "env", "Expected `env` to be an env name"),
    ],
)
def test_run_settings_refuse_bad_values_naming_the_field(kwargs, field, message):
    with pytest.raises(SettingError, match=message) as info:
        RunSettings(**{"env": "gymnasium:CartPole-v1", **kwargs})
    assert info.value.field == field and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "field", "message"),
    [
        ({"budget": -1}, "budget", "Expected `budget` to be a non-negative int, got -1"),
        ({"budget": True}, "budget", "non-negative int, got True"),
        ({"workers": 0}, "workers", "Expected `workers` to be a positive int, got 0"),
        ({"stop_when_confident": 1.5}, "stop_when_confident", r"in \(0, 1\], got 1.5"),
        ({"stop_when_confident": "0.5"}, "stop_when_confident", r"in \(0, 1\], got '0.5'"),
        ({"stop_when_confident": True}, "stop_when_confident", r"in \(0, 1\], got True"),
        ({"stop_when_confident": [0.5]}, "stop_when_confident", r"in \(0, 1\], got \[0.5\]"),
        ({"must_beat": True}, "must_beat", "Expected `must_beat` to be a finite number, got True"),
        ({"must_beat": float("nan")}, "must_beat", "finite number, got nan"),
        ({"confidence": True}, "confidence", r"Expected `confidence` in \(0, 1\), got True"),
        ({"backend": "slurm"}, "backend", "Expected `backend` to be one of"),
        ({"backend_options": {"address": "auto"}}, "backend_options", "backend='thread'"),
        ({"tolerance": -0.1}, "tolerance", "Expected `tolerance` to be a finite number >= 0"),
        ({"tolerance": float("inf")}, "tolerance", "finite number >= 0 .* got inf"),
        ({"tolerance": True}, "tolerance", "finite number >= 0 .* got True"),
        ({"stop_rule": "frequentist"}, "stop_rule", "Expected `stop_rule` to be one of"),
        ({"stop_rule": "anytime"}, "return_bounds", "Expected `return_bounds` .* got None"),
        ({"return_bounds": (1.0, 0.0)}, "return_bounds", r"low < high .* got \(1.0, 0.0\)"),
        ({"return_bounds": (0.0, float("nan"))}, "return_bounds", "two finite numbers"),
        ({"return_bounds": "0,1"}, "return_bounds", "two finite numbers"),
    ],
)
def test_run_options_refuse_bad_values_naming_the_field(kwargs, field, message):
    with pytest.raises(SettingError, match=message) as info:
        RunOptions(**{"budget": 3, **kwargs})
    assert info.value.field == field


def test_defaults_are_the_dataclasses_and_the_entry_points_read_them():
    import inspect

    from torchrl_aops.workflow.run.front import select_checkpoints

    params = inspect.signature(select_checkpoints).parameters
    for name in ("gamma", "seed", "num_states", "max_steps"):
        assert params[name].default == getattr(RunSettings, name)
    for name in ("workers", "backend", "stop_when_confident", "progress", "tolerance",
                 "stop_rule", "return_bounds"):  # fmt: skip
        assert params[name].default == getattr(RunOptions, name)
    assert RunOptions.backend in BACKENDS


def test_split_overrides_takes_fields_of_either_type_and_old_names():
    settings, options = split_overrides(
        None, None, {"env": "e", "gamma": 0.5, "budget": 4, "fqe_kwargs": {"num_steps": 3}}
    )
    assert settings == RunSettings(env="e", gamma=0.5, fqe={"num_steps": 3})
    assert options == RunOptions(budget=4)
    s2, o2 = split_overrides(settings, options, {"workers": 2, "seed": 7})
    assert (s2.seed, s2.gamma, o2.workers, o2.budget) == (7, 0.5, 2, 4)
    with pytest.raises(TypeError, match=r"Unexpected run setting\(s\) \['gama'\]"):
        split_overrides(settings, options, {"gama": 0.9})
    with pytest.raises(TypeError, match="Expected `budget`"):
        split_overrides(settings, None, {})


def test_the_split_is_the_resume_rule():
    where = Path("/run/state.db")
    s = RunSettings(env="gymnasium:CartPole-v1", gamma=0.9, fqe={"hidden_sizes": (32, 32)})
    recorded = s.record("data-a")
    assert recorded["fqe_kwargs"] == {"hidden_sizes": [32, 32]}  # as JSON gives it back
    s.check_resume(recorded, "data-a", where)  # the same settings: fine
    s.check_resume({}, "data-b", where)  # nothing recorded yet: fine
    with pytest.raises(ValueError, match="Expected dataset content of the resumed run"):
        s.check_resume(recorded, "data-b", where)
    for change in ({"gamma": 0.8}, {"seed": 1}, {"num_states": 5}, {"max_steps": 10},
                   {"selector": {"noise": "homoscedastic"}},
                   {"env": "gymnasium:Acrobot-v1"}):  # fmt: skip
        other = RunSettings(**{**s.__dict__, **change})
        name = next(iter(change))
        with pytest.raises(ValueError, match="of the resumed run to be"):
            other.check_resume(recorded, "data-a", where)
        assert name  # each field that gives a return its meaning is checked
    # A factory is compared only when both runs named the env by a string.
    RunSettings(**{**s.__dict__, "env": lambda: None}).check_resume(recorded, "data-a", where)
    old = {k: v for k, v in recorded.items() if k != "fqe_kwargs"}
    with pytest.raises(ValueError, match="recorded without `fqe_kwargs`"):
        s.check_resume(old, "data-a", where)


def test_the_selector_settings_are_a_checked_selector_config():
    """`RunSettings.selector` is a SelectorConfig (a mapping becomes one at the door, checked
    by its fields); the store records its fields that are not their default, and a resumed
    run compares configs, not how they were written."""
    from torchrl_aops.selection.config import SelectorConfig

    where = Path("/run/state.db")
    s = RunSettings(env="e", selector={"noise": "homoscedastic", "sqrt_beta": 3})
    assert s.selector == SelectorConfig(noise="homoscedastic", sqrt_beta=3.0)
    assert RunSettings(env="e").selector == SelectorConfig()
    recorded = s.record("d")
    assert recorded["selector_kwargs"] == {"noise": "homoscedastic", "sqrt_beta": 3.0}
    RunSettings(
        env="e", selector=SelectorConfig(noise="homoscedastic", sqrt_beta=3.0)
    ).check_resume(recorded, "d", where)
    # A run recorded with a default written out (before the config was normalised) resumes.
    old = {**recorded, "selector_kwargs": {"noise": "homoscedastic", "sqrt_beta": 3, "seed": 0,
                                           "kernel": "matern12+52"}}  # fmt: skip
    s.check_resume(old, "d", where)
    with pytest.raises(ValueError, match="`selector_kwargs` of the resumed run"):
        RunSettings(env="e", selector={"noise": "homoscedastic"}).check_resume(recorded, "d", where)
    for bad, match in (({"noise": "loud"}, "noise"), ({"sqrt_bta": 1.0}, "sqrt_bta"),
                       (["noise"], "SelectorConfig or a mapping")):  # fmt: skip
        with pytest.raises(SettingError, match=match) as info:
            RunSettings(env="e", selector=bad)
        assert info.value.field == "selector"


def test_fqe_settings_are_checked_by_fqe_config_at_once():
    with pytest.raises(SettingError, match="Expected `fqe` settings that FQE takes") as info:
        RunSettings(env="e", fqe={"num_step": 3})
    assert info.value.field == "fqe"
    with pytest.raises(SettingError, match="num_steps"):
        RunSettings(env="e", fqe={"num_steps": 0})


def test_run_options_read_the_stopping_rule_by_their_deploy_rule():
    from torchrl_aops.selection.selector import ActivePolicySelector

    sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[0.0, 10.0], seed=0)
    for _ in range(3):
        sel.observe(0, 0.0)
        sel.observe(1, 10.0)
    assert RunOptions(budget=6).stop_reason(sel) is None  # no stopping rule: never stops
    assert RunOptions(budget=6, stop_when_confident=0.9).stop_reason(sel) == "confident"
    bar = RunOptions(budget=6, stop_when_confident=0.9, must_beat=1e6)
    assert bar.stop_reason(sel) == sel.stop_reason(0.9, must_beat=1e6) == "none_qualifies"
    # Six returns in [0, 10] certify nothing to the anytime rule: it needs many more.
    anytime = RunOptions(
        budget=6, stop_when_confident=0.9, stop_rule="anytime", return_bounds=(0.0, 10.0)
    )
    assert anytime.stop_reason(sel) is None
    claim = RunOptions(budget=6, stop_when_confident=0.9, tolerance=0.5).stop_claim(sel)
    assert claim["tolerance"] == 0.5 and claim["probability_good"] >= 0.9
    assert claim["stop_rule"] == "bayes" and claim["tolerance_rule"] == "given"
