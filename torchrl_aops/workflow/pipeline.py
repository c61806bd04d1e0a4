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

After every return the run takes a trace entry (the recommendation, its posterior,
P(best), the expected regret, the budget used;
:func:`~torchrl_aops.workflow.loggers.trace_entry`), writes it to the store and, with
`logger=`, logs it to a TorchRL logger
(:class:`~torchrl_aops.workflow.loggers.SelectionLogger`); `report.json` holds them
all under `"trace"`.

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

import math
import os
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..errors import ArgumentError, OrderError
from ..offline.support import FEW_TRANSITIONS, check_transitions, count_transitions
from ..selection.selector import ActivePolicySelector
from ._cache import compute_fqe, compute_model_based, fingerprint_actions, support_feature
from .checkpoints import Candidate, CandidateSet, CheckpointSkippedWarning
from .datasets import DatasetSource, conform_actions, dataset_id, load_dataset, resolve_dataset
from .factories import UserFunctionError, resolve_env
from .loggers import SelectionLogger, check_logger_kind, make_logger, trace_entry
from .loop import episode_seed, run_episodes
from .recording import SelectionRecorder
from .rollouts import RolloutRunner
from .rundir import LoadedRun, RunDir, load_run
from .settings import RunOptions, RunSettings, split_overrides
from .store import SelectionStore

__all__ = [
    "LoadedRun",
    "RunDir",
    "RunOptions",
    "RunSettings",
    "SelectionResult",
    "SelectionRun",
    "deploy_decision",
    "load_candidates",
    "load_run",
    "load_selector",
    "rewrite_report",
    "select_checkpoints",
]


