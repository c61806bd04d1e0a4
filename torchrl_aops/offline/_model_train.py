"""The model ensemble of the model-based estimate and its training (private helper).

`E` members share an architecture: an MLP from the normalised observation and
action to a Gaussian over the normalised change of the observation and the
reward (mean and log standard deviation per feature, the log-std softly
bounded as in PETS, Chua et al. 2018) and, when the data has terminations, a
termination logit. Their parameters are stacked along a leading dimension
(:mod:`._fqe_critic`'s batched MLP, one `baddbmm` per layer), so one call
evaluates every member on every input. Each member trains on its own
bootstrap resample of the transitions from its own initialisation, with a
Gaussian negative log-likelihood (and a binary cross-entropy on
termination); the parameters with the lowest held-out error are kept.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from ._fqe_config import _seed
from ._fqe_critic import critic_forward, init_member_params
from ._model_config import EnsembleMismatchError, ModelBasedConfig

__all__ = ["Ensemble", "train_ensemble"]

# Stream tags for _seed(seed, tag, ...), apart from FQE's.
SPLIT, BATCHES, BOOT, INIT, SUBSET, NOISE, ACTIONS, TERM_INIT = range(100, 108)
_MIN_LOGSTD, _MAX_LOGSTD = -6.0, 1.0
_EVAL_CHUNK = 8192


@dataclass
class Ensemble:
    """The trained members and the normalisation they read and write.

    `params` are `[weight_0, bias_0, ...]` stacked over members, `(E, ...)`.
    Observations are standardised by `obs_loc/obs_scale`, continuous actions
    by `act_loc/act_scale` (discrete ones are one-hot); the targets are the
    standardised change of the observation and reward (`delta_*`, `rew_*`).
    """

    params: list[torch.Tensor]
    term_params: list[torch.Tensor] | None
    obs_loc: torch.Tensor
    obs_scale: torch.Tensor
    act_loc: torch.Tensor
    act_scale: torch.Tensor
    delta_loc: torch.Tensor
    delta_scale: torch.Tensor
    rew_loc: float
    rew_scale: float
    obs_lo: torch.Tensor
    obs_hi: torch.Tensor
    rew_lo: float
    rew_hi: float
    has_term: bool
    discrete: bool
    num_actions: int | None

    @property
    def num_members(self) -> int:
        return self.params[0].shape[0]

    @property
    def obs_dim(self) -> int:
        return self.obs_loc.shape[0]

    def encode_actions(self, act: torch.Tensor) -> torch.Tensor:
        """`(n, A)` continuous actions or `(n,)` indices -> `(n, in_a)` model inputs."""
        if self.discrete:
            assert self.num_actions is not None  # set with `discrete` (`infer_action_space`)
            return torch.nn.functional.one_hot(act.long(), self.num_actions).float()
        return (act.float() - self.act_loc) / self.act_scale

    def inputs(self, obs: torch.Tensor, act_enc: torch.Tensor) -> torch.Tensor:
        return torch.cat([(obs - self.obs_loc) / self.obs_scale, act_enc], -1)

    def forward(self, x: torch.Tensor, params: list[torch.Tensor] | None = None):
        """Every member on `x` `(n, in)` (or `(E, n, in)`, one set each).

        Returns:
            `(mean, logstd, logit)`: `(E, n, D + 1)` twice (normalised change of
            the observation, then reward) and `(E, n)` termination logits
            (None without terminations in the data).
        """
        out = critic_forward(self.params if params is None else params, x)
        d1 = self.obs_dim + 1
        mean, raw = out[..., :d1], out[..., d1:]
        logstd = _MAX_LOGSTD - torch.nn.functional.softplus(_MAX_LOGSTD - raw)
        logstd = _MIN_LOGSTD + torch.nn.functional.softplus(logstd - _MIN_LOGSTD)
        logit = critic_forward(self.term_params, x)[..., 0] if self.term_params else None
        return mean, logstd, logit

    def state_dict(self) -> TensorDict:
        names = {f"p{i}": p for i, p in enumerate(self.params)}
        names |= {f"t{i}": p for i, p in enumerate(self.term_params or [])}
        tensors = {k: getattr(self, k) for k in _NORMALIZATION}
        scalars = {k: torch.tensor(float(getattr(self, k))) for k in _SCALARS}
        return TensorDict(params=TensorDict(names), normalization=TensorDict(tensors | scalars))


def _scale(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    loc, scale = x.mean(0), x.std(0) if x.shape[0] > 1 else torch.ones_like(x[0])
    return loc, torch.where(scale > 1e-8, scale, torch.ones_like(scale))


def _stacked(cfg: ModelBasedConfig, in_dim: int, out: int, tag: int, device) -> list:
    """`E` MLPs' initial parameters, stacked (member `e` seeded by `(seed, tag, e)`)."""
    members = [
        init_member_params(
            in_dim, cfg.hidden_sizes, out, seed=_seed(cfg.seed, tag, e), output_bias=0.0
        )
        for e in range(cfg.num_members)
    ]
    return [
        torch.stack([m[name] for m in members]).to(device).requires_grad_(True)
        for name in members[0]
    ]


