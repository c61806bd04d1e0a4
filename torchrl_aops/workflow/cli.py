"""`torchrl-aops`: pick the checkpoint to deploy from the command line.

A thin Typer layer over :mod:`torchrl_aops.workflow.pipeline` and
:mod:`torchrl_aops.workflow.report`; every command's docstring is its help. Needs the
`cli` extra (`pip install torchrl_aops[cli]`).

Exit codes (the same for every command, set in one place, :class:`_Commands`):
0 success, 1 a gate failed (`select --fail-below`), 2 a usage or data error
(one line on stderr naming the argument or file), 3 an internal error, 4 no candidate
clears `select --must-beat` (nothing to deploy; `report` of such a run too). A
traceback is printed only with `torchrl-aops --debug ...` (or
`TORCHRL_AOPS_DEBUG=1`). stdout carries only each command's result (the
recommended path for `select`); logs and progress go to stderr, without
colour codes unless stderr is a terminal.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import sys
import traceback
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import typer
from typer.core import TyperGroup

from ..errors import AopsError, ArgumentError
from .factories import resolve_env
from .settings import BACKENDS, MAX_RUN_SEED, STOP_RULES, TRUST_FEATURES, RunOptions, RunSettings

# torch, torchrl and GPyTorch are imported only by the commands that use them: `--help`,
# `--version` and the operator's `observe`, `retract`, `release` import none of them, and
# `suggest` and `status` only the selector's torch and GPyTorch (benchmarks/cli_startup.py).

__all__ = [
    "EXIT_DATA",
    "EXIT_GATE",
    "EXIT_INTERNAL",
    "EXIT_NONE_QUALIFIES",
    "EXIT_OK",
    "app",
    "main",
    "quiet_host_logs",
]

EXIT_OK, EXIT_GATE, EXIT_DATA, EXIT_INTERNAL, EXIT_NONE_QUALIFIES = 0, 1, 2, 3, 4

# What is the user's to fix (exit 2, one line): the error tree, and what the system says
# of a file it names (permissions, a full disk, a missing path). Anything else is a bug of
# ours or of a library we call (exit 3), even a bare ValueError or KeyError. Commands that
# clean up first catch these (`_fail` re-raises an OSError that names no file).
_LIBRARY_ERRORS = (AopsError, OSError)


def _is_users(err: BaseException) -> bool:
    if isinstance(err, AopsError):
        return True
    return isinstance(err, OSError) and err.filename is not None


def _fail(err: BaseException) -> BaseException:
    """One `Error: ...` line on stderr and exit 2 for the user's errors; others go on as bugs.

    Commands that catch errors to clean up first end with `raise _fail(err) from None`.
    """
    if not _is_users(err):
        return err  # re-raised: `_Commands` reports it as an internal error (exit 3)
    typer.echo(f"Error: {_user_message(err)}", err=True)
    return typer.Exit(EXIT_DATA)


def _user_message(err: BaseException) -> str:
    """The error on one line, the argument it names written as its flag (`seed` -> --seed)."""
    message = _one_line(err)
    name = getattr(err, "argument", None)
    flag = _FLAG_OF.get(name) if isinstance(name, str) else None
    return message.replace(f"`{name}`", flag) if flag else message


def _one_line(err: BaseException) -> str:
    message = err.args[0] if isinstance(err, KeyError) and err.args else err
    return " ".join(str(message).split())


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is at the time (a test runner may swap it)."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


# Commands that never import torchrl (an operator runs them once per episode; they start fast).
_LIGHT_COMMANDS = frozenset({"suggest", "observe", "status", "retract", "release"})


def quiet_host_logs(verbose: bool, *, import_torchrl: bool = True) -> None:
    """Host libraries' logs to stderr, plain unless it is a terminal; INFO only with --verbose.

    torchrl replaces every handler of its logger when it is imported (and writes INFO lines,
    in colour, to stdout), so it is imported first; processes started by this one (episode
    workers) get the same settings through torchrl's own environment variables.
    """
    os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
    if not verbose:
        os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    if import_torchrl:
        import torchrl  # noqa: F401  (its import-time logging set-up, before ours)
    logger = logging.getLogger("torchrl")
    for handler in list(logger.handlers):
        if type(handler) is logging.StreamHandler or isinstance(handler, _StderrHandler):
            logger.removeHandler(handler)  # torchrl's own handler writes to stdout
    handler = _StderrHandler()
    if not sys.stderr.isatty():
        handler.setFormatter(logging.Formatter("%(name)s %(levelname)s: %(message)s"))
    level = logging.INFO if verbose else logging.WARNING
    handler.setLevel(level)
    logger.setLevel(level)
    logger.addHandler(handler)
    # dm_control imports glfw, which warns on a machine without a display; episodes
    # are not rendered, so it is harmless (set MUJOCO_GL=egl to render headless).
    warnings.filterwarnings("ignore", message=r".*DISPLAY environment variable is missing")


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"torchrl-aops {version('torchrl_aops')}")
        raise typer.Exit()


def _is_cli_exception(err: BaseException) -> bool:
    # click's (or typer's vendored click's) UsageError and kin carry their own exit code.
    return hasattr(err, "exit_code") and type(err).__module__.startswith(("click", "typer"))


class _Commands(TyperGroup):
    """Every command runs through here: the one place where errors become exit codes."""

    def invoke(self, ctx: typer.Context) -> Any:
        debug = bool(os.environ.get("TORCHRL_AOPS_DEBUG"))
        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort):
            raise
        except Exception as err:
            if _is_cli_exception(err):  # usage errors: typer prints them and exits 2
                raise
            self._exit_for(err, debug or bool((ctx.obj or {}).get("debug")))
        except KeyboardInterrupt:
            typer.echo("Interrupted.", err=True)
            raise typer.Exit(130) from None

    @staticmethod
    def _exit_for(err: Exception, debug: bool) -> None:
        if debug:
            traceback.print_exc()
        if _is_users(err):
            raise _fail(err) from None
        typer.echo(
            f"Internal error: {type(err).__name__}: {_one_line(err)[:500]}. This is a bug in "
            "torchrl-aops or a library it uses; rerun with `torchrl-aops --debug ...` for the "
            "traceback and report it.",
            err=True,
        )
        raise typer.Exit(EXIT_INTERNAL) from None


app = typer.Typer(
    name="torchrl-aops",
    help="Active offline policy selection: pick the best checkpoint with few online rollouts.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    cls=_Commands,
)


@app.callback()
def _root(
    ctx: typer.Context,
    debug: bool = typer.Option(
        False, "--debug", help="Print tracebacks and the host libraries' INFO logs (stderr)."
    ),
    verbose: bool = typer.Option(
        False, "--verbose", help="Show the host libraries' INFO logs (torchrl's; stderr)."
    ),
    version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """Active offline policy selection: pick the best checkpoint with few online rollouts.

    Exit codes: 0 ok, 1 gate failed (--fail-below), 2 usage or data error, 3 internal error,
    4 no candidate clears --must-beat.
    """
    ctx.obj = {"debug": debug or bool(os.environ.get("TORCHRL_AOPS_DEBUG"))}
    quiet_host_logs(
        verbose or ctx.obj["debug"], import_torchrl=ctx.invoked_subcommand not in _LIGHT_COMMANDS
    )


def _finite(value: float | None) -> float | None:
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"expected a finite number, got {value}")
    return value


def _key_values(values: list[str] | None, flag: str, example: str | None = None) -> dict[str, Any]:
    """`KEY=VALUE` items (JSON values, else strings; lists as tuples)."""
    out: dict[str, Any] = {}
    for item in values or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            hint = f" (e.g. {example})" if example else ""
            raise typer.BadParameter(f"expected KEY=VALUE{hint}, got {item!r}", param_hint=flag)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = tuple(value) if isinstance(value, list) else value
    return out


def _fqe_options(values: list[str] | None, gamma: float, seed: int) -> dict[str, Any]:
    """`--fqe-option KEY=VALUE` items as FQE settings, all checked before any work."""
    from ..offline.fqe import FQEConfig

    try:
        options = FQEConfig.parse_options(values or [])
        for key, flag in (("gamma", "--gamma"), ("seed", "--seed")):
            if key in options:
                raise ArgumentError(
                    f"expected {key} set by {flag}, got {key}={options[key]!r} here"
                )
        FQEConfig(**options, gamma=gamma, seed=seed)
    except (TypeError, ValueError) as err:
        msg = str(err)
        raise typer.BadParameter(msg[:1].lower() + msg[1:], param_hint="--fqe-option") from None
    return options


def _bounds(value: str | None, flag: str) -> tuple[float, float] | None:
    """`LOW,HIGH` as two floats (RunOptions checks them), or a BadParameter naming `flag`."""
    if value is None:
        return None
    parts = value.split(",")
    try:
        low, high = (float(p) for p in parts)
    except ValueError:
        raise typer.BadParameter(
            f"expected LOW,HIGH (two numbers, e.g. 0,1000), got {value!r}", param_hint=flag
        ) from None
    return low, high


def _choice(value: str, choices: tuple[str, ...], name: str) -> str:
    if value not in choices:
        raise typer.BadParameter(f"expected one of {', '.join(choices)}, got {value!r}")
    return value


def _backend_options(
    backend: str,
    address: str | None,
    episode_timeout: float | None,
    connect_timeout: float | None = None,
):
    given = (
        ("address", address),
        ("episode_timeout", episode_timeout),
        ("connect_timeout", connect_timeout),
    )
    options = {k: v for k, v in given if v}
    if options and backend != "ray":
        flags = " and ".join(f"--{k.replace('_', '-')}" for k in options)
        raise typer.BadParameter(
            f"{flags} {'need' if len(options) > 1 else 'needs'} --backend ray",
            param_hint="--backend",
        )
    return options or None


# Which flag sets which field of the run's settings (workflow.settings): the one place
# that says it. A refused value names its flag.
SETTING_FLAGS: dict[str, str] = {
    # RunSettings: must match on --resume.
    "env": "--env",
    "gamma": "--gamma",
    "seed": "--seed",
    "num_states": "--num-states",
    "max_steps": "--max-steps",
    "fqe": "--fqe-option",
    "selector": "--ope-trust or --return-noise",
    "ope": "--ope",
    "model": "--model-option",
    "trust_feature": "--trust-feature",
    # RunOptions: may change on --resume.
    "budget": "--budget",
    "workers": "--workers",
    "backend": "--backend",
    "backend_options": "--address",
    "stop_when_confident": "--stop-when-confident",
    "tolerance": "--tolerance",
    "stop_rule": "--stop-rule",
    "return_bounds": "--return-bounds",
    "progress": "--progress",
    "deploy": "--deploy",
    "must_beat": "--must-beat",
    "confidence": "--confidence",
}


# The flag of each name an error may give as its `argument`: the settings', then the inputs'.
_FLAG_OF: dict[str, str] = {
    **SETTING_FLAGS,
    # The recorded names of settings (the store's config, `select_checkpoints`'s arguments).
    "selector_kwargs": SETTING_FLAGS["selector"],
    "fqe_kwargs": SETTING_FLAGS["fqe"],
    "model_kwargs": SETTING_FLAGS["model"],
    "dataset": "--dataset",
    "data": "--dataset",
    "policy_factory": "--policy-factory",
    "logger_dir": "--logger-dir",
}


def _settings(cls: type, **values: Any) -> Any:
    """`cls(**values)` (a settings dataclass), a refused field reported under its flag."""
    from .settings import SettingError

    try:
        return cls(**values)
    except SettingError as err:
        message = str(err)
        for name, option in SETTING_FLAGS.items():  # every setting it names, by its flag
            message = message.replace(f"`{name}`", option)
        flag = SETTING_FLAGS.get(err.field, err.field)
        raise typer.BadParameter(message, param_hint=flag) from None


def _env(value: str) -> str:
    try:
        resolve_env(value)
    except (ValueError, TypeError) as err:
        raise typer.BadParameter(" ".join(str(err).split())) from None
    return value


def _factory(value: str) -> str:
    from .checkpoints import resolve_factory

    try:
        resolve_factory(value)
    except (ValueError, TypeError) as err:
        raise typer.BadParameter(" ".join(str(err).split())) from None
    return value


def _dataset_options(
    mcap_spec: Path | None,
    strict: bool,
    progress: bool = False,
    dataset_option: list[str] | None = None,
    dataset_download: bool = False,
) -> dict:
    extra = _key_values(dataset_option, "--dataset-option", "root=/data/minari")
    if dataset_download:
        extra["download"] = True
    if mcap_spec is None and not strict:
        return extra
    return {"spec": mcap_spec, "strict": strict or None, "progress": progress or None, **extra}


def _dataset(
    dataset: str,
    mcap_spec: Path | None,
    strict: bool,
    dataset_option: list[str] | None = None,
    dataset_download: bool = False,
):
    from .datasets import resolve_dataset

    options = _dataset_options(mcap_spec, strict, False, dataset_option, dataset_download)
    return resolve_dataset(dataset, options=options)


CheckpointDir = typer.Argument(..., help="Directory of TorchRL checkpoints (scanned recursively).")
PolicyFactory = typer.Option(
    ...,
    "--policy-factory",
    callback=_factory,
    help="'module:function' (or 'file.py:function') building a fresh policy of the checkpoints.",
)
Dataset = typer.Option(
    ...,
    "--dataset",
    help="Offline data: an `rb.dumps(dir)` directory, 'mcap:PATH_OR_GLOB' (with --mcap-spec), "
    "a TorchRL dataset 'minari:ID', 'd4rl:ID', 'openx:ID', ... (local data unless "
    "--dataset-download) or a 'module:function' returning a replay buffer or TensorDict.",
)
DatasetOptions = typer.Option(
    None,
    "--dataset-option",
    help="Option KEY=VALUE (JSON value) of a TorchRL dataset's constructor (e.g. root=DIR for "
    "minari:ID), repeatable.",
)
DatasetDownload = typer.Option(
    False,
    "--dataset-download",
    help="Let TorchRL download a 'minari:', 'd4rl:', ... dataset missing locally.",
)
McapSpecFile = typer.Option(
    None, "--mcap-spec", help="TOML spec mapping MCAP topics to transitions (see docs/mcap.md)."
)
RecordMcap = typer.Option(
    None,
    "--record-mcap",
    help="Write every episode and the posterior after each return to this MCAP file "
    "(a new file, unless --overwrite).",
)
Strict = typer.Option(
    False, "--strict", help="Refuse truncated MCAP files instead of reading what is readable."
)
Out = typer.Option(..., "--out", help="Output directory: state, caches, report.json, report.png.")
Gamma = typer.Option(RunSettings.gamma, "--gamma", help="Discount of FQE and of the returns.")
Seed = typer.Option(
    RunSettings.seed,
    "--seed",
    min=0,
    max=MAX_RUN_SEED,
    help="Seed of the selector, FQE, fingerprints and episodes "
    f"(0-{MAX_RUN_SEED}: every episode seed then fits 32 bits).",
)
NumStates = typer.Option(
    RunSettings.num_states, "--num-states", min=1, help="States per fingerprint."
)
ReportOut = typer.Argument(..., help="Output directory of a `select` run.")
Top = typer.Option(
    10,
    "--top",
    min=0,
    help="Candidates listed by posterior mean and by P(best) (the rest in one line); 0: none.",
)


def _print_table(report_path: Path, top: int) -> None:
    from .report import summary_table

    if top:
        typer.echo(summary_table(json.loads(Path(report_path).read_text()), top=top), err=True)


def _step_summary_target() -> Path | None:
    """`$GITHUB_STEP_SUMMARY`, checked before any work; `None` (and a warning) if unwritable.

    The summary is a courtesy to the CI page: a file that cannot be written is a warning,
    never a change to the gate's answer (the exit code and the pick on stdout).
    """
    target = os.environ.get("GITHUB_STEP_SUMMARY")
    if not target:
        return None
    from .files import check_output_file

    try:
        return check_output_file(target, option="GITHUB_STEP_SUMMARY", overwrite=True)
    except AopsError as err:
        _warn_summary(target, err)
        return None


def _warn_summary(target: str | Path, err: BaseException) -> None:
    typer.echo(
        f"Warning: the job summary GITHUB_STEP_SUMMARY={str(target)!r} cannot be written "
        f"({_one_line(err)}); it is skipped, the result stands.",
        err=True,
    )


def _write_step_summary(target: Path | None, report_path: Path, top: int) -> None:
    """Append the markdown summary to the CI job's page (`$GITHUB_STEP_SUMMARY`), if any."""
    if target is None:
        return
    from .report import markdown_summary

    text = markdown_summary(json.loads(Path(report_path).read_text()), top=top or 10)
    try:
        with open(target, "a", encoding="utf-8") as f:
            f.write(text + "\n")
    except OSError as err:  # it changed since the check: still only a warning
        _warn_summary(target, err)