@dataclass
class SelectionResult:
    """Outcome of a selection run (:meth:`SelectionRun.finish`, :func:`select_checkpoints`).

    Attributes:
        recommended: id of the recommended candidate.
        recommended_path: absolute path of its checkpoint.
        recommended_index: its index among the candidates.
        posterior_mean: posterior mean of its value.
        posterior_std: posterior standard deviation of its value.
        probability_best: posterior probability that it is the best candidate.
        num_rollouts: returns in the log (at most `budget`).
        stopped_early: whether `stop_when_confident` ended the loop.
        stop_reason: why it ended early: `"confident"` (the deploy rule's candidate is
            within the tolerance of the best with that probability) or `"none_qualifies"`
            (with `must_beat`: every candidate is below the bar with that probability);
            `None` when it did not.
        candidates: the candidates, in selector order.
        skipped: `"path: reason"` of each checkpoint that could not be used.
        report_path: the written `report.json`.
        timings: seconds spent per stage in this call.
        selector: the selector, with every return observed.
        report: the content of `report.json`; `report["candidates"][k]` is candidate `k`'s
            row (its OPE value and error, posterior, returns), in selector order.
        decision: the deploy rule's decision (:func:`deploy_decision`: `rule`, `must_beat`,
            `confidence`, `candidate`, `name`, `qualifies`, `expected_regret`,
            `probability_above` per candidate); with
            `must_beat` and no candidate that clears it, `recommended`,
            `recommended_path` and `recommended_index` are `None` and the posterior
            fields describe the arg-max of the posterior mean.
    """

    recommended: str | None
    recommended_path: Path | None
    recommended_index: int | None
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
    report: dict[str, Any] = field(default_factory=dict, repr=False)
    decision: dict[str, Any] = field(default_factory=dict)
    stop_reason: str | None = None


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
    directory = Path(checkpoint_dir).expanduser().absolute()
    if not directory.is_dir():
        raise ArgumentError(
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
        raise ArgumentError(
            f"Found no usable checkpoint in {str(directory)!r}"
            + (f" ({len(skipped)} skipped: {skipped[0]})" if skipped else "")
            + "; check the directory and `policy_factory`."
        )
    return cands, skipped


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


# ------------------------------------------------------------------- the run


class SelectionRun:
    """One selection run as steps: :meth:`prepare`, :meth:`offline`, :meth:`online`, :meth:`finish`.

    Args:
        checkpoint_dir: directory of TorchRL checkpoints (scanned recursively).

    Keyword Args:
        policy_factory: `() -> nn.Module` (or `"module:function"`) building a
            fresh policy of the checkpoints' architecture.
        dataset: offline data for FQE and fingerprints: a replay buffer, a
            TensorDict of transitions, a directory written by `rb.dumps`,
            `"mcap:PATH_OR_GLOB"` (with `dataset_options={"spec": ...}`) or a
            `"module:function"` loader (see :mod:`torchrl_aops.workflow.datasets`).
        out_dir: where the state, caches and report go (a :class:`RunDir` or a path).
        settings: what gives the returns their meaning (:class:`RunSettings`; must
            match on resume).
        options: how the budget is spent (:class:`RunOptions`; may change on resume).
        resume: continue the run recorded in `out_dir` (raising `budget` is allowed).
        dataset_options: options of the dataset's scheme (`mcap`: `spec`, `strict`).
        true_values: known values of the candidates in selector order, for the report's
            regret (may be set after :meth:`prepare`, once the order is known).
        recorder: a :class:`~torchrl_aops.workflow.recording.SelectionRecorder`
            receiving every episode, the posterior after every return and `report.png`;
            the caller closes it.
        logger: a TorchRL logger (:class:`torchrl.record.loggers.Logger`; the caller
            closes it) or a kind (`"csv"`, `"tensorboard"`, `"wandb"`, `"mlflow"`,
            `"trackio"`; made when the online step starts, closed with the run) receiving
            each trace entry as `aops/...` scalars and, at the end, the report's table
            and `report.png` (:class:`~torchrl_aops.workflow.loggers.SelectionLogger`).
        logger_dir: where a logger given by kind writes (default: `out_dir/logs`).
        exp_name: its experiment name (default `"select"`; a resumed run with the same
            name continues the same series).
        trust_pickles: read checkpoints and a dataset directory with loaders
            that unpickle (only for files you trust; see `docs/security.md`).
        follow_symlinks: read checkpoints that symlinks lead to outside `checkpoint_dir`.
        **overrides: fields of :class:`RunSettings` or :class:`RunOptions` (`env=`,
            `budget=`, `gamma=`, ...), applied over `settings` and `options`.

    The steps run in order, each once (:meth:`online` may run again with new options);
    the state lives on the object. Use it as a context manager, or call :meth:`close`,
    to release the store's lock if a step fails.

    Attributes:
        run_dir: the output directory (:class:`RunDir`).
        candidates: the candidates in selector order (after :meth:`prepare`).
        policies: their loaded policies, in the same order.
        skipped: `"path: reason"` of each checkpoint that could not be used.
        selector: the selector (after :meth:`offline`).
        timings: seconds per stage.
    """

    def __init__(
        self,
        checkpoint_dir: str | os.PathLike,
        *,
        policy_factory: Callable[[], torch.nn.Module] | str,
        dataset: Any,
        out_dir: str | os.PathLike | RunDir,
        settings: RunSettings | None = None,
        options: RunOptions | None = None,
        resume: bool = False,
        dataset_options: Mapping[str, Any] | None = None,
        true_values: Sequence[float] | None = None,
        recorder: SelectionRecorder | None = None,
        logger: Any = None,
        logger_dir: str | os.PathLike | None = None,
        exp_name: str | None = None,
        trust_pickles: bool = False,
        follow_symlinks: bool = False,
        **overrides: Any,
    ) -> None:
        self.settings, self.options = split_overrides(settings, options, overrides)
        self._log_spec = _logger_spec(logger, logger_dir, exp_name)
        if recorder is not None and self.options.backend == "ray":
            raise ArgumentError(
                "Expected a local backend ('thread' or 'process') with `recorder`: Ray workers do "
                "not send trajectories back; record with --backend thread."
            )
        self.checkpoint_dir = Path(checkpoint_dir).expanduser().absolute()
        self.run_dir = RunDir(out_dir)
        self.policy_factory = policy_factory
        self.dataset = dataset
        self.resume = bool(resume)
        self.dataset_options = dataset_options
        self.true_values = true_values
        self.recorder = recorder
        self.trust_pickles = trust_pickles
        self.follow_symlinks = follow_symlinks
        self.timings: dict[str, float] = {}
        self.skipped: tuple[str, ...] = ()
        self.candidates: tuple[Candidate, ...] = ()
        self.policies: list[torch.nn.Module] = []
        self.selector: ActivePolicySelector | None = None
        self.stopped = False
        self.stop_reason: str | None = None  # "confident" / "none_qualifies" once stopped
        self.data_transitions: int | None = None
        self.warnings: list[str] = []  # for the report: what the user should know of the run
        self._say = _say if self.options.progress else (lambda _msg: None)
        self._t0 = time.perf_counter()
        self._store: SelectionStore | None = None
        self._data: Any = None
        self._cache_tag = ""
        self._new_from = 0  # candidates from this index on are not in the store yet
        self._next_seed: int | None = None
        self._diagnostics: dict[str, list[Any]] = {}  # OPE diagnostics by record key
        self._log: SelectionLogger | None = None

    # ------------------------------------------------------------- lifecycle

    def __enter__(self) -> SelectionRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the store (and its lock) and a logger made by kind; the run can be resumed."""
        self._close_store()
        if self._log is not None:
            self._log.close()
            self._log = None

    def _close_store(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None

    @property
    def ids(self) -> list[str]:
        """The candidates' ids, in selector order."""
        return [c.id for c in self.candidates]

    @property
    def store(self) -> SelectionStore:
        """The run's store (open between :meth:`prepare` and :meth:`finish`)."""
        if self._store is None:
            raise OrderError("The run's store is not open: call prepare() first.")
        return self._store

    # ---------------------------------------------------------------- prepare

    def prepare(self) -> SelectionRun:
        """Check the inputs, read the data and the candidates, open the state (resume rules).

        Everything that can be checked cheaply is checked here, before FQE: the env
        (built once), the data, the candidates and how they fit together. A refused
        call leaves nothing behind.

        Raises:
            ValueError: bad inputs, no usable checkpoint, an `out_dir` that already
                holds returns without `resume`, or a resumed run whose settings or
                candidates differ.
        """
        if self.run_dir.holds_legacy_state_only() and not self.resume:
            raise ArgumentError(
                f"Output directory {str(self.run_dir.path)!r} holds a selection run of "
                "torchrl_aops 0.1; pass resume=True (--resume) to migrate and continue it, or "
                "choose another output directory."
            )
        created = self.run_dir.check_writable()
        try:
            loaded, data_id = self._read_inputs()
        except BaseException:
            if created:
                self.run_dir.remove_if_empty()  # a refused call leaves nothing behind
            raise
        self._store = self.run_dir.open_store()
        try:
            self._open_state(loaded, data_id)
        except BaseException:
            self.close()
            raise
        self.timings["load_s"] = time.perf_counter() - self._t0
        return self

    def _check_data_size(self, data: Any) -> None:
        """Too few transitions for the estimates: refused; few: a warning in the report."""
        n = check_transitions(count_transitions(data), "the off-policy estimates (`dataset`)")
        self.data_transitions = n
        if n < FEW_TRANSITIONS:
            self.warnings.append(
                f"the offline data holds {n} transitions (fewer than {FEW_TRANSITIONS}): the "
                "off-policy estimates and their error bars rest on little data"
            )
            self._say(f"warning: {self.warnings[-1]}")

    def _read_inputs(self) -> tuple[dict[str, torch.nn.Module], str]:
        """The env probed, the data read, the checkpoints scanned and their policies checked."""
        env = self.settings.env
        probe_env = None
        try:
            dataset = resolve_dataset(self.dataset, options=self.dataset_options)
            self._env_factory = resolve_env(env)
            probe_env = _build_env(self._env_factory, env)
            self._say("reading the dataset")
            if isinstance(dataset, DatasetSource):
                data = dataset.load()  # bad data fails here, before any state is written
            else:
                data = load_dataset(dataset, trust_pickles=self.trust_pickles)
            data_id = dataset_id(data)
            data = conform_actions(data, action_spec=probe_env.action_spec)  # integer or one-hot
            self._check_data_size(data)
            self._cache_tag = dataset.cache_key if isinstance(dataset, DatasetSource) else data_id
            self._data = data
            self._say("scanning the checkpoints")
            cands, skipped = load_candidates(
                self.checkpoint_dir,
                self.policy_factory,
                trust_pickles=self.trust_pickles,
                follow_symlinks=self.follow_symlinks,
            )
            loaded = {c.id: cands.load(c.id) for c in cands.present}
            for cid, reason in _check_policies(loaded, data, probe_env, env).items():
                skipped = (*skipped, f"{cands[cid].path}: {reason}")
                del loaded[cid]
            if not loaded:
                raise ArgumentError(
                    f"Found no usable checkpoint in {str(self.checkpoint_dir)!r}; every one was "
                    f"skipped (first: {skipped[0]})."
                )
        finally:
            if probe_env is not None and not getattr(probe_env, "is_closed", True):
                probe_env.close()
        self._cands, self.skipped = cands, skipped
        return loaded, data_id

    def _open_state(self, loaded: Mapping[str, torch.nn.Module], data_id: str) -> None:
        """Apply the resume rules, record the settings and fix the candidates' order."""
        store, where = self.store, self.run_dir.state_file
        if store.num_logged == 0 and store.candidate_ids:  # retracted returns count here
            # A run that failed before its first return: start it again in
            # place; the FQE and fingerprint caches are keyed and stay valid.
            store.clear()
            self._say(
                f"{self.run_dir.path}: the previous run recorded no return; starting it again "
                "in place"
            )
        elif store.num_logged and not self.resume:
            raise ArgumentError(
                f"Output directory {str(self.run_dir.path)!r} already holds a selection run "
                f"({len(store)} returns); pass resume=True (--resume) to continue it or choose "
                "another output directory."
            )
        self.settings.check_resume(store.config if store.num_logged else {}, data_id, where)
        self._check_budget(self.options.budget)
        store.update_config(
            **self.settings.record(data_id),
            checkpoint_dir=str(self.checkpoint_dir),
            budget=self.options.budget,
        )
        old_ids = store.candidate_ids
        absent = [c for c in old_ids if c not in loaded]
        if absent:
            raise ArgumentError(
                f"Expected the checkpoints of the resumed run to be present, got {len(absent)} "
                f"missing (first: {absent[0]!r}); restore them or start a new out_dir."
            )
        # Checkpoints that appeared since the run started join it as new candidates.
        ids = old_ids + [c for c in loaded if c not in set(old_ids)]
        self.candidates = tuple(self._cands[c] for c in ids)
        self.policies = [loaded[c] for c in ids]
        self._new_from = len(old_ids)

    def _check_budget(self, budget: int) -> None:
        if len(self.store) > budget:
            raise ArgumentError(
                f"Expected `budget` of the resumed run to be at least the {len(self.store)} "
                f"returns already recorded in {str(self.run_dir.state_file)!r}, got {budget}; "
                "pass a larger budget (or read the run with `report`)."
            )

    # ---------------------------------------------------------------- offline

    def offline(self) -> SelectionRun:
        """The OPE estimates and fingerprints (cached in the run directory); the selector."""
        ids, s = self.ids, self.settings
        estimates = self._estimates()
        t = time.perf_counter()
        self._say(f"fingerprints of {len(ids)} candidates")
        fingerprint, actions = fingerprint_actions(
            ids,
            self.policies,
            self._data,
            self.run_dir,
            num_states=s.num_states,
            seed=s.seed,
            data_id=self._cache_tag,
            fit=s.uses_support and s.trust_feature == "action",
        )
        distances = fingerprint.distances(actions)
        self.timings["fingerprint_s"] = time.perf_counter() - t
        support = None
        if s.uses_support and s.trust_feature == "disagreement":
            disagreement = self._diagnostics["model_disagreement"]
            support = _finite_or_max(
                torch.tensor(
                    [math.nan if v is None else v for v in disagreement], dtype=torch.float64
                )
            )
        elif s.uses_support:
            first = estimates["ope"] if "fqe" in s.ope else estimates["ope_model"]
            support = support_feature(
                s.trust_feature,
                ope=first,
                data=self._data,
                gamma=s.gamma,
                fingerprint=fingerprint,
                actions=actions,
            )
        if support is not None:
            estimates["ope_support"] = support
        n_old = self._new_from
        if len(ids) > n_old:
            self.store.add_candidates(
                {
                    **c.to_dict(),
                    **{key: _optional(v[j]) for key, v in estimates.items()},
                    **{key: v[j] for key, v in self._diagnostics.items()},
                }
                for j, c in enumerate(self.candidates)
                if j >= n_old
            )
            self.store.set_distances(distances)
        elif self.store.distances_missing:  # deleted since: the same inputs make them again
            self._say("the distances file is missing: writing it again from the fingerprints")
            self.store.set_distances(distances)
        self.selector = self.run_dir.selector(self.store)
        self.run_dir.save_snapshot(self.store, self.selector)
        if self.recorder is not None:
            for c, policy in zip(self.candidates, self.policies, strict=True):
                path = str(self.checkpoint_dir / c.path)
                self.recorder.add_candidate(policy, name=c.id, checkpoint=path)
        return self

    def _estimates(self) -> dict[str, torch.Tensor]:
        """Each OPE source's values and errors, `(K,)` each, by the candidate record's key.

        Their diagnostics (FQE's TD error, divergence and steps, the model's
        disagreement) go to `self._diagnostics`, by record key (`fqe_td_error`, ...).
        """
        ids, s = self.ids, self.settings
        common = dict(gamma=s.gamma, seed=s.seed, progress=self.options.progress,
                      data_id=self._cache_tag)  # fmt: skip
        out: dict[str, torch.Tensor] = {}
        computed = []
        if "fqe" in s.ope:
            t = time.perf_counter()
            self._say(f"FQE of {len(ids)} candidates")
            fqe = compute_fqe(
                ids, self.policies, self._data, self.run_dir, fqe_kwargs=s.fqe, **common
            )
            computed.append(("fqe", "ope", fqe))
            self.timings["fqe_s"] = time.perf_counter() - t
        if "model" in s.ope:
            t = time.perf_counter()
            self._say(f"model-based OPE of {len(ids)} candidates")
            model = compute_model_based(
                ids, self.policies, self._data, self.run_dir, model_kwargs=s.model, **common
            )
            computed.append(("model", "ope_model", model))
            self.timings["model_s"] = time.perf_counter() - t
        self._diagnostics = {}
        for name, key, est in computed:
            out[key], out[f"{key}_stderr"] = est.value, est.stderr
            for diag, values in est.diagnostics.items():
                self._diagnostics[f"{name}_{diag}"] = values
        return out

    # ----------------------------------------------------------------- online

    def online(self, options: RunOptions | None = None) -> SelectionRun:
        """Spend the budget: suggest, run, record and observe, until done or confident.

        Args:
            options: new options for this call (a larger budget, other workers, ...);
                the run's own by default.
        """
        if self.selector is None:
            raise OrderError("Call offline() before online().")
        if options is not None:
            self._check_budget(options.budget)
            self.store.update_config(budget=options.budget)
            self.options = options
        opts, t = self.options, time.perf_counter()
        self._open_logger()
        self._recover_trace()
        self.stop_reason = opts.stop_reason(self.selector) if len(self.store) else None
        self.stopped = self.stop_reason is not None
        self._reissue, self._held = _pending_slots(self.store, self.ids, self.settings.seed)
        if self._held:  # said even without progress: the run does less than its budget
            _say(
                f"{len(self._held)} episode(s) reserved by operators are still pending: they "
                "count in the budget and every suggestion conditions on them; record their "
                "returns with `torchrl-aops observe`"
            )
        runner = self._runner()
        try:
            with _progress_bar(
                opts.progress, opts.budget, min(len(self.store), opts.budget)
            ) as bar:
                self._advance = bar
                run_episodes(
                    runner,
                    self.policies,
                    budget=opts.budget,
                    done=len(self.store) + len(self._held),
                    choose=self._choose,
                    next_seed=self._take_seed,
                    record=self._record,
                    stop=lambda: self.stopped,
                )
        finally:
            runner.close()
        self.timings["rollouts_s"] = time.perf_counter() - t
        return self

    def _runner(self) -> RolloutRunner:
        s, o = self.settings, self.options
        env = s.env
        if o.backend == "ray":  # an env name travels as a string: each worker resolves it
            env = env if isinstance(env, str) else self._env_factory
        else:
            env = self._env_factory
        return RolloutRunner(
            env,
            gamma=s.gamma,
            max_steps=s.max_steps,
            num_workers=o.workers,
            backend=o.backend,
            backend_options=dict(o.backend_options) if o.backend_options else None,
            recorder=self.recorder,
        )

    def _choose(self, running: list[int]) -> int:
        """The next candidate to run: a slot of a killed run first, else the selector's pick."""
        seed = self.settings.seed
        if self._reissue:  # killed before its return: the same candidate and seed
            r = self._reissue.popleft()
            self._next_seed = episode_seed(seed, r["seed"])
            return int(r["index"])
        pending = [*running, *self._held]
        k = self.selector.suggest(pending=pending)
        info = {"source": "select", "pending": pending, "observed": len(self.store)}
        r = self.store.reserve(k, info=info)
        self._next_seed = episode_seed(seed, r["seed"])
        return k

    def _take_seed(self) -> int:
        seed, self._next_seed = self._next_seed, None
        return int(seed)

    def _record(self, k: int, res: Any) -> None:
        """A finished episode: logged, observed, snapshotted, recorded, then the stopping rule."""
        store, selector = self.store, self.selector
        obs = store.record(
            self.ids[k],
            res.discounted_return,
            seed=res.seed,
            observation_id=f"episode-{res.seed}",
            info=res.to_dict(),
        )
        selector.observe(k, res.discounted_return)
        self.run_dir.save_snapshot(store, selector)
        entry = self._trace(obs)
        self._advance(f"rollouts (best: {entry['recommended'] or 'none qualifies'})")
        self.stop_reason = self.options.stop_reason(selector)  # the trace's samples, reused
        self.stopped = self.stop_reason is not None

    def _trace(self, obs: Any) -> dict[str, Any]:
        """The trace entry after the return `obs`: stored, then logged and recorded."""
        store, selector = self.store, self.selector
        entry = trace_entry(
            selector,
            step=store.num_logged,  # never repeats, even after a retraction
            budget_used=len(store),
            budget=self.options.budget,
            candidate=obs.candidate,
            episode_return=obs.value,
            decision=self._decide()[1] if _custom_rule(self.options) else None,
        )
        entry = store.add_trace(obs.id, entry)
        if self._log is not None:
            self._log.log_step(entry)
        if self.recorder is not None:
            _record_posterior(self.recorder, selector, store.num_logged)
        return entry

    def _recover_trace(self) -> None:
        """The trace entry of the last return, if a kill came between the two.

        The selector reflects every return in the log (snapshot, then replay), so the
        entry is the posterior after it. Returns an operator recorded (`observe`) have
        no entry: `select` did not report them.
        """
        obs = self.store.observations
        if not obs or self.store.traced(obs[-1].id) or obs[-1].info.get("source") == "operator":
            return
        self._trace(obs[-1])

    def _open_logger(self) -> None:
        """The logger, made from its kind the first time the budget is spent."""
        if self._log is not None or self._log_spec is None:
            return
        logger, logger_dir, exp_name = self._log_spec
        if isinstance(logger, str):
            directory = self.run_dir.log_dir if logger_dir is None else logger_dir
            made = make_logger(logger, directory, exp_name or "select")
            self._log = SelectionLogger(made, owns=True)
        else:
            self._log = SelectionLogger(logger)

    # ----------------------------------------------------------------- finish

    def finish(self) -> SelectionResult:
        """Write the report, release the store and return the :class:`SelectionResult`."""
        from .report import report_data, save_report

        store, selector, o = self.store, self.selector, self.options
        self.timings["episodes_wall_s_all_runs"] = sum(
            float(ob.info.get("wall_time", 0.0)) for ob in store.observations
        )
        self.timings["total_s"] = time.perf_counter() - self._t0
        self.run_dir.save_snapshot(store, selector)
        records, num_rollouts, trace = list(store.candidates), len(store), list(store.trace)
        self._close_store()
        k, decision = self._decide()
        data = report_data(
            selector,
            candidates=records,
            timings=self.timings,
            true_values=self.true_values,
            metadata={
                "budget": o.budget,
                "stopped_early": self.stopped,
                "stop_reason": self.stop_reason,
                "skipped": list(self.skipped),
                "data_transitions": self.data_transitions,
                "retractions": len(store.retractions),
                **({"warnings": list(self.warnings)} if self.warnings else {}),
                "checkpoint_dir": str(self.checkpoint_dir),
                "stop_when_confident": o.stop_when_confident,
                **({"stop": o.stop_claim(selector)} if o.stop_when_confident is not None else {}),
                "workers": o.workers,
                "backend": o.backend,
                **({"deploy": decision} if _custom_rule(o) else {}),
            },
            trace=trace,
            decision=decision,
        )
        report_path = save_report(data, self.run_dir.path)
        plot = self.run_dir.report_plot_file
        if self.recorder is not None and plot.is_file():
            self.recorder.attach("report.png", plot, "image/png")
        if self._log is not None:
            self._log.log_report(data, plot)
        self.close()
        shown = selector.recommend() if k is None else k
        mean, std = selector.posterior()
        return SelectionResult(
            recommended=None if k is None else self.ids[k],
            recommended_path=None if k is None else self.checkpoint_dir / self.candidates[k].path,
            recommended_index=k,
            posterior_mean=float(mean[shown]),
            posterior_std=float(std[shown]),
            probability_best=float(selector.probability_best()[shown]),
            num_rollouts=num_rollouts,
            stopped_early=bool(self.stopped),
            stop_reason=self.stop_reason,
            candidates=self.candidates,
            skipped=self.skipped,
            report_path=report_path,
            timings=self.timings,
            selector=selector,
            report=data,
            decision=decision,
        )

    def _decide(self) -> tuple[int | None, dict[str, Any]]:
        """The candidate the deploy rule picks (`None`: none clears `must_beat`), and why."""
        o = self.options
        decision = deploy_decision(
            self.selector,
            rule=o.deploy,
            must_beat=o.must_beat,
            confidence=o.confidence,
            seed=self.settings.seed,
        )
        return decision["candidate"], decision


def deploy_decision(
    selector: ActivePolicySelector,
    *,
    rule: str = "mean",
    must_beat: float | None = None,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """What the deploy rule decides on the posterior now (`report.json`'s `metadata.deploy`).

    Args:
        selector: the selector, with its returns observed.

    Keyword Args:
        rule: `"mean"` (the arg-max of the posterior mean) or `"lcb"` (of the lower bound).
        must_beat: the bar a deployed candidate must clear with probability `confidence`.
        confidence: the probability of `"lcb"` and of `must_beat`.
        seed: seeds the joint samples of the expected regret (the run's seed, so a report
            rewritten later from the saved state decides the same).

    Returns:
        `rule`, `must_beat`, `confidence`; `candidate` (its index, `None` when none clears
        the bar), `name`, `qualifies`, `expected_regret` (of the decision; against the best
        of the candidates and the bar with `must_beat`) and `probability_above` (per
        candidate, in selector order; `None` without a bar).

    Examples:
        >>> sel = ActivePolicySelector([[0.0, 1.0], [1.0, 0.0]], ope=[1.0, 2.0], names=["a", "b"])
        >>> d = deploy_decision(sel, must_beat=1e6)
        >>> d["candidate"], d["qualifies"], len(d["probability_above"])
        (None, False, 2)
    """
    out: dict[str, Any] = {"rule": rule, "must_beat": must_beat, "confidence": confidence}
    gen = torch.Generator().manual_seed(int(seed))  # the selector's stream is left alone
    if rule == "mean" and must_beat is None:  # the paper's rule
        k: int | None = selector.recommend()
        regret, above = selector.expected_regret(), None
    elif must_beat is None:
        post = selector.joint_posterior()
        k = post.deploy(rule, confidence=confidence)  # type: ignore[arg-type]
        regret, above = post.expected_regret(k, generator=gen), None
    else:
        d = selector.joint_posterior().must_beat(
            must_beat,
            confidence,
            rule=rule,  # type: ignore[arg-type]
            generator=gen,
        )
        k, regret = d.candidate, d.expected_regret
        above = [float(p) for p in d.probability_above]
    return {
        **out,
        "candidate": k,
        "name": None if k is None else selector.names[k],
        "qualifies": k is not None,
        "expected_regret": float(regret),
        "probability_above": above,
    }


def rewrite_report(out_dir: str | os.PathLike) -> tuple[LoadedRun, dict[str, Any]]:
    """Rewrite `report.json` and `report.png` from the saved state of a run (`torchrl-aops report`).

    The deploy rule, bar and confidence are those the run recorded (`report.json`'s
    `metadata.deploy`; the paper's rule when there is none) and the decision is made
    again on the posterior of the saved state, with the run's seed: on a finished run it
    is the run's own. The run's `metadata` and `timings` are carried over.

    Returns:
        The run (:func:`load_run`) and the report's content.

    Raises:
        ValueError: `out_dir` holds no selection state, or one without distances yet.
    """
    from .report import report_data, save_report

    run = load_run(out_dir)
    previous = _previous_report(RunDir(out_dir).report_file)
    metadata = dict(previous.get("metadata") or {})
    rule = metadata.get("deploy") or {}
    decision = deploy_decision(
        run.selector,
        rule=rule.get("rule", "mean"),
        must_beat=rule.get("must_beat"),
        confidence=rule.get("confidence", RunOptions.confidence),
        seed=int(run.config.get("seed", RunSettings.seed)),
    )
    data = report_data(
        run.selector,
        candidates=run.candidates,
        timings=previous.get("timings"),
        metadata={
            **metadata,
            "retractions": run.retractions,
            **({"deploy": decision} if rule else {}),
        },
        trace=run.trace,
        decision=decision,
    )
    save_report(data, out_dir)
    return run, data


def _previous_report(path: Path) -> dict[str, Any]:
    """The content of the `report.json` a run wrote (`{}`: none, or not one we can read)."""
    if not path.is_file():
        return {}
    from ._safe_read import read_json

    try:
        data = read_json(path)
    except ValueError as err:
        _say(f"{err} Rewriting it with the paper's deploy rule.")
        return {}
    return data if isinstance(data, dict) else {}


# ------------------------------------------------------------------ main entry


def select_checkpoints(
    checkpoint_dir: str | os.PathLike,
    *,
    policy_factory: Callable[[], torch.nn.Module] | str,
    env: str | Callable[[], Any],
    dataset: Any,
    budget: int,
    out_dir: str | os.PathLike,
    gamma: float = RunSettings.gamma,
    seed: int = RunSettings.seed,
    num_states: int = RunSettings.num_states,
    stop_when_confident: float | None = RunOptions.stop_when_confident,
    resume: bool = False,
    workers: int = RunOptions.workers,
    progress: bool = RunOptions.progress,
    fqe_kwargs: Mapping[str, Any] | None = None,
    selector_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = RunSettings.max_steps,
    true_values: Sequence[float] | None = None,
    backend: str = RunOptions.backend,
    backend_options: Mapping[str, Any] | None = RunOptions.backend_options,
    trust_pickles: bool = False,
    follow_symlinks: bool = False,
    dataset_options: Mapping[str, Any] | None = None,
    recorder: SelectionRecorder | None = None,
    logger: Any = None,
    logger_dir: str | os.PathLike | None = None,
    exp_name: str | None = None,
    trust_feature: str = RunSettings.trust_feature,
    ope: Sequence[str] = RunSettings.ope,
    model_kwargs: Mapping[str, Any] | None = None,
    deploy: str = RunOptions.deploy,
    must_beat: float | None = RunOptions.must_beat,
    confidence: float = RunOptions.confidence,
    tolerance: float | None = RunOptions.tolerance,
    stop_rule: str = RunOptions.stop_rule,
    return_bounds: tuple[float, float] | None = RunOptions.return_bounds,
) -> SelectionResult:
    """Pick the checkpoint to deploy with at most `budget` online episodes.

    A :class:`SelectionRun` from start to end: the arguments are those of
    :class:`SelectionRun`, :class:`RunSettings` (`env`, `gamma`, `seed`, `num_states`,
    `max_steps`, `fqe_kwargs`, `selector_kwargs`, `trust_feature`, `ope` (the OPE sources:
    `("fqe",)`, `("model",)` or both), `model_kwargs` (the model-based estimate's
    settings); they must match on resume) and
    :class:`RunOptions` (`budget`, `workers`, `backend`, `backend_options`,
    `stop_when_confident`, `tolerance`, `stop_rule`, `return_bounds`, `progress`,
    `deploy`, `must_beat`, `confidence`; they may change). A run that recorded no return
    yet is started again in place, with or without `resume`.

    Returns:
        A :class:`SelectionResult`.

    Raises:
        ValueError: bad arguments, no usable checkpoint, an `out_dir` that
            already holds returns without `resume=True`, a resumed run whose
            settings or candidates differ, an env that cannot be built or does
            not fit the policies, or unreadable inputs (the file is named).
    """
    settings = RunSettings(
        env=env,
        gamma=gamma,
        seed=seed,
        num_states=num_states,
        max_steps=max_steps,
        fqe=fqe_kwargs or {},
        selector=selector_kwargs or {},
        trust_feature=trust_feature,  # type: ignore[arg-type]
        ope=tuple(ope),
        model=model_kwargs or {},
    )
    options = RunOptions(
        budget=budget, workers=workers, backend_options=backend_options,
        stop_when_confident=stop_when_confident, tolerance=tolerance,
        return_bounds=return_bounds, progress=progress, must_beat=must_beat,
        confidence=confidence, backend=backend, stop_rule=stop_rule,  # type: ignore[arg-type]
        deploy=deploy,  # type: ignore[arg-type]
    )  # fmt: skip
    with SelectionRun(
        checkpoint_dir,
        policy_factory=policy_factory,
        dataset=dataset,
        out_dir=out_dir,
        settings=settings,
        options=options,
        resume=resume,
        dataset_options=dataset_options,
        true_values=true_values,
        recorder=recorder,
        logger=logger,
        logger_dir=logger_dir,
        exp_name=exp_name,
        trust_pickles=trust_pickles,
        follow_symlinks=follow_symlinks,
    ) as run:
        return run.prepare().offline().online().finish()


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


def _say(message: str) -> None:
    print(f"torchrl-aops: {message}", file=sys.stderr, flush=True)


def _build_env(env_factory: Callable[[], Any], env: Any) -> Any:
    from torchrl.envs import EnvBase

    name = env if isinstance(env, str) else getattr(env, "__name__", repr(env))
    try:
        built = env_factory()
    except UserFunctionError:
        raise  # names --env and the function already
    except Exception as err:
        raise ArgumentError(
            f"Could not build the env {name!r} given as `env`: {type(err).__name__}: "
            f"{' '.join(str(err).split())[:300]}"
        ) from err
    if not isinstance(built, EnvBase):
        raise ArgumentError(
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
        raise ArgumentError(
            f"Expected the dataset to hold the observations of env {name!r} ({obs_keys}), "
            f"got no {missing}; check `dataset` and `env`."
        )
    for key in obs_keys:
        want, got = env.observation_spec[key].shape, sample.get(key).shape[1:]
        if got != want:
            raise ArgumentError(
                f"Expected the dataset's observation {key!r} to have the shape {tuple(want)} of "
                f"env {name!r}, got {tuple(got)}; check `dataset` and `env`."
            )
    shape = env.action_spec.shape
    if action_key in sample.keys() and sample.get(action_key).shape[1:] != shape:
        raise ArgumentError(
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
            raise ArgumentError(
                f"Expected the policies to act in env {name!r}; the first one fails on its "
                f"reset state: {type(err).__name__}: {' '.join(str(err).split())[:300]}"
            ) from err
        if tuple(act.shape[-len(shape) :] if len(shape) else ()) != tuple(shape):
            raise ArgumentError(
                f"Expected the policies' actions to have the shape {tuple(shape)} of env "
                f"{name!r}'s action spec, got {tuple(act.shape)}."
            )
    return bad


def _logger_spec(logger: Any, logger_dir: Any, exp_name: Any) -> tuple[Any, Any, Any] | None:
    """`(logger, logger_dir, exp_name)` checked before any work; `None` without a logger."""
    if logger is None:
        if logger_dir is not None or exp_name is not None:
            raise ArgumentError(
                "Expected `logger` (a kind such as 'tensorboard') with `logger_dir` or "
                "`exp_name`; pass it, or leave them out."
            )
        return None
    if not isinstance(logger, str):
        if logger_dir is not None or exp_name is not None:
            raise ArgumentError(
                "Expected `logger_dir` and `exp_name` only with a logger kind: a logger "
                "object has its own directory and name."
            )
        SelectionLogger(logger)  # a TypeError now for anything that cannot log scalars
        return logger, None, None
    check_logger_kind(logger)
    if exp_name is not None and (not isinstance(exp_name, str) or not exp_name.strip()):
        raise ArgumentError(f"Expected `exp_name` to be a non-empty string, got {exp_name!r}.")
    directory = None if logger_dir is None else Path(logger_dir).expanduser().absolute()
    if directory is not None and directory.exists() and not directory.is_dir():
        raise ArgumentError(
            f"Expected `logger_dir` {str(directory)!r} to be a directory; it is a file."
        )
    return logger, directory, exp_name


def _record_posterior(recorder: SelectionRecorder, selector: ActivePolicySelector, n: int) -> None:
    mean, std = selector.posterior()
    recorder.record_posterior(
        names=selector.names,
        mean=mean.tolist(),
        std=std.tolist(),
        probability_best=selector.probability_best().tolist(),
        num_observations=n,
    )


def _optional(x: torch.Tensor) -> float | None:
    """A record's number: `None` for nan (no estimate)."""
    return None if torch.isnan(x) else float(x)


def _finite_or_max(x: torch.Tensor) -> torch.Tensor:
    """`x` with its nans (diverged rollouts) set to its largest finite value (or 0)."""
    finite = torch.isfinite(x)
    top = x[finite].max() if finite.any() else torch.zeros((), dtype=x.dtype)
    return torch.where(finite, x, top)


def _custom_rule(options: RunOptions) -> bool:
    """Whether the run decides by another rule than the posterior mean's arg-max."""
    return options.deploy != "mean" or options.must_beat is not None
