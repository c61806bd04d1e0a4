"""Joining a Ray cluster within a time limit, or a clear error naming `--address`.

`ray.init(address="HOST:PORT")` with nothing (or no Ray) behind the address
retries for minutes, logging the node's own IP instead of the address given.
:func:`connect` first tries a TCP connection to `HOST:PORT` (refused or
unreachable: an error at once), then runs `ray.init` in a daemon thread and
gives up after `timeout` seconds.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

from torchrl_aops.errors import ConnectError


def _ray() -> Any:
    """The `ray` module, or an ImportError saying how to install it."""
    try:
        import ray
    except ImportError as err:  # pragma: no cover - the extra is missing
        raise ImportError(
            "The Ray backend needs Ray; install it with `pip install torchrl_aops[ray]`."
        ) from err
    return ray


DEFAULT_CONNECT_TIMEOUT = 30.0  # seconds; a healthy head answers in well under one


class RayConnectError(ConnectError):
    """Ray could not be reached at the address given (`--address`) in time."""


def _error(address: str, timeout: float, why: str) -> RayConnectError:
    return RayConnectError(
        f"Could not connect to a Ray cluster at --address {address!r} within {timeout:g} s: "
        f"{why}. Check the address (`ray status` on the head prints it; 'auto' joins the "
        "cluster of `ray start --head` on this machine), or raise --connect-timeout."
    )


def _host_port(address: str) -> tuple[str, int] | None:
    """`(host, port)` of a plain `HOST:PORT` address, else `None` (`auto`, `ray://...`)."""
    if "://" in address or address.strip().lower() in ("auto", "local", ""):
        return None
    host, sep, port = address.strip().rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]") or "127.0.0.1", int(port)


def _probe(address: str, timeout: float) -> None:
    target = _host_port(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout):
            pass
    except OSError as err:
        why = "timed out" if isinstance(err, TimeoutError) else (err.strerror or str(err))
        raise _error(
            address, timeout, f"no TCP connection to {target[0]}:{target[1]} ({why})"
        ) from None


def connect(ray: Any, address: str | None, *, timeout: float, **init_kwargs: Any) -> None:
    """`ray.init(address=address, **init_kwargs)`, or a :class:`RayConnectError` after `timeout` s.

    `address=None` starts a local Ray (no limit: nothing to wait for).

    Raises:
        RayConnectError: nothing answered at `address`, Ray refused the
            connection, or `ray.init` did not return within `timeout` seconds.
    """
    if address is None:
        ray.init(**init_kwargs)
        return
    start = time.monotonic()
    _probe(address, timeout)
    outcome: dict[str, BaseException | None] = {}

    def init() -> None:
        try:
            ray.init(address=address, **init_kwargs)
            outcome["error"] = None
        except BaseException as err:  # handed to the caller's thread
            outcome["error"] = err

    thread = threading.Thread(target=init, name="ray-connect", daemon=True)
    thread.start()
    thread.join(max(0.0, timeout - (time.monotonic() - start)))
    if "error" not in outcome:
        raise _error(address, timeout, "`ray.init` did not return")
    err = outcome["error"]
    if err is not None:
        raise _error(
            address, timeout, f"{type(err).__name__}: {' '.join(str(err).split())[:300]}"
        ) from err
