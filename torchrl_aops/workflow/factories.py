"""Callables named by strings, as a command line gives them: factories and environments.

The one place where `"module:function"` strings and env names
(`"gymnasium:CartPole-v1"`, `"dm_control:cartpole/swingup"`) become
callables. Env names are schemes registered under the entry-point group
`torchrl_aops.envs` (this package registers `gymnasium`, `gym`, `dm_control`
and `dmc` from `torchrl_aops.integrations.envs`); a third-party package adds
its own simulator the same way, without code here::

    [project.entry-points."torchrl_aops.envs"]
    isaac = "my_pkg.envs:env_factory"   # env_factory("isaac:<task>") -> () -> EnvBase
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ArgumentError, ArgumentTypeError, UserFunctionError

if TYPE_CHECKING:  # torch only for the annotation: `torchrl-aops --help` does not import it
    from torch import nn

__all__ = [
    "ENV_ENTRY_POINT_GROUP",
    "UserFunction",
    "UserFunctionError",
    "env_schemes",
    "resolve_env",
    "resolve_factory",
    "user_function",
]

ENV_ENTRY_POINT_GROUP = "torchrl_aops.envs"


class UserFunction:
    """A user's function named by a `"module:function"` string, blamed for its own errors.

    Calling it calls the function; any `Exception` it raises comes out as a
    :class:`UserFunctionError` naming `option` and `spec`.

    Args:
        spec: the `"module:function"` string (see :func:`resolve_factory`).
        option: the CLI option that gave it (e.g. `"--dataset"`).

    Examples:
        >>> f = UserFunction("math:sqrt", option="--env")
        >>> f(4.0)
        2.0
        >>> f(-1.0)
        Traceback (most recent call last):
        ...
        torchrl_aops.errors.UserFunctionError: --env 'math:sqrt' raised \
ValueError: math domain error. The error comes from that function, not from torchrl-aops: \
fix it, or call it alone to debug it (`torchrl-aops --debug ...` prints its traceback).
    """

    def __init__(self, spec: str, *, option: str) -> None:
        self.spec, self.option = spec, option
        self.function = resolve_factory(spec)
        self.__name__ = spec

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return self.function(*args, **kwargs)
        except Exception as err:
            raise UserFunctionError(self.option, self.spec, err) from err

    def __reduce__(self):  # a worker process resolves the string again
        return (_user_function, (self.spec, self.option))

    def __repr__(self) -> str:
        return f"UserFunction({self.spec!r}, option={self.option!r})"


def _user_function(spec: str, option: str) -> UserFunction:
    return UserFunction(spec, option=option)


def user_function(spec: str, *, option: str) -> UserFunction:
    """The callable named by `spec`, whose errors are reported as the user's (see
    :class:`UserFunction`)."""
    return UserFunction(spec, option=option)


def resolve_factory(spec: str) -> Callable[[], nn.Module]:
    """Resolve a `"module:function"` string (as given on a CLI) to a callable.

    Args:
        spec: `"package.module:attr"` or `"path/to/file.py:attr"`; `attr` may
            be dotted (`"module:Class.builder"`).

    Returns:
        The callable named by `spec`.

    Raises:
        ValueError: `spec` is malformed, or the module or attribute is missing.
        TypeError: the attribute is not callable.

    Examples:
        >>> resolve_factory("collections:OrderedDict")
        <class 'collections.OrderedDict'>
    """
    if (
        not isinstance(spec, str)
        or spec.count(":") != 1
        or spec.startswith(":")
        or spec.endswith(":")
    ):
        raise ArgumentError(
            "Expected `factory` as 'module:function' (e.g. 'my_pkg.policies:make_policy'), got "
            f"{spec!r}."
        )
    module_name, attr_path = spec.split(":")
    if module_name.endswith(".py"):
        file = Path(module_name)
        if not file.is_file():
            raise ArgumentError(
                f"Expected `factory` module file {module_name!r} to exist; no such file."
            )
        mod_name = f"_torchrl_aops_factory_{file.stem}"
        loader_spec = importlib.util.spec_from_file_location(mod_name, file)
        module = importlib.util.module_from_spec(loader_spec)  # type: ignore[arg-type]
        sys.modules[mod_name] = module
        loader_spec.loader.exec_module(module)  # type: ignore[union-attr]
    else:
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            raise ArgumentError(
                f"Could not import module {module_name!r} of `factory` {spec!r}: {err}. "
                "Check the name and that it is on PYTHONPATH."
            ) from err
    obj: Any = module
    for part in attr_path.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as err:
            raise ArgumentError(
                f"Module {module_name!r} has no attribute {attr_path!r} (from `factory` {spec!r})."
            ) from err
    if not callable(obj):
        raise ArgumentTypeError(
            f"Expected `factory` {spec!r} to name a callable, got {type(obj).__name__}."
        )
    return obj


def env_schemes() -> dict[str, Any]:
    """The registered env-name schemes (`{"gymnasium": <entry point>, ...}`), lower-cased."""
    return {ep.name.lower(): ep for ep in entry_points(group=ENV_ENTRY_POINT_GROUP)}


def resolve_env(env: str | Callable[[], Any]) -> Callable[[], Any]:
    """A zero-argument env factory from an env name, a `"module:function"` string or a callable.

    Args:
        env: a registered env name (`"gymnasium:CartPole-v1"`,
            `"dm_control:cartpole/swingup"`; see :func:`env_schemes`), a
            `"module:function"` factory, or a zero-argument callable (returned as is).

    Returns:
        A zero-argument callable building the env; for registered names it is
        picklable, so process workers can use it.

    Raises:
        ValueError: a malformed name, or a factory that cannot be imported.
        TypeError: `env` is neither a string nor a callable.

    Examples:
        >>> factory = resolve_env("gymnasium:CartPole-v1")
        >>> factory().action_spec.shape
        torch.Size([2])
    """
    if callable(env):
        return env
    if not isinstance(env, str):
        raise ArgumentTypeError(
            f"Expected `env` to be a name, 'module:function' or callable, got {type(env).__name__}."
        )
    scheme = env.partition(":")[0].strip().lower()
    schemes = env_schemes()
    if scheme in schemes:
        return schemes[scheme].load()(env)
    try:
        return user_function(env, option="--env")
    except (ValueError, TypeError) as err:
        names = ", ".join(f"'{s}:...'" for s in sorted(schemes)) or "none registered"
        raise ArgumentError(
            f"Expected `env` to be an env name (schemes: {names}) or a 'module:function' "
            f"factory, got {env!r}: {err}"
        ) from err
