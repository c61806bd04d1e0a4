"""Tests for torchrl_aops.integrations.envs: TorchRL environments from short names."""

from __future__ import annotations

import pickle

import pytest
import torch
from torchrl_aops.integrations.envs import build_env, env_factory, make_env, parse_env_name


@pytest.mark.parametrize(
    ("name", "parsed"),
    [
        ("gymnasium:CartPole-v1", ("gymnasium", ("CartPole-v1",))),
        ("gym:Pendulum-v1", ("gymnasium", ("Pendulum-v1",))),
        (" Gym : Pendulum-v1 ", ("gymnasium", ("Pendulum-v1",))),  # spaces, case
        ("dm_control:cartpole/swingup", ("dm_control", ("cartpole", "swingup"))),
        ("dmc:cheetah/run", ("dm_control", ("cheetah", "run"))),
    ],
)
def test_parse_env_name(name, parsed):
    assert parse_env_name(name) == parsed


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("CartPole-v1", "Expected an env name like 'gymnasium:CartPole-v1'"),
        (3, "Expected an env name like"),
        ("gym:", "Expected a gymnasium env id after 'gym:'"),
        ("dm_control:cartpole", "Expected 'dm_control:<domain>/<task>'"),
        ("dmc:cartpole/", "Expected 'dm_control:<domain>/<task>'"),
        ("dmc:a/b/c", "Expected 'dm_control:<domain>/<task>'"),
        ("atari:Pong", r"Expected the env library to be one of \['gymnasium', 'gym', "),
    ],
)
def test_bad_env_names(name, message):
    with pytest.raises(ValueError, match=message):
        parse_env_name(name)


def test_env_factory_fails_early_and_is_picklable():
    with pytest.raises(ValueError, match="Expected the env library to be one of"):
        env_factory("atari:Pong")  # before any env is built
    factory = pickle.loads(pickle.dumps(env_factory("gymnasium:Pendulum-v1")))
    env = factory()
    assert env.action_spec.shape == (1,)
    env.close()


def test_gymnasium_env():
    env = build_env("gymnasium:CartPole-v1")
    env.set_seed(0)
    td = env.rollout(5)
    assert td["observation"].shape == (5, 4) and td["next", "reward"].shape == (5, 1)
    env.close()


def test_dm_control_observations_become_one_float32_vector():
    env = build_env("dm_control:cartpole/swingup")
    obs = env.observation_spec["observation"]
    assert obs.shape == (5,) and obs.dtype == torch.float32
    # the dm-control entries (position 3, velocity 2) are gone, concatenated
    assert set(env.observation_spec.keys()) == {"observation"}
    td = env.rollout(3)
    assert td["observation"].shape == (3, 5) and td["next", "reward"].shape == (3, 1)
    assert td["observation"].dtype == torch.float32
    env.close()


def test_kwargs_reach_the_torchrl_env():
    env = build_env("gymnasium:CartPole-v1", device="cpu")
    assert env.device == torch.device("cpu")
    env.close()


def test_make_env_is_the_deprecated_name_of_build_env():
    with pytest.warns(DeprecationWarning, match="`build_env`"):
        env = make_env("gymnasium:CartPole-v1")
    assert env.observation_spec["observation"].shape == (4,)
    env.close()
