"""The errors torchrl-aops raises on purpose: one tree, rooted at :class:`AopsError`.

Each error is something a user can act on: a refused argument or flag, bad offline
data or an unsafe file, a selection state that is locked, damaged or saved with other
settings, a user's own function that failed. Each names what it refers to
(`argument`, `path`) and subclasses the built-in type the API raised there before the
tree existed, so `except ValueError` in a caller's code still catches a refused value.

The command line maps the tree to exit code 2 (one line on stderr) and anything else
to exit code 3, "a bug": a bare `ValueError` or `KeyError` is never taken for the
user's mistake. The tree imports nothing of the package, so every wing may raise it.

    AopsError
    ├── ArgumentError (ValueError)          a refused value of an argument or flag
    │   ├── SettingError                    a run setting (`field`), mapped to its flag
    │   └── ModelMismatchError              a trained model of other settings or shapes
    ├── ArgumentTypeError (TypeError)       an argument of the wrong type
    ├── NotFoundError (KeyError)            an unknown id, slot or key
    ├── OutOfRangeError (IndexError)        an index outside the candidates
    ├── DataError (ValueError)              offline data or a file's contents
    │   ├── TooLittleDataError              fewer transitions than an estimator needs
    │   ├── UnsafeFileError                 reading it would run code, or leave the root
    │   └── TruncatedFileError              shorter than its metadata says
    ├── MissingFileError (FileNotFoundError) an input file or directory that is not there
    ├── StateError                          the selection state (`path`)
    │   ├── StateCorruptError (ValueError)  not a readable selection state
    │   ├── StateLockedError (RuntimeError) another process holds it
    │   └── StateMismatchError (ValueError) saved with other settings
    ├── ClosedError (ValueError)            a runner or store used after `close()`
    ├── OrderError (RuntimeError)           a method called before the one it needs
    ├── EnvironmentFailedError (RuntimeError) episodes that keep failing on workers
    ├── ConnectError (ConnectionError)      a cluster that does not answer
    ├── UnsupportedPlatformError (RuntimeError) a platform without what is needed
    └── UserFunctionError                   a user's `module:function` raised
"""

from __future__ import annotations

import re
from typing import Any

__all__ = [
    "AopsError",
    "ArgumentError",
    "ArgumentTypeError",
    "ClosedError",
    "ConnectError",
    "DataError",
    "EnvironmentFailedError",
    "MissingFileError",
    "ModelMismatchError",
    "NotFoundError",
    "OrderError",
    "OutOfRangeError",
    "SettingError",
    "StateCorruptError",
    "StateError",
    "StateLockedError",
    "StateMismatchError",
    "TooLittleDataError",
    "TruncatedFileError",
    "UnsafeFileError",
    "UnsupportedPlatformError",
    "UserFunctionError",
]

_NAMED = re.compile(r"`([A-Za-z_][\w.\[\]'\"-]*)`")


def _first_name(message: str) -> str | None:
    """The first `name` quoted in backticks in a message ("Expected `budget` ..." -> budget)."""
    match = _NAMED.search(message)
    return match.group(1) if match else None


class AopsError(Exception):
    """Base of the errors torchrl-aops raises on purpose (the CLI's exit code 2).

    Attributes:
        argument: the argument, flag or field the error is about, or `None`. Given, or
            else the first name in backticks in the message.
        path: the file or directory the error is about, or `None`.
    """

    def __init__(self, message: str = "", *, argument: str | None = None, path: Any = None):
        super().__init__(message)
        self.argument = argument if argument is not None else _first_name(str(message))
        self.path = path

    def __str__(self) -> str:  # KeyError quotes its message; none of ours is quoted
        return str(self.args[0]) if self.args else ""


class ArgumentError(AopsError, ValueError):
    """A refused value of an argument (Python) or a flag (CLI)."""


class SettingError(ArgumentError):
    """A refused run setting; `field` names it (the CLI maps it to its flag)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message, argument=field)
        self.field = field

    def __reduce__(self):  # picklable (Ray, worker processes) despite the two arguments
        return type(self), (self.field, str(self))


class ModelMismatchError(ArgumentError):
    """A trained model (an ensemble, a critic) given for other settings or data shapes."""


class ArgumentTypeError(AopsError, TypeError):
    """An argument of the wrong type."""


class NotFoundError(AopsError, KeyError):
    """An unknown id, slot, observation or data key (a `KeyError`, printed unquoted)."""


class OutOfRangeError(AopsError, IndexError):
    """An index outside the candidates."""


class DataError(AopsError, ValueError):
    """Offline data, a dataset or a file whose contents cannot be used."""


class TooLittleDataError(DataError):
    """Fewer transitions than an estimator needs; the message says how many of each."""


class UnsafeFileError(DataError):
    """A file that is not read: it would run code (a pickle) or it leads outside the root."""


class TruncatedFileError(DataError):
    """A file shorter than its metadata says (cut off or overwritten); it is not read."""


class MissingFileError(AopsError, FileNotFoundError):
    """An input file or directory that is not there."""


class StateError(AopsError):
    """The selection state (`path`) cannot be used as it is."""


class StateCorruptError(StateError, ValueError):
    """The state file exists but is not a readable selection state."""


class StateLockedError(StateError, RuntimeError):
    """Another process holds the state file.

    Attributes:
        path: the state file.
        pid: PID recorded by the holder, or `None` if none was recorded.
    """

    def __init__(self, path: Any, pid: int | None, holder: str = "") -> None:
        who = (
            f"process {pid}" + (f" ({holder})" if holder else "")
            if pid is not None
            else "another process"
        )
        super().__init__(
            f"Selection state {path} is locked by {who}. Stop that run, or use another state "
            "file; two runs on one state would record the same episodes twice.",
            path=path,
        )
        self.pid, self.holder = pid, holder

    def __reduce__(self):
        return type(self), (self.path, self.pid, self.holder)


class StateMismatchError(StateError, ValueError):
    """A state saved with other settings than the ones given (resume, `load_state_dict`)."""


class ClosedError(AopsError, ValueError):
    """A runner, store or recorder used after it was closed."""


class OrderError(AopsError, RuntimeError):
    """A method called before the one it needs (`online()` before `offline()`)."""


class EnvironmentFailedError(AopsError, RuntimeError):
    """Episodes that keep failing (the environment or the workers), after every retry."""


class ConnectError(AopsError, ConnectionError):
    """A cluster (Ray) that does not answer at the address given, in time."""


class UnsupportedPlatformError(AopsError, RuntimeError):
    """The platform lacks what is needed (file locks)."""


class UserFunctionError(AopsError):
    """A user's `module:function` (dataset, policy factory, env factory) raised an error.

    Its message names the option, the function and the error it raised; the CLI
    reports it as a usage or data error (exit code 2), not as a bug of torchrl-aops.
    The original error is its `__cause__` (and `error`).

    Attributes:
        option: the CLI option that named the function (`"--dataset"`).
        spec: the `"module:function"` string.
        error: the exception the function raised.
    """

    def __init__(self, option: str, spec: str, error: BaseException) -> None:
        what = " ".join(str(error).split())[:500]
        super().__init__(
            f"{option} {spec!r} raised {type(error).__name__}: {what}. The error comes from "
            f"that function, not from torchrl-aops: fix it, or call it alone to debug it "
            "(`torchrl-aops --debug ...` prints its traceback).",
            argument=option,
        )
        self.option, self.spec, self.error = option, spec, error

    def __reduce__(self):
        return type(self), (self.option, self.spec, self.error)
