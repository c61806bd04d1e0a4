"""End-to-end selection of a checkpoint: scan, FQE, fingerprints, active rollouts, report.

:func:`select_checkpoints` is what the `torchrl-aops select` command runs:

1. discover the candidates of a checkpoint directory
   (:class:`~torchrl_aops.workflow.checkpoints.CandidateSet`) and load each policy;
2. estimate each policy's value offline with FQE and fingerprint its actions
   on states of the offline dataset; both are cached in `out_dir` under the
   candidate ids, so a rerun or a resumed run does not recompute them;
3. run the active loop: the selector suggests policies, a
   :class:`~torchrl_aops.workflow.rollouts.RolloutRunner` plays their episodes (up to
   `workers` at a time; a worker that finishes gets its next policy at once,
   chosen with the still-running ones as pending), every return is written to a
   :class:`~torchrl_aops.workflow.store.SelectionStore` before the next step, and a
   snapshot of the selector is saved next to it;
4. write `report.json` and `report.png` (:func:`torchrl_aops.workflow.report.write_report`).

A run killed at any point resumes with `resume=True`: the selector is
restored from its last snapshot (not rebuilt by replaying every return, which
would refit its hyper-parameters differently) and only the returns recorded
after the snapshot are replayed; episodes that were running when the process
died are played again with fresh seeds, so the log ends with exactly `budget`
returns, none lost or counted twice.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..selection.selector import ActivePolicySelector
from ._cache import (
    compute_fingerprints,
    compute_fqe,
)
from ._snapshot import open_selector, save_snapshot
from .checkpoints import Candidate, CandidateSet, CheckpointSkippedWarning
from .datasets import DatasetSource, resolve_dataset
from .factories import resolve_env
from .loop import episode_seed, run_episodes
from .recording import SelectionRecorder
from .rollouts import RolloutRunner
from .store import SelectionStore

__all__ = [
    "LoadedRun",
    "SelectionResult",
    "load_candidates",
    "load_run",
    "load_selector",
    "select_checkpoints",
]

STATE_FILE = "state.db"
LEGACY_STATE_FILE = "state.json"  # torchrl_aops 0.1; migrated to STATE_FILE on resume


def _has_state(out: Path) -> bool:
    return (out / STATE_FILE).is_file() or (out / LEGACY_STATE_FILE).is_file()


def _open_store(out: Path) -> SelectionStore:
    """The run's store, migrating a 0.1 `state.json` into `state.db` the first time."""
    return SelectionStore(out / STATE_FILE, migrate_from=out / LEGACY_STATE_FILE)


@dataclass
class SelectionResult:
    """Outcome of :func:`select_checkpoints`.

    Attributes:
        recommended: id of the recommended candidate.
        recommended_path: absolute path of its checkpoint.
        recommended_index: its index among the candidates.
        posterior_mean: posterior mean of its value.
        posterior_std: posterior standard deviation of its value.
        probability_best: posterior probability that it is the best candidate.
        num_rollouts: returns in the log (at most `budget`).
        stopped_early: whether `stop_when_confident` ended the loop.
        candidates: the candidates, in selector order.
        skipped: `"path: reason"` of each checkpoint that could not be used.
        report_path: the written `report.json`.
        timings: seconds spent per stage in this call.
        selector: the selector, with every return observed.
    """

    recommended: str
    recommended_path: Path
    recommended_index: int
    posterior_mean: float
    posterior_std: float
    probability_best: float
    num_rollouts: int
    stopped_early: bool
    candidates: tuple[Candidate, ...]
    skipped: tuple[str, ...]
    report_path: Path
    timings: dict[str, float] = field(default_factory=dict)
    selector: ActivePolicySelector | None = field(default=None, repr=False)


# --------------------------------------------------------------------- inputs


def load_candidates(
    checkpoint_dir: str | os.PathLike, policy_factory: Callable[[], torch.nn.Module] | str
) -> tuple[CandidateSet, tuple[str, ...]]:
    """Scan `checkpoint_dir`; returns the set and `"path: reason"` of each skipped checkpoint.

    Raises:
        ValueError: the directory does not exist or holds no usable checkpoint.
    """
    directory = Path(checkpoint_dir).expanduser()
    if not directory.is_dir():
        raise ValueError(
            f"Expected `checkpoint_dir` {str(directory)!r} to be a directory; it is not."
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CheckpointSkippedWarning)
        cands = CandidateSet(directory, policy_factory)
    skipped = tuple(str(s) for s in cands.skipped)
    if not cands.present:
        raise ValueError(
            f"Found no usable checkpoint in {str(directory)!r}"
            + (f" ({len(skipped)} skipped: {skipped[0]})" if skipped else "")
            + "; check the directory and `policy_factory`."
        )
    return cands, skipped


