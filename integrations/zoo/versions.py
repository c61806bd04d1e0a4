"""The library versions a cached zoo was built with, and whether the installed ones match.

A zoo's dataset, trained candidates and true values come out of the simulator: the move to
mujoco 4.1.0 changed the main job's zoo (true values 0.73-19.45 became 0.73-10.72) with the
same seed and settings. So a cached zoo is reused only under the versions it was built with
(:data:`KEYED_LIBRARIES`: mujoco, dm-control, gymnasium, torch; exact version strings,
`2.13.0+cpu` included), which every builder records in its `zoo.json` under `"versions"`
(with torchrl and tensordict, for the record).

A zoo built before the versions were recorded (its `"versions"` lacks one of the four)
is taken as built with the lock's versions (`constraints.txt`, and the Makefile's `TORCH`
for torch): the versions its numbers were measured with. It is reused only if the installed
versions are the lock's and any version it did record agrees; it is then adopted: the
versions are written into its `zoo.json` (with a `versions_adopted` note), so the next check
is exact and a later change of the lock does not move it along. Without a lock (an installed
package, not a checkout) such a zoo is rebuilt. docs/reproducibility.md tells the rule.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

__all__ = [
    "KEYED_LIBRARIES",
    "LOCK_FILE",
    "RECORDED_LIBRARIES",
    "cache_is_current",
    "check_zoo_versions",
    "installed_versions",
    "locked_versions",
    "normalise",
    "read_lock",
]

# The libraries a zoo is keyed by (distribution names, as pip spells them).
KEYED_LIBRARIES: tuple[str, ...] = ("mujoco", "dm-control", "gymnasium", "torch")
# Recorded beside them, not keyed (the lock pins them; `constraints.txt`).
RECORDED_LIBRARIES: tuple[str, ...] = ("torchrl", "tensordict")

# The checkout's lock: constraints.txt (pip constraints) and the Makefile's torch pin.
ROOT = Path(__file__).resolve().parents[2]
LOCK_FILE = "constraints.txt"
_TORCH_PIN = re.compile(r"^TORCH\s*\??=\s*torch==(\S+)\s*$", re.M)


def normalise(name: str) -> str:
    """A distribution name as PEP 503 compares them.

    Examples:
        >>> normalise("dm_control"), normalise("Markdown.It_py")
        ('dm-control', 'markdown-it-py')
    """
    return re.sub(r"[-_.]+", "-", name).lower()


def installed_versions(
    names: tuple[str, ...] = (*KEYED_LIBRARIES, *RECORDED_LIBRARIES),
) -> dict[str, str | None]:
    """The installed version of each distribution (`None`: not installed), from its metadata.

    Examples:
        >>> installed_versions(("not-a-package-here",))
        {'not-a-package-here': None}
    """
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def read_lock(root: str | os.PathLike = ROOT) -> dict[str, str] | None:
    """`{package: version}` of the checkout's lock, or `None` without a lock file.

    `constraints.txt` (`name==version` lines, names normalised) gives all but torch, which
    the Makefile pins (`TORCH ?= torch==2.13.0`, the CPU build).
    """
    lock = Path(root) / LOCK_FILE
    if not lock.is_file():
        return None
    pins: dict[str, str] = {}
    for line in lock.read_text().splitlines():
        name, sep, pinned = line.split("#", 1)[0].strip().partition("==")
        if sep:
            pins[normalise(name)] = pinned.strip()
    makefile = Path(root) / "Makefile"
    if makefile.is_file() and (match := _TORCH_PIN.search(makefile.read_text())):
        pins.setdefault("torch", match.group(1))
    return pins


def locked_versions(root: str | os.PathLike = ROOT) -> dict[str, str] | None:
    """The lock's versions of :data:`KEYED_LIBRARIES` (those it names), or `None` without a
    lock file (see :func:`read_lock`)."""
    pins = read_lock(root)
    return None if pins is None else {n: pins[n] for n in KEYED_LIBRARIES if n in pins}


def _public(v: str | None) -> str | None:
    """A version without its local label (`2.13.0+cpu` -> `2.13.0`), as a lock pins it."""
    return None if v is None else v.split("+", 1)[0]


def _differences(built: Mapping[str, Any], now: Mapping[str, Any], names, *, public=False):
    same = _public if public else (lambda v: v)
    return [n for n in names if n in built and same(built[n]) != same(now.get(n))]


def _say(names, built: Mapping[str, Any], now: Mapping[str, Any]) -> str:
    return ", ".join(f"{n} {built.get(n)} (installed: {now.get(n)})" for n in names)


def check_zoo_versions(
    path: str | os.PathLike,
    meta: dict[str, Any],
    *,
    installed: Mapping[str, str | None] | None = None,
    lock_root: str | os.PathLike = ROOT,
) -> str | None:
    """`None` if the zoo at `path` (`meta`: its `zoo.json`) may be reused here, else why not.

    A zoo from before the versions were recorded is adopted when the rule of this module's
    docstring allows it: `meta["versions"]` and its `zoo.json` then get the versions.

    Args:
        path: the zoo directory.
        meta: its `zoo.json`, as loaded (updated in place on adoption).

    Keyword Args:
        installed: the installed versions (default: :func:`installed_versions`).
        lock_root: where the lock (`constraints.txt`, `Makefile`) is.

    Returns:
        `None`, or one sentence naming each library whose version differs.
    """
    now = dict(installed if installed is not None else installed_versions())
    built = dict(meta.get("versions") or {})
    if all(n in built for n in KEYED_LIBRARIES):
        changed = _differences(built, now, KEYED_LIBRARIES)
        if not changed:
            return None
        return f"it was built with {_say(changed, built, now)}"
    lock = locked_versions(lock_root)
    if lock is None or set(lock) != set(KEYED_LIBRARIES):
        return (
            "it was built before zoos recorded their simulator versions, and there is no "
            f"lock ({Path(lock_root) / LOCK_FILE}) naming {', '.join(KEYED_LIBRARIES)} to take "
            "them from"
        )
    off_lock = _differences(lock, now, KEYED_LIBRARIES, public=True)
    if off_lock:
        return (
            "it was built before zoos recorded their simulator versions, so it counts as built "
            f"with the lock's ({LOCK_FILE}): {_say(off_lock, lock, now)}"
        )
    recorded = _differences(built, now, KEYED_LIBRARIES)
    if recorded:
        return f"it was built with {_say(recorded, built, now)}"
    meta["versions"] = {**built, **{n: now.get(n) for n in KEYED_LIBRARIES}}
    meta["versions_adopted"] = (
        f"{datetime.now(UTC):%Y-%m-%d}: built before zoos recorded their simulator versions; "
        f"taken as the lock's ({LOCK_FILE}), which the installed versions matched"
    )
    target = Path(path) / "zoo.json"
    tmp = target.with_name(f".{target.name}.tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, target)
    return None


def cache_is_current(path: str | os.PathLike, meta: dict[str, Any], *, what: str, log=None) -> bool:
    """Whether the cached zoo at `path` was built with the installed versions
    (:func:`check_zoo_versions`); when not, says why it is rebuilt, through `log` (one line)
    when given, else as a `UserWarning`."""
    reason = check_zoo_versions(path, meta)
    if reason is None:
        return True
    message = f"{what}: not reusing the cached zoo at {path}: {reason}; rebuilding it"
    if log is not None:
        log(message)
    else:
        warnings.warn(message, UserWarning, stacklevel=3)
    return False
