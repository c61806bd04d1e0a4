"""TorchRL environments from short names: `"gymnasium:CartPole-v1"`, `"dmc:cartpole/swingup"`.

Needs the `envs` extra (`pip install torchrl_aops[envs]`); simulators are
imported only when an env is built.

- `"gymnasium:<id>"` (alias `"gym:<id>"`): `torchrl.envs.GymEnv(<id>)`.
- `"dm_control:<domain>/<task>"` (alias `"dmc:"`): `torchrl.envs.DMControlEnv`
  with its float64 observation entries concatenated into one float32
  `"observation"` (`CatTensors` + `DoubleToFloat`), as most policies expect.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any

from torchrl_aops.errors import ArgumentError

__all__ = ["build_env", "env_factory", "make_env", "parse_env_name"]

_GYM = ("gymnasium", "gym")
_DMC = ("dm_control", "dmc")


def parse_env_name(name: str) -> tuple[str, tuple[str, ...]]:
    """Split an env name into its library and its arguments.

    Args:
        name: `"gymnasium:<id>"`, `"gym:<id>"`, `"dm_control:<domain>/<task>"`
            or `"dmc:<domain>/<task>"`.

    Returns:
        `("gymnasium", (id,))` or `("dm_control", (domain, task))`.

    Raises:
        ValueError: the name does not follow one of these forms.

    Examples:
        >>> parse_env_name("gymnasium:CartPole-v1")
        ('gymnasium', ('CartPole-v1',))
        >>> parse_env_name("dmc:cartpole/swingup")
        ('dm_control', ('cartpole', 'swingup'))
    """
    if not isinstance(name, str) or ":" not in name:
        raise ArgumentError(
            "Expected an env name like 'gymnasium:CartPole-v1' or 'dm_control:cartpole/swingup', "
            f"got {name!r}."
        )
    lib, _, rest = name.partition(":")
    lib = lib.strip().lower()
    rest = rest.strip()
    if lib in _GYM:
        if not rest:
            raise ArgumentError(f"Expected a gymnasium env id after '{lib}:', got {name!r}.")
        return "gymnasium", (rest,)
    if lib in _DMC:
        parts = rest.split("/")
        if len(parts) != 2 or not all(parts):
            raise ArgumentError(
                "Expected 'dm_control:<domain>/<task>' (e.g. 'dm_control:cartpole/swingup'), "
                f"got {name!r}."
            )
        return "dm_control", (parts[0], parts[1])
    raise ArgumentError(
        f"Expected the env library to be one of {list(_GYM + _DMC)}, got {lib!r} in {name!r}."
    )


def build_env(name: str, **kwargs: Any):
    """Build the TorchRL env named by `name` (see :func:`parse_env_name`).

    Args:
        name: env name.
        **kwargs: forwarded to `GymEnv` / `DMControlEnv` (`device`, `from_pixels`, ...).

    Returns:
        A TorchRL `EnvBase`; dm-control envs are wrapped in a
        `TransformedEnv` with a single float32 `"observation"`.

    Examples:
        >>> env = build_env("gymnasium:CartPole-v1")
        >>> env.observation_spec["observation"].shape
        torch.Size([4])
    """
    lib, args = parse_env_name(name)
    if lib == "gymnasium":
        from torchrl.envs import GymEnv

        return GymEnv(args[0], **kwargs)
    from torchrl.envs import CatTensors, Compose, DMControlEnv, DoubleToFloat, TransformedEnv

    base = DMControlEnv(*args, **kwargs)
    keys = [k for k in base.observation_spec.keys() if k != "pixels"]
    if not keys:
        return base
    return TransformedEnv(
        base,
        Compose(
            CatTensors(in_keys=keys, out_key="observation", del_keys=True),
            DoubleToFloat(),
        ),
    )


def env_factory(name: str, **kwargs: Any) -> Callable[[], Any]:
    """A picklable zero-argument factory for :func:`build_env` (usable by process workers).

    Examples:
        >>> factory = env_factory("gymnasium:Pendulum-v1")
        >>> factory().action_spec.shape
        torch.Size([1])
    """
    parse_env_name(name)  # fail early on a bad name
    return functools.partial(build_env, name, **kwargs)


def make_env(name: str, **kwargs: Any):
    """Deprecated name of :func:`build_env` (goes in 0.3; `make_env` means a zero-argument
    env factory elsewhere in TorchRL code and in this package's examples)."""
    warnings.warn(
        "`torchrl_aops.integrations.envs.make_env` is now `build_env`.",
        DeprecationWarning,
        stacklevel=2,
    )
    return build_env(name, **kwargs)
