"""`select`: pick the checkpoint to deploy, and say so (stdout) and why (stderr)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from ...errors import AopsError
from ..settings import RunOptions, RunSettings
from ._errors import _LIBRARY_ERRORS, EXIT_GATE, EXIT_NONE_QUALIFIES, _fail, _one_line
from ._options import (
    Address,
    BackendOption,
    Budget,
    CheckpointDir,
    Confidence,
    ConnectTimeout,
    Dataset,
    DatasetDownload,
    DatasetOptions,
    DeployOption,
    EnvOption,
    EpisodeTimeout,
    ExpName,
    FailBelow,
    FollowSymlinks,
    FqeOption,
    Gamma,
    LoggerDir,
    LoggerOption,
    MaxSteps,
    McapSpecFile,
    ModelOption,
    MustBeat,
    NumStates,
    OpeOption,
    OpeSources,
    OpeTrust,
    OpeWaitOption,
    Out,
    Overwrite,
    PolicyFactory,
    Progress,
    RecordMcap,
    Resume,
    ReturnBoundsOption,
    ReturnNoise,
    Seed,
    SelectorOption,
    StopRuleOption,
    StopWhenConfident,
    Strict,
    ToleranceOption,
    Top,
    TrustFeature,
    TrustPickles,
    Workers,
)
from ._output import _print_table, _step_summary_target, _write_step_summary
from ._parse import (
    _backend_options,
    _bounds,
    _dataset_options,
    _fqe_options,
    _key_values,
    _ope_options,
    _selector_settings,
    _settings,
)
from .app import app


@app.command()
def select(
    checkpoint_dir: Path = CheckpointDir,
    policy_factory: str = PolicyFactory,
    env: str = EnvOption,
    dataset: str = Dataset,
    dataset_option: list[str] | None = DatasetOptions,
    dataset_download: bool = DatasetDownload,
    mcap_spec: Path | None = McapSpecFile,
    strict: bool = Strict,
    record_mcap: Path | None = RecordMcap,
    overwrite: bool = Overwrite,
    logger: str | None = LoggerOption,
    logger_dir: Path | None = LoggerDir,
    exp_name: str | None = ExpName,
    budget: int = Budget,
    out: Path = Out,
    resume: bool = Resume,
    stop_when_confident: float | None = StopWhenConfident,
    tolerance: float | None = ToleranceOption,
    stop_rule: str = StopRuleOption,
    return_bounds: str | None = ReturnBoundsOption,
    ope_wait: float = OpeWaitOption,
    fail_below: float | None = FailBelow,
    workers: int = Workers,
    backend: str = BackendOption,
    address: str | None = Address,
    episode_timeout: float | None = EpisodeTimeout,
    connect_timeout: float | None = ConnectTimeout,
    gamma: float = Gamma,
    seed: int = Seed,
    num_states: int = NumStates,
    max_steps: int | None = MaxSteps,
    fqe_option: list[str] | None = FqeOption,
    ope: str = OpeSources,
    model_option: list[str] | None = ModelOption,
    ope_trust: str | None = OpeTrust,
    return_noise: str | None = ReturnNoise,
    selector_option: list[str] | None = SelectorOption,
    ope_option: list[str] | None = OpeOption,
    trust_feature: str = TrustFeature,
    progress: bool = Progress,
    deploy: str = DeployOption,
    must_beat: float | None = MustBeat,
    confidence: float = Confidence,
    trust_pickles: bool = TrustPickles,
    follow_symlinks: bool = FollowSymlinks,
    top: int = Top,
) -> None:
    """Pick the checkpoint to deploy: FQE + fingerprints, then active online rollouts.

    Prints the path of the recommended checkpoint on stdout (the summary goes
    to stderr) and writes OUT/report.json and OUT/report.png. With
    --fail-below, exits with code 1 when the recommendation's posterior mean
    is below the threshold.
    """
    settings = _settings(
        RunSettings,
        env=env,
        gamma=gamma,
        seed=seed,
        num_states=num_states,
        max_steps=max_steps,
        selector=_selector_settings(selector_option, ope_trust=ope_trust, noise=return_noise),
        trust_feature=trust_feature,
        ope=tuple(o.strip() for o in ope.split(",") if o.strip()),
        model=_key_values(model_option, "--model-option"),
        ope_options=_ope_options(ope_option),
    )
    settings = replace(settings, fqe=_fqe_options(fqe_option, settings.gamma, settings.seed))
    options = _settings(
        RunOptions, budget=budget, workers=workers, backend=backend,
        backend_options=_backend_options(backend, address, episode_timeout, connect_timeout),
        stop_when_confident=stop_when_confident, tolerance=tolerance, stop_rule=stop_rule,
        return_bounds=_bounds(return_bounds, "--return-bounds"), progress=progress,
        deploy=deploy, must_beat=must_beat, confidence=confidence, ope_wait=ope_wait,
    )  # fmt: skip
    record_mcap = _record_path(record_mcap, overwrite)
    logger_dir = _check_logger_flags(logger, logger_dir, exp_name)
    summary = _step_summary_target()
    result = _run_selection(
        checkpoint_dir,
        settings,
        options,
        record_mcap,
        overwrite,
        policy_factory=policy_factory,
        dataset=dataset,
        out_dir=out,
        resume=resume,
        dataset_options=_dataset_options(
            mcap_spec, strict, progress, dataset_option, dataset_download
        ),
        trust_pickles=trust_pickles,
        follow_symlinks=follow_symlinks,
        logger=logger,
        logger_dir=logger_dir,
        exp_name=exp_name,
    )
    _say_result(result, top, fail_below, must_beat, confidence, summary)


def _stopped(reason: str | None, claim: dict[str, Any] | None = None) -> str:
    """What the stop rule said when it ended the run, for the summary line."""
    if reason is None:
        return ""
    if reason == "none_qualifies":
        return " (stopped: none can qualify)"
    if reason == "confident" and claim:
        rule = " by the anytime rule" if claim.get("stop_rule") == "anytime" else ""
        return (
            f" (stopped: P(within {claim['tolerance']:.3g} of the best) >= "
            f"{claim['threshold']:g}{rule})"
        )
    return f" (stopped: {reason})"


def _say_arrival(metadata: dict[str, Any]) -> None:
    """When the background off-policy estimates joined the run (--ope-wait above 0)."""
    if "ope_arrival" not in metadata:
        return
    arrival = metadata["ope_arrival"]
    if arrival is None:
        typer.echo(
            "the off-policy estimates did not arrive before the run ended (--ope-wait 1): "
            "the pick rests on the fingerprints and the returns",
            err=True,
        )
        return
    typer.echo(
        f"the off-policy estimates arrived {arrival['seconds']:.0f} s into the run, after "
        f"{arrival['returns_before']} return(s) (waited {arrival['waited_s']:.0f} s for them)",
        err=True,
    )


def _say_result(result, top: int, fail_below, must_beat, confidence, summary=None) -> None:
    """The summary (stderr), the recommended path (stdout), then the gates' exit codes."""
    for line in result.skipped:
        typer.echo(f"skipped: {line}", err=True)
    _print_table(result.report_path, top)
    what = (
        f"recommended {result.recommended}"
        if result.recommended is not None
        else "none qualifies; the posterior mean's best"
    )
    typer.echo(
        f"{what} (posterior mean {result.posterior_mean:.4g} "
        f"± {result.posterior_std:.3g}, P(best) {result.probability_best:.2f}) after "
        f"{result.num_rollouts} rollouts"
        f"{_stopped(result.stop_reason, result.report.get('metadata', {}).get('stop'))}; "
        f"report: {result.report_path}",
        err=True,
    )
    _say_arrival(result.report.get("metadata", {}))
    _write_step_summary(summary, result.report_path, top)
    if result.recommended is None:  # --must-beat: no candidate clears the bar
        p = max(result.decision["probability_above"])
        typer.echo(
            f"NONE QUALIFIES: no candidate has P(value > {must_beat:g}) >= {confidence:g} "
            f"(the highest is {p:.3f}); nothing to deploy.",
            err=True,
        )
        raise typer.Exit(EXIT_NONE_QUALIFIES)
    typer.echo(str(result.recommended_path))
    if fail_below is not None and result.posterior_mean < fail_below:
        typer.echo(
            f"FAIL: recommended checkpoint's posterior mean {result.posterior_mean:.4g} is below "
            f"--fail-below {fail_below:g}.",
            err=True,
        )
        raise typer.Exit(EXIT_GATE)