@dataclass
class LoadedRun:
    """A finished or interrupted run read back from its output directory (:func:`load_run`).

    Attributes:
        selector: the selector (last snapshot plus the returns recorded after it).
        candidates: the store's candidate records (`id`, `path`, `ope`, ...), in selector order.
        config: the run's recorded settings (`checkpoint_dir`, `gamma`, `seed`, `budget`, ...).
    """

    selector: ActivePolicySelector
    candidates: list[dict[str, Any]]
    config: dict[str, Any]

    def recommended_path(self) -> str:
        """The recommended checkpoint's absolute path (its id when the run recorded no path)."""
        rec = self.candidates[self.selector.recommend()]
        root = self.config.get("checkpoint_dir")
        return str(Path(root) / rec["path"]) if root and rec.get("path") else str(rec["id"])


def load_run(out_dir: str | os.PathLike) -> LoadedRun:
    """Read back the run recorded in `out_dir`.

    Raises:
        ValueError: `out_dir` holds no selection state, or one without distances yet.
    """
    out = Path(out_dir)
    if not _has_state(out):
        raise ValueError(
            f"Expected a selection state at {str(out / STATE_FILE)!r}; run `select` first."
        )
    with _open_store(out) as store:
        records = list(store.candidates)
        if store.distances is None:
            raise ValueError(
                f"The selection state in {str(out)!r} has no distances yet; run `select` first."
            )
        config = store.config
        selector = open_selector(
            out, store, config.get("selector_kwargs", {}), config.get("seed", 0)
        )
    return LoadedRun(selector=selector, candidates=records, config=config)


def load_selector(out_dir: str | os.PathLike) -> tuple[ActivePolicySelector, list[dict[str, Any]]]:
    """The selector and candidate records of the run in `out_dir` (see :func:`load_run`)."""
    run = load_run(out_dir)
    return run.selector, run.candidates


@contextmanager
def _progress_bar(enabled: bool, total: int, done: int) -> Iterator[Callable[[str], None]]:
    if not enabled:
        yield lambda _msg: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        transient=False,
        console=Console(stderr=True),  # stdout is for the recommended path
    ) as bar:
        task = bar.add_task("rollouts", total=total, completed=done)
        yield lambda msg: bar.update(task, advance=1, description=msg)


# ------------------------------------------------------------------ main entry


