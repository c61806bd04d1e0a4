"""One selection run as an object with steps: scan, FQE, fingerprints, active rollouts, report.

:class:`SelectionRun` is what the `torchrl-aops select` command runs
(:func:`~torchrl_aops.workflow.run.front.select_checkpoints` in one call):

1. :meth:`~SelectionRun.prepare`: the inputs checked and read once (the candidates of a
   checkpoint directory, :class:`~torchrl_aops.workflow.checkpoints.CandidateSet`, each
   policy loaded and run on the data), then the state opened under the resume rule;
2. :meth:`~SelectionRun.offline`: each policy's value estimated offline (FQE, and the
   model-based estimate with `ope=("fqe", "model")`) and its actions fingerprinted on
   states of the offline dataset, all cached in `out_dir` under the candidate ids, so a
   rerun or a resumed run does not recompute them; then the selector (with `ope_wait >
   0` the estimates train in a background process and join it mid-run);
3. :meth:`~SelectionRun.online`: the active loop: the selector suggests policies, a
   :class:`~torchrl_aops.workflow.rollouts.RolloutRunner` plays their episodes (up to
   `workers` at a time; a worker that finishes gets its next policy at once, chosen with
   the still-running ones as pending), every return is written to the run's
   :class:`~torchrl_aops.workflow.state.store.SelectionStore` before the next step, and
   a snapshot of the selector is saved next to it;
4. :meth:`~SelectionRun.finish`: `report.json` and `report.png`
   (:func:`torchrl_aops.workflow.report.write_report`).

After every return the run takes a trace entry (the recommendation, its posterior,
P(best), the expected regret, the budget used;
:func:`~torchrl_aops.workflow.loggers.trace_entry`), writes it to the store and, with
`logger=`, logs it to a TorchRL logger
(:class:`~torchrl_aops.workflow.loggers.SelectionLogger`); `report.json` holds them
all under `"trace"`.

A run killed at any point resumes with `resume=True`: the selector is restored from its
last snapshot (not rebuilt by replaying every return, which would refit its
hyper-parameters differently) and only the returns recorded after the snapshot are
replayed. Every episode has a slot in the store's reservations, numbered in the order
they are reserved (by `select` and by operator `suggest` calls alike), and slot `n` is
played with episode seed :func:`~torchrl_aops.workflow.loop.episode_seed` `(seed, n)`.
An episode that was running when the process died is played again first, with its
slot's candidate and seed, so the log ends with exactly `budget` returns, none lost or
counted twice. Slots that operators reserved and have not observed yet count in the
budget, and every suggestion conditions on them as on running episodes.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ..._progress import progress_bar
from ...errors import ArgumentError, OrderError
from ...selection.selector import ActivePolicySelector
from .._cache import fingerprint_actions
from ..checkpoints import Candidate
from ..loggers import SelectionLogger, trace_entry
from ..loop import episode_seed, run_episodes
from ..recording import SelectionRecorder
from ..rundir import RunDir
from ..settings import RunOptions, RunSettings, split_overrides
from ..state._records import ope_sources
from ..state.store import SelectionStore
from ._background import BackgroundEstimates, arrival_note, offline_estimates
from ._inputs import logger_spec, open_logger, read_inputs
from ._offline import optional, support_values
from ._online import custom_rule, decide, make_runner, pending_slots, record_posterior
from ._result import SelectionResult
from ._say import say

__all__ = ["SelectionResult", "SelectionRun"]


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
        self._log_spec = logger_spec(logger, logger_dir, exp_name)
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
        self._say = say if self.options.progress else (lambda _msg: None)
        self._t0 = time.perf_counter()
        self._store: SelectionStore | None = None
        self._data: Any = None
        self._cache_tag = ""
        self._new_from = 0  # candidates from this index on are not in the store yet
        self._next_seed: int | None = None
        self._diagnostics: dict[str, list[Any]] = {}  # OPE diagnostics by record key
        self._log: SelectionLogger | None = None
        self._background: BackgroundEstimates | None = None
        self._held: list[int] = []

    # ------------------------------------------------------------- lifecycle

    def __enter__(self) -> SelectionRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the store (and its lock) and a logger made by kind; the run can be resumed."""
        if self._background is not None:
            self._background.close()
            self._background = None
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

    @property
    def _selector(self) -> ActivePolicySelector:
        assert self.selector is not None, "the selector is built by offline(), the step before"
        return self.selector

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

    def _read_inputs(self) -> tuple[dict[str, torch.nn.Module], str]:
        """The inputs checked and read once (`_inputs.read_inputs`), kept on the run."""
        inputs = read_inputs(
            self.checkpoint_dir,
            policy_factory=self.policy_factory,
            dataset=self.dataset,
            env=self.settings.env,
            dataset_options=self.dataset_options,
            trust_pickles=self.trust_pickles,
            follow_symlinks=self.follow_symlinks,
            say=self._say,
        )
        self._env_factory, self._data = inputs.env_factory, inputs.data
        self._cache_tag, self.data_transitions = inputs.cache_tag, inputs.transitions
        self.warnings.extend(inputs.warnings)
        self._cands, self.skipped = inputs.candidates, inputs.skipped
        return inputs.policies, inputs.data_id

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
        """The OPE estimates and fingerprints (cached in the run directory); the selector.

        With `ope_wait > 0` the estimates not yet cached train in the background
        (:class:`~torchrl_aops.workflow.run._background.BackgroundEstimates`) and the
        selector starts from the fingerprints alone; they join it in :meth:`online`.
        """
        ids, s = self.ids, self.settings
        hold = not ope_sources(self.store.candidates)  # not joined yet: held back by the rule
        found, self._background = offline_estimates(
            ids, self.policies, self._data, self.run_dir, s, self.options,
            cache_tag=self._cache_tag, say=self._say, timings=self.timings, hold=hold,
        )  # fmt: skip
        estimates, self._diagnostics = found if found is not None else ({}, {})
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
        support = support_values(
            s, estimates, self._diagnostics, data=self._data, fingerprint=fingerprint,
            actions=actions,
        )  # fmt: skip
        if support is not None:
            estimates["ope_support"] = support
        n_old = self._new_from
        # Estimates of candidates the store holds without them (they arrived in the cache
        # after a kill) are written too.
        first = 0 if estimates and hold else n_old
        if len(ids) > first:
            self._store_estimates(estimates, first)
        if len(ids) > n_old:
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

    def _store_estimates(self, estimates: Mapping[str, Any], first: int) -> None:
        """Write the candidates from `first` on: new ones whole, the others' estimates."""
        self.store.add_candidates(
            {
                **(c.to_dict() if j >= self._new_from else {"id": c.id}),
                **{key: optional(v[j]) for key, v in estimates.items()},
                **{key: v[j] for key, v in self._diagnostics.items()},
            }
            for j, c in enumerate(self.candidates)
            if j >= first
        )

    def _join_estimates(self, running: int, *, final: bool = False) -> None:
        """The background estimates into the store and the selector, once they are in (or
        once `ope_wait`'s share of the budget has started: then waiting for them)."""
        bg = self._background
        started = len(self.store) + running + len(self._held)
        if bg is None or not bg.due(started, self.options, final=final):
            return
        estimates, self._diagnostics = bg.result(self.timings)
        self._background = None
        self._store_estimates(estimates, 0)
        self.store.update_config(ope_arrival=bg.arrival(len(self.store), self._t0))
        self.selector = self.run_dir.selector(self.store)  # rebuilt: a new source
        self.run_dir.save_snapshot(self.store, self.selector)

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
        if self._log is None:  # made from its kind the first time the budget is spent
            self._log = open_logger(self._log_spec, self.run_dir.log_dir)
        self._recover_trace()
        self.stop_reason = opts.stop_reason(self.selector) if len(self.store) else None
        self.stopped = self.stop_reason is not None
        self._reissue, self._held = pending_slots(self.store, self.ids, self.settings.seed)
        if self._held:  # said even without progress: the run does less than its budget
            say(
                f"{len(self._held)} episode(s) reserved by operators are still pending: they "
                "count in the budget and every suggestion conditions on them; record their "
                "returns with `torchrl-aops observe`"
            )
        runner = make_runner(self.settings, opts, self._env_factory, self.recorder)
        try:
            with progress_bar(
                opts.progress, opts.budget, "rollouts", completed=min(len(self.store), opts.budget),
                columns="count", transient=False,
            ) as advance:  # fmt: skip
                self._advance = advance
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

    def _choose(self, running: list[int]) -> int:
        """The next candidate to run: a slot of a killed run first, else the selector's pick."""
        seed = self.settings.seed
        if self._reissue:  # killed before its return: the same candidate and seed
            r = self._reissue.popleft()
            self._next_seed = episode_seed(seed, r["seed"])
            return int(r["index"])
        self._join_estimates(len(running))
        self.timings.setdefault("first_episode_s", time.perf_counter() - self._t0)
        pending = [*running, *self._held]
        k = self._selector.suggest(pending=pending)
        info = {"source": "select", "pending": pending, "observed": len(self.store)}
        r = self.store.reserve(k, info=info)
        self._next_seed = episode_seed(seed, r["seed"])
        return k

    def _take_seed(self) -> int:
        seed, self._next_seed = self._next_seed, None
        assert seed is not None  # `_choose` set it for this episode
        return int(seed)

    def _record(self, k: int, res: Any) -> None:
        """A finished episode: logged, observed, snapshotted, recorded, then the stopping rule."""
        store, selector = self.store, self._selector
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
        ope = self._background.note() if self._background is not None else ""  # its progress
        self._advance(1, f"rollouts (best: {entry['recommended'] or 'none qualifies'}{ope})")
        self.stop_reason = self.options.stop_reason(selector)  # the trace's samples, reused
        self.stopped = self.stop_reason is not None

    def _trace(self, obs: Any) -> dict[str, Any]:
        """The trace entry after the return `obs`: stored, then logged and recorded."""
        store, selector = self.store, self._selector
        entry = trace_entry(
            selector,
            step=store.num_logged,  # never repeats, even after a retraction
            budget_used=len(store),
            budget=self.options.budget,
            candidate=obs.candidate,
            episode_return=obs.value,
            decision=self._decide()[1] if custom_rule(self.options) else None,
        )
        entry = store.add_trace(obs.id, entry)
        if self._log is not None:
            self._log.log_step(entry)
        if self.recorder is not None:
            record_posterior(self.recorder, selector, store.num_logged)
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

    # ----------------------------------------------------------------- finish

    def finish(self) -> SelectionResult:
        """Write the report, release the store and return the :class:`SelectionResult`."""
        from ..report import report_data, save_report

        self._join_estimates(0, final=True)
        store, selector, o = self.store, self._selector, self.options
        self.timings["episodes_wall_s_all_runs"] = sum(
            float(ob.info.get("wall_time", 0.0)) for ob in store.observations
        )
        self.timings["total_s"] = time.perf_counter() - self._t0
        self.run_dir.save_snapshot(store, selector)
        records, num_rollouts, trace = list(store.candidates), len(store), list(store.trace)
        arrival = store.config.get("ope_arrival")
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
                **arrival_note(self.settings, o, arrival, bool(ope_sources(records))),
                **({"deploy": decision} if custom_rule(o) else {}),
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
        return decide(self._selector, self.options, self.settings.seed)