def _check_logger_flags(
    logger: str | None, logger_dir: Path | None, exp_name: str | None
) -> Path | None:
    """`--logger-dir` and `--exp-name` only with `--logger`; the directory checked before work."""
    if logger is None and (logger_dir is not None or exp_name is not None):
        flag = "--logger-dir" if logger_dir is not None else "--exp-name"
        raise typer.BadParameter("needs --logger (the kind to log to)", param_hint=flag)
    if logger_dir is None:
        return None
    from ..files import check_output_dir

    try:
        return check_output_dir(logger_dir, option="--logger-dir")
    except AopsError as err:
        raise typer.BadParameter(_one_line(err), param_hint="--logger-dir") from None


def _record_path(record_mcap: Path | None, overwrite: bool) -> Path | None:
    """`--record-mcap`, checked before any work: a run never ends on a file it cannot write."""
    if overwrite and record_mcap is None:
        raise typer.BadParameter(
            "needs --record-mcap (the file it may replace)", param_hint="--overwrite"
        )
    if record_mcap is None:
        return None
    from ..files import check_output_file

    try:
        return check_output_file(record_mcap, option="--record-mcap", overwrite=overwrite)
    except ValueError as err:
        raise _fail(err) from None


def _run_selection(checkpoint_dir, settings, options, record_mcap, overwrite, **inputs):
    """The whole run, with the MCAP recorder (if any) opened and closed around it."""
    from ..run.steps import SelectionRun

    recorder = None
    try:
        if record_mcap is not None:
            from ..recording import make_recorder

            recorder = make_recorder("mcap", record_mcap, overwrite=overwrite)
        with SelectionRun(
            checkpoint_dir, settings=settings, options=options, recorder=recorder, **inputs
        ) as run:
            return run.prepare().offline().online().finish()
    except _LIBRARY_ERRORS as err:
        if recorder is not None and getattr(recorder, "episodes", 1) == 0:
            getattr(recorder, "abort", recorder.close)()  # nothing recorded: leave no file
        raise _fail(err) from None
    finally:
        if recorder is not None:
            recorder.close()
