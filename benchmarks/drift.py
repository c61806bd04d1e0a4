"""The newest releases against the lock: what moved, and the main job's digits under each.

`make drift` installs the newest releases that `pyproject.toml` allows (no lock) into
`.venv-drift`, then runs this with both interpreters:

    python benchmarks/drift.py --locked .venv/bin/python --newest .venv-drift/bin/python

It prints (1) each package of the newest install whose version is not the lock's
(`constraints.txt`, and the Makefile's `TORCH` for torch), and (2) the main job's digits, the
zoo's range of true values and each method's pick, true value and regret, from the locked
install and the newest side by side, marking what changed. By default the main job's
`--fast` run (its tiny zoo, built afresh by each install in a temporary folder: minutes);
`--full` runs the real one: the locked install reuses its cached zoo (`$TORCHRL_AOPS_CACHE`,
as `make demo`), the newest builds and keeps its own in `--newest-cache` (a zoo per set of
versions, over 30 minutes to build), so neither touches the other's cache.

It reports and does not judge: the exit status is 0 whatever moved, 1 only when a run failed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from torchrl_aops.integrations.zoo.versions import LOCK_FILE, normalise, read_lock

ROOT = Path(__file__).resolve().parents[1]
# Not in the lock by design (`pip freeze` leaves out the installers; the package is this one).
_UNLOCKED = frozenset({"pip", "setuptools", "wheel", "torchrl-aops"})
_VERSIONS = (
    "import json, importlib.metadata as m; "
    "print(json.dumps({d.metadata['Name']: d.version for d in m.distributions()}))"
)


def installed(python: str) -> dict[str, str]:
    """`{package: version}` of every distribution installed for `python`."""
    out = subprocess.run([python, "-c", _VERSIONS], capture_output=True, text=True, check=True)
    return {normalise(k): v for k, v in json.loads(out.stdout).items()}


def moved(lock: dict[str, str], newest: dict[str, str]) -> list[tuple[str, str, str]]:
    """`(package, lock's version, newest)` of each package of `newest` not at the lock's
    version ("-" where the lock names none); torchrl_aops itself and the installers (pip,
    setuptools, wheel) are left out. A local label (`+cpu`) does not count as a move.

    Examples:
        >>> moved({"mujoco": "4.2.0", "torch": "2.13.0"},
        ...       {"mujoco": "4.3.0", "torch": "2.13.0+cpu", "new-dep": "1.0", "pip": "26.3"})
        [('mujoco', '4.2.0', '4.3.0'), ('new-dep', '-', '1.0')]
    """
    rows = []
    for name in sorted(newest):
        if name in _UNLOCKED:
            continue
        pinned = lock.get(name)
        if pinned is None or pinned.split("+")[0] != newest[name].split("+")[0]:
            rows.append((name, pinned or "-", newest[name]))
    return rows


def digits(summary: dict) -> dict[str, str]:
    """The main job's digits, as it prints them, from its `main_job.json`; and the sums of
    every candidate's true value and FQE value to 6 digits, which move where 2 decimals
    would not (the `--fast` zoo's values are small).

    Examples:
        >>> s = {"candidates": [{"true_value": 0.734, "ope": 1.0}, {"true_value": 19.451,
        ...                                                         "ope": 12.5}],
        ...      "comparison": {"A-OPS": {"name": "seed0_frames002000", "true_value": 19.451,
        ...                               "regret": 0.0}}}
        >>> digits(s)["A-OPS regret"]
        '0.00'
        >>> digits(s)["true values"], digits(s)["sum of FQE values"]
        ('0.73..19.45', '13.5')
    """
    truth = [c["true_value"] for c in summary["candidates"]]
    fqe = [c["ope"] for c in summary["candidates"] if c.get("ope") is not None]
    out = {
        "candidates": str(len(truth)),
        "true values": f"{min(truth):.2f}..{max(truth):.2f}",
        "sum of true values": f"{sum(truth):.6g}",
        "sum of FQE values": f"{sum(fqe):.6g}",
    }
    for method, row in summary["comparison"].items():
        out[f"{method} pick"] = row["name"]
        out[f"{method} true value"] = f"{row['true_value']:.2f}"
        out[f"{method} regret"] = f"{row['regret']:.2f}"
    return out


def side_by_side(locked: dict[str, str], newest: dict[str, str]) -> str:
    """The digits of both installs in three columns, `changed` where they differ.

    Examples:
        >>> print(side_by_side({"A-OPS regret": "0.00"}, {"A-OPS regret": "1.20"}))
        digit         locked  newest
        A-OPS regret  0.00    1.20  changed
    """
    rows = [("digit", "locked", "newest", "")]
    for key in dict.fromkeys([*locked, *newest]):
        a, b = locked.get(key, "-"), newest.get(key, "-")
        rows.append((key, a, b, "" if a == b else "changed"))
    widths = [max(len(r[i]) for r in rows) + 2 for i in range(3)]
    return "\n".join(
        "".join(c.ljust(w) for c, w in zip(r[:3], widths, strict=True)).rstrip()
        + (f"  {r[3]}" if r[3] else "")
        for r in rows
    )


def run_main_job(python: str, out: Path, *, full: bool, cache: Path | None) -> dict:
    """The main job under `python` (its own zoo cache when `cache` is given): its summary."""
    args = [python, "-m", "torchrl_aops.integrations.main_job", "--out", str(out), "--no-progress"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    if cache is not None:
        env["TORCHRL_AOPS_CACHE"] = str(cache)
    if not full:  # the tiny zoo, never in a cache another run reads
        args += ["--fast", "--zoo-dir", str(out / "zoo")]
    print(f"==> {' '.join(args)}", flush=True)
    subprocess.run(args, env=env, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return json.loads((out / "main_job.json").read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--locked", default=str(ROOT / ".venv" / "bin" / "python"))
    p.add_argument("--newest", default=str(ROOT / ".venv-drift" / "bin" / "python"))
    p.add_argument("--full", action="store_true", help="the real main job (hours), not --fast")
    p.add_argument(
        "--newest-cache",
        type=Path,
        default=Path.home() / ".cache" / "torchrl_aops-drift",
        help="the newest install's zoo cache with --full (never the locked install's)",
    )
    args = p.parse_args(argv)
    lock = read_lock(ROOT)
    if lock is None:
        print(f"drift: no lock ({ROOT / LOCK_FILE}) to compare with", file=sys.stderr)
        return 1
    try:
        rows = moved(lock, installed(args.newest))
        off = [r for r in moved(lock, installed(args.locked)) if r[1] != "-"]
    except (OSError, subprocess.CalledProcessError) as err:
        print(f"drift: could not read the installs' versions: {err}", file=sys.stderr)
        return 1
    print(f"packages of the newest install not at the lock's version ({len(rows)}):")
    width = max((len(r[0]) for r in rows), default=0) + 2
    for name, pinned, newest in rows:
        print(f"  {name.ljust(width)}{pinned} -> {newest}")
    if off:
        print(f"(the locked install is off its lock for {', '.join(r[0] for r in off)})")
    with tempfile.TemporaryDirectory(prefix="aops_drift_") as tmp:
        try:
            locked = run_main_job(args.locked, Path(tmp) / "locked", full=args.full, cache=None)
            cache = args.newest_cache if args.full else None
            newest = run_main_job(args.newest, Path(tmp) / "newest", full=args.full, cache=cache)
        except subprocess.CalledProcessError as err:
            print(f"drift: {' '.join(err.cmd)} exited {err.returncode}", file=sys.stderr)
            return 1
    print(f"\nthe main job's digits ({'full' if args.full else '--fast'}):")
    print(side_by_side(digits(locked), digits(newest)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
