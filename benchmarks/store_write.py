"""Write time of the selection store: 10,000 returns at K=1000, median and p99.

Every call is timed from entry to return (the change is fsynced when it
returns): `reserve_seeds(1)` then `record(...)`, as the pipeline does per
episode. The store before the SQLite log (a JSON file rewritten whole, from
git `--baseline-ref`) is timed on a few writes at the same K, with an empty
log and with a log of `--observations` returns already in it.

    python benchmarks/store_write.py                      # K=1000, 10,000 returns
    python benchmarks/store_write.py --baseline-writes 0  # the new store only
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

from torchrl_aops.workflow.state.store import SelectionStore

ROOT = Path(__file__).resolve().parents[1]


def _quantiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "n": len(ms),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "mean_ms": float(a.mean()),
    }


def _candidates(k: int) -> list[dict]:
    return [
        {"id": f"ckpt-{i:05d}", "path": f"run/ckpt-{i:05d}.pt", "ope": float(i % 97)}
        for i in range(k)
    ]


def bench_new(directory: Path, k: int, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    dist = torch.from_numpy(rng.random((k, k)))
    record_ms, reserve_ms = [], []
    with SelectionStore(directory / "state.db", config={"gamma": 0.99}) as store:
        store.add_candidates(_candidates(k))
        t = time.perf_counter()
        store.set_distances(dist)
        distances_s = time.perf_counter() - t
        for _ in range(n):
            t = time.perf_counter()
            (s,) = store.reserve_seeds(1)
            t1 = time.perf_counter()
            store.record(
                int(rng.integers(k)),
                float(rng.normal()),
                seed=s,
                observation_id=f"episode-{s}",
                info={"length": 200, "wall_time": 0.1, "truncated": False},
            )
            t2 = time.perf_counter()
            reserve_ms.append(1e3 * (t1 - t))
            record_ms.append(1e3 * (t2 - t1))
    t = time.perf_counter()
    with SelectionStore(directory / "state.db") as store:
        assert len(store) == n
    reopen_s = time.perf_counter() - t
    return {
        "record": _quantiles(record_ms),
        "reserve_seeds": _quantiles(reserve_ms),
        "record_first_1000": _quantiles(record_ms[:1000]),
        "record_last_1000": _quantiles(record_ms[-1000:]),
        "set_distances_s": distances_s,
        "reopen_s": reopen_s,
        "files_mb": sum(p.stat().st_size for p in directory.iterdir()) / 2**20,
    }


def bench_fsync(directory: Path, n: int) -> dict:
    """The floor: append 200 bytes to a file and fsync it, on the same disk."""
    ms = []
    with (directory / "fsync.bin").open("ab") as f:
        for _ in range(n):
            t = time.perf_counter()
            f.write(b"x" * 200)
            f.flush()
            os.fsync(f.fileno())
            ms.append(1e3 * (time.perf_counter() - t))
    return _quantiles(ms)


def _old_store(ref: str):
    try:
        src = subprocess.run(
            ["git", "show", f"{ref}:torchrl_aops/workflow/store.py"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        print(f"(no baseline: cannot read the old store from git {ref}: {err})")
        return None
    path = Path(tempfile.mkdtemp()) / "store_v1.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("store_v1", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["store_v1"] = mod
    spec.loader.exec_module(mod)
    return mod


def bench_old(mod, directory: Path, k: int, prefill: int, writes: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    now = datetime.now(UTC).isoformat()
    state = {
        "format": mod.FORMAT,
        "version": mod.FORMAT_VERSION,
        "created_at": now,
        "updated_at": now,
        "revision": 0,
        "config": {"gamma": 0.99},
        "candidates": [{**c, "ope_stderr": None} for c in _candidates(k)],
        "distances": rng.random((k, k)).tolist(),
        "next_seed": prefill,
        "observations": [
            {
                "id": f"episode-{i}",
                "candidate": f"ckpt-{i % k:05d}",
                "index": i % k,
                "value": float(rng.normal()),
                "seed": i,
                "timestamp": now,
                "info": {"length": 200, "wall_time": 0.1, "truncated": False},
            }
            for i in range(prefill)
        ],
        "selector_state": None,
    }
    path = directory / f"state_{prefill}.json"
    path.write_text(json.dumps(state, indent=1))
    record_ms, reserve_ms = [], []
    with mod.SelectionStore(path) as store:
        for _ in range(writes):
            t = time.perf_counter()
            (s,) = store.reserve_seeds(1)
            t1 = time.perf_counter()
            store.record(int(rng.integers(k)), 1.0, seed=s, observation_id=f"episode-{s}")
            t2 = time.perf_counter()
            reserve_ms.append(1e3 * (t1 - t))
            record_ms.append(1e3 * (t2 - t1))
    return {"record": _quantiles(record_ms), "reserve_seeds": _quantiles(reserve_ms)}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--candidates", type=int, default=1000, help="K")
    p.add_argument("--observations", type=int, default=10_000, help="returns recorded")
    p.add_argument("--baseline-ref", default="f7be32d", help="git ref of the JSON store")
    p.add_argument("--baseline-writes", type=int, default=10, help="0: no baseline")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dir", default=None, help="where to write (default: a temporary dir)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out: dict = {"K": args.candidates, "observations": args.observations}
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        (Path(d) / "new").mkdir()
        out["fsync_floor"] = bench_fsync(Path(d), min(args.observations, 2000))
        out["sqlite"] = bench_new(Path(d) / "new", args.candidates, args.observations, args.seed)
        mod = _old_store(args.baseline_ref) if args.baseline_writes > 0 else None
        if mod is not None:
            out["json_rewrite"] = {
                f"log_{n}": bench_old(
                    mod, Path(d), args.candidates, n, args.baseline_writes, args.seed
                )
                for n in (0, args.observations)
            }
    new = out["sqlite"]
    print(f"K={args.candidates}, {args.observations} returns; write time per call (ms)")
    print(f"{'store':<34}{'call':<15}{'median':>9}{'p99':>9}{'max':>9}")
    rows = [
        ("append + fsync (the disk's floor)", "", out["fsync_floor"]),
        ("SQLite log (this)", "record", new["record"]),
        ("SQLite log (this)", "reserve_seeds", new["reserve_seeds"]),
        ("  first 1000 records", "record", new["record_first_1000"]),
        ("  last 1000 records", "record", new["record_last_1000"]),
    ]
    for name, res in out.get("json_rewrite", {}).items():
        label = f"JSON rewrite ({args.baseline_ref}), {name.replace('_', ' ')}"
        rows += [(label, "record", res["record"]), (label, "reserve_seeds", res["reserve_seeds"])]
    for name, call, q in rows:
        print(f"{name:<34}{call:<15}{q['median_ms']:>9.2f}{q['p99_ms']:>9.2f}{q['max_ms']:>9.2f}")
    print(
        f"set_distances (once) {new['set_distances_s']:.3f} s; reopen with "
        f"{args.observations} returns {new['reopen_s']:.3f} s; files {new['files_mb']:.1f} MiB"
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
