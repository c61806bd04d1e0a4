"""Start-up of the command line: each command timed as a whole process, every repeat and the max.

`torchrl-aops --version` and `--help`, then the operator's verbs on a real run directory:
`select --budget 0` prepares it (`--candidates` tiny CartPole checkpoints, a replay buffer
dumped by `rb.dumps`, FQE, fingerprints), `--observations` returns are recorded with
`suggest` and `observe`, and then each repeat times, in an operator's order,

    suggest OUT --json  ->  observe OUT CANDIDATE RETURN --seed SEED  ->  status OUT

and, after the repeats, `release OUT SEED` of slots reserved for it and `retract OUT ID` of
returns recorded by the repeats. Every command is a fresh process of the console script
(`torchrl-aops`, else `python -m torchrl_aops.workflow.cli`) with one BLAS/OpenMP thread;
the wall time from start to exit is what an operator waits. For scale, the same is timed for
`python -c pass`, `import torch`, importing the selector (torch, GPyTorch, SciPy) and
importing and building one (its first GPyTorch kernel makes torch import sympy): the floor of
`suggest` and `status`, which read the GP posterior.

Prints a markdown table: every repeat, the max and the median, and the limit of issue 35
(0.5 s for `--help` and `--version`, 1 s for the operator verbs).

    python benchmarks/cli_startup.py                         # this checkout
    python benchmarks/cli_startup.py --source /path/to/other  # another checkout's package
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Issue 35: what "answers at once" means, in seconds, per command.
LIMITS = {
    "--version": 0.5,
    "--help": 0.5,
    "suggest": 1.0,
    "observe": 1.0,
    "status": 1.0,
    "retract": 1.0,
    "release": 1.0,
}
# Rows timed for scale (no limit): what any command that needs them pays at least. The first
# GPyTorch kernel (and torch's InverseGamma) calls `torch.broadcast_shapes`, which imports
# sympy in torch 2.13: building a selector costs that on top of importing it.
FLOORS = {
    "python -c pass": "pass",
    "import torch": "import torch",
    "import the selector": "import torchrl_aops.selection.selector",
    "import and build a selector": (
        "import torch; from torchrl_aops.selection.selector import ActivePolicySelector; "
        "ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0])"
    ),
}


class Timer:
    """Runs commands as fresh processes of `source`'s package (first on the path, and the
    working directory) with one BLAS/OpenMP thread, and times each from start to exit."""

    def __init__(self, source: Path) -> None:
        self.source = source
        path = os.pathsep.join(p for p in (str(source), os.environ.get("PYTHONPATH", "")) if p)
        self.env = {
            **os.environ,
            "OMP_NUM_THREADS": "1",
            "OPENBLAS_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "PYTHONPATH": path,
        }

    def run(self, argv: list[str]) -> tuple[float, str]:
        """Wall seconds of one process from start to exit, and its stdout (it must exit 0)."""
        t0 = time.perf_counter()
        out = subprocess.run(
            argv, env=self.env, cwd=self.source, capture_output=True, text=True, timeout=600
        )
        seconds = time.perf_counter() - t0
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} exited {out.returncode}: {out.stderr[-2000:]}")
        return seconds, out.stdout

    def cli(self, *args: str) -> tuple[float, str]:
        """`torchrl-aops ARGS...`, timed."""
        return self.run([*cli_command(), *args])


def cli_command() -> list[str]:
    """The console script beside this interpreter, else the module."""
    script = Path(sys.executable).with_name("torchrl-aops")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-m", "torchrl_aops.workflow.cli"]


def prepare(root: Path, candidates: int, observations: int, timer: Timer) -> Path:
    """A run directory as an operator has it: `select --budget 0`, then a few returns."""
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # torchrl's INFO lines, here
    sys.path.insert(0, str(ROOT / "tests"))
    from aops_helpers import write_checkpoints, write_dataset

    write_checkpoints(root / "ckpt", num=candidates)
    write_dataset(root / "data", frames=400)
    out = root / "run"
    select = [
        *("select", str(root / "ckpt")),
        *("--policy-factory", str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"),
        *("--env", "gymnasium:CartPole-v1", "--dataset", str(root / "data")),
        *("--budget", "0", "--out", str(out), "--gamma", "0.9", "--num-states", "50"),
        *("--max-steps", "25", "--no-progress"),
        *("--fqe-option", "num_steps=150", "--fqe-option", "min_steps=50"),
        *("--fqe-option", "hidden_sizes=[16]", "--fqe-option", "num_bootstrap=2"),
    ]
    timer.cli(*select)
    for _ in range(observations):
        suggest_and_observe(out, timer)
    return out


def episode_return(candidate: str, seed: int) -> float:
    """A made-up return that differs by candidate (the selector has something to learn)."""
    return float(sum(map(ord, candidate)) % 17) + (seed % 7) / 7.0


def suggest_and_observe(out: Path, timer: Timer) -> tuple[dict[str, float], dict]:
    """One operator round, each command timed: `suggest`, `observe` its slot, `status`."""
    times: dict[str, float] = {}
    times["suggest"], stdout = timer.cli("suggest", str(out), "--json")
    slot = json.loads(stdout.splitlines()[0])
    value = episode_return(slot["candidate"], slot["seed"])
    observe = ["observe", str(out), slot["candidate"], f"{value}", "--seed", str(slot["seed"])]
    times["observe"], _ = timer.cli(*observe)
    times["status"], _ = timer.cli("status", str(out))
    return times, slot


def measure(out: Path, repeats: int, timer: Timer) -> dict[str, list[float]]:
    """Every command's wall times, `repeats` each, in an operator's order."""
    times: dict[str, list[float]] = {name: [] for name in (*FLOORS, *LIMITS)}
    for _ in range(repeats):
        for name, code in FLOORS.items():
            times[name].append(timer.run([sys.executable, "-c", code])[0])
        for flag in ("--version", "--help"):
            times[flag].append(timer.cli(flag)[0])
    observed = []
    for _ in range(repeats):
        round_times, slot = suggest_and_observe(out, timer)
        for name, seconds in round_times.items():
            times[name].append(seconds)
        observed.append(slot)
    _, stdout = timer.cli("suggest", str(out), "--n", str(repeats), "--json")
    for line in stdout.splitlines():
        times["release"].append(timer.cli("release", str(out), str(json.loads(line)["seed"]))[0])
    for slot in observed:
        retract = ["retract", str(out), slot["observation_id"], "--reason", "benchmark"]
        times["retract"].append(timer.cli(*retract)[0])
    return times


def table(times: dict[str, list[float]]) -> str:
    """The markdown table: every repeat, the max, the median and the limit (seconds).

    Examples:
        >>> print(table({"--version": [0.21, 0.25], "import torch": [1.0, 1.2]}))
        | command | every repeat (s) | max (s) | median (s) | limit (s) |
        |---|---|---|---|---|
        | `--version` | 0.21 0.25 | **0.25** | 0.23 | 0.5 |
        | import torch | 1.00 1.20 | **1.20** | 1.10 | - |
    """
    lines = [
        "| command | every repeat (s) | max (s) | median (s) | limit (s) |",
        "|---|---|---|---|---|",
    ]
    for name, seconds in times.items():
        if not seconds:
            continue
        shown = f"`{name}`" if name in LIMITS else name
        limit = LIMITS.get(name)
        lines.append(
            f"| {shown} | {' '.join(f'{s:.2f}' for s in seconds)} | **{max(seconds):.2f}** | "
            f"{statistics.median(seconds):.2f} | {'-' if limit is None else f'{limit:g}'} |"
        )
    return "\n".join(lines)


def describe(source: Path) -> str:
    """Date, machine, load, interpreter and the source measured, one line each."""

    def git(*args: str) -> str:
        out = subprocess.run(["git", "-C", str(source), *args], capture_output=True, text=True)
        return out.stdout.strip()

    commit = git("rev-parse", "--short", "HEAD")
    if commit and git("status", "--porcelain", "--untracked-files=no"):
        commit += " and uncommitted changes"
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return "\n".join(
        [
            f"date: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC",
            f"machine: {os.cpu_count()} cores, {platform.machine()}, {platform.system()}",
            f"load average (1, 5, 15 min): {load}",
            f"python: {platform.python_version()}; command: {' '.join(cli_command())}",
            f"source: {source} ({commit or 'not a git checkout'})",
        ]
    )


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5, help="timed runs of each command")
    p.add_argument("--candidates", type=int, default=12, help="checkpoints in the run")
    p.add_argument("--observations", type=int, default=6, help="returns before the timing")
    p.add_argument("--source", type=Path, default=ROOT, help="the checkout whose package is timed")
    p.add_argument("--json", type=Path, default=None, help="also write every time here")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats: expected at least 1, got {args.repeats}")
    source = args.source.resolve()
    timer = Timer(source)
    root = Path(tempfile.mkdtemp(prefix="cli_startup_"))
    try:
        out = prepare(root, args.candidates, args.observations, timer)
        print(describe(source))
        times = measure(out, args.repeats, timer)
        print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
        print(
            f"{args.candidates} candidates, {args.observations} returns before the first "
            f"repeat, {args.repeats} repeats\n"
        )
        print(table(times))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    if args.json is not None:
        args.json.write_text(json.dumps(times, indent=1) + "\n")
    return times


if __name__ == "__main__":
    main()
