"""The single owner of a state: an exclusive `fcntl.flock` on `<file>.lock`.

The store holds the lock for its whole life; a second process gets a
:class:`~torchrl_aops.errors.StateLockedError` naming the file and the PID holding it.
The kernel drops the lock when the holder dies, even by `SIGKILL`. `fcntl` is imported
when a store opens, so `import torchrl_aops` works on every platform.
"""

from __future__ import annotations

import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

from ...errors import StateLockedError, UnsupportedPlatformError
from ._codec import utc_now


def _fcntl() -> Any:
    """`fcntl`, imported when a store opens (so `import torchrl_aops` works everywhere)."""
    try:
        import fcntl
    except ImportError:
        raise UnsupportedPlatformError(
            "SelectionStore locks its state file with fcntl.flock, which this platform "
            f"({sys.platform}) lacks; run the selection under Linux or macOS (on Windows: WSL). "
            "The selector itself (torchrl_aops.ActivePolicySelector) works without it."
        ) from None
    return fcntl


def flock(lock_path: Path, target: Path) -> int:
    """Take the exclusive lock of `target` on `lock_path`; its file descriptor."""
    fcntl = _fcntl()
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            text = os.pread(fd, 4096, 0).decode(errors="replace")
        finally:
            os.close(fd)
        pid, holder = None, ""
        try:
            info = json.loads(text)
            pid, holder = int(info["pid"]), str(info.get("host", ""))
        except (ValueError, KeyError, TypeError):
            pass
        raise StateLockedError(target, pid, holder) from None
    os.ftruncate(fd, 0)
    os.pwrite(
        fd,
        json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": utc_now()}).encode(),
        0,
    )
    os.fsync(fd)
    return fd


def unlock(fd: int) -> None:
    fcntl = _fcntl()
    try:
        os.ftruncate(fd, 0)
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
