"""The batched FQE training loop (private helper of :mod:`torchrl_aops.offline.fqe`)."""

from __future__ import annotations

import contextlib
import warnings

import torch
from tensordict import TensorDict, TensorDictBase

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

__all__ = ["fit_batched"]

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
            raise ValueError(
                f"Expected `init_index` with one entry per policy ({k}), got {len(init_index)}."
            )
        if prev.batch_size[1] != b or set(prev.keys()) != set(names):
            raise ValueError(
                "Expected `init_from` critics with the same architecture (num_bootstrap="
                f"{b}, {len(names) // 2} layers), got batch_size {list(prev.batch_size)} and "
                f"parameters {sorted(prev.keys())}."
            )
        for n in names:
            if prev[n].shape[2:] != params[n].shape[2:]:
                raise ValueError(
                    f"Expected `init_from` parameter {n!r} of shape {tuple(params[n].shape[2:])}"
                    f" per critic, got {tuple(prev[n].shape[2:])}; hidden sizes or input "
                    "dimension differ."
                )
        for i, j in enumerate(init_index):
            if j is None:
                continue
            if not 0 <= j < k_prev:
                raise ValueError(
                    f"Expected `init_index` entries in [0, {k_prev}) or None, got {j} for "
                    f"policy {i}."
                )
            if not all(torch.isfinite(prev[n][j]).all() for n in names):
                continue  # a diverged previous critic: start this policy fresh
            for n in names:
                params[n][i] = prev[n][j]
    return [params[n].reshape(k * b, *params[n].shape[2:]).to(device) for n in names], names


@contextlib.contextmanager
def _progress(show: bool, total: int):
    if not show:
        yield lambda n, msg="": None
        return
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task("FQE", total=total)
        yield lambda n, msg="": bar.update(task, advance=n, description=f"FQE {msg}")


