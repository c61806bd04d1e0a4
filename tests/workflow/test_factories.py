"""Tests for torchrl_aops.workflow.factories: the one resolver of factory and env names."""

from __future__ import annotations

import pickle
import sys
import textwrap
from importlib.metadata import EntryPoint

import pytest
import torch
from torch import nn

from torchrl_aops.workflow import factories
from torchrl_aops.workflow.factories import (
    ENV_ENTRY_POINT_GROUP,
    env_schemes,
    resolve_env,
    resolve_factory,
)

MODULE = "aops_test_factories_mod"


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A user's module on PYTHONPATH with a policy factory, an env factory and a constant."""
    path = tmp_path / f"{MODULE}.py"
    path.write_text(
        textwrap.dedent(
            """
            from torch import nn
            from torchrl.envs import GymEnv

            def make_policy():
                return nn.Linear(4, 2)

            class Builders:
                small = staticmethod(make_policy)

            def make_env():
                return GymEnv("CartPole-v1")

            def env_factory(name):
                # an entry point of a third-party scheme: name -> zero-argument factory
                task = name.partition(":")[2]
                return lambda: ("toy env", task)

            NOT_CALLABLE = 3
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield path
    for name in [m for m in sys.modules if m == MODULE or m.startswith("_torchrl_aops_factory_")]:
        del sys.modules[name]


def test_resolve_factory_names(user_module):
    assert resolve_factory("collections:OrderedDict").__name__ == "OrderedDict"
    assert isinstance(resolve_factory(f"{MODULE}:make_policy")(), nn.Linear)
    assert isinstance(resolve_factory(f"{MODULE}:Builders.small")(), nn.Linear)  # dotted attr
    from_file = resolve_factory(f"{user_module}:make_policy")  # a path to a .py file
    assert isinstance(from_file(), nn.Linear) and from_file.__module__.startswith("_torchrl_aops")


@pytest.mark.parametrize("spec", ["no_colon", ":make", "module:", "a:b:c", 3, None])
def test_resolve_factory_malformed(spec):
    with pytest.raises(ValueError, match=r"Expected `factory` as 'module:function' .*got"):
        resolve_factory(spec)


def test_resolve_factory_missing_parts_name_what_is_wrong(user_module, tmp_path):
    with pytest.raises(
        ValueError, match="Could not import module 'no_such_module_xyz'.*PYTHONPATH"
    ):
        resolve_factory("no_such_module_xyz:make")
    with pytest.raises(ValueError, match=f"Module '{MODULE}' has no attribute 'Builders.big'"):
        resolve_factory(f"{MODULE}:Builders.big")
    with pytest.raises(TypeError, match=f"Expected `factory` '{MODULE}:NOT_CALLABLE' to name a"):
        resolve_factory(f"{MODULE}:NOT_CALLABLE")
    with pytest.raises(ValueError, match="module file .*nope.py' to exist; no such file"):
        resolve_factory(f"{tmp_path}/nope.py:make")


def test_env_schemes_are_the_registered_entry_points():
    schemes = env_schemes()
    assert ENV_ENTRY_POINT_GROUP == "torchrl_aops.envs"
    assert {"gymnasium", "gym", "dm_control", "dmc"} <= set(schemes)
    assert all(ep.group == ENV_ENTRY_POINT_GROUP for ep in schemes.values())
    assert schemes["dmc"].value == "torchrl_aops.integrations.envs:env_factory"


@pytest.mark.parametrize(
    ("name", "obs_shape"),
    [
        ("gymnasium:CartPole-v1", (4,)),
        ("GYM:CartPole-v1", (4,)),  # schemes are case-insensitive
        ("dmc:cartpole/swingup", (5,)),
    ],
)
def test_resolve_env_registered_names(name, obs_shape):
    factory = resolve_env(name)
    # picklable, so process workers can build their own env
    env = pickle.loads(pickle.dumps(factory))()
    try:
        assert env.observation_spec["observation"].shape == obs_shape
        td = env.reset()
        assert td["observation"].dtype == torch.float32
    finally:
        env.close()


def test_resolve_env_callables_and_module_functions(user_module):
    def make():
        return "mine"

    assert resolve_env(make) is make  # a callable is returned as is
    env = resolve_env(f"{MODULE}:make_env")()
    assert env.action_spec.shape == (2,)
    env.close()


def test_resolve_env_bad_names():
    with pytest.raises(
        ValueError, match=r"Expected `env` to be an env name \(schemes: .*'dmc:\.\.\.'"
    ):
        resolve_env("atari:Pong")
    with pytest.raises(ValueError, match="got 'CartPole-v1'"):
        resolve_env("CartPole-v1")
    with pytest.raises(
        TypeError, match="Expected `env` to be a name, 'module:function' or callable, got int"
    ):
        resolve_env(3)
    # a registered scheme with a bad remainder fails there, with that scheme's message
    with pytest.raises(ValueError, match="Expected 'dm_control:<domain>/<task>'"):
        resolve_env("dm_control:cartpole")


def test_a_third_party_scheme_is_found_by_its_entry_point(user_module, monkeypatch):
    toy = EntryPoint(name="Toy", value=f"{MODULE}:env_factory", group=ENV_ENTRY_POINT_GROUP)
    real = factories.entry_points

    def with_toy(*, group):
        return [*real(group=group), toy]

    monkeypatch.setattr(factories, "entry_points", with_toy)
    assert "toy" in env_schemes()
    assert resolve_env("toy:lander")() == ("toy env", "lander")
    assert "'toy:...'" in str(pytest.raises(ValueError, resolve_env, "nope:x").value)
