"""A selection run in one call: :func:`select_checkpoints`, and the run's pieces read back.

:func:`select_checkpoints` is :class:`~torchrl_aops.workflow.run.steps.SelectionRun`
from start to end, its settings as keyword arguments; :func:`load_candidates` scans a
checkpoint directory as a run does, and :func:`load_selector` reads back the selector of
a run's output directory.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from ...selection.selector import ActivePolicySelector
from ..recording import SelectionRecorder
from ..rundir import load_run
from ..settings import RunOptions, RunSettings, as_selector_config
from ._inputs import load_candidates
from ._result import SelectionResult
from .steps import SelectionRun

__all__ = ["load_candidates", "load_selector", "select_checkpoints"]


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
    ope_wait: float = RunOptions.ope_wait,
    ope_options: Mapping[str, Mapping[str, Any]] | None = None,
) -> SelectionResult:
    """Pick the checkpoint to deploy with at most `budget` online episodes.

    A :class:`SelectionRun` from start to end: the arguments are those of
    :class:`SelectionRun`, :class:`RunSettings` (`env`, `gamma`, `seed`, `num_states`,
    `max_steps`, `fqe_kwargs`, `selector_kwargs`, `trust_feature`, `ope` (the OPE sources:
    `("fqe",)`, `("model",)` or both), `model_kwargs`, `ope_options` (the model's and the
    other registered sources' settings); they must match on resume) and
    :class:`RunOptions` (`budget`, `workers`, `backend`, `backend_options`,
    `stop_when_confident`, `tolerance`, `stop_rule`, `return_bounds`, `progress`,
    `deploy`, `must_beat`, `confidence`, `ope_wait` (how much of the budget may run while
    the off-policy estimates train in the background); they may change). A run that
    recorded no return yet is started again in place, with or without `resume`.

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
        selector=as_selector_config(selector_kwargs),
        trust_feature=trust_feature,  # type: ignore[arg-type]
        ope=tuple(ope),
        model=model_kwargs or {},
        ope_options=ope_options or {},
    )
    options = RunOptions(
        budget=budget, workers=workers, backend_options=backend_options,
        stop_when_confident=stop_when_confident, tolerance=tolerance,
        return_bounds=return_bounds, progress=progress, must_beat=must_beat,
        confidence=confidence, backend=backend, stop_rule=stop_rule,  # type: ignore[arg-type]
        deploy=deploy, ope_wait=ope_wait,  # type: ignore[arg-type]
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


def load_selector(out_dir: str | os.PathLike) -> tuple[ActivePolicySelector, list[dict[str, Any]]]:
    """The selector and candidate records of the run in `out_dir` (see :func:`load_run`)."""
    run = load_run(out_dir)
    return run.selector, run.candidates
