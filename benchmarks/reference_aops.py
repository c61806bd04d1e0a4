"""The A-OPS recipe as the authors released it, re-implemented in torch for other seeds and sizes.

The issue's reference numbers (the authors' TensorFlow code) exist only for
seeds 805-904 and K=50. To compare this package with the released recipe on
other seed sets and candidate-set sizes, this module replays that recipe,
batched over experiments (every experiment has its own hyper-parameters and
Adam state; Adam is element-wise, so one optimiser over the stacked
parameters is the same as one per experiment):

- a GP over the K policies, kernel `sigma^2 exp(-d / l) + b` (Matérn 1/2 of
  the action distance plus a constant), constant offset `c`;
- every OPE value enters as one more return of its policy, with the same
  noise variance `v` (the released code ties them);
- the exact log marginal likelihood from per-policy counts, means and mean
  squares, no priors (the notebook turns them off when FQE is used);
- hyper-parameters initialised at `c = 0`, `sigma^2 = 2`, `l` = the median of
  the distance matrix (its zero diagonal included), `b = 10`, `v = 1000`, and
  moved by 1000 Adam steps at learning rate 0.001 each time the model is
  queried after a new observation (lazily, as the released code does: A-OPS
  refits on the OPE values before its first suggestion and after each rollout
  when it recommends, GP+Uniform only after each rollout);
- UCB `mean + 5 std` of the latent value, ties broken at random;
  recommendation the arg-max of the posterior mean.

On seeds 805-904 it gives regrets within 1.4 standard errors of the authors'
numbers at every budget (README), so the same comparison can run anywhere.

    python benchmarks/reference_aops.py --experiments 100 --seed-offset 805
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_experiments import (  # noqa: E402
    BUDGETS,
    REFERENCE,
    add_experiment_arguments,
    experiments,
    load,
    mean_se,
)

LOG_2PI = math.log(2.0 * math.pi)


class ReleasedGP:
    """`B` independent copies of the released GP (tied noise), fitted together.

    Args:
        distances: `(B, K, K)` policy distances, one matrix per experiment.
        ope: `(B, K)` OPE values, each entered as one observation of its policy.
        adam_steps: Adam steps per refit (the released notebook: 1000).
        lr: Adam learning rate (0.001).
        dtype: float64 (default, for exact checks) or float32 (the released code's,
            which the command line uses).
    """

    def __init__(
        self,
        distances: torch.Tensor,
        ope: torch.Tensor,
        adam_steps: int = 1000,
        lr: float = 1e-3,
        dtype: torch.dtype = torch.float64,
    ):
        self.d = torch.as_tensor(distances).to(dtype)
        b, k = ope.shape
        self.n = torch.ones(b, k, dtype=dtype)
        self.mean = torch.as_tensor(ope).to(dtype).clone()
        self.sq_mean = self.mean.square()
        # numpy's median of the whole matrix, as the notebook takes it.
        median = torch.quantile(self.d.reshape(b, -1).double(), 0.5, dim=1).to(dtype)
        full = lambda x: torch.full((b,), x, dtype=dtype)  # noqa: E731
        self.theta = {
            "offset": full(0.0),
            "log_noise": full(math.log(1000.0)),
            "log_var": full(math.log(2.0)),
            "log_len": median.log(),
            "log_bias": full(math.log(10.0)),
        }
        # Adam's moments and step count persist across refits (one optimiser per model).
        self.m = {key: torch.zeros_like(v) for key, v in self.theta.items()}
        self.v = {key: torch.zeros_like(v) for key, v in self.theta.items()}
        self.t = 0
        self.lr = lr
        self.adam_steps = adam_steps
        self.stale = True
        self._posterior = None  # cached until the next observation

    def add(self, arm: torch.Tensor, value: torch.Tensor) -> None:
        """One observation per experiment: `arm` `(B,)` long, `value` `(B,)`."""
        rows = torch.arange(len(arm))
        value = value.to(self.mean.dtype)
        n = self.n[rows, arm] + 1.0
        self.mean[rows, arm] += (value - self.mean[rows, arm]) / n
        self.sq_mean[rows, arm] += (value.square() - self.sq_mean[rows, arm]) / n
        self.n[rows, arm] = n
        self.stale = True
        self._posterior = None

    def _kernel(self, th):
        var, ls, bias = th["log_var"].exp(), th["log_len"].exp(), th["log_bias"].exp()
        return var[:, None, None] * torch.exp(-self.d / ls[:, None, None]) + bias[:, None, None]

    def _chol(self, kmat):
        chol, info = torch.linalg.cholesky_ex(kmat)
        if bool((info > 0).any()):
            eye = torch.eye(kmat.shape[-1], dtype=kmat.dtype)
            chol = torch.linalg.cholesky(kmat + 1e-6 * kmat.diagonal(dim1=-2, dim2=-1).mean() * eye)
        return chol

    def log_marginal(self, th) -> torch.Tensor:
        """`(B,)` log marginal likelihoods of everything observed (differentiable in `th`)."""
        return self.value_and_grad(th)[0]

    def value_and_grad(self, th) -> tuple[torch.Tensor, dict]:
        """`(B,)` log marginal likelihoods and their analytic gradients in `theta`.

        `dL = 0.5 tr((a a^T - K^-1) dK) + d(extra)` with `a = K^-1 (ybar - c)`; the
        same numbers as autograd through the value (tested), about twice as fast.
        """
        noise = th["log_noise"].exp()
        var, ls, bias = th["log_var"].exp(), th["log_len"].exp(), th["log_bias"].exp()
        k = self.n.shape[1]
        shape = torch.exp(-self.d / ls[:, None, None])
        o_mean = self.mean - th["offset"][:, None]
        o_var = noise[:, None] / self.n
        kmat = var[:, None, None] * shape + bias[:, None, None] + torch.diag_embed(o_var)
        chol = self._chol(kmat)
        kinv = torch.cholesky_inverse(chol)
        alpha = (kinv @ o_mean[..., None])[..., 0]
        w = alpha[:, :, None] * alpha[:, None, :] - kinv
        spread = (self.sq_mean - self.mean.square()).clamp_min(0.0)
        total = self.n.sum(1)
        within = (self.n * spread).sum(1) / noise
        value = (
            -0.5 * within
            - 0.5 * (LOG_2PI * (total - k) + noise.log() * total - o_var.log().sum(1))
            - 0.5 * LOG_2PI * k
            - chol.diagonal(dim1=-2, dim2=-1).log().sum(1)
            - 0.5 * (alpha * o_mean).sum(1)
        )
        ws = (w * shape).sum((1, 2))
        grad = {
            "offset": alpha.sum(1),
            "log_noise": 0.5 * (w.diagonal(dim1=-2, dim2=-1) * o_var).sum(1)
            + 0.5 * within
            - 0.5 * (total - k),
            "log_var": 0.5 * var * ws,
            "log_len": 0.5 * var * (w * shape * self.d).sum((1, 2)) / ls,
            "log_bias": 0.5 * bias * w.sum((1, 2)),
        }
        return value, grad

    def refit(self) -> None:
        """`adam_steps` Adam steps on the negative log marginal likelihood, if anything is new."""
        if not self.stale:
            return
        b1, b2, eps = 0.9, 0.999, 1e-8
        th = self.theta
        for _ in range(self.adam_steps):
            self.t += 1
            _, grad = self.value_and_grad(th)
            c1, c2 = 1.0 - b1**self.t, 1.0 - b2**self.t
            for key, g in grad.items():
                g = -g  # the loss is the negative log marginal likelihood
                self.m[key].mul_(b1).add_(g, alpha=1.0 - b1)
                self.v[key].mul_(b2).addcmul_(g, g, value=1.0 - b2)
                th[key] -= self.lr * (self.m[key] / c1) / ((self.v[key] / c2).sqrt() + eps)
        self.stale = False

    def posterior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`(B, K)` posterior mean and standard deviation of the latent values (refits first)."""
        self.refit()
        if self._posterior is not None:
            return self._posterior
        th = self.theta
        noise = th["log_noise"].exp()[:, None]
        kxx = self._kernel(th)
        chol = self._chol(kxx + torch.diag_embed(noise / self.n))
        a = torch.linalg.solve_triangular(
            chol, (self.mean - th["offset"][:, None])[..., None], upper=False
        )
        a2 = torch.linalg.solve_triangular(chol, kxx, upper=False)
        mean = (a2.transpose(-1, -2) @ a)[..., 0] + th["offset"][:, None]
        var = kxx.diagonal(dim1=-2, dim2=-1) - a2.square().sum(1)
        self._posterior = (mean, var.clamp_min(0.0).sqrt())
        return self._posterior