def fit_batched(
    cfg: FQEConfig,
    trans,
    data_act,
    kind,
    n_act,
    acts_next,
    acts_init,
    init_obs,
    *,
    init_from,
    init_index,
) -> FQEResult:
    """Train all `K * B` critics together; see :meth:`torchrl_aops.offline.fqe.FQE.fit`."""
    if isinstance(init_from, FQEResult):
        init_from = init_from.state_dict()
    if init_from is not None and not isinstance(init_from, TensorDictBase):
        raise TypeError(
            "Expected `init_from` to be an FQEResult or its state_dict(), got "
            f"{type(init_from).__name__}."
        )
    k, b, gamma = len(acts_next), cfg.num_bootstrap, cfg.gamma
    c_total = k * b
    device = cfg.device or trans.obs.device
    norm = _normalization(cfg, trans, data_act, kind, init_from)
    if norm["obs_loc"].shape[0] != trans.obs.shape[1]:
        raise ValueError(
            f"Expected `init_from` normalisation for {trans.obs.shape[1]} observation features,"
            f" got {norm['obs_loc'].shape[0]}."
        )
    c = float(norm["reward_scale"])
    nd = norm.to(device)

    def obs_n(x):
        return ((x.to(device) - nd["obs_loc"]) / nd["obs_scale"]).float()

    def act_n(x):
        return ((x.to(device) - nd["act_loc"]) / nd["act_scale"]).float()

    n = trans.obs.shape[0]
    obs, next_obs = obs_n(trans.obs), obs_n(trans.next_obs)
    s0 = obs_n(init_obs)
    reward = (trans.reward.to(device) * c).float()
    notterm = (~trans.terminated).to(device).float()
    if kind == "continuous":
        act = act_n(data_act)
        nxt = act_n(_stack_samples(acts_next, "next"))  # (K, N, M, A)
        ini = act_n(_stack_samples(acts_init, "initial"))  # (K, S, M0, A)
        in_dim, out_dim = obs.shape[1] + act.shape[1], 1
    else:
        act = data_act.to(device)
        nxt = torch.stack([a.probs for a in acts_next], 0).to(device)  # (K, N, A)
        ini = torch.stack([a.probs for a in acts_init], 0).to(device)  # (K, S, A)
        in_dim, out_dim = obs.shape[1], n_act

    def expand_k(t):  # (K, ...) -> (K*B, ...), critic index = policy * B + member
        return t.unsqueeze(1).expand(k, b, *t.shape[1:]).reshape(c_total, *t.shape[1:])

    pol_of = torch.arange(c_total, device=device) // b  # policy of each critic

    def select(pol_acts, sl):  # (K, n, ...) -> (critics in sl, n, ...)
        return expand_k(pol_acts) if sl is None else pol_acts[pol_of[sl]]

    def q_data(params, idx):
        if kind == "continuous":
            return critic_forward(params, torch.cat([obs[idx], act[idx]], -1))[..., 0]
        q = critic_forward(params, obs[idx])  # (C, n, A)
        return q.gather(-1, act[idx].view(1, -1, 1).expand(q.shape[0], -1, 1))[..., 0]

    def q_policy(params, states, pol_acts, sl=None, sel=None):
        """E_{a ~ pi} Q(s, a): states `(n, D)`, pol_acts `(K, n, M, A)` or `(K, n, A)`.

        `sel`, if given, is the critics' own actions, `select(pol_acts, sl)`.
        """
        if sel is None:
            sel = select(pol_acts, sl)
        if kind == "continuous":
            cc, nn_, m, _ = sel.shape
            x = torch.cat([states[None, :, None, :].expand(cc, nn_, m, -1), sel], -1)
            return critic_forward(params, x.reshape(cc, nn_ * m, -1)).reshape(cc, nn_, m).mean(-1)
        return (critic_forward(params, states) * sel).sum(-1)

    def td_targets(params, idx, sl=None, sel=None, states=None):
        with torch.no_grad():
            # A next value outside what the rewards allow is an extrapolation error:
            # clipping it keeps overestimates from compounding through the bootstrap.
            states = next_obs[idx] if states is None else states
            pol = None if sel is not None else nxt[:, idx]
            q_next = q_policy(params, states, pol, sl, sel).clamp(lo * c, hi * c)
            return reward[idx] + gamma * notterm[idx] * q_next

    def features(params, x):
        h = critic_features(params, x)
        h = h.expand(c_total, *h.shape[-2:]) if h.dim() == 2 else h
        return torch.cat([h, torch.ones_like(h[..., :1])], -1)  # (C, n, H + 1)

    def lstd_features(params, idx):
        """`Phi` of the data pairs and `Phi'` of the policy's next pairs, `(C, n, dim)`."""
        if kind == "continuous":
            phi = features(params, torch.cat([obs[idx], act[idx]], -1))
            pa = nxt[:, idx]  # (K, n, M, A)
            kk, nn_, m, _ = pa.shape
            x = torch.cat([next_obs[idx][None, :, None, :].expand(kk, nn_, m, -1), pa], -1)
            phi2 = features(params, expand_k(x.reshape(kk, nn_ * m, -1)))
            return phi, phi2.reshape(c_total, nn_, m, -1).mean(2)
        hs, hs2 = features(params, obs[idx]), features(params, next_obs[idx])
        onehot = torch.nn.functional.one_hot(act[idx], n_act).float()
        phi = (hs.unsqueeze(-1) * onehot[None, :, None, :]).flatten(-2)
        phi2 = (hs2.unsqueeze(-1) * expand_k(nxt[:, idx]).unsqueeze(-2)).flatten(-2)
        return phi, phi2

    def lstd_head(params, lstd_idx, lstd_w):
        """Least-squares TD fixed point of each critic's last layer given its features.

        Solves `Phi^T W (Phi - gamma (1 - terminated) Phi'_pi) theta = Phi^T W r`
        (ridge-regularised) per critic: all Bellman backups of the linear head
        at once. Critics whose solution is not finite or leaves the possible
        value range keep their head. Returns the new last-layer weight and bias.
        """
        with torch.no_grad():
            dim = ((cfg.hidden_sizes[-1] if cfg.hidden_sizes else in_dim) + 1) * (
                1 if kind == "continuous" else n_act
            )
            a_mat = torch.zeros(c_total, dim, dim, device=device)
            rhs = torch.zeros(c_total, dim, device=device)
            gram = torch.zeros(c_total, device=device)
            total = lstd_idx.shape[0]
            for j in range(0, total, _LSTD_CHUNK):  # accumulate to bound memory
                idx, wj = lstd_idx[j : j + _LSTD_CHUNK], lstd_w[:, j : j + _LSTD_CHUNK] / total
                phi, phi2 = lstd_features(params, idx)
                wphi = phi * wj.unsqueeze(-1)
                a_mat += torch.einsum("cni,cnj->cij", wphi, phi - gamma * notterm[idx, None] * phi2)
                rhs += torch.einsum("cni,n->ci", wphi, reward[idx])
                gram += torch.einsum("cni,cni->c", wphi, phi) / dim
            eye = torch.eye(dim, device=device)
            a_mat = a_mat + (cfg.lstd_ridge * gram.clamp_min(1e-8))[:, None, None] * eye
            theta, info = torch.linalg.solve_ex(a_mat.double(), rhs.double())
            theta = theta.float()
            phi, _ = lstd_features(params, lstd_idx[:_LSTD_CHUNK])
            q = torch.einsum("cni,ci->cn", phi, theta)
            ok = (info == 0) & torch.isfinite(theta).all(-1)
            ok &= torch.isfinite(q).all(-1) & (q.amin(-1) >= lo_n) & (q.amax(-1) <= hi_n)
            w_old, b_old = params[-2].detach(), params[-1].detach()
            theta = theta.view(c_total, -1, out_dim)
            w_new = torch.where(ok[:, None, None], theta[:, :-1], w_old)
            b_new = torch.where(ok[:, None, None], theta[:, -1:], b_old)
            return w_new, b_new

    def elementwise_loss(delta):
        if cfg.loss == "l2":
            return 0.5 * delta.square()
        return torch.nn.functional.huber_loss(
            delta, torch.zeros_like(delta), reduction="none", delta=cfg.huber_delta
        )

    # ----------------------------------------------------------- random streams
    g = torch.Generator().manual_seed(_seed(cfg.seed, _SPLIT))
    perm = torch.randperm(n, generator=g)
    n_val = int(round(cfg.holdout_fraction * n)) if n >= 20 else 0
    val_idx, train_idx = perm[:n_val][:_MAX_HELDOUT].to(device), perm[n_val:].to(device)
    n_train = train_idx.shape[0]
    g = torch.Generator().manual_seed(_seed(cfg.seed, _BATCHES))
    batch_pos = torch.randint(n_train, (cfg.num_steps, cfg.batch_size), generator=g).to(device)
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
    boot = boot.to(device)

    g = torch.Generator().manual_seed(_seed(cfg.seed, _LSTD))
    lstd_pos = torch.randperm(n_train, generator=g)[: cfg.lstd_samples].to(device)
    lstd_idx, lstd_w = train_idx[lstd_pos], boot[:, lstd_pos].repeat(k, 1)

    level = float(reward.mean()) / (1 - gamma)
    params, names = _init_params(cfg, in_dim, out_dim, k, level, init_from, init_index, device)
    target = [p.clone() for p in params]
    # Blocks of critics keep activations cache-sized; each critic's gradient is its own
    # either way, so results do not depend on the block size. Each block's parameters are
    # leaf views of the full `(C, ...)` tensors, so a block's backward writes its own
    # gradients directly (no slice-backward scatter into full-size zero gradients) and
    # the optimizer's in-place updates land in `params`.
    block = cfg.critics_per_block or c_total
    blocks = [slice(c0, min(c0 + block, c_total)) for c0 in range(0, c_total, block)]
    leaves = [[p[sl].requires_grad_() for p in params] for sl in blocks]
    target_blocks = [[t[sl] for t in target] for sl in blocks]
    flat_leaves = [p for blk in leaves for p in blk]
    try:  # one fused kernel for all parameters; falls back where unsupported
        opt = torch.optim.Adam(flat_leaves, lr=cfg.lr, fused=True)
    except (RuntimeError, TypeError):
        opt = torch.optim.Adam(flat_leaves, lr=cfg.lr, foreach=True)
    final = [p.detach().clone() for p in params]

    lo, hi = _value_range(trans.reward, trans.terminated, gamma)
    width = (hi - lo) if hi > lo else max(abs(hi), 1.0)
    lo_n, hi_n = (lo - cfg.divergence_slack * width) * c, (hi + cfg.divergence_slack * width) * c

    active = [True] * k
    steps = [cfg.num_steps] * k
    reason = ["trained for all num_steps"] * k
    diverged = [None] * k
    td_rms = torch.full((k,), float("nan"))

    def freeze(i, step, why):
        active[i] = False
        steps[i] = step
        reason[i] = why
        sl = slice(i * b, (i + 1) * b)
        for f, p in zip(final, params, strict=True):
            f[sl] = p.detach()[sl]

    history = [[] for _ in range(k)]  # initial-state value (normalised) at each evaluation
    tol_n = cfg.early_stopping_tol * width * c
    min_steps = cfg.min_steps

    # Evaluations run block by block too: K * B critics' activations on the held-out
    # set at once would be the largest allocation of the fit (GBs at K = 100).
    def init_values(prm):
        with torch.no_grad():
            return torch.cat(
                [
                    torch.cat(
                        [
                            q_policy(
                                [p[sl] for p in prm], s0[j : j + _CHUNK], ini[:, j : j + _CHUNK], sl
                            )
                            for j in range(0, len(s0), _CHUNK)
                        ],
                        -1,
                    )
                    .double()
                    .mean(-1)
                    for sl in blocks
                ]
            ).view(k, b)

    def evaluate(step):
        with torch.no_grad():
            v0 = init_values(params).mean(-1)
            if n_val > 0:
                q = torch.cat([q_data([p[sl] for p in params], val_idx) for sl in blocks])
                y = [td_targets([t[sl] for t in target], val_idx, sl) for sl in blocks]
                delta = torch.cat(y) - q
                msq = delta.square().mean(-1).view(k, b)
                qmean = q.mean(-1).view(k, b)
        for i in range(k):
            if not active[i]:
                continue
            if n_val > 0:
                bad = ~torch.isfinite(msq[i]) | ~torch.isfinite(qmean[i])
                bad |= (qmean[i] < lo_n) | (qmean[i] > hi_n)
                if bad.any():
                    diverged[i] = (
                        f"held-out mean Q {qmean[i].max().item() / c:.4g} (or nan) left the "
                        f"possible range [{lo:.4g}, {hi:.4g}] at step {step}"
                    )
                    freeze(i, step, "diverged")
                    continue
                td_rms[i] = float(msq[i].mean()) ** 0.5 / c
            history[i].append(float(v0[i]))
            last = history[i][-(cfg.patience + 1) :]
            if (
                cfg.early_stopping
                and step >= min_steps
                and len(last) == cfg.patience + 1
                and max(last) - min(last) <= tol_n
            ):
                freeze(i, step, "early stopped: initial-state value converged")

    hard = cfg.target_update == "hard"
    with _progress(cfg.progress, cfg.num_steps) as advance:
        for step in range(cfg.num_steps):
            idx = train_idx[batch_pos[step]]
            w = boot[:, batch_pos[step]].repeat(k, 1)  # (C, batch), member j's weights
            opt.zero_grad(set_to_none=True)
            # Gathered once per step, shared by the blocks: each critic's next actions.
            nxt_c, nobs = expand_k(nxt[:, idx]), next_obs[idx]
            for sl, blk, tgt in zip(blocks, leaves, target_blocks, strict=True):
                y = td_targets(tgt, idx, sl, sel=nxt_c[sl], states=nobs)
                delta = q_data(blk, idx) - y
                (w[sl] * elementwise_loss(delta)).mean(-1).sum().backward()
            opt.step()
            with torch.no_grad():
                if hard:
                    if (step + 1) % cfg.hard_update_period == 0:
                        torch._foreach_copy_(target, params)
                else:
                    torch._foreach_lerp_(target, params, cfg.tau)
            if cfg.lstd_every and (step + 1) % cfg.lstd_every == 0 and step + 1 < cfg.num_steps:
                w_new, b_new = lstd_head(params, lstd_idx, lstd_w)
                with torch.no_grad():
                    for dst in (params, target):
                        dst[-2].copy_(w_new)
                        dst[-1].copy_(b_new)
            if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.num_steps:
                evaluate(step + 1)
                advance(cfg.eval_every, f"{sum(active)}/{k} policies training")
                if not any(active):
                    break
    for i in range(k):
        if active[i]:
            freeze(i, cfg.num_steps, reason[i])

    if cfg.lstd_every:
        final[-2], final[-1] = lstd_head(final, lstd_idx, lstd_w)
    member = (init_values(final) / c).cpu()
    value, stderr = member.mean(-1), member.std(-1) if b > 1 else torch.full((k,), float("nan"))
    flags = torch.zeros(k, dtype=torch.bool)
    messages = []
    for i in range(k):
        m = member[i]
        if diverged[i] is None and (~torch.isfinite(m) | (m * c < lo_n) | (m * c > hi_n)).any():
            diverged[i] = (
                f"initial-state value {m.max().item():.4g} (or nan) is outside the "
                f"possible range [{lo:.4g}, {hi:.4g}]"
            )
        if diverged[i] is not None:
            flags[i] = True
            value[i] = stderr[i] = float("nan")
            messages.append(
                f"policy {i}: diverged, {diverged[i]} (slack {cfg.divergence_slack:.0%}); value "
                "set to nan. Try a lower `lr`, a smaller `tau` or `target_update='hard'`, or "
                "more data covering this policy's actions."
            )
        else:
            messages.append(
                f"policy {i}: value {value[i].item():.4g} +- {stderr[i].item():.2g} after "
                f"{steps[i]} steps ({reason[i]})."
            )
    if flags.any():
        bad = flags.nonzero().flatten().tolist()
        warnings.warn(
            f"FQE diverged for policies {bad}; their value is nan. "
            + " ".join(messages[i] for i in bad),
            FQEDivergenceWarning,
            stacklevel=3,
        )
    critic = TensorDict(
        {
            n_: f.detach().reshape(k, b, *f.shape[1:]).cpu()
            for n_, f in zip(names, final, strict=True)
        },
        batch_size=[k, b],
    )
    return FQEResult(
        value=value.float(),
        stderr=stderr.float(),
        diverged=flags,
        messages=messages,
        member_values=member.float(),
        num_steps=torch.tensor(steps),
        td_error=td_rms,
        critic=critic,
        normalization=norm.cpu(),
    )


def _value_range(reward: torch.Tensor, terminated: torch.Tensor, gamma: float):
    """`[lo, hi]` that any discounted return can reach given the observed rewards."""
    lo, hi = float(reward.min()), float(reward.max())
    if bool(terminated.any()):
        lo, hi = min(lo, 0.0), max(hi, 0.0)
    return lo / (1 - gamma), hi / (1 - gamma)