def _targets(trans, device) -> tuple[torch.Tensor, ...]:
    obs, nxt = trans.obs.to(device), trans.next_obs.to(device)
    return obs, nxt - obs, trans.reward.to(device).float(), trans.terminated.to(device).float()


def _init_ensemble(cfg: ModelBasedConfig, trans, data_act, kind, n_act, device) -> Ensemble:
    obs, delta, rew, term = _targets(trans, device)
    obs_loc, obs_scale = _scale(obs)
    delta_loc, delta_scale = _scale(delta)
    if kind == "continuous":
        act_loc, act_scale = _scale(data_act.to(device).float())
        in_a = act_loc.shape[0]
    else:
        act_loc = act_scale = torch.zeros(0, device=device)
        in_a = n_act
    lo = torch.minimum(obs.min(0).values, (obs + delta).min(0).values)
    hi = torch.maximum(obs.max(0).values, (obs + delta).max(0).values)
    width = (hi - lo) * cfg.obs_margin
    in_dim = obs.shape[1] + in_a
    params = _stacked(cfg, in_dim, 2 * (obs.shape[1] + 1), INIT, device)
    # Termination is its own network: sharing the dynamics' features, it learned little more
    # than the base rate (the features serve the Gaussian likelihood's far larger gradients).
    term_params = _stacked(cfg, in_dim, 1, TERM_INIT, device) if bool(term.any()) else None
    rew_scale = float(rew.std()) if rew.numel() > 1 else 1.0
    return Ensemble(
        params=params,
        term_params=term_params,
        obs_loc=obs_loc,
        obs_scale=obs_scale,
        act_loc=act_loc,
        act_scale=act_scale,
        delta_loc=delta_loc,
        delta_scale=delta_scale,
        rew_loc=float(rew.mean()),
        rew_scale=rew_scale if rew_scale > 1e-8 else 1.0,
        obs_lo=lo - width,
        obs_hi=hi + width,
        rew_lo=float(rew.min()),
        rew_hi=float(rew.max()),
        has_term=term_params is not None,
        discrete=kind != "continuous",
        num_actions=n_act,
    )


def _dataset(ens: Ensemble, trans, data_act, device):
    """Model inputs `(N, in)`, targets `(N, D + 1)` and termination flags `(N,)`."""
    obs, delta, rew, term = _targets(trans, device)
    x = ens.inputs(obs, ens.encode_actions(data_act.to(device)))
    y = torch.cat(
        [(delta - ens.delta_loc) / ens.delta_scale, ((rew - ens.rew_loc) / ens.rew_scale)[:, None]],
        -1,
    )
    return x, y, term


def _loss(ens: Ensemble, x, y, term) -> torch.Tensor:
    """Sum over members of each member's mean Gaussian NLL (+ termination BCE)."""
    mean, logstd, logit = ens.forward(x)
    nll = (0.5 * ((y - mean) * torch.exp(-logstd)) ** 2 + logstd).mean((1, 2))
    if logit is not None:
        nll = nll + torch.nn.functional.binary_cross_entropy_with_logits(
            logit, term, reduction="none"
        ).mean(1)
    return nll.sum()


@torch.no_grad()
def heldout_stats(ens: Ensemble, x, y, params=None) -> tuple[torch.Tensor, float]:
    """Each member's held-out mean squared error `(E,)` and the members' mean disagreement."""
    sq = torch.zeros(ens.num_members, device=x.device)
    spread = 0.0
    for j in range(0, x.shape[0], _EVAL_CHUNK):
        mean, _, _ = ens.forward(x[j : j + _EVAL_CHUNK], params)
        sq += ((mean - y[j : j + _EVAL_CHUNK]) ** 2).mean(-1).sum(-1)
        spread += float(mean.std(0).mean(-1).sum())
    return sq / x.shape[0], spread / x.shape[0]