TrustPickles = typer.Option(
    False,
    "--trust-pickles",
    help="Also read files that need unpickling (runs code from them): only for files you trust.",
)
FollowSymlinks = typer.Option(
    False, "--follow-symlinks", help="Read checkpoints that symlinks lead to outside the directory."
)
FqeOption = typer.Option(
    None,
    "--fqe-option",
    help="An FQE setting KEY=VALUE (a field of FQEConfig; JSON value), repeatable.",
)


EnvOption = typer.Option(
    ...,
    "--env",
    callback=_env,
    help="'gymnasium:CartPole-v1', 'dm_control:cartpole/swingup' or a 'module:function'.",
)
Budget = typer.Option(100, "--budget", help="Online episodes to spend in total.")
Resume = typer.Option(False, "--resume", help="Continue the run recorded in --out.")
StopWhenConfident = typer.Option(
    RunOptions.stop_when_confident,
    "--stop-when-confident",
    help="Stop once the candidate --deploy picks is within --tolerance of the best with "
    "this probability (with --must-beat: also once every candidate is below the bar with it).",
)
ToleranceOption = typer.Option(
    RunOptions.tolerance,
    "--tolerance",
    help="How far below the best a pick may be and still count as right, in return units "
    "(0: only the best). Default: a fifth of the spread (max - min) of the candidates' "
    "posterior means.",
)
StopRuleOption = typer.Option(
    RunOptions.stop_rule,
    "--stop-rule",
    callback=lambda v: _choice(v, STOP_RULES, "--stop-rule"),
    help="What --stop-when-confident reads: bayes (the GP posterior) or anytime "
    "(confidence sequences on the returns, right with that probability whatever the model; "
    "needs --return-bounds).",
)
ReturnBoundsOption = typer.Option(
    None,
    "--return-bounds",
    help="LOW,HIGH: the least and most an episode can return (for --stop-rule anytime).",
)
FailBelow = typer.Option(
    None,
    "--fail-below",
    callback=_finite,
    help="Exit with code 1 if the recommended posterior mean is below this value (CI gate).",
)
Workers = typer.Option(RunOptions.workers, "--workers", help="Episodes run in parallel.")
BackendOption = typer.Option(
    RunOptions.backend,
    "--backend",
    callback=lambda v: _choice(v, BACKENDS, "--backend"),
    help="Where episodes run: thread, process or ray (Ray actors; the `ray` extra).",
)
Address = typer.Option(
    None,
    "--address",
    help="--backend ray: 'auto' (the cluster of `ray start --head`) or HOST:PORT; "
    "default: a local Ray started for this run.",
)
EpisodeTimeout = typer.Option(
    None,
    "--episode-timeout",
    min=0.001,
    help="--backend ray: seconds after which a running episode is retried on a fresh worker.",
)
ConnectTimeout = typer.Option(
    None,
    "--connect-timeout",
    min=0.001,
    help="--backend ray --address: seconds to wait for the cluster (default 30), then exit 2.",
)
Overwrite = typer.Option(False, "--overwrite", help="Let --record-mcap replace an existing file.")


