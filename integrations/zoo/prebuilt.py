"""The main job's zoo, shipped prebuilt in the repository, so `make demo` does not train it.

`data/zoo/<name>/` of a checkout holds a built zoo's files as tensors and JSON only (the
policies' state dicts, read with `weights_only=True`; the offline dataset's `*.memmap`
storage and its JSON metadata; `true_values.json`; `zoo.json`), and `MANIFEST.json`
beside them: every file's SHA-256 and size, and the command that rebuilds it.
`prefetch.pkl`, the pickle `rb.dumps` writes beside a buffer, is not shipped (nothing
reads it).

:func:`install_prebuilt` copies a shipped zoo into an empty cache directory once every
file matches the manifest; :func:`~torchrl_aops.integrations.zoo.snapshots.get_zoo` calls
it before building, and then checks the zoo as any cached one (the seed, the build
settings and the simulator versions of docs/reproducibility.md: a zoo shipped under other
versions than the installed ones is rebuilt, saying why). An installed package (a wheel)
has no `data/`, and builds as before. :func:`ship` writes the shipped copy from a built
zoo: `python benchmarks/build_zoo.py --zoo cartpole_swingup --ship`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from torchrl_aops.errors import DataError

__all__ = ["MANIFEST", "PREBUILT_ROOT", "install_prebuilt", "prebuilt_dir", "ship", "verify"]

# A checkout's `data/zoo` (this file is `integrations/zoo/prebuilt.py`).
PREBUILT_ROOT = Path(__file__).resolve().parents[2] / "data" / "zoo"
MANIFEST = "MANIFEST.json"
_SHIPPED_SUFFIXES = (".pt", ".memmap", ".json")  # tensors and JSON only


def _sha256(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def prebuilt_dir(name: str, root: Path | None = None) -> Path | None:
    """The shipped copy of zoo `name`, or `None` where there is none (an installed wheel)."""
    path = (PREBUILT_ROOT if root is None else Path(root)) / name
    return path if (path / MANIFEST).is_file() else None


def verify(path: str | os.PathLike) -> list[str]:
    """What is wrong with the shipped zoo at `path` (a missing, changed or unlisted file);
    `[]` when every file matches its manifest."""
    path = Path(path)
    try:
        files = json.loads((path / MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        return [f"{MANIFEST} cannot be read ({err})"]
    problems = []
    for rel, entry in sorted(files.items()):
        f = path / rel
        if not f.is_file():
            problems.append(f"{rel}: missing")
        elif f.stat().st_size != entry.get("bytes") or _sha256(f) != entry.get("sha256"):
            problems.append(f"{rel}: its content is not the manifest's")
    listed = set(files) | {MANIFEST}
    extra = [str(f.relative_to(path)) for f in path.rglob("*") if f.is_file()]
    problems += [f"{rel}: not in the manifest" for rel in sorted(set(extra) - listed)]
    return problems


def install_prebuilt(
    name: str,
    dest: str | os.PathLike,
    *,
    root: Path | None = None,
    log: Callable[[str], None] | None = None,
) -> bool:
    """Copy the shipped zoo `name` into `dest` (absent or empty); whether it was copied.

    Nothing is copied (and `False` returned) when there is no shipped copy, `dest`
    holds anything, or a file does not match the manifest (said through `log`).
    """
    say = log or (lambda _msg: None)
    source = prebuilt_dir(name, root)
    dest = Path(dest)
    if source is None or (dest.exists() and any(dest.iterdir())):
        return False
    problems = verify(source)
    if problems:
        say(f"{name}: not using the prebuilt zoo in {source}: {'; '.join(problems[:3])}")
        return False
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=dest.parent))
    try:
        for rel in json.loads((source / MANIFEST).read_text())["files"]:
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source / rel, staging / rel)
        if dest.exists():
            dest.rmdir()  # empty, checked above
        staging.rename(dest)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    say(f"{name}: copied the prebuilt zoo shipped in {source} (every file's sha256 checked)")
    return True


def ship(name: str, built: str | os.PathLike, *, root: Path | None = None) -> Path:
    """Write the shipped copy of the built zoo at `built` (tensors and JSON only) and its
    manifest under `root` (default :data:`PREBUILT_ROOT`); returns its directory."""
    built = Path(built)
    if not (built / "zoo.json").is_file():
        raise DataError(f"Expected a built zoo at {str(built)!r} (its zoo.json), got none.")
    out = (PREBUILT_ROOT if root is None else Path(root)) / name
    if out.exists():
        shutil.rmtree(out)
    files = {}
    for f in sorted(built.rglob("*")):
        if f.is_file() and f.suffix in _SHIPPED_SUFFIXES:
            rel = str(f.relative_to(built))
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, out / rel)
            files[rel] = {"sha256": _sha256(f), "bytes": f.stat().st_size}
    manifest = {
        "zoo": name,
        "files": files,
        "rebuild": f"python benchmarks/build_zoo.py --zoo {name} --ship",
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return out
