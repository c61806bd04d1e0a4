"""The options and arguments of the commands, each declared once, with its check and help.

A callback refuses a bad value before any work, with `typer.BadParameter` naming the flag
(an env or factory that cannot be resolved, a choice that is not one, a logger whose
package is missing). The choices of the selector's settings are read when a flag is used,
so that `--help` imports no torch. A flag that sets a run setting takes its default from
the setting's field (:mod:`torchrl_aops.workflow.settings`), never a copy of it
(`tests/workflow/test_settings_declared_once.py`).
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from typing import Any

import typer

from ..factories import resolve_env
from ..settings import (
    BACKENDS,
    DEFAULT_BUDGET,
    MAX_RUN_SEED,
    REPORT_TOP,
    STOP_RULES,
    TRUST_FEATURES,
    RunOptions,
    RunSettings,
)
from ._errors import EXIT_NONE_QUALIFIES


def _finite(value: float | None) -> float | None:
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"expected a finite number, got {value}")
    return value


def _share(value: float, name: str) -> float:
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise typer.BadParameter(f"Expected {name} in [0, 1], got {value!r}.")
    return value


def _choice(value: str, choices: tuple[str, ...], name: str) -> str:
    if value not in choices:
        raise typer.BadParameter(f"expected one of {', '.join(choices)}, got {value!r}")
    return value


def _env(value: str) -> str:
    try:
        resolve_env(value)
    except (ValueError, TypeError) as err:
        raise typer.BadParameter(" ".join(str(err).split())) from None
    return value


def _factory(value: str) -> str:
    from ..checkpoints import resolve_factory

    try:
        resolve_factory(value)
    except (ValueError, TypeError) as err:
        raise typer.BadParameter(" ".join(str(err).split())) from None
    return value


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
    REPORT_TOP,
    "--top",
    min=0,
    help="Candidates listed by posterior mean and by P(best) (the rest in one line); 0: none.",
)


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
Budget = typer.Option(DEFAULT_BUDGET, "--budget", help="Online episodes to spend in total.")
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
OpeWaitOption = typer.Option(
    RunOptions.ope_wait,
    "--ope-wait",
    callback=lambda v: _share(v, "--ope-wait"),
    help="Share of --budget, in [0, 1], that may run before the off-policy estimates arrive: "
    "above 0 they train in a background process while the first episodes run (0: wait for "
    "them before any episode; 1: never wait).",
)
ReturnBoundsOption = typer.Option(
    None if RunOptions.return_bounds is None else "{:g},{:g}".format(*RunOptions.return_bounds),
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
    from ..loggers import LOGGER_PACKAGES, logger_kinds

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
    from ...selection.models.trust import TRUST_NAMES

    return TRUST_NAMES


def _noise_names() -> tuple[str, ...]:
    from ...selection.config import NOISE_NAMES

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
OpeOption = typer.Option(
    None,
    "--ope-option",
    help="A setting of another registered OPE source in --ope, NAME.KEY=VALUE (JSON value), "
    "repeatable (FQE's are --fqe-option, the model's --model-option).",
)
SelectorOption = typer.Option(
    None,
    "--selector-option",
    help="A selector setting KEY=VALUE (a field of SelectorConfig, e.g. sqrt_beta=3 or "
    "priors='{\"nugget\": [0.3, 2.0]}'; JSON value), repeatable. The seed is --seed's; "
    "--ope-trust and --return-noise set their own fields.",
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


# ------------------------------------------------------ operator in the loop
# `suggest` / `observe` / `status`: episodes run outside this process (a robot,
# a lab's scheduler) on a run prepared by `select --budget 0`.

OperatorOut = typer.Argument(..., help="Output directory of a `select` run (e.g. --budget 0).")
LockTimeout = typer.Option(
    60.0, "--timeout", min=0.0, help="Seconds to wait for another process holding the state."
)


ReleaseSlots = typer.Argument(
    None, metavar="[SLOT]...", help="Seeds of the reserved slots, as `suggest` printed them."
)
