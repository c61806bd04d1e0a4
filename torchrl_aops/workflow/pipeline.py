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
after the snapshot are replayed. Every episode has a slot in the store's
reservations, numbered in the order they are reserved (by `select` and by
operator `suggest` calls alike), and slot `n` is played with episode seed
:func:`~torchrl_aops.workflow.loop.episode_seed` `(seed, n)`. An episode that
was running when the process died is played again first, with its slot's
candidate and seed, so the log ends with exactly `budget` returns, none lost
or counted twice, and (with one worker) a killed and resumed run records the
same returns and writes the same report as an uninterrupted one. Slots that
operators reserved and have not observed yet are respected: they count in the
budget, every suggestion conditions on them as on running episodes, and their
returns come from `observe`.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import warnings
from collections import deque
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
from .datasets import DatasetSource, conform_actions, dataset_id, load_dataset, resolve_dataset
from .factories import resolve_env
from .loop import episode_seed, run_episodes
from .recording import SelectionRecorder
from .rollouts import RolloutRunner
from .store import LEGACY_STATE_FILE, STATE_FILE, has_run_state, open_run_store

__all__ = [
    "LoadedRun",
    "SelectionResult",
    "load_candidates",
    "load_run",
    "load_selector",
    "select_checkpoints",
]

_has_state = has_run_state
_open_store = open_run_store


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
    checkpoint_dir: str | os.PathLike,
    policy_factory: Callable[[], torch.nn.Module] | str,
    *,
    trust_pickles: bool = False,
    follow_symlinks: bool = False,
) -> tuple[CandidateSet, tuple[str, ...]]:
    """Scan `checkpoint_dir`; returns the set and `"path: reason"` of each skipped checkpoint.

    `trust_pickles` and `follow_symlinks` are those of
    :class:`~torchrl_aops.workflow.checkpoints.CandidateSet`.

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
        cands = CandidateSet(
            directory,
            policy_factory,
            trust_pickles=trust_pickles,
            follow_symlinks=follow_symlinks,
        )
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
    trust_pickles: bool = False,
    follow_symlinks: bool = False,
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
        trust_pickles: read checkpoints and a dataset directory with loaders
            that unpickle (only for files you trust; see `docs/security.md`).
        follow_symlinks: read checkpoints that symlinks lead to outside `checkpoint_dir`.

    A resumed run must keep every setting that changes what a return or an
    OPE value means (`gamma`, `seed`, `num_states`, `env`, `max_steps`,
    `fqe_kwargs`, `selector_kwargs` and the dataset's content); `budget`,
    `workers`, `stop_when_confident` and `progress` may change. A run that
    recorded no return yet is started again in place, with or without `resume`.

    Returns:
        A :class:`SelectionResult`.

    Raises:
        ValueError: bad arguments, no usable checkpoint, an `out_dir` that
            already holds returns without `resume=True`, a resumed run whose
            settings or candidates differ, an env that cannot be built or does
            not fit the policies, or unreadable inputs (the file is named).
    """
    from .report import write_report

    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 0:
        raise ValueError(f"Expected `budget` to be a non-negative int, got {budget!r}.")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"Expected `workers` to be a positive int, got {workers!r}.")
    if stop_when_confident is not None and not 0.0 < float(stop_when_confident) <= 1.0:
        raise ValueError(f"Expected `stop_when_confident` in (0, 1], got {stop_when_confident!r}.")
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1
    ):
        raise ValueError(f"Expected `max_steps` to be a positive int or None, got {max_steps!r}.")
    if not (isinstance(gamma, (int, float)) and 0.0 <= float(gamma) < 1.0):
        raise ValueError(f"Expected `gamma` in [0, 1), got {gamma!r}.")
    out = Path(out_dir).expanduser().absolute()
    state_path = out / STATE_FILE
    if (out / LEGACY_STATE_FILE).is_file() and not (out / STATE_FILE).is_file() and not resume:
        raise ValueError(
            f"Output directory {str(out)!r} holds a selection run of torchrl_aops 0.1; pass "
            "resume=True (--resume) to migrate and continue it, or choose another output directory."
        )
    created = not out.exists()
    _check_out_dir(out)
    say = _say if progress else (lambda _msg: None)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    # Everything that can be checked cheaply is checked before FQE: the env
    # (built once), the data, the candidates, and how they fit together.
    probe_env = None
    try:
        dataset = resolve_dataset(dataset, options=dataset_options)
        env_factory = resolve_env(env)
        probe_env = _build_env(env_factory, env)
        say("reading the dataset")
        if isinstance(dataset, DatasetSource):
            data = dataset.load()  # bad data fails here, before any state is written
        else:
            data = load_dataset(dataset, trust_pickles=trust_pickles)
        data_id = dataset_id(data)
        data = conform_actions(data, action_spec=probe_env.action_spec)  # integer or one-hot
        say("scanning the checkpoints")
        cands, skipped = load_candidates(
            checkpoint_dir,
            policy_factory,
            trust_pickles=trust_pickles,
            follow_symlinks=follow_symlinks,
        )
        present = [c.id for c in cands.present]
        loaded = {c: cands.load(c) for c in present}
        bad = _check_policies(loaded, data, probe_env, env)
        for cid, reason in bad.items():
            skipped = (*skipped, f"{cands[cid].path}: {reason}")
            del loaded[cid]
        if not loaded:
            raise ValueError(
                f"Found no usable checkpoint in {str(checkpoint_dir)!r}; every one was skipped "
                f"(first: {skipped[0]})."
            )
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a refused call leaves nothing behind
        raise
    finally:
        if probe_env is not None and not getattr(probe_env, "is_closed", True):
            probe_env.close()
    config = {
        "gamma": float(gamma),
        "seed": int(seed),
        "num_states": int(num_states),
        "env": env if isinstance(env, str) else repr(env),
        "selector_kwargs": dict(selector_kwargs or {}),
        "max_steps": max_steps,
        "dataset_id": data_id,
        "fqe_kwargs": {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in sorted(dict(fqe_kwargs or {}).items())
        },
    }
    store = _open_store(out)
    try:
        restarted = False
        if len(store) == 0 and store.candidate_ids:
            # A run that failed before its first return: start it again in
            # place; the FQE and fingerprint caches are keyed and stay valid.
            store.clear()
            restarted = True
        elif len(store) and not resume:
            raise ValueError(
                f"Output directory {str(out)!r} already holds a selection run "
                f"({len(store)} returns); pass resume=True (--resume) to continue it or choose "
                "another output directory."
            )
        if restarted:
            say(f"{out}: the previous run recorded no return; starting it again in place")
        old = store.config if len(store) else {}
        _check_resume(old, config, state_path)
        if len(store) > budget:
            raise ValueError(
                f"Expected `budget` of the resumed run to be at least the {len(store)} returns "
                f"already recorded in {str(state_path)!r}, got {budget}; pass a larger budget "
                "(or read the run with `report`)."
            )
        store.update_config(
            **config, checkpoint_dir=str(Path(checkpoint_dir).absolute()), budget=budget
        )
        old_ids = store.candidate_ids
        absent = [c for c in old_ids if c not in loaded]
        if absent:
            raise ValueError(
                f"Expected the checkpoints of the resumed run to be present, got {len(absent)} "
                f"missing (first: {absent[0]!r}); restore them or start a new out_dir."
            )
        # Checkpoints that appeared since the run started join it as new candidates.
        ids = old_ids + [c for c in loaded if c not in set(old_ids)]
        candidates = tuple(cands[c] for c in ids)
        policies = [loaded[c] for c in ids]
        timings["load_s"] = time.perf_counter() - t0

        t = time.perf_counter()
        say(f"FQE of {len(ids)} candidates")
        cache_tag = dataset.cache_key if isinstance(dataset, DatasetSource) else data_id
        ope, ope_err = compute_fqe(
            ids,
            policies,
            data,
            out,
            gamma=gamma,
            seed=seed,
            fqe_kwargs=fqe_kwargs,
            progress=progress,
            data_id=cache_tag,
        )
        timings["fqe_s"] = time.perf_counter() - t
        t = time.perf_counter()
        say(f"fingerprints of {len(ids)} candidates")
        distances = compute_fingerprints(
            ids, policies, data, out, num_states=num_states, seed=seed, data_id=cache_tag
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

                reissue, held = _pending_slots(store, ids, seed)
                if held:  # said even without progress: the run does less than its budget
                    _say(
                        f"{len(held)} episode(s) reserved by operators are still pending: they "
                        "count in the budget and every suggestion conditions on them; record "
                        "their returns with `torchrl-aops observe`"
                    )
                slot: dict[str, int] = {}

                def choose(running: list[int]) -> int:
                    if reissue:  # killed before its return: the same candidate and seed
                        r = reissue.popleft()
                        slot["seed"] = episode_seed(seed, r["seed"])
                        return int(r["index"])
                    pending = [*running, *held]
                    k = selector.suggest(pending=pending)
                    info = {"source": "select", "pending": pending, "observed": len(store)}
                    r = store.reserve(k, info=info)
                    slot["seed"] = episode_seed(seed, r["seed"])
                    return k

                run_episodes(
                    runner,
                    policies,
                    budget=budget,
                    done=len(store) + len(held),
                    choose=choose,
                    next_seed=lambda: slot.pop("seed"),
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


def _pending_slots(store, ids: Sequence[str], seed: int) -> tuple[deque[dict[str, Any]], list[int]]:
    """The reserved slots without a return: `select`'s to play again, and operators' indices.

    Only one process holds the store, so a slot that `select` reserved and
    never recorded belongs to a run that died: it is played again, first.
    A slot reserved by an operator (`suggest`) is theirs to run and observe.
    """
    reissue: deque[dict[str, Any]] = deque()
    held: list[int] = []
    for r in store.pending_reservations(lambda n: episode_seed(seed, n)):
        if (r.get("info") or {}).get("source") != "select":
            held.append(int(r["index"]))
        elif r["index"] < len(ids) and ids[r["index"]] == r["candidate"]:
            reissue.append(r)
    return reissue, held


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


# ------------------------------------------------------------------ checks

# Settings that change what a recorded return or OPE value means.
_RESUME_KEYS = (
    "gamma",
    "seed",
    "num_states",
    "selector_kwargs",
    "max_steps",
    "dataset_id",
    "fqe_kwargs",
)


def _check_resume(old: Mapping[str, Any], config: Mapping[str, Any], state_path: Path) -> None:
    names = list(_RESUME_KEYS)
    if not config["env"].startswith("<") and not str(old.get("env", "")).startswith("<"):
        names.append("env")  # names and "module:function" strings, not factories' reprs
    for name in names:
        if name not in old and old:
            if name in ("max_steps", "dataset_id", "fqe_kwargs"):
                raise ValueError(
                    f"The run in {str(state_path)!r} was recorded without `{name}` (an older "
                    "version); its returns cannot be checked against this call. Start a new "
                    "out_dir."
                )
            continue
        if name in old and old[name] != json.loads(json.dumps(config[name])):
            what = "dataset content" if name == "dataset_id" else f"`{name}`"
            raise ValueError(
                f"Expected {what} of the resumed run to be {old[name]!r} as recorded in "
                f"{str(state_path)!r}, got {config[name]!r}; the recorded returns and OPE "
                "values would mean something else. Use the same value or a new out_dir."
            )


def _say(message: str) -> None:
    print(f"torchrl-aops: {message}", file=sys.stderr, flush=True)


def _check_out_dir(out: Path) -> None:
    """Refuse an `out_dir` that is a file or cannot be written, before any work."""
    for parent in (out, *out.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(
                    f"Expected `out_dir` {str(out)!r} to be a directory, but {str(parent)!r} "
                    "is a file."
                )
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-", delete=True)
        probe.close()
    except OSError as err:
        raise ValueError(
            f"Expected `out_dir` {str(out)!r} to be a writable directory; "
            f"{type(err).__name__}: {err.strerror or err}."
        ) from err


def _build_env(env_factory: Callable[[], Any], env: Any) -> Any:
    from torchrl.envs import EnvBase

    name = env if isinstance(env, str) else getattr(env, "__name__", repr(env))
    try:
        built = env_factory()
    except Exception as err:
        raise ValueError(
            f"Could not build the env {name!r} given as `env`: {type(err).__name__}: "
            f"{' '.join(str(err).split())[:300]}"
        ) from err
    if not isinstance(built, EnvBase):
        raise ValueError(
            f"Expected `env` {name!r} to build a TorchRL env (EnvBase), got {type(built).__name__}."
        )
    return built


def _check_policies(
    policies: Mapping[str, torch.nn.Module], data: Any, env: Any, env_name: Any
) -> dict[str, str]:
    """Run each policy on a few dataset states; `{id: reason}` of those that fail.

    A policy that raises or acts nan/inf on the data is skipped; one that
    does not fit the env (or the env the data) is an error.
    """
    from tensordict import TensorDictBase
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = data if isinstance(data, TensorDictBase) else data[:]
    sample = td[: min(16, td.shape[0])]
    action_key = "action"
    bad: dict[str, str] = {}
    name = env_name if isinstance(env_name, str) else repr(env_name)
    obs_keys = list(env.observation_spec.keys(True, True))
    read = {  # what the policies read, where they say (TensorDictModule.in_keys)
        k for p in policies.values() for k in getattr(p, "in_keys", None) or ()
    }
    if read:
        obs_keys = [k for k in obs_keys if k in read]
    missing = [k for k in obs_keys if k not in sample.keys(True, True)]
    if missing:
        raise ValueError(
            f"Expected the dataset to hold the observations of env {name!r} ({obs_keys}), "
            f"got no {missing}; check `dataset` and `env`."
        )
    for key in obs_keys:
        want, got = env.observation_spec[key].shape, sample.get(key).shape[1:]
        if got != want:
            raise ValueError(
                f"Expected the dataset's observation {key!r} to have the shape {tuple(want)} of "
                f"env {name!r}, got {tuple(got)}; check `dataset` and `env`."
            )
    shape = env.action_spec.shape
    if action_key in sample.keys() and sample.get(action_key).shape[1:] != shape:
        raise ValueError(
            f"Expected the dataset's actions to have the shape {tuple(shape)} of env {name!r}'s "
            f"action spec, got {tuple(sample.get(action_key).shape[1:])}."
        )
    first_ok = None
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for cid, policy in policies.items():
            try:
                out = policy(sample.clone())
                act = out.get(action_key)
            except Exception as err:
                bad[cid] = f"the policy fails on the dataset's states ({type(err).__name__}: {err})"
                continue
            if act.is_floating_point() and not torch.isfinite(act).all():
                bad[cid] = "the policy's actions on the dataset's states are nan/inf"
                continue
            if first_ok is None:
                first_ok = policy
    if first_ok is not None:
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                act = first_ok(env.reset()).get(action_key)
        except Exception as err:
            raise ValueError(
                f"Expected the policies to act in env {name!r}; the first one fails on its "
                f"reset state: {type(err).__name__}: {' '.join(str(err).split())[:300]}"
            ) from err
        if tuple(act.shape[-len(shape) :] if len(shape) else ()) != tuple(shape):
            raise ValueError(
                f"Expected the policies' actions to have the shape {tuple(shape)} of env "
                f"{name!r}'s action spec, got {tuple(act.shape)}."
            )
    return bad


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
