"""The batched FQE training loop (private helper of :mod:`torchrl_aops.offline.fqe`)."""

from __future__ import annotations

import warnings
from typing import cast

import torch
from tensordict import TensorDict, TensorDictBase

from .._progress import progress_bar
from ..errors import ArgumentError, ArgumentTypeError
from ._fqe_config import (
    _BATCHES,
    _BOOT,
    _INIT,
    _LSTD,
    _SPLIT,
    FQEConfig,
    FQEDivergenceWarning,
    FQEResult,
    _seed,
)
from ._fqe_critic import critic_features, critic_forward, init_member_params, param_names

__all__ = ["BatchedFit"]

_MAX_HELDOUT = 4096  # held-out transitions scored per evaluation
_CHUNK = 4096  # states per forward pass when scoring initial states
_LSTD_CHUNK = 1024  # transitions per block of the least-squares accumulation


def _stack_samples(acts, name: str) -> torch.Tensor:
    """`(K, N, M, A)` continuous samples, deterministic policies repeated to M."""
    m = max(a.samples.shape[1] for a in acts)
    return torch.stack([a.samples.expand(-1, m, -1) for a in acts], 0)


def _normalization(cfg, trans, data_act, kind, init_from) -> TensorDictBase:
    if init_from is not None:
        return init_from["normalization"].clone()
    obs = torch.cat([trans.obs, trans.next_obs], 0)
    loc, scale = obs.mean(0), obs.std(0) if obs.shape[0] > 1 else torch.ones(obs.shape[1])
    if not cfg.normalize_observations:
        loc, scale = torch.zeros_like(loc), torch.ones_like(scale)
    scale = torch.where(scale > 1e-6, scale, torch.ones_like(scale))
    if kind == "continuous" and cfg.normalize_observations:
        a_loc = data_act.mean(0)
        a_scale = data_act.std(0) if data_act.shape[0] > 1 else torch.ones(data_act.shape[1])
        a_scale = torch.where(a_scale > 1e-6, a_scale, torch.ones_like(a_scale))
    else:
        width = data_act.shape[1] if kind == "continuous" else 0
        a_loc, a_scale = torch.zeros(width), torch.ones(width)
    r_max = float(trans.reward.abs().max())
    c = (1 - cfg.gamma) / r_max if cfg.normalize_rewards and r_max > 0 else 1.0
    return TensorDict(
        obs_loc=loc,
        obs_scale=scale,
        act_loc=a_loc,
        act_scale=a_scale,
        reward_scale=torch.tensor(c, dtype=torch.float64),
    )


def _init_params(cfg, in_dim, out_dim, k, level, init_from, init_index, device):
    b = cfg.num_bootstrap
    names = param_names(len(cfg.hidden_sizes) + 1)
    members = [
        init_member_params(
            in_dim, cfg.hidden_sizes, out_dim, seed=_seed(cfg.seed, _INIT, j), output_bias=level
        )
        for j in range(b)
    ]
    # (K, B, ...): the same initial critic for member j of every policy.
    params = {
        n: torch.stack([m[n] for m in members], 0).expand(k, *([-1] * 3)).clone() for n in names
    }
    if init_from is not None:
        prev = init_from["critic"]
        k_prev = prev.batch_size[0]
        if init_index is None:
            init_index = [min(i, k_prev - 1) for i in range(k)]
        init_index = list(init_index)
        if len(init_index) != k:
            raise ArgumentError(
                f"Expected `init_index` with one entry per policy ({k}), got {len(init_index)}."
            )
        if prev.batch_size[1] != b or set(prev.keys()) != set(names):
            raise ArgumentError(
                "Expected `init_from` critics with the same architecture (num_bootstrap="
                f"{b}, {len(names) // 2} layers), got batch_size {list(prev.batch_size)} and "
                f"parameters {sorted(prev.keys())}."
            )
        for n in names:
            if prev[n].shape[2:] != params[n].shape[2:]:
                raise ArgumentError(
                    f"Expected `init_from` parameter {n!r} of shape {tuple(params[n].shape[2:])}"
                    f" per critic, got {tuple(prev[n].shape[2:])}; hidden sizes or input "
                    "dimension differ."
                )
        for i, j in enumerate(init_index):
            if j is None:
                continue
            if not 0 <= j < k_prev:
                raise ArgumentError(
                    f"Expected `init_index` entries in [0, {k_prev}) or None, got {j} for "
                    f"policy {i}."
                )
            if not all(torch.isfinite(prev[n][j]).all() for n in names):
                continue  # a diverged previous critic: start this policy fresh
            for n in names:
                params[n][i] = prev[n][j]
    return [params[n].reshape(k * b, *params[n].shape[2:]).to(device) for n in names], names