def _logger_kind(value: str | None) -> str | None:
    """`--logger`, refused before any work: a kind this TorchRL has, its package installed."""
    if value is None:
        return None
    from .loggers import LOGGER_PACKAGES, logger_kinds

    _choice(value, logger_kinds(), "--logger")
    package = LOGGER_PACKAGES[value]
    if package is not None and importlib.util.find_spec(package) is None:
        raise typer.BadParameter(
            f"{value} needs the {package!r} package, which is not installed: pip install {package}"
        )
    return value


LoggerOption = typer.Option(
    None,
    "--logger",
    callback=_logger_kind,
    help="Also log to a TorchRL logger: csv, tensorboard, wandb, mlflow or trackio (those "
    "this TorchRL has). After every return: the recommendation, its posterior mean and std, "
    "P(best), the expected regret, the budget used (aops/...); at the end the report's table "
    "and report.png. See docs/logging.md.",
)
LoggerDir = typer.Option(None, "--logger-dir", help="Where --logger writes (default: OUT/logs).")
ExpName = typer.Option(
    None,
    "--exp-name",
    help="--logger's experiment name (default: select; a --resume with the same name goes on "
    "with the same series).",
)


def _selector_choice(flag: str, help: str, names: Callable[[], tuple[str, ...]]) -> Any:
    """An optional flag that takes one of a selector setting's `names()` (read when used)."""

    def check(value: str | None) -> str | None:
        return None if value is None else _choice(value, names(), flag)

    return typer.Option(None, flag, callback=check, help=help)


