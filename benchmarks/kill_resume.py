"""SIGKILL `torchrl-aops select` at random moments, resume, and count returns lost or doubled.

A small real setup (4 CartPole checkpoints written by `CheckpointRotation`, a
replay buffer dumped by `rb.dumps`, FQE, fingerprints, episodes of a CartPole
whose steps take 10 ms): one uninterrupted run with `--budget 24`, then the
same command run as a subprocess and killed with SIGKILL after a random delay
(drawn uniformly over the uninterrupted run's wall time), resumed with
`--resume`, killed again, ... `--kills-per-run` times, then a new run is started the same
way, until `--kills` kills; finally every run is resumed to the end. Each
kill is tagged with the phase it hit (start-up, FQE, fingerprints, episodes).

Prints: the kills per phase, the returns lost (recorded before a kill and
missing after) and doubled (an observation id or an episode seed twice, or
more than `budget` returns), and whether the final report equals the
uninterrupted run's, over the runs that were killed at least once (same
recommendation; the same returns, (candidate, seed, value) in log order; the same posterior
means and stds).

Run: `python benchmarks/kill_resume.py --kills 30 --budget 24 --seed 0 [--kills-per-run 3]`.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def slow_env():
    """CartPole-v1 whose steps take 10 ms longer, so that kills can land inside episodes."""
    from torchrl.envs import GymEnv

    class _SlowCartPole(GymEnv):
        def _step(self, tensordict):
            time.sleep(0.01)
            return super()._step(tensordict)

    return _SlowCartPole("CartPole-v1")


def _args(inputs: Path, out: Path, budget: int) -> list[str]:
    return [
        "select",
        str(inputs / "ckpt"),
        "--policy-factory",
        str(ROOT / "tests" / "aops_helpers.py") + ":make_policy",
        "--env",
        str(Path(__file__).resolve()) + ":slow_env",
        "--dataset",
        str(inputs / "data"),
        "--budget",
        str(budget),
        "--out",
        str(out),
        "--gamma",
        "0.9",
        "--num-states",
        "50",
        "--max-steps",
        "40",
        "--no-progress",
        "--fqe-option",
        "num_steps=300",
        "--fqe-option",
        "hidden_sizes=[16]",
        "--fqe-option",
        "num_bootstrap=2",
        "--fqe-option",
        "min_steps=100",
    ]


def _cmd(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "torchrl_aops.workflow.cli", *args]


def _env() -> dict[str, str]:
    # This checkout's package first (so a copy of the repository measures its own code).
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": path}


def has_run_state(out: Path) -> bool:
    from torchrl_aops.workflow.state.store import has_run_state as has

    return has(out)


def _log(out: Path) -> list[dict]:
    from torchrl_aops.workflow.state.store import STATE_FILE, StateCorruptError, read_state

    try:
        return read_state(out / STATE_FILE)["observations"]
    except (FileNotFoundError, StateCorruptError, KeyError):
        return []


def _phase(out: Path) -> str:
    fqe = (out / "fqe.json").exists()
    if (out / "fingerprints.pt").exists() and not fqe:  # --ope-wait: FQE beside the episodes
        return "episodes, FQE in the background" if _log(out) else "fingerprints, FQE started"
    if _log(out):
        return "episodes"
    if (out / "fingerprints.pt").exists():
        return "episodes"  # before the first return, after the offline steps
    if fqe:
        return "fingerprints"
    if has_run_state(out):
        return "fqe"
    return "start-up"


def _report(out: Path) -> dict:
    rep = json.loads((out / "report.json").read_text())
    return {
        "recommended": rep["recommendation"]["name"],
        "posterior": [
            (c["name"], c["posterior_mean"], c["posterior_std"]) for c in rep["candidates"]
        ],
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=30)
    p.add_argument("--budget", type=int, default=24)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--kills-per-run",
        type=int,
        default=3,
        help="start a new run (a new OUT) after this many kills of one, so that kills land in "
        "the start-up, FQE and fingerprint phases too (a resume reuses the cached ones)",
    )
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "tests"))
    from aops_helpers import write_checkpoints, write_dataset

    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="kill-resume-") as tmp:
        tmp = Path(tmp)
        write_checkpoints(tmp / "ckpt", num=4)
        write_dataset(tmp / "data", frames=400)

        t = time.perf_counter()
        ref = subprocess.run(
            _cmd(_args(tmp, tmp / "ref", args.budget)),
            cwd=ROOT,
            env=_env(),
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t
        if ref.returncode != 0:
            raise SystemExit(f"uninterrupted run failed:\n{ref.stderr[-2000:]}")
        print(f"uninterrupted run: {wall:.1f} s, {len(_log(tmp / 'ref'))} returns")

        outs = [tmp / "killed-0"]
        phases: dict[str, int] = {}
        lost: set[str] = set()
        seen: dict[Path, set[str]] = {}
        kills = 0
        per_run: dict[Path, int] = {}
        finished: set[Path] = set()  # ended by themselves (exit 0): their report is final
        while kills < args.kills:
            if outs[-1] in finished or per_run.get(outs[-1], 0) >= args.kills_per_run:
                outs.append(tmp / f"killed-{len(outs)}")
            out = outs[-1]
            extra = ["--resume"] if has_run_state(out) else []
            proc = subprocess.Popen(
                _cmd(_args(tmp, out, args.budget) + extra),
                cwd=ROOT,
                env=_env(),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            try:
                code = proc.wait(rng.uniform(0.0, wall))
                if code != 0:
                    raise SystemExit(f"a run of {out} exited with {code} before its kill")
                finished.add(out)  # it finished first: the next attempt is a new run
                continue
            except subprocess.TimeoutExpired:
                phase = _phase(out)
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
            kills += 1
            per_run[out] = per_run.get(out, 0) + 1
            phases[phase] = phases.get(phase, 0) + 1
            ids = {o["id"] for o in _log(out)}
            lost |= seen.get(out, set()) - ids
            seen[out] = ids
        ref_log = _log(tmp / "ref")
        ref_report = _report(tmp / "ref")
        doubled = 0
        equal = {"recommendation": 0, "returns": 0, "posterior": 0}
        outs = [out for out in outs if per_run.get(out, 0)]  # the runs that were killed
        for out in outs:
            if out not in finished:
                final = subprocess.run(
                    _cmd(_args(tmp, out, args.budget) + (["--resume"] * has_run_state(out))),
                    cwd=ROOT,
                    env=_env(),
                    capture_output=True,
                    text=True,
                )
                if final.returncode != 0:
                    raise SystemExit(f"final resume of {out} failed:\n{final.stderr[-2000:]}")
            log = _log(out)
            ids = [o["id"] for o in log]
            seeds = [o["seed"] for o in log]
            lost |= seen.get(out, set()) - set(ids)
            lost |= {f"{out.name}:missing{i}" for i in range(max(0, args.budget - len(log)))}
            doubled += (len(ids) - len(set(ids))) + (len(seeds) - len(set(seeds)))
            doubled += max(0, len(log) - args.budget)
            rep = _report(out)
            equal["recommendation"] += rep["recommended"] == ref_report["recommended"]
            equal["posterior"] += rep["posterior"] == ref_report["posterior"]
            equal["returns"] += [(o["candidate"], o["seed"], o["value"]) for o in log] == [
                (o["candidate"], o["seed"], o["value"]) for o in ref_log
            ]
        print(
            f"kills: {kills} (per phase: {dict(sorted(phases.items()))}) over {len(outs)} "
            f"interrupted run(s) of budget {args.budget}"
        )
        print(f"returns lost: {len(lost)}   doubled: {doubled}   (target 0 / 0)")
        same = all(v == len(outs) for v in equal.values())
        print(f"final report equals an uninterrupted run's: {'yes' if same else 'no'}")
        print(
            "final report equals the uninterrupted run's, runs out of "
            f"{len(outs)}: recommendation {equal['recommendation']}, the same returns "
            f"{equal['returns']}, the same posterior {equal['posterior']}"
        )


if __name__ == "__main__":
    main()