class BatchedFit:
    """One fit of all `K * B` critics together; see :meth:`torchrl_aops.offline.fqe.FQE.fit`.

    The constructor prepares the normalised tensors, the random streams and
    the critics; :meth:`run` trains (:meth:`train_step`, :meth:`evaluate`)
    and returns the :class:`FQEResult`. Critic `c` belongs to policy `c // B`
    (member `c % B`); its parameters are rows of the `(K * B, ...)` tensors.
    """

    def __init__(
        self,
        cfg: FQEConfig,
        trans,
        data_act: torch.Tensor,
        kind: str,
        n_act: int | None,
        acts_next: list,
        acts_init: list,
        init_obs: torch.Tensor,
        *,
        init_from: FQEResult | TensorDictBase | None,
        init_index,
        progress: bool,
    ) -> None:
        if isinstance(init_from, FQEResult):  # (the cast: mypy allows a subclass of both)
            init_from = cast(TensorDictBase, init_from.state_dict())
        if init_from is not None and not isinstance(init_from, TensorDictBase):
            raise ArgumentTypeError(
                "Expected `init_from` to be an FQEResult or its state_dict(), got "
                f"{type(init_from).__name__}."
            )
        self.cfg, self.kind, self.n_act, self.progress = cfg, kind, n_act, progress
        self.k, self.b, self.gamma = len(acts_next), cfg.num_bootstrap, cfg.gamma
        self.c_total = self.k * self.b
        self.device = cfg.device or trans.obs.device
        self._prepare_data(trans, data_act, acts_next, acts_init, init_obs, init_from)
        self._draw_streams()
        self._init_critics(init_from, init_index)
        self._init_tracking(trans)

    @property
    def _num_actions(self) -> int:
        """The number of discrete actions (`infer_action_space` counts every discrete kind's)."""
        assert self.n_act is not None
        return self.n_act

    # ------------------------------------------------------------------ setup
    def _prepare_data(self, trans, data_act, acts_next, acts_init, init_obs, init_from) -> None:
        """Normalised transitions, and the policies' actions as `(K, ...)` tensors."""
        norm = _normalization(self.cfg, trans, data_act, self.kind, init_from)
        if norm["obs_loc"].shape[0] != trans.obs.shape[1]:
            raise ArgumentError(
                f"Expected `init_from` normalisation for {trans.obs.shape[1]} observation "
                f"features, got {norm['obs_loc'].shape[0]}."
            )
        self.norm, self.c = norm, float(norm["reward_scale"])
        self._nd = norm.to(self.device)
        self.n = trans.obs.shape[0]
        self.obs, self.next_obs = self._obs_n(trans.obs), self._obs_n(trans.next_obs)
        self.s0 = self._obs_n(init_obs)
        self.reward = (trans.reward.to(self.device) * self.c).float()
        self.notterm = (~trans.terminated).to(self.device).float()
        if self.kind == "continuous":
            self.act = self._act_n(data_act)
            self.nxt = self._act_n(_stack_samples(acts_next, "next"))  # (K, N, M, A)
            self.ini = self._act_n(_stack_samples(acts_init, "initial"))  # (K, S, M0, A)
            self.in_dim, self.out_dim = self.obs.shape[1] + self.act.shape[1], 1
        else:
            self.act = data_act.to(self.device)
            self.nxt = torch.stack([a.probs for a in acts_next], 0).to(self.device)  # (K, N, A)
            self.ini = torch.stack([a.probs for a in acts_init], 0).to(self.device)  # (K, S, A)
            self.in_dim, self.out_dim = self.obs.shape[1], self._num_actions
        self.pol_of = torch.arange(self.c_total, device=self.device) // self.b

    def _draw_streams(self) -> None:
        """Held-out split, minibatch indices, bootstrap weights, least-squares samples."""
        cfg, n, b, device = self.cfg, self.n, self.b, self.device
        g = torch.Generator().manual_seed(_seed(cfg.seed, _SPLIT))
        perm = torch.randperm(n, generator=g)
        self.n_val = int(round(cfg.holdout_fraction * n)) if n >= 20 else 0
        self.val_idx = perm[: self.n_val][:_MAX_HELDOUT].to(device)
        self.train_idx = perm[self.n_val :].to(device)
        n_train = self.train_idx.shape[0]
        g = torch.Generator().manual_seed(_seed(cfg.seed, _BATCHES))
        self.batch_pos = torch.randint(n_train, (cfg.num_steps, cfg.batch_size), generator=g).to(
            device
        )
        if b == 1:
            boot = torch.ones(1, n_train)
        else:
            boot = torch.empty(b, n_train)
            for j in range(b):
                gj = torch.Generator().manual_seed(_seed(cfg.seed, _BOOT, j))
                if cfg.bootstrap_weights == "poisson":
                    boot[j] = torch.poisson(torch.ones(n_train), generator=gj)
                else:
                    boot[j] = torch.empty(n_train).exponential_(generator=gj)
        self.boot = boot.to(device)
        g = torch.Generator().manual_seed(_seed(cfg.seed, _LSTD))
        lstd_pos = torch.randperm(n_train, generator=g)[: cfg.lstd_samples].to(device)
        self.lstd_idx = self.train_idx[lstd_pos]
        self.lstd_w = self.boot[:, lstd_pos].repeat(self.k, 1)

    def _init_critics(self, init_from, init_index) -> None:
        """Online and target parameters, their blocks and the optimizer.

        Blocks of critics keep activations cache-sized; each critic's gradient
        is its own either way, so results do not depend on the block size.
        Each block's parameters are leaf views of the full `(C, ...)` tensors,
        so a block's backward writes its own gradients directly (no
        slice-backward scatter into full-size zero gradients) and the
        optimizer's in-place updates land in `params`.
        """
        level = float(self.reward.mean()) / (1 - self.gamma)
        self.params, self.names = _init_params(
            self.cfg, self.in_dim, self.out_dim, self.k, level, init_from, init_index, self.device
        )
        self.target = [p.clone() for p in self.params]
        block = self.cfg.critics_per_block or self.c_total
        self.blocks = [
            slice(c0, min(c0 + block, self.c_total)) for c0 in range(0, self.c_total, block)
        ]
        self.leaves = [[p[sl].requires_grad_() for p in self.params] for sl in self.blocks]
        self.target_blocks = [[t[sl] for t in self.target] for sl in self.blocks]
        flat_leaves = [p for blk in self.leaves for p in blk]
        try:  # one fused kernel for all parameters; falls back where unsupported
            self.opt = torch.optim.Adam(flat_leaves, lr=self.cfg.lr, fused=True)
        except (RuntimeError, TypeError):
            self.opt = torch.optim.Adam(flat_leaves, lr=self.cfg.lr, foreach=True)
        self.final = [p.detach().clone() for p in self.params]

    def _init_tracking(self, trans) -> None:
        """The value range, and each policy's training state."""
        cfg, k, c = self.cfg, self.k, self.c
        self.lo, self.hi = _value_range(trans.reward, trans.terminated, self.gamma)
        lo, hi = self.lo, self.hi
        self.width = (hi - lo) if hi > lo else max(abs(hi), 1.0)
        self.lo_n = (lo - cfg.divergence_slack * self.width) * c
        self.hi_n = (hi + cfg.divergence_slack * self.width) * c
        self.active = [True] * k
        self.steps = [cfg.num_steps] * k
        self.reason = ["trained for all num_steps"] * k
        self.diverged: list[str | None] = [None] * k
        self.td_rms = torch.full((k,), float("nan"))
        self.history: list[list[float]] = [[] for _ in range(k)]  # initial-state value (normalised)
        self.tol_n = cfg.early_stopping_tol * self.width * c
        self.min_steps = cfg.resolved_min_steps

    # ------------------------------------------------------------------ tensors
    def _obs_n(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.to(self.device) - self._nd["obs_loc"]) / self._nd["obs_scale"]).float()

    def _act_n(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.to(self.device) - self._nd["act_loc"]) / self._nd["act_scale"]).float()

    def _expand_k(self, t: torch.Tensor) -> torch.Tensor:
        """`(K, ...) -> (K*B, ...)`, critic index = policy * B + member."""
        k, b = self.k, self.b
        return t.unsqueeze(1).expand(k, b, *t.shape[1:]).reshape(self.c_total, *t.shape[1:])

    def _select(self, pol_acts: torch.Tensor, sl: slice | None) -> torch.Tensor:
        """`(K, n, ...) -> (critics in sl, n, ...)`."""
        return self._expand_k(pol_acts) if sl is None else pol_acts[self.pol_of[sl]]

    def _q_data(self, params, idx: torch.Tensor) -> torch.Tensor:
        """Q of the dataset's own state-action pairs `idx`, `(C, n)`."""
        if self.kind == "continuous":
            return critic_forward(params, torch.cat([self.obs[idx], self.act[idx]], -1))[..., 0]
        q = critic_forward(params, self.obs[idx])  # (C, n, A)
        return q.gather(-1, self.act[idx].view(1, -1, 1).expand(q.shape[0], -1, 1))[..., 0]

    def _q_policy(self, params, states, pol_acts, sl=None, sel=None) -> torch.Tensor:
        """E_{a ~ pi} Q(s, a): states `(n, D)`, pol_acts `(K, n, M, A)` or `(K, n, A)`.

        `sel`, if given, is the critics' own actions, `_select(pol_acts, sl)`.
        """
        if sel is None:
            sel = self._select(pol_acts, sl)
        if self.kind == "continuous":
            cc, nn_, m, _ = sel.shape
            x = torch.cat([states[None, :, None, :].expand(cc, nn_, m, -1), sel], -1)
            return critic_forward(params, x.reshape(cc, nn_ * m, -1)).reshape(cc, nn_, m).mean(-1)
        return (critic_forward(params, states) * sel).sum(-1)

    def _td_targets(self, params, idx, sl=None, sel=None, states=None) -> torch.Tensor:
        with torch.no_grad():
            # A next value outside what the rewards allow is an extrapolation error:
            # clipping it keeps overestimates from compounding through the bootstrap.
            states = self.next_obs[idx] if states is None else states
            pol = None if sel is not None else self.nxt[:, idx]
            q_next = self._q_policy(params, states, pol, sl, sel).clamp(
                self.lo * self.c, self.hi * self.c
            )
            return self.reward[idx] + self.gamma * self.notterm[idx] * q_next

    def _elementwise_loss(self, delta: torch.Tensor) -> torch.Tensor:
        if self.cfg.loss == "l2":
            return 0.5 * delta.square()
        return torch.nn.functional.huber_loss(
            delta, torch.zeros_like(delta), reduction="none", delta=self.cfg.huber_delta
        )

    # ------------------------------------------------------------------ LSTD-Q head
    def _features(self, params, x: torch.Tensor) -> torch.Tensor:
        h = critic_features(params, x)
        h = h.expand(self.c_total, *h.shape[-2:]) if h.dim() == 2 else h
        return torch.cat([h, torch.ones_like(h[..., :1])], -1)  # (C, n, H + 1)

    def _lstd_features(self, params, idx) -> tuple[torch.Tensor, torch.Tensor]:
        """`Phi` of the data pairs and `Phi'` of the policy's next pairs, `(C, n, dim)`."""
        obs, next_obs = self.obs[idx], self.next_obs[idx]
        if self.kind == "continuous":
            phi = self._features(params, torch.cat([obs, self.act[idx]], -1))
            pa = self.nxt[:, idx]  # (K, n, M, A)
            kk, nn_, m, _ = pa.shape
            x = torch.cat([next_obs[None, :, None, :].expand(kk, nn_, m, -1), pa], -1)
            phi2 = self._features(params, self._expand_k(x.reshape(kk, nn_ * m, -1)))
            return phi, phi2.reshape(self.c_total, nn_, m, -1).mean(2)
        hs, hs2 = self._features(params, obs), self._features(params, next_obs)
        onehot = torch.nn.functional.one_hot(self.act[idx], self._num_actions).float()
        phi = (hs.unsqueeze(-1) * onehot[None, :, None, :]).flatten(-2)
        phi2 = (hs2.unsqueeze(-1) * self._expand_k(self.nxt[:, idx]).unsqueeze(-2)).flatten(-2)
        return phi, phi2

    def _lstd_head(self, params) -> tuple[torch.Tensor, torch.Tensor]:
        """Least-squares TD fixed point of each critic's last layer given its features.

        Solves `Phi^T W (Phi - gamma (1 - terminated) Phi'_pi) theta = Phi^T W r`
        (ridge-regularised) per critic: all Bellman backups of the linear head
        at once. Critics whose solution is not finite or leaves the possible
        value range keep their head. Returns the new last-layer weight and bias.
        """
        cfg, c_total, device = self.cfg, self.c_total, self.device
        lstd_idx, lstd_w = self.lstd_idx, self.lstd_w
        with torch.no_grad():
            dim = ((cfg.hidden_sizes[-1] if cfg.hidden_sizes else self.in_dim) + 1) * (
                1 if self.kind == "continuous" else self._num_actions
            )
            a_mat = torch.zeros(c_total, dim, dim, device=device)
            rhs = torch.zeros(c_total, dim, device=device)
            gram = torch.zeros(c_total, device=device)
            total = lstd_idx.shape[0]
            for j in range(0, total, _LSTD_CHUNK):  # accumulate to bound memory
                idx, wj = lstd_idx[j : j + _LSTD_CHUNK], lstd_w[:, j : j + _LSTD_CHUNK] / total
                phi, phi2 = self._lstd_features(params, idx)
                wphi = phi * wj.unsqueeze(-1)
                a_mat += torch.einsum(
                    "cni,cnj->cij", wphi, phi - self.gamma * self.notterm[idx, None] * phi2
                )
                rhs += torch.einsum("cni,n->ci", wphi, self.reward[idx])
                gram += torch.einsum("cni,cni->c", wphi, phi) / dim
            eye = torch.eye(dim, device=device)
            a_mat = a_mat + (cfg.lstd_ridge * gram.clamp_min(1e-8))[:, None, None] * eye
            theta, info = torch.linalg.solve_ex(a_mat.double(), rhs.double())
            theta = theta.float()
            phi, _ = self._lstd_features(params, lstd_idx[:_LSTD_CHUNK])
            q = torch.einsum("cni,ci->cn", phi, theta)
            ok = (info == 0) & torch.isfinite(theta).all(-1)
            ok &= torch.isfinite(q).all(-1) & (q.amin(-1) >= self.lo_n) & (q.amax(-1) <= self.hi_n)
            w_old, b_old = params[-2].detach(), params[-1].detach()
            theta = theta.view(c_total, -1, self.out_dim)
            w_new = torch.where(ok[:, None, None], theta[:, :-1], w_old)
            b_new = torch.where(ok[:, None, None], theta[:, -1:], b_old)
            return w_new, b_new

    # ------------------------------------------------------------------ training
    def run(self) -> FQEResult:
        """Train until every policy stopped or `num_steps` ran; the values and messages."""
        cfg = self.cfg
        # stderr: stdout is for results (`torchrl-aops select` prints the recommended path).
        with progress_bar(self.progress, cfg.num_steps, "FQE") as advance:
            for step in range(cfg.num_steps):
                self.train_step(step)
                if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.num_steps:
                    self.evaluate(step + 1)
                    advance(cfg.eval_every, f"FQE {sum(self.active)}/{self.k} policies training")
                    if not any(self.active):
                        break
        for i in range(self.k):
            if self.active[i]:
                self._freeze(i, cfg.num_steps, self.reason[i])
        if cfg.lstd_every:
            self.final[-2], self.final[-1] = self._lstd_head(self.final)
        return self._result()

    def train_step(self, step: int) -> None:
        """One optimizer step of every critic on minibatch `step`, then the target update."""
        cfg, k = self.cfg, self.k
        idx = self.train_idx[self.batch_pos[step]]
        w = self.boot[:, self.batch_pos[step]].repeat(k, 1)  # (C, batch), member j's weights
        self.opt.zero_grad(set_to_none=True)
        # Gathered once per step, shared by the blocks: each critic's next actions.
        nxt_c, nobs = self._expand_k(self.nxt[:, idx]), self.next_obs[idx]
        for sl, blk, tgt in zip(self.blocks, self.leaves, self.target_blocks, strict=True):
            y = self._td_targets(tgt, idx, sl, sel=nxt_c[sl], states=nobs)
            delta = self._q_data(blk, idx) - y
            (w[sl] * self._elementwise_loss(delta)).mean(-1).sum().backward()
        self.opt.step()
        with torch.no_grad():
            if cfg.target_update == "hard":
                if (step + 1) % cfg.hard_update_period == 0:
                    torch._foreach_copy_(self.target, self.params)
            else:
                torch._foreach_lerp_(self.target, self.params, cfg.tau)
        if cfg.lstd_every and (step + 1) % cfg.lstd_every == 0 and step + 1 < cfg.num_steps:
            w_new, b_new = self._lstd_head(self.params)
            with torch.no_grad():
                for dst in (self.params, self.target):
                    dst[-2].copy_(w_new)
                    dst[-1].copy_(b_new)

    def _freeze(self, i: int, step: int, why: str) -> None:
        """Stop training policy `i`: keep its critics as they are now."""
        self.active[i] = False
        self.steps[i] = step
        self.reason[i] = why
        sl = slice(i * self.b, (i + 1) * self.b)
        for f, p in zip(self.final, self.params, strict=True):
            f[sl] = p.detach()[sl]

    def _init_values(self, prm) -> torch.Tensor:
        """`(K, B)` initial-state values (normalised), block by block.

        Evaluations run block by block too: K * B critics' activations on the
        held-out set at once would be the largest allocation of the fit (GBs
        at K = 100).
        """
        s0, ini = self.s0, self.ini
        with torch.no_grad():
            return torch.cat(
                [
                    torch.cat(
                        [
                            self._q_policy(
                                [p[sl] for p in prm], s0[j : j + _CHUNK], ini[:, j : j + _CHUNK], sl
                            )
                            for j in range(0, len(s0), _CHUNK)
                        ],
                        -1,
                    )
                    .double()
                    .mean(-1)
                    for sl in self.blocks
                ]
            ).view(self.k, self.b)

    def _heldout(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`(K, B)` mean squared held-out TD error and mean held-out Q."""
        k, b, val_idx, blocks = self.k, self.b, self.val_idx, self.blocks
        with torch.no_grad():
            q = torch.cat([self._q_data([p[sl] for p in self.params], val_idx) for sl in blocks])
            y = [self._td_targets([t[sl] for t in self.target], val_idx, sl) for sl in blocks]
            delta = torch.cat(y) - q
            return delta.square().mean(-1).view(k, b), q.mean(-1).view(k, b)

    def evaluate(self, step: int) -> None:
        """Flag diverged policies, record values, and stop the converged ones."""
        cfg, c = self.cfg, self.c
        v0 = self._init_values(self.params).mean(-1)
        if self.n_val > 0:
            msq, qmean = self._heldout()
        for i in range(self.k):
            if not self.active[i]:
                continue
            if self.n_val > 0:
                bad = ~torch.isfinite(msq[i]) | ~torch.isfinite(qmean[i])
                bad |= (qmean[i] < self.lo_n) | (qmean[i] > self.hi_n)
                if bad.any():
                    self.diverged[i] = (
                        f"held-out mean Q {qmean[i].max().item() / c:.4g} (or nan) left the "
                        f"possible range [{self.lo:.4g}, {self.hi:.4g}] at step {step}"
                    )
                    self._freeze(i, step, "diverged")
                    continue
                self.td_rms[i] = float(msq[i].mean()) ** 0.5 / c
            self.history[i].append(float(v0[i]))
            last = self.history[i][-(cfg.patience + 1) :]
            if (
                cfg.early_stopping
                and step >= self.min_steps
                and len(last) == cfg.patience + 1
                and max(last) - min(last) <= self.tol_n
            ):
                self._freeze(i, step, "early stopped: initial-state value converged")

    # ------------------------------------------------------------------ result
    def _result(self) -> FQEResult:
        k, b, c = self.k, self.b, self.c
        member = (self._init_values(self.final) / c).cpu()
        value, stderr = member.mean(-1), member.std(-1) if b > 1 else torch.full((k,), float("nan"))
        flags = torch.zeros(k, dtype=torch.bool)
        messages = []
        for i in range(k):
            m = member[i]
            if (
                self.diverged[i] is None
                and (~torch.isfinite(m) | (m * c < self.lo_n) | (m * c > self.hi_n)).any()
            ):
                self.diverged[i] = (
                    f"initial-state value {m.max().item():.4g} (or nan) is outside the "
                    f"possible range [{self.lo:.4g}, {self.hi:.4g}]"
                )
            if self.diverged[i] is not None:
                flags[i] = True
                value[i] = stderr[i] = float("nan")
            messages.append(self._message(i, value[i].item(), stderr[i].item()))
        if flags.any():
            bad = flags.nonzero().flatten().tolist()
            warnings.warn(
                f"FQE diverged for policies {bad}; their value is nan. "
                + " ".join(messages[i] for i in bad),
                FQEDivergenceWarning,
                stacklevel=4,
            )
        critic = TensorDict(
            {
                n_: f.detach().reshape(k, b, *f.shape[1:]).cpu()
                for n_, f in zip(self.names, self.final, strict=True)
            },
            batch_size=[k, b],
        )
        return FQEResult(
            value=value.float(),
            stderr=stderr.float(),
            diverged=flags,
            messages=messages,
            member_values=member.float(),
            num_steps=torch.tensor(self.steps),
            td_error=self.td_rms,
            critic=critic,
            normalization=self.norm.cpu(),
        )

    def _message(self, i: int, value: float, stderr: float) -> str:
        if self.diverged[i] is not None:
            return (
                f"policy {i}: diverged, {self.diverged[i]} (slack {self.cfg.divergence_slack:.0%});"
                " value set to nan. Try a lower `lr`, a smaller `tau` or `target_update='hard'`, "
                "or more data covering this policy's actions."
            )
        return (
            f"policy {i}: value {value:.4g} +- {stderr:.2g} after "
            f"{self.steps[i]} steps ({self.reason[i]})."
        )


def _value_range(reward: torch.Tensor, terminated: torch.Tensor, gamma: float):
    """`[lo, hi]` that any discounted return can reach given the observed rewards."""
    lo, hi = float(reward.min()), float(reward.max())
    if bool(terminated.any()):
        lo, hi = min(lo, 0.0), max(hi, 0.0)
    return lo / (1 - gamma), hi / (1 - gamma)