def _trust_names() -> tuple[str, ...]:
    from ..selection.models.trust import TRUST_NAMES

    return TRUST_NAMES


def _noise_names() -> tuple[str, ...]:
    from ..selection.config import NOISE_NAMES

    return NOISE_NAMES


OpeTrust = _selector_choice(
    "--ope-trust",
    "How far each candidate's OPE estimate is trusted: shared (the default: one OPE "
    "noise, the paper's), outlier (heavy-tailed per candidate), support or support+outlier (noise "
    "growing with --trust-feature). See docs/offline_zoo.md.",
    _trust_names,
)
ReturnNoise = _selector_choice(
    "--return-noise",
    "How the GP models the spread of each candidate's returns: pooled (the default: its "
    "own and similar candidates' scatter; best where candidates differ in how erratic they "
    "are), homoscedastic (one fitted spread, the paper's; better on the offline-trained suite, "
    "where candidates' returns spread alike) or heteroscedastic. See docs/design.md.",
    _noise_names,
)
TrustFeature = typer.Option(
    RunSettings.trust_feature,
    "--trust-feature",
    callback=lambda v: _choice(v, TRUST_FEATURES, "--trust-feature"),
    help="What a support kind of --ope-trust reads: excess (FQE above the data's best episode "
    "return), action (action distance from the data on the fingerprint states) or "
    "disagreement (the model ensemble's, along each candidate's rollouts; needs --ope model).",
)
OpeSources = typer.Option(
    ",".join(RunSettings.ope),
    "--ope",
    help="Off-policy estimates the GP fuses, comma-separated: fqe, model (a learned dynamics "
    "ensemble, every candidate rolled out in it) or fqe,model; each gets its own fitted noise.",
)
ModelOption = typer.Option(
    None,
    "--model-option",
    help="Setting of the model-based estimate KEY=VALUE (JSON value, e.g. num_steps=1000), "
    "repeatable.",
)