def _split(cfg: ModelBasedConfig, n: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The held-out and training positions of `n` transitions (seeded by `cfg.seed`)."""
    gen = torch.Generator().manual_seed(_seed(cfg.seed, SPLIT))
    perm = torch.randperm(n, generator=gen).to(device)
    n_hold = int(round(cfg.holdout_fraction * n)) if n > 1 else 0
    return perm[:n_hold], perm[n_hold:]


def _final_stats(ens: Ensemble, x, y, hold) -> tuple[torch.Tensor, float]:
    """The members' held-out RMSE `(E,)` and disagreement (nan without a held-out set)."""
    if not hold.numel():
        return torch.full((ens.num_members,), math.nan), math.nan
    err, spread = heldout_stats(ens, x[hold], y[hold])
    return err.sqrt().cpu(), spread


_NORMALIZATION = ("obs_loc", "obs_scale", "act_loc", "act_scale", "delta_loc", "delta_scale",
                  "obs_lo", "obs_hi")  # fmt: skip
_SCALARS = ("rew_loc", "rew_scale", "rew_lo", "rew_hi")


def load_ensemble(
    cfg: ModelBasedConfig, trans, data_act, kind, n_act, state
) -> tuple[Ensemble, torch.Tensor, float]:
    """A trained ensemble (:meth:`Ensemble.state_dict`, a result's `model`) for new data:
    its members and normalisation as they were trained, its held-out error and disagreement
    measured on this data's held-out split. No training.

    Raises:
        EnsembleMismatchError: `state` is not an ensemble of these settings for data of these
            shapes.
    """
    device = torch.device(cfg.device) if cfg.device is not None else trans.obs.device
    ens = _init_ensemble(cfg, trans, data_act, kind, n_act, device)  # the shapes it must have
    try:
        params, norm = state["params"], state["normalization"]
        new = [params[f"p{i}"].to(device) for i in range(len(ens.params))]
        term = (
            [params[f"t{i}"].to(device) for i in range(len(ens.params))] if "t0" in params else None
        )
        extra = (
            set(params.keys())
            - {f"p{i}" for i in range(len(new))}
            - {f"t{i}" for i in range(len(term or []))}
        )
        tensors = {k: norm[k].to(device) for k in _NORMALIZATION}
        scalars = {k: float(norm[k]) for k in _SCALARS}
    except (KeyError, TypeError, AttributeError) as err:
        raise EnsembleMismatchError(
            f"Expected `ensemble` to be a trained model's state (a ModelBasedResult's `model`), "
            f"got one without {err}."
        ) from None
    shapes = [tuple(p.shape) for p in ens.params]
    if (
        extra
        or [tuple(p.shape) for p in new] != shapes
        or any(tuple(t.shape) != tuple(getattr(ens, k).shape) for k, t in tensors.items())
    ):
        raise EnsembleMismatchError(
            "Expected `ensemble` trained with these settings (num_members, hidden_sizes) on data "
            f"of these observation and action shapes (parameters {shapes}), got parameters "
            f"{[tuple(p.shape) for p in new]}."
        )
    ens.params, ens.term_params, ens.has_term = new, term, term is not None
    for k, v in (tensors | scalars).items():
        setattr(ens, k, v)
    x, y, _ = _dataset(ens, trans, data_act, device)
    hold, _ = _split(cfg, x.shape[0], device)
    return ens, *_final_stats(ens, x, y, hold)


def train_ensemble(
    cfg: ModelBasedConfig, trans, data_act, kind, n_act, advance: Callable[[int, str], None]
) -> tuple[Ensemble, torch.Tensor, float]:
    """Train the ensemble on the transitions.

    Returns:
        `(ensemble, model_error, data_disagreement)`: the members with their
        best held-out parameters, their held-out RMSE `(E,)` and the members'
        disagreement on the held-out transitions (nan without a held-out set).
    """
    device = torch.device(cfg.device) if cfg.device is not None else trans.obs.device
    ens = _init_ensemble(cfg, trans, data_act, kind, n_act, device)
    x, y, term = _dataset(ens, trans, data_act, device)
    n, e_num = x.shape[0], cfg.num_members
    hold, train = _split(cfg, n, device)
    n_hold = hold.numel()
    boot = torch.stack(
        [
            torch.randint(
                train.numel(),
                (train.numel(),),
                generator=torch.Generator().manual_seed(_seed(cfg.seed, BOOT, e)),
            )
            for e in range(e_num)
        ]
    ).to(device)
    boot = train[boot]  # (E, N_train) each member's resample
    trainable = ens.params + (ens.term_params or [])
    opt = torch.optim.Adam(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)
    batch_gen = torch.Generator().manual_seed(_seed(cfg.seed, BATCHES))
    best = [p.detach().clone() for p in trainable]
    best_err = torch.full((e_num,), math.inf, device=device)
    rows = torch.arange(e_num, device=device)[:, None]
    for step in range(1, cfg.num_steps + 1):
        pick = torch.randint(boot.shape[1], (e_num, cfg.batch_size), generator=batch_gen)
        idx = boot[rows, pick.to(device)]  # (E, B)
        opt.zero_grad(set_to_none=True)
        _loss(ens, x[idx], y[idx], term[idx]).backward()
        opt.step()
        if n_hold and (step % cfg.eval_every == 0 or step == cfg.num_steps):
            err, _ = heldout_stats(ens, x[hold], y[hold])
            better = err < best_err
            best_err = torch.where(better, err, best_err)
            for b, p in zip(best, trainable, strict=True):
                b[better] = p.detach()[better]
        advance(1, "model-based OPE: training the models")
    final = best if n_hold else [p.detach().clone() for p in trainable]
    ens.params, ens.term_params = final[: len(ens.params)], final[len(ens.params) :] or None
    return ens, *_final_stats(ens, x, y, hold)
