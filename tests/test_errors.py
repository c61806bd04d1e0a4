"""The error tree: one base, the built-in types callers catch, the names each error carries."""

from __future__ import annotations

import inspect
import pickle

import pytest

from torchrl_aops import errors
from torchrl_aops.errors import (
    AopsError,
    ArgumentError,
    NotFoundError,
    SettingError,
    StateLockedError,
    UserFunctionError,
)

BUILTIN_OF = {
    "ArgumentError": ValueError,
    "ArgumentTypeError": TypeError,
    "NotFoundError": KeyError,
    "OutOfRangeError": IndexError,
    "DataError": ValueError,
    "MissingFileError": FileNotFoundError,
    "StateCorruptError": ValueError,
    "StateLockedError": RuntimeError,
    "StateMismatchError": ValueError,
    "ClosedError": ValueError,
    "OrderError": RuntimeError,
    "ConnectError": ConnectionError,
}


def _classes():
    return [
        c
        for _, c in inspect.getmembers(errors, inspect.isclass)
        if issubclass(c, Exception) and c.__module__ == errors.__name__
    ]


def test_every_error_of_the_module_is_in_the_tree_and_exported():
    names = {c.__name__ for c in _classes()}
    assert names == set(errors.__all__)
    assert all(issubclass(c, AopsError) for c in _classes())


@pytest.mark.parametrize(("name", "builtin"), sorted(BUILTIN_OF.items()))
def test_each_kind_is_still_the_builtin_callers_catch(name, builtin):
    assert issubclass(getattr(errors, name), builtin)


def test_an_error_names_its_argument_from_the_message_or_as_given():
    assert ArgumentError("Expected `budget` to be a positive int, got 0.").argument == "budget"
    assert ArgumentError("no name here").argument is None
    assert ArgumentError("Expected `x`", argument="--flag").argument == "--flag"
    assert SettingError("gamma", "Expected `gamma` in [0, 1]").field == "gamma"


def test_a_not_found_error_prints_without_the_quotes_keyerror_adds():
    assert str(NotFoundError("No observation 'x' in state.db")) == "No observation 'x' in state.db"


@pytest.mark.parametrize(
    "err",
    [
        ArgumentError("Expected `n` > 0", path="/tmp/x"),
        SettingError("seed", "Expected `seed` < 2**63"),
        StateLockedError("/tmp/state.db", 123, "select"),
        UserFunctionError("--dataset", "m:f", ValueError("boom")),
    ],
)
def test_errors_survive_pickling_as_ray_and_worker_processes_send_them(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err)
    assert str(back) == str(err)
    assert back.argument == err.argument


def test_the_old_import_places_still_work():
    from torchrl_aops import StateCorruptError
    from torchrl_aops.workflow.factories import UserFunctionError as Old
    from torchrl_aops.workflow.settings import SettingError as OldSetting
    from torchrl_aops.workflow.state.store import StateLockedError as OldLocked

    assert Old is UserFunctionError and OldSetting is SettingError
    assert OldLocked is StateLockedError and issubclass(StateCorruptError, AopsError)
