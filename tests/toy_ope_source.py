"""A third OPE source, added as a user would: this one file and one `SOURCES` entry
(`tests/workflow/test_ope_sources.py` registers it). Its estimate is the policy's mean
action on the data's observations times `scale` (no learning: a stand-in for a real
estimator), cached in the run directory's `toy.json` like FQE's values."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from torchrl_aops.workflow._cache import OPEValues
from torchrl_aops.workflow.ope_sources import OPESource
from torchrl_aops.workflow.rundir import RunDir

CACHE = "toy.json"

ENTRY = OPESource(
    name="toy",
    value_key="ope_toy",
    stderr_key="ope_toy_stderr",
    diagnostics=("action_mean",),
    settings=None,  # its settings are `RunSettings.ope_options["toy"]`
    estimate=f"{__name__}:estimate",
    settings_kwarg="toy_kwargs",
    hook=f"{__name__}:hook_estimate",
    says="toy OPE",
    cache_files=(CACHE,),
)


def _value(policy: Any, observations: torch.Tensor, scale: float) -> float:
    from tensordict import TensorDict

    with torch.no_grad():
        out = policy(TensorDict({"observation": observations}, batch_size=[len(observations)]))
    return scale * float(out.get("action_value", out["action"]).float().mean())


def _observations(data: Any) -> torch.Tensor:
    td = data if hasattr(data, "batch_size") else data[:]
    return td["observation"][:64].float()


def estimate(ids, policies, data, run_dir, *, gamma, seed, toy_kwargs=None, progress=False,
             data_id=None, cached_only=False, **_: Any) -> OPEValues | None:  # fmt: skip
    """The run's cached estimate of each candidate (`None` with `cached_only` and a miss)."""
    scale = float(dict(toy_kwargs or {}).get("scale", 1.0))
    path = Path(RunDir(run_dir).path) / CACHE
    cache = json.loads(path.read_text()) if path.is_file() else {}
    key = f"{data_id}|{gamma}|{seed}|{scale}"
    known = cache.get(key, {})
    if cached_only and any(i not in known for i in ids):
        return None
    obs = None
    for i, policy in zip(ids, policies, strict=True):
        if i not in known:
            obs = _observations(data) if obs is None else obs
            known[i] = _value(policy, obs, scale)
    path.write_text(json.dumps({**cache, key: known}))
    values = torch.tensor([known[i] for i in ids], dtype=torch.float64)
    means = [v / scale for v in values.tolist()]
    return OPEValues(values, torch.full_like(values, 0.5), {"action_mean": means})


def hook_estimate(estimates: Any, policy: Any) -> tuple[float, float, dict[str, float]]:
    """The Trainer hook's estimate of one snapshot."""
    scale = float(estimates._settings.ope_options.get("toy", {}).get("scale", 1.0))
    value = _value(policy, _observations(estimates.replay_buffer), scale)
    return (value, 0.5, {}) if math.isfinite(value) else (math.nan, 0.0, {})