def run_released(
    distances, ope, returns, draws, true_mean, steps, acquisition="ucb", seed=0, **gp_kw
):
    """Regret curves `(B, steps)` of the released recipe, A-OPS (`"ucb"`) or GP+Uniform+OPE.

    Args:
        distances: `(B, K, K)`; ope: `(B, K)`; returns: `(B, K, R)` recorded returns;
        draws: `(B, K, >= steps)` indices into them (the i-th rollout of policy k of
        experiment b is `returns[b, k, draws[b, k, i]]`); true_mean: `(B, K)`.
    """
    if acquisition not in ("ucb", "uniform"):
        raise ValueError(f"Expected `acquisition` 'ucb' or 'uniform', got {acquisition!r}.")
    gp = ReleasedGP(torch.as_tensor(distances), torch.as_tensor(ope), **gp_kw)
    rng = np.random.default_rng(seed)
    b, k = true_mean.shape
    used = np.zeros((b, k), dtype=int)
    rows = np.arange(b)
    best = true_mean.max(1)
    regrets = np.zeros((b, steps))
    for t in range(steps):
        if acquisition == "ucb":
            mean, std = (x.numpy() for x in gp.posterior())
            score = mean + 5.0 * std
            # Ties at random, as the released agent does.
            score = np.where(score == score.max(1, keepdims=True), rng.random((b, k)), -np.inf)
            arm = score.argmax(1)
        else:
            arm = rng.integers(0, k, size=b)
        value = returns[rows, arm, draws[rows, arm, used[rows, arm]]]
        used[rows, arm] += 1
        gp.add(torch.as_tensor(arm), torch.as_tensor(value, dtype=torch.float64))
        mean, _ = gp.posterior()
        regrets[:, t] = best - true_mean[rows, mean.numpy().argmax(1)]
    return regrets


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_experiment_arguments(p)
    p.add_argument("--adam-steps", type=int, default=1000)
    p.add_argument(
        "--dtype", default="float32", choices=["float32", "float64"],
        help="the released code runs in float32",
    )  # fmt: skip
    p.add_argument("--methods", default="ucb,uniform", help="ucb (A-OPS) and/or uniform")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = p.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",")]
    if not methods or any(m not in ("ucb", "uniform") for m in methods):
        p.error(f"--methods: expected 'ucb', 'uniform' or 'ucb,uniform', got {args.methods!r}")
    torch.set_num_threads(1)
    if not args.data.exists():
        raise SystemExit(f"error: data file {args.data} not found; pass --data PATH.")
    ex = experiments(load(args.data), args.num_policies, args.seed_offset, args.experiments,
                     args.steps)  # fmt: skip
    names = {"ucb": "A-OPS (GP+UCB+OPE)", "uniform": "GP+Uniform+OPE"}
    budgets = [b for b in BUDGETS if b <= args.steps]
    print(
        f"Released A-OPS recipe (torch replay), K={args.num_policies}, seeds "
        f"{args.seed_offset}-{args.seed_offset + args.experiments - 1}"
    )
    print(f"{'method':24s}" + "".join(f"{b:>14d}" for b in budgets))
    summary = {}
    for acq in methods:
        t0 = time.time()
        reg = run_released(
            ex["distances"], ex["ope"], ex["returns"], ex["draws"], ex["true_mean"], args.steps,
            acquisition=acq, seed=args.seed_offset, adam_steps=args.adam_steps,
            dtype=getattr(torch, args.dtype),
        )  # fmt: skip
        mean, se = mean_se(reg)
        m = names[acq]
        summary[m] = {
            "mean": mean.tolist(),
            "se": se.tolist(),
            "seconds": time.time() - t0,
            "curves": reg.round(4).tolist(),
        }
        print(f"{m:24s}" + "".join(f"{mean[b - 1]:8.2f} ±{se[b - 1]:4.2f}" for b in budgets))
        if args.num_policies == 50 and args.seed_offset == 805:
            ref = REFERENCE[m]
            print(
                f"{'  authors (TF code)':24s}"
                + "".join(f"{ref[BUDGETS.index(b)]:14.2f}" for b in budgets)
            )
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"reference_aops_K{args.num_policies}_s{args.seed_offset}_n{args.experiments}"
    (args.out / f"{stem}.json").write_text(
        json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "regret": summary})
    )
    return summary


if __name__ == "__main__":
    main()