def select_checkpoints(
    checkpoint_dir: str | os.PathLike,
    *,
    policy_factory: Callable[[], torch.nn.Module] | str,
    env: str | Callable[[], Any],
    dataset: Any,
    budget: int,
    out_dir: str | os.PathLike,
    gamma: float = 0.99,
    seed: int = 0,
    num_states: int = 1000,
    stop_when_confident: float | None = None,
    resume: bool = False,
    workers: int = 1,
    progress: bool = True,
    fqe_kwargs: Mapping[str, Any] | None = None,
    selector_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    true_values: Sequence[float] | None = None,
    backend: str = "thread",
    backend_options: Mapping[str, Any] | None = None,
    dataset_options: Mapping[str, Any] | None = None,
    recorder: SelectionRecorder | None = None,
) -> SelectionResult:
    """Pick the checkpoint to deploy with at most `budget` online episodes.

    Args:
        checkpoint_dir: directory of TorchRL checkpoints (scanned recursively).

    Keyword Args:
        policy_factory: `() -> nn.Module` (or `"module:function"`) building a
            fresh policy of the checkpoints' architecture.
        env: env name (`"gymnasium:CartPole-v1"`, `"dm_control:cartpole/swingup"`),
            `"module:function"` or zero-argument factory.
        dataset: offline data for FQE and fingerprints: a replay buffer, a
            TensorDict of transitions, a directory written by `rb.dumps`,
            `"mcap:PATH_OR_GLOB"` (with `dataset_options={"spec": ...}`) or a
            `"module:function"` loader (see :mod:`torchrl_aops.workflow.datasets`).
        budget: total number of online episodes (returns in the log).
        out_dir: where the state, caches and report go.
        gamma: discount of FQE and of the episode returns.
        seed: seed of the selector, FQE, fingerprint states and episode seeds.
        num_states: states per fingerprint.
        stop_when_confident: stop once the recommended candidate's posterior
            probability of being the best reaches this value.
        resume: continue the run recorded in `out_dir` (raising `budget` is allowed).
        workers: episodes run in parallel; each freed worker is refilled with
            `selector.suggest(pending=<the running policies>)`.
        progress: show progress bars (rich).
        fqe_kwargs: extra arguments of :class:`torchrl_aops.offline.fqe.FQE`.
        selector_kwargs: extra arguments of :class:`ActivePolicySelector`.
        max_steps: cap on episode length (`None`: until the env is done).
        true_values: known values of the candidates, for the report's regret.
        backend: where episodes run: `"thread"` (`env.rollout` in threads of
            this process), `"process"` (`torchrl.collectors.Evaluator`
            child processes) or `"ray"` (Ray actors, the `ray` extra; see
            :class:`torchrl_aops.integrations.ray.RayRolloutBackend`). Every
            backend refills a worker as soon as its episode ends.
        backend_options: options of the `"ray"` backend (`address`,
            `episode_timeout`, ...).
        dataset_options: options of the dataset's scheme (`mcap`: `spec`, `strict`).
        recorder: a :class:`~torchrl_aops.workflow.recording.SelectionRecorder`
            (e.g. `torchrl_aops.integrations.mcap.McapRecorder`) receiving every
            episode, the posterior after every return and `report.png`; the caller closes it.

    Returns:
        A :class:`SelectionResult`.

    Raises:
        ValueError: bad arguments, no usable checkpoint, an `out_dir` that
            already holds a run without `resume=True`, or a resumed run whose
            settings or candidates differ.
    """
    from .report import write_report

    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 0:
        raise ValueError(f"Expected `budget` to be a non-negative int, got {budget!r}.")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"Expected `workers` to be a positive int, got {workers!r}.")
    if stop_when_confident is not None and not 0.0 < float(stop_when_confident) <= 1.0:
        raise ValueError(f"Expected `stop_when_confident` in (0, 1], got {stop_when_confident!r}.")
    out = Path(out_dir).expanduser().absolute()
    state_path = out / STATE_FILE
    if _has_state(out) and not resume:
        raise ValueError(
            f"Output directory {str(out)!r} already holds a selection run; pass resume=True "
            "(--resume) to continue it or choose another output directory."
        )
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    dataset = resolve_dataset(dataset, options=dataset_options)
    env_factory = resolve_env(env)
    cands, skipped = load_candidates(checkpoint_dir, policy_factory)
    if isinstance(dataset, DatasetSource) and not state_path.exists():
        dataset.load()  # a new run: bad data fails here, before any state is written
    config = {
        "gamma": float(gamma),
        "seed": int(seed),
        "num_states": int(num_states),
        "env": env if isinstance(env, str) else repr(env),
        "selector_kwargs": dict(selector_kwargs or {}),
    }
    store = _open_store(out)
    try:
        old = store.config
        names = ["gamma", "seed", "num_states", "selector_kwargs"]
        if not config["env"].startswith("<") and not str(old.get("env", "")).startswith("<"):
            names.append("env")  # names and "module:function" strings, not factories' reprs
        for name in names:
            if name in old and old[name] != json.loads(json.dumps(config[name])):
                raise ValueError(
                    f"Expected `{name}` of the resumed run to be {old[name]!r} as recorded in "
                    f"{str(state_path)!r}, got {config[name]!r}; use the same value or a new "
                    "out_dir."
                )
        store.update_config(
            **config, checkpoint_dir=str(Path(checkpoint_dir).absolute()), budget=budget
        )
        old_ids = store.candidate_ids
        absent = [c for c in old_ids if c not in cands or cands[c].status != "present"]
        if absent:
            raise ValueError(
                f"Expected the checkpoints of the resumed run to be present, got {len(absent)} "
                f"missing (first: {absent[0]!r}); restore them or start a new out_dir."
            )
        # Checkpoints that appeared since the run started join it as new candidates.
        ids = old_ids + [c.id for c in cands.present if c.id not in set(old_ids)]
        candidates = tuple(cands[c] for c in ids)
        policies = [cands.load(c) for c in ids]
        timings["load_s"] = time.perf_counter() - t0

        t = time.perf_counter()
        ope, ope_err = compute_fqe(
            ids,
            policies,
            dataset,
            out,
            gamma=gamma,
            seed=seed,
            fqe_kwargs=fqe_kwargs,
            progress=progress,
        )
        timings["fqe_s"] = time.perf_counter() - t
        t = time.perf_counter()
        distances = compute_fingerprints(
            ids, policies, dataset, out, num_states=num_states, seed=seed
        )
        timings["fingerprint_s"] = time.perf_counter() - t
        if len(ids) > len(old_ids):
            n_old = len(old_ids)
            store.add_candidates(
                {
                    **c.to_dict(),
                    "ope": None if torch.isnan(v) else float(v),
                    "ope_stderr": None if torch.isnan(e) else float(e),
                }
                for c, v, e in zip(candidates[n_old:], ope[n_old:], ope_err[n_old:], strict=True)
            )
            store.set_distances(distances)
        selector = open_selector(out, store, config["selector_kwargs"], seed)
        save_snapshot(out, store, selector)
        if recorder is not None:
            for c, policy in zip(candidates, policies, strict=True):
                recorder.add_candidate(policy, name=c.id, checkpoint=str(cands.directory / c.path))

        t = time.perf_counter()
        stopped = _confident(selector, stop_when_confident) if len(store) else False
        runner = _runner(
            env, env_factory, backend, backend_options, gamma, max_steps, workers, recorder
        )
        try:
            with _progress_bar(progress, budget, min(len(store), budget)) as advance:

                def record(k: int, res) -> None:
                    nonlocal stopped
                    store.record(
                        ids[k],
                        res.discounted_return,
                        seed=res.seed,
                        observation_id=f"episode-{res.seed}",
                        info=res.to_dict(),
                    )
                    selector.observe(k, res.discounted_return)
                    save_snapshot(out, store, selector)
                    if recorder is not None:
                        _record_posterior(recorder, selector, len(store))
                    advance(f"rollouts (best: {selector.recommend()})")
                    stopped = _confident(selector, stop_when_confident)

                run_episodes(
                    runner,
                    policies,
                    budget=budget,
                    done=len(store),
                    choose=lambda pending: selector.suggest(pending=pending),
                    next_seed=lambda: episode_seed(seed, store.reserve_seeds(1)[0]),
                    record=record,
                    stop=lambda: stopped,
                )
        finally:
            runner.close()
        timings["rollouts_s"] = time.perf_counter() - t
        timings["episodes_wall_s_all_runs"] = sum(
            float(o.info.get("wall_time", 0.0)) for o in store.observations
        )
        timings["total_s"] = time.perf_counter() - t0
        save_snapshot(out, store, selector)
        records = list(store.candidates)
        num_rollouts = len(store)
    finally:
        store.close()

    report_path = write_report(
        selector,
        out,
        candidates=records,
        timings=timings,
        true_values=true_values,
        metadata={
            "budget": budget,
            "stopped_early": stopped,
            "skipped": list(skipped),
            "checkpoint_dir": str(Path(checkpoint_dir).absolute()),
            "stop_when_confident": stop_when_confident,
            "workers": workers,
            "backend": backend,
        },
    )
    if recorder is not None:
        png = report_path.with_name("report.png")
        if png.is_file():
            recorder.attach("report.png", png, "image/png")
    k = selector.recommend()
    mean, std = selector.posterior()
    return SelectionResult(
        recommended=ids[k],
        recommended_path=cands.directory / candidates[k].path,
        recommended_index=k,
        posterior_mean=float(mean[k]),
        posterior_std=float(std[k]),
        probability_best=float(selector.probability_best()[k]),
        num_rollouts=num_rollouts,
        stopped_early=bool(stopped),
        candidates=candidates,
        skipped=skipped,
        report_path=report_path,
        timings=timings,
        selector=selector,
    )


