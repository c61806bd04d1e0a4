"""The one atomic file writer: a temporary file in the same directory, fsync, rename, fsync.

A reader sees the old file or the new one, never a torn one, and after the
call returns the new file survives a power cut (the file and the directory
entry are both flushed). Every file the package writes into an output
directory (state, caches, snapshot, report) goes through here.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any

from ..errors import ArgumentError

__all__ = [
    "atomic_torch_save",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
]


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows: directories cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_output_file(
    path: str | os.PathLike, *, option: str = "path", overwrite: bool = False
) -> Path:
    """Check, before any work, that a file can be written at `path`; its absolute path.

    An output file is never overwritten unless asked: an existing file is
    refused without `overwrite`, a directory always, and so is a path whose
    parent cannot be made (a missing parent is made by the writer only
    under a writable directory).

    Args:
        path: where the file will be written.

    Keyword Args:
        option: how the caller names the path in messages (e.g. `"--record-mcap"`).
        overwrite: accept an existing file (it is replaced).

    Returns:
        `path`, expanded and absolute.

    Raises:
        ArgumentError: `path` is a directory, an existing file without
            `overwrite`, or under something that is not a writable directory (a
            `ValueError`).

    Examples:
        >>> import tempfile, pathlib
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = check_output_file(f"{d}/new/run.mcap", option="--record-mcap")
        ...     check_output_file(d, option="--record-mcap")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_aops.errors.ArgumentError: Expected --record-mcap to name a file, got ...
    """
    path = Path(path).expanduser().absolute()
    if path.is_dir():
        raise ArgumentError(
            f"Expected {option} to name a file, got the directory {str(path)!r}; name a file "
            f"inside it (e.g. {str(path / 'run.mcap')!r})."
        )
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise ArgumentError(
                f"Expected {option} to name a new file, got {str(path)!r}, which exists; "
                "choose another path, or pass --overwrite to replace it."
            )
        if not path.is_file():
            raise ArgumentError(f"Expected {option} {str(path)!r} to be a regular file to replace.")
    _writable_base(path.parent, option, "a path")
    return path


def _writable_base(path: Path, option: str, what: str) -> None:
    """The first existing directory at or above `path` must be a writable directory."""
    parent = path
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent  # the writer makes the missing directories below it
    if not parent.is_dir():
        raise ArgumentError(
            f"Cannot write {option} {str(path)!r}: {str(parent)!r} is not a directory; "
            f"choose {what} under a directory.",
            argument=option,
            path=path,
        )
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ArgumentError(
            f"Cannot write {option} {str(path)!r}: the directory {str(parent)!r} is not "
            f"writable; choose {what} under a writable directory.",
            argument=option,
            path=path,
        )


def check_output_dir(path: str | os.PathLike, *, option: str = "path") -> Path:
    """Check, before any work, that files can be written in the directory `path`.

    `path` may exist (a writable directory) or not (it is made under the first
    existing directory above it, which must be writable).

    Args:
        path: the output directory.

    Keyword Args:
        option: how the caller names the path in messages (e.g. `"--logger-dir"`).

    Returns:
        `path`, expanded and absolute.

    Raises:
        ArgumentError: `path` is a file, lies under a file, or under a directory that
            is not writable (a `ValueError`).

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / "f").write_text("x")
        >>> check_output_dir(d / "logs" / "a", option="--logger-dir") == d / "logs" / "a"
        True
        >>> check_output_dir(d / "f" / "logs", option="--logger-dir")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_aops.errors.ArgumentError: Cannot write --logger-dir '...': '...' is not a ...
    """
    path = Path(path).expanduser().absolute()
    if path.exists() and not path.is_dir():
        raise ArgumentError(
            f"Expected {option} to name a directory, got the file {str(path)!r}; name a "
            "directory (it is made if missing).",
            argument=option,
            path=path,
        )
    _writable_base(path, option, "a directory")
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically and durably (creating parent directories).

    Examples:
        >>> import tempfile, pathlib
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d) / "a" / "x.bin"
        ...     atomic_write_bytes(p, b"hello")
        ...     p.read_bytes(), sorted(q.name for q in p.parent.iterdir())
        (b'hello', ['x.bin'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600; give the file the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """`torch.save(obj)` into `path` atomically (see :func:`atomic_write_bytes`)."""
    import torch  # here, not at the top: writing the state's other files needs no torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())
