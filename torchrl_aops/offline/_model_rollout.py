"""Rolling every candidate out in the learned model (private helper of :mod:`.model_based`).

Each member rolls each policy out from every initial state on its own (its
own prediction at its own states), so a policy's `E` rollouts give `E` value
estimates. At every step all members are also evaluated at the states each
rollout reached, and the spread of their predictions is the disagreement.
All candidates of a chunk go through the ensemble in one call; each policy is
called once per step on its `E * S` states. The model noise and the policies'
action draws are seeded per step only, the same for every candidate (common
random numbers), so an estimate does not depend on the other candidates.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from ..errors import ArgumentError
from ._fqe_config import _seed
from ._fqe_data import _call, action_index
from ._model_config import ModelBasedConfig
from ._model_train import ACTIONS, NOISE, Ensemble

__all__ = ["RolloutSpec", "Rollouts", "rollout_all"]


@dataclass
class RolloutSpec:
    """What the policies read and write: keys, shapes, dtypes and the action space."""

    obs_key: object
    action_key: object
    obs_shape: torch.Size
    obs_dtype: torch.dtype
    action_shape: torch.Size
    kind: str
    num_actions: int | None


@dataclass
class Rollouts:
    """Per policy: member values `(K, E)`, disagreement `(K,)`, and why a rollout failed."""

    member_values: torch.Tensor
    disagreement: torch.Tensor
    failure: list[str | None]


def _actions(policy, k: int, obs: torch.Tensor, spec: RolloutSpec, stochastic: bool, seed: int):
    """The policy's actions on flat observations `(n, D)`: `(encoded input, failure)`."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    n = obs.shape[0]
    td = TensorDict({spec.obs_key: obs.reshape(n, *spec.obs_shape).to(spec.obs_dtype)}, [n])
    et = ExplorationType.RANDOM if stochastic else ExplorationType.DETERMINISTIC
    with set_exploration_type(et):
        torch.manual_seed(seed)
        act = _call(policy, td, k, spec.action_key).get(spec.action_key).detach()
    if act.shape[1:] != spec.action_shape:
        raise ArgumentError(
            f"Expected policy {k} to output actions of shape {tuple(spec.action_shape)} per "
            f"state (the dataset's {spec.action_key!r}), got {tuple(act.shape[1:])}; check the "
            "policy's action spec."
        )
    act = act.to(obs.device)
    bad = ~torch.isfinite(act.reshape(n, -1).float()).all(-1)
    if bad.any():
        return None, f"{int(bad.sum())} of {n} actions not finite"
    if spec.kind == "continuous":
        return act.reshape(n, -1).float(), None
    return action_index(act, spec.kind, spec.num_actions, f"the actions of policy {k}"), None


def _predict(ens: Ensemble, x: torch.Tensor, kc: int, s_num: int, measure: bool):
    """Each rollout's own member's prediction at its states, and (if `measure`) the spread.

    `x` is `(kc * E * S, in)`, rollout-major. Returns the own member's mean and
    log-std `(kc, E, S, D + 1)`, termination logit `(kc, E, S)` (or None), and
    the members' disagreement `(kc, E, S)` (None unless `measure`).
    """
    e_num = ens.num_members
    with torch.no_grad():
        if not measure:  # member e on rollout e's states only
            xe = x.reshape(kc, e_num, s_num, -1).transpose(0, 1).reshape(e_num, kc * s_num, -1)
            mean, logstd, logit = ens.forward(xe)  # (E, kc * S, ...)

            def own(t):
                return t.reshape(e_num, kc, s_num, *t.shape[2:]).transpose(0, 1)

            return own(mean), own(logstd), None if logit is None else own(logit), None
        mean, logstd, logit = ens.forward(x)  # every member on every rollout's states
    idx = torch.arange(e_num, device=x.device)

    def diag(t):  # (E_m, kc * E * S, ...) -> (kc, E, S, ...), member e at rollout e
        t = t.reshape(e_num, kc, e_num, s_num, *t.shape[2:])
        return t[idx, :, idx].transpose(0, 1)

    spread = mean.reshape(e_num, kc, e_num, s_num, -1).std(0).mean(-1)
    return diag(mean), diag(logstd), None if logit is None else diag(logit), spread