_BACKENDS = ("thread", "process", "ray")


def _runner(
    env, env_factory, backend, backend_options, gamma, max_steps, workers, recorder
) -> RolloutRunner:
    if backend not in _BACKENDS:
        raise ValueError(f"Expected `backend` to be one of {_BACKENDS}, got {backend!r}.")
    if backend_options and backend != "ray":
        raise ValueError(
            f"Expected no `backend_options` for backend={backend!r}, got {sorted(backend_options)}."
        )
    common = dict(gamma=gamma, max_steps=max_steps, num_workers=workers)
    if recorder is not None and backend == "ray":
        raise ValueError(
            "Expected a local backend ('thread' or 'process') with `recorder`: Ray workers do "
            "not send trajectories back; record with --backend thread."
        )
    if recorder is not None:
        common["recorder"] = recorder
    if backend == "process":
        return RolloutRunner(
            env_factory, backend="evaluator", evaluator_backend="process", **common
        )
    if backend == "ray":
        # An env name travels as a string: each Ray worker resolves it itself.
        return RolloutRunner(
            env if isinstance(env, str) else env_factory,
            backend="ray",
            backend_options=dict(backend_options or {}),
            **common,
        )
    return RolloutRunner(env_factory, **common)


def _record_posterior(recorder: SelectionRecorder, selector: ActivePolicySelector, n: int) -> None:
    mean, std = selector.posterior()
    recorder.record_posterior(
        names=selector.names,
        mean=mean.tolist(),
        std=std.tolist(),
        probability_best=selector.probability_best().tolist(),
        num_observations=n,
    )


def _confident(selector: ActivePolicySelector, threshold: float | None) -> bool:
    if threshold is None:
        return False
    return float(selector.probability_best()[selector.recommend()]) >= float(threshold)