DeployOption = typer.Option(
    RunOptions.deploy,
    "--deploy",
    help="Deploy rule: mean (the arg-max of the posterior mean) or lcb (the highest lower "
    "confidence bound at --confidence: a cautious deploy).",
)
MustBeat = typer.Option(
    RunOptions.must_beat,
    "--must-beat",
    callback=_finite,
    help="Recommend only a candidate with P(value > VALUE) >= --confidence; if none has, "
    f"say so and exit with code {EXIT_NONE_QUALIFIES} (a deploy gate).",
)
Confidence = typer.Option(
    RunOptions.confidence, "--confidence", help="Probability of --deploy lcb and --must-beat."
)
MaxSteps = typer.Option(RunSettings.max_steps, "--max-steps", help="Cap on episode length.")
Progress = typer.Option(
    RunOptions.progress, "--progress/--no-progress", help="Show progress bars (stderr)."
)


def _selector_settings(**chosen: str | None) -> dict[str, str]:
    """The selector settings the flags chose. Only those that differ from the default are
    written down, so runs from before a flag existed resume unchanged."""
    from ..selection.config import SelectorConfig

    return {
        name: value
        for name, value in chosen.items()
        if value is not None and value != getattr(SelectorConfig, name)
    }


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
        selector=_selector_settings(ope_trust=ope_trust, noise=return_noise),
        trust_feature=trust_feature,
        ope=tuple(o.strip() for o in ope.split(",") if o.strip()),
        model=_key_values(model_option, "--model-option"),
    )
    settings = replace(settings, fqe=_fqe_options(fqe_option, settings.gamma, settings.seed))
    options = _settings(
        RunOptions, budget=budget, workers=workers, backend=backend,
        backend_options=_backend_options(backend, address, episode_timeout, connect_timeout),
        stop_when_confident=stop_when_confident, tolerance=tolerance, stop_rule=stop_rule,
        return_bounds=_bounds(return_bounds, "--return-bounds"), progress=progress,
        deploy=deploy, must_beat=must_beat, confidence=confidence,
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
    from .files import check_output_dir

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
    from .files import check_output_file

    try:
        return check_output_file(record_mcap, option="--record-mcap", overwrite=overwrite)
    except ValueError as err:
        raise _fail(err) from None


def _run_selection(checkpoint_dir, settings, options, record_mcap, overwrite, **inputs):
    """The whole run, with the MCAP recorder (if any) opened and closed around it."""
    from .pipeline import SelectionRun

    recorder = None
    try:
        if record_mcap is not None:
            from .recording import make_recorder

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


def _policies(
    checkpoint_dir: Path, policy_factory: str, trust_pickles: bool, follow_symlinks: bool
):
    from . import pipeline

    cands, skipped = pipeline.load_candidates(
        checkpoint_dir,
        policy_factory,
        trust_pickles=trust_pickles,
        follow_symlinks=follow_symlinks,
    )
    for line in skipped:
        typer.echo(f"skipped: {line}", err=True)
    ids = [c.id for c in cands.present]
    return ids, [cands.load(c) for c in ids]


@app.command()
def fqe(
    checkpoint_dir: Path = CheckpointDir,
    policy_factory: str = PolicyFactory,
    dataset: str = Dataset,
    out: Path = Out,
    gamma: float = Gamma,
    dataset_option: list[str] | None = DatasetOptions,
    dataset_download: bool = DatasetDownload,
    mcap_spec: Path | None = McapSpecFile,
    strict: bool = Strict,
    seed: int = Seed,
    fqe_option: list[str] | None = FqeOption,
    trust_pickles: bool = TrustPickles,
    follow_symlinks: bool = FollowSymlinks,
) -> None:
    """Estimate every checkpoint's value offline with FQE (cached in OUT/fqe.json).

    Prints one line per checkpoint: its id, value and standard error.
    """
    fqe_kwargs = _fqe_options(fqe_option, gamma, seed)
    try:
        ids, policies = _policies(checkpoint_dir, policy_factory, trust_pickles, follow_symlinks)
        from ._cache import compute_fqe

        values, errs, _ = compute_fqe(
            ids,
            policies,
            _dataset(dataset, mcap_spec, strict, dataset_option, dataset_download),
            out,
            gamma=gamma,
            seed=seed,
            fqe_kwargs=fqe_kwargs,
            progress=sys.stderr.isatty(),
            trust_pickles=trust_pickles,
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    for cid, v, e in zip(ids, values.tolist(), errs.tolist(), strict=True):
        typer.echo(f"{cid}\t{v:.6g}\t{e:.3g}")


@app.command()
def fingerprint(
    checkpoint_dir: Path = CheckpointDir,
    policy_factory: str = PolicyFactory,
    dataset: str = Dataset,
    out: Path = Out,
    dataset_option: list[str] | None = DatasetOptions,
    dataset_download: bool = DatasetDownload,
    mcap_spec: Path | None = McapSpecFile,
    strict: bool = Strict,
    num_states: int = NumStates,
    seed: int = Seed,
    trust_pickles: bool = TrustPickles,
    follow_symlinks: bool = FollowSymlinks,
) -> None:
    """Fingerprint every checkpoint's actions on offline states (cached in OUT/fingerprints.pt).

    Writes the `(K, K)` distance matrix to OUT/distances.json and prints its size.
    """
    try:
        ids, policies = _policies(checkpoint_dir, policy_factory, trust_pickles, follow_symlinks)
        from ._cache import compute_fingerprints

        d = compute_fingerprints(
            ids,
            policies,
            _dataset(dataset, mcap_spec, strict, dataset_option, dataset_download),
            out,
            num_states=num_states,
            seed=seed,
            trust_pickles=trust_pickles,
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    path = Path(out) / "distances.json"
    path.write_text(json.dumps({"ids": ids, "distances": d.tolist()}, indent=1) + "\n")
    typer.echo(f"{len(ids)} candidates; distances written to {path}")


@app.command()
def report(
    out: Path = ReportOut,
    top: int = Top,
    fmt: str = typer.Option(
        "text",
        "--format",
        callback=lambda v: _choice(v, ("text", "markdown", "json"), "--format"),
        help="stdout: text (the recommended path; the table on stderr), markdown (the summary, "
        "e.g. >> $GITHUB_STEP_SUMMARY) or json (report.json).",
    ),
) -> None:
    """Rewrite OUT/report.json and OUT/report.png from the saved state of a run, finished or not.

    Prints the path of the checkpoint to deploy (--format text), the markdown
    summary (--format markdown) or the report's JSON (--format json). The deploy
    rule, --must-beat and --confidence are those the run recorded in report.json;
    with text, when no candidate clears the bar it prints no path and exits with
    code 4, as `select` did.
    """
    from . import pipeline
    from .report import markdown_summary

    run, data = pipeline.rewrite_report(out)
    path = pipeline.RunDir(out).report_file
    if fmt == "json":
        typer.echo(path.read_text().rstrip("\n"))
        return
    if fmt == "markdown":
        typer.echo(markdown_summary(data, top=top), nl=False)
        return
    _print_table(path, top)
    typer.echo(f"report: {path} ({len(run.selector.history)} rollouts)", err=True)
    rec = data["recommendation"]
    if not rec.get("qualifies", True):
        typer.echo("NONE QUALIFIES: nothing to deploy.", err=True)
        raise typer.Exit(EXIT_NONE_QUALIFIES)
    typer.echo(run.recommended_path(int(rec["index"])))


# ------------------------------------------------------ operator in the loop
# `suggest` / `observe` / `status`: episodes run outside this process (a robot,
# a lab's scheduler) on a run prepared by `select --budget 0`.

OperatorOut = typer.Argument(..., help="Output directory of a `select` run (e.g. --budget 0).")
LockTimeout = typer.Option(
    60.0, "--timeout", min=0.0, help="Seconds to wait for another process holding the state."
)


@app.command()
def suggest(
    out: Path = OperatorOut,
    n: int = typer.Option(
        1,
        "--n",
        min=1,
        help="Number of slots to reserve: at most the budget left, or 1000 in a run without one.",
    ),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per line."),
    timeout: float = LockTimeout,
) -> None:
    """Reserve the next candidate(s) to run, each with its episode seed.

    Prints one line per slot: candidate, seed and checkpoint (with --json: an
    object with at least `candidate`, `checkpoint` and `seed`). Run each and
    report its return with `observe OUT CANDIDATE RETURN --seed SEED`.
    """
    from . import operator

    try:
        slots = operator.suggest(out, n, timeout=timeout)
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    for slot in slots:
        if as_json:
            typer.echo(json.dumps(slot.to_dict()))
        else:
            typer.echo(f"{slot.candidate}\t{slot.seed}\t{slot.checkpoint}")


@app.command(context_settings={"ignore_unknown_options": True})
def observe(
    out: Path = OperatorOut,
    candidate: str = typer.Argument(..., help="Candidate id, as `suggest` prints it."),
    value: str = typer.Argument(..., metavar="RETURN", help="The episode's return (e.g. -141.7)."),
    seed: int | None = typer.Option(None, "--seed", min=0, help="Seed of the reserved slot."),
    observation_id: str | None = typer.Option(
        None, "--id", help="Unique id of the episode (default: episode-SEED); retries are no-ops."
    ),
    unplanned: bool = typer.Option(
        False, "--unplanned", help="Accept an episode that was not reserved by `suggest`."
    ),
    timeout: float = LockTimeout,
) -> None:
    """Record the return of an episode run elsewhere (idempotent by observation id).

    Refuses an unknown candidate, a non-finite return or one beyond 1e100 in
    magnitude, or a seed that was not reserved (unless --unplanned) with one
    line on stderr and exit code 2, leaving the state unchanged.
    """
    from . import operator

    try:
        obs = operator.observe(
            out,
            candidate,
            value,
            seed=seed,
            observation_id=observation_id,
            unplanned=unplanned,
            timeout=timeout,
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    typer.echo(f"recorded {obs.id}: {obs.candidate} {obs.value:.6g} (seed {obs.seed})", err=True)


@app.command()
def status(
    out: Path = OperatorOut,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    timeout: float = LockTimeout,
    tolerance: float | None = ToleranceOption,
) -> None:
    """Show the recommendation, P(best), P(within the tolerance of the best), expected
    regret, rollouts and pending reservations."""
    from . import operator

    try:
        st = operator.status(out, timeout=timeout, tolerance=tolerance)
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    if as_json:
        typer.echo(json.dumps(st.to_dict()))
        return
    budget = "" if st.budget is None else f" of budget {st.budget}"
    typer.echo(
        f"recommended {st.recommended} (posterior mean {st.posterior_mean:.4g} "
        f"± {st.posterior_std:.3g}, P(best) {st.probability_best:.2f}, P(within "
        f"{st.tolerance:.3g} of the best) {st.probability_good:.2f}, expected regret "
        f"{st.expected_regret:.3g}) after {st.num_rollouts} rollouts{budget}"
    )
    typer.echo(f"checkpoint: {st.checkpoint}")
    for cid, count in st.rollouts.items():
        typer.echo(f"  {cid}\t{count} rollouts")
    typer.echo(f"pending reservations: {len(st.pending)}")
    for p in st.pending:
        typer.echo(
            f"  {p['candidate']}\tseed {p['seed']}\treserved {_age(p['age_s'])} ago "
            f"({p['timestamp']})"
        )
    if st.retracted:
        typer.echo(f"retracted: {len(st.retracted)} ({', '.join(st.retracted[:5])}"
                   f"{', ...' if len(st.retracted) > 5 else ''})")  # fmt: skip


def _age(seconds: float) -> str:
    """`42s`, `7m05s`, `3h02m`, `2d04h`."""
    s = max(0, int(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


@app.command()
def retract(
    out: Path = OperatorOut,
    observation_id: str = typer.Argument(
        ..., metavar="ID", help="Id of the recorded return, as `observe` printed it."
    ),
    reason: str | None = typer.Option(None, "--reason", help="Why, kept with the retraction."),
    timeout: float = LockTimeout,
) -> None:
    """Withdraw a recorded return: kept in the log, marked, and no longer used.

    The retraction is an entry of the log (nothing is deleted), so `status`,
    `report` and `select --resume` read the run as if the return had never
    been observed. The id stays taken and the slot stays used: record the
    episode again under a new --id (or run a new one). Works on a run whose
    log holds a return the selector refuses.
    """
    from . import operator

    try:
        obs = operator.retract(out, observation_id, reason=reason, timeout=timeout)
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    typer.echo(f"retracted {obs.id}: {obs.candidate} {obs.value:.6g} (seed {obs.seed})", err=True)


ReleaseSlots = typer.Argument(
    None, metavar="[SLOT]...", help="Seeds of the reserved slots, as `suggest` printed them."
)


@app.command()
def release(
    out: Path = OperatorOut,
    seeds: list[int] | None = ReleaseSlots,
    all_unreported: bool = typer.Option(
        False, "--all-unreported", help="Release every pending slot."
    ),
    timeout: float = LockTimeout,
) -> None:
    """Free reserved slots that will never be run: no longer pending, nor counted in the budget.

    Prints one line per slot released now (candidate, seed); a slot released before is
    counted apart, unchanged. A slot that has a return cannot be released (retract the
    return instead).
    """
    from . import operator

    try:
        released = operator.release(
            out, list(seeds or ()), all_unreported=all_unreported, timeout=timeout
        )
    except _LIBRARY_ERRORS as err:
        raise _fail(err) from None
    before = [r for r in released if r["already_released"]]
    for r in released:
        if not r["already_released"]:
            typer.echo(f"{r['candidate']}\t{r['seed']}")
    again = f"; {len(before)} released before, unchanged" if before else ""
    typer.echo(f"released {len(released) - len(before)} slot(s){again}", err=True)


def main() -> None:
    """Console entry point `torchrl-aops` (exit codes: see the module docstring)."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