def _rollout_chunk(
    cfg: ModelBasedConfig,
    ens: Ensemble,
    policies: Sequence,
    ks: Sequence[int],
    init_obs: torch.Tensor,
    spec: RolloutSpec,
    flags: Sequence[bool],
    advance: Callable[[int, str], None],
) -> tuple[torch.Tensor, torch.Tensor, list[str | None]]:
    e_num, s_num, d = ens.num_members, init_obs.shape[0], ens.obs_dim
    kc, horizon, gamma = len(ks), cfg.resolved_horizon(), cfg.gamma
    dev = init_obs.device
    obs = init_obs[None, None].expand(kc, e_num, s_num, d).clone()
    alive = torch.ones(kc, e_num, s_num, device=dev)
    ret = torch.zeros(kc, e_num, s_num, device=dev)
    dis, wsum = torch.zeros(kc, device=dev), torch.zeros(kc, device=dev)
    failure: list[str | None] = [None] * kc
    for t in range(horizon):
        act_seed = _seed(cfg.seed, ACTIONS, t)
        encoded = []
        for j, k in enumerate(ks):
            a, why = _actions(policies[k], k, obs[j].reshape(-1, d), spec, flags[k], act_seed)
            if why is not None and failure[j] is None:
                failure[j] = f"{why} at step {t}"
            if a is None:  # the candidate is marked; zeros keep the others' rollout going
                rows = e_num * s_num
                a = (
                    torch.zeros(rows, dtype=torch.long, device=dev)
                    if ens.discrete
                    else torch.zeros(rows, ens.act_loc.shape[0], device=dev)
                )
            encoded.append(ens.encode_actions(a))
        x = ens.inputs(obs.reshape(-1, d), torch.cat(encoded, 0))
        measure = t % cfg.disagreement_every == 0
        m_own, ls_own, lg_own, spread = _predict(ens, x, kc, s_num, measure)
        y = m_own
        if cfg.sample_dynamics:
            gen = torch.Generator().manual_seed(_seed(cfg.seed, NOISE, t))
            noise = torch.randn(e_num, s_num, d + 1, generator=gen).to(dev)
            y = m_own + torch.exp(ls_own) * noise
        delta = y[..., :d] * ens.delta_scale + ens.delta_loc
        reward = (y[..., d] * ens.rew_scale + ens.rew_loc).clamp(ens.rew_lo, ens.rew_hi)
        w = alive * gamma**t
        ret += w * reward
        if spread is not None:
            dis += (w * spread).sum((1, 2))
            wsum += w.sum((1, 2))
        if lg_own is not None:
            alive = alive * (1.0 - torch.sigmoid(lg_own))
        nxt = torch.maximum(torch.minimum(obs + delta, ens.obs_hi), ens.obs_lo)
        finite = torch.isfinite(nxt).all(-1).all(-1).all(-1) & torch.isfinite(ret).all(-1).all(-1)
        for j in range(kc):
            if not bool(finite[j]) and failure[j] is None:
                failure[j] = f"model predictions not finite at step {t}"
        obs = torch.nan_to_num(nxt, nan=0.0, posinf=0.0, neginf=0.0)
        advance(kc, "model-based OPE: rolling out")
    values = ret.mean(-1)  # (kc, E)
    disagreement = dis / wsum.clamp_min(1e-12)
    for j in range(kc):
        if failure[j] is not None:
            values[j] = torch.nan
            disagreement[j] = torch.nan
    return values, disagreement, failure


def rollout_all(
    cfg: ModelBasedConfig,
    ens: Ensemble,
    policies: Sequence,
    init_obs: torch.Tensor,
    spec: RolloutSpec,
    flags: Sequence[bool],
    advance: Callable[[int, str], None],
) -> Rollouts:
    """Roll every policy out from `init_obs` `(S, D)` for the configured horizon."""
    k = len(policies)
    e_num, s_num = ens.num_members, init_obs.shape[0]
    chunk = max(1, cfg.rollout_chunk // (e_num * e_num * s_num))
    values, dis, failure = [], [], []
    devices = [init_obs.device] if init_obs.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        for start in range(0, k, chunk):
            ks = list(range(start, min(k, start + chunk)))
            v, dd, f = _rollout_chunk(cfg, ens, policies, ks, init_obs, spec, flags, advance)
            values.append(v)
            dis.append(dd)
            failure += f
    return Rollouts(torch.cat(values).cpu(), torch.cat(dis).cpu(), failure)
