"""Offline quality of FQE on the ground-truth zoos, and the cost of fingerprinting.

For each zoo (built on first use into the cache, see ``benchmarks/build_zoo.py``)
this fits ``FQE(policies, gamma=0.99)`` on the zoo's offline dataset and
compares its values with the true discounted values:

- Spearman rank correlation (targets: >= 0.8),
- normalised regret@1: ``(best true - true of FQE's top pick) / (best - worst)`` (target <= 0.1),
- normalised MAE: ``mean |FQE - true| / (best - worst)``,
- the OPE-selection metrics compared across libraries: top-k regret
  (``regret@k``, normalised like regret@1) and SharpeRatio@k as SCOPE-RL
  defines it (``sharpe@k``, against the behaviour policy's value in the data),
  for k = 1, 3, 5,

- coverage of FQE's standard error: the fraction of the K policies whose true
  value lies within ±1 and ±2 stderr of the FQE value (68% and 95% if the
  stderr measured the error), and the median of |FQE - true| / stderr. The
  stderr is the spread of FQE's bootstrap critics (transitions reweighted),
  so it measures the sampling noise of the fit, not FQE's bias; with
  ``--fqe-seeds N`` FQE is refit with N seeds and the spread across seeds
  (initialisation, minibatch order) is added in quadrature,

and times ``PolicyFingerprint(num_states=1000)`` on the K policies. Run::

    python benchmarks/offline_quality.py [--zoo cartpole_v1] [--fast] [--fqe-seeds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torchrl_aops.integrations.zoo import (
    ALL_ZOO_NAMES,
    NOISY_OFFLINE_ZOO_NAME,
    OFFLINE_ZOO_NAME,
    get_offline_zoo,
    get_zoo,
)

from torchrl_aops.offline.fingerprint import PolicyFingerprint


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their average rank."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(x, y) -> float:
    """Spearman rank correlation of two 1-d arrays (nan if one of them is constant)."""
    rx, ry = _ranks(np.asarray(x, float)), _ranks(np.asarray(y, float))
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def quality(estimate, truth) -> dict[str, float]:
    """Spearman, normalised regret@1 and normalised MAE of `estimate` against `truth`."""
    est, tru = np.asarray(estimate, float), np.asarray(truth, float)
    width = tru.max() - tru.min()
    ok = np.isfinite(est)
    pick = int(np.nanargmax(np.where(ok, est, -np.inf)))
    return {
        "spearman": spearman(est[ok], tru[ok]),
        "regret@1": float((tru.max() - tru[pick]) / width),
        "nmae": float(np.abs(est[ok] - tru[ok]).mean() / width),
        "pick": pick,
    }


def _top_k_truth(estimate, truth, k: int) -> np.ndarray:
    """True values of the `k` candidates the estimate ranks highest (best estimate first)."""
    est, tru = np.asarray(estimate, float), np.asarray(truth, float)
    if not 1 <= k <= len(tru):
        raise ValueError(f"Expected k in [1, {len(tru)}], got {k}.")
    order = np.argsort(-np.where(np.isfinite(est), est, -np.inf), kind="stable")
    return tru[order[:k]]


def regret_at_k(estimate, truth, k: int, *, normalize: bool = True) -> float:
    """Top-k regret: best true value minus the best true value among the estimate's top `k`.

    What a user pays when the estimate shortlists `k` candidates and the best of
    them is deployed after checking them online (k = 1: the estimate's pick);
    with `normalize`, divided by the true range (best - worst), as regret@1 above.
    """
    tru = np.asarray(truth, float)
    regret = float(tru.max() - _top_k_truth(estimate, truth, k).max())
    width = float(tru.max() - tru.min())
    return regret / width if normalize and width > 0 else regret


def sharpe_ratio_at_k(estimate, truth, k: int, baseline: float, *, clip: bool = True) -> float:
    """SharpeRatio@k of SCOPE-RL (Kiyohara et al., 2023): return over risk of a top-k shortlist.

    `(max(best@k - baseline, 0)) / std@k`, where best@k and std@k (ddof=1) are
    the maximum and the standard deviation of the true values of the
    estimate's top `k` candidates, and `baseline` is the behaviour policy's
    value (SCOPE-RL: the mean discounted return in the logged data). As
    SCOPE-RL's `clip_sharpe_ratio=True` (its default), for k >= 2 a nan is 0
    and the ratio is clipped to [0, 100]; at k = 1 the std, and so the ratio,
    is nan (`scope_rl/ope/ops.py`, `OffPolicySelection.evaluate_topk_*`).
    """
    top = _top_k_truth(estimate, truth, k)
    std = float(top.std(ddof=1)) if k > 1 else float("nan")
    gain = max(float(top.max()) - float(baseline), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = float(np.float64(gain) / np.float64(std))
    if clip and k > 1:
        ratio = float(np.clip(np.nan_to_num(ratio, nan=0.0, posinf=1e2), 0.0, 1e2))
    return ratio


def behaviour_value(dataset, gamma: float) -> float:
    """Mean discounted return of the dataset's episodes (its behaviour policy's value).

    Episodes start at `is_init`; an episode cut by the end of the data counts
    with the rewards it has, as SCOPE-RL sums its fixed-length trajectories.
    """
    from tensordict import TensorDictBase

    td = dataset if isinstance(dataset, TensorDictBase) else dataset[:]
    reward = td.get(("next", "reward")).reshape(-1).double().numpy()
    start = td.get("is_init").reshape(len(reward), -1).any(-1).numpy()
    starts = [*np.flatnonzero(start), len(reward)]
    returns = [
        float((reward[a:b] * gamma ** np.arange(b - a)).sum())
        for a, b in zip(starts[:-1], starts[1:], strict=True)
    ]
    return float(np.mean(returns))


SELECTION_KS = (1, 3, 5)


def selection_metrics(estimate, truth, baseline: float, ks=SELECTION_KS) -> dict[str, float]:
    """Top-k regret (normalised) and SharpeRatio@k for each `k` (those above K are left out)."""
    out: dict[str, float] = {}
    for k in ks:
        if k <= len(truth):
            out[f"regret@{k}"] = regret_at_k(estimate, truth, k)
            out[f"sharpe@{k}"] = sharpe_ratio_at_k(estimate, truth, k, baseline)
    return out


def coverage(estimate, stderr, truth) -> dict[str, float]:
    """How often `truth` lies within ±1 and ±2 `stderr` of `estimate`, over the finite ones."""
    est, err, tru = (np.asarray(a, float) for a in (estimate, stderr, truth))
    ok = np.isfinite(est) & np.isfinite(err)
    z = np.abs(est[ok] - tru[ok]) / np.maximum(err[ok], 1e-12)
    return {
        "cover1": float((z <= 1).mean()),
        "cover2": float((z <= 2).mean()),
        "median_z": float(np.median(z)),
        "n": int(ok.sum()),
    }


def fingerprint_cost(zoo, num_states: int = 1000) -> dict[str, float]:
    fp = PolicyFingerprint(num_states=num_states, seed=0)
    t0 = time.perf_counter()
    fp.fit(zoo.dataset)
    t1 = time.perf_counter()
    actions = fp(zoo.policies)
    t2 = time.perf_counter()
    d = fp.distances(actions)
    t3 = time.perf_counter()
    return {
        "fit_s": t1 - t0,
        "actions_s": t2 - t1,
        "distances_s": t3 - t2,
        "num_states": actions.shape[1],
        "mean_distance": float(d[~torch.eye(len(d), dtype=torch.bool)].mean()),
    }


def _parse_options(items: list[str]) -> dict:
    """`["lr=3e-4", "loss=l2"]` -> `{"lr": 3e-4, "loss": "l2"}` (literals where they parse)."""
    import ast

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"Expected --fqe-option KEY=VALUE, got {item!r}.")
        try:
            out[key.strip()] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key.strip()] = value
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--zoo", choices=[*ALL_ZOO_NAMES, "all"], default="all")
    parser.add_argument(
        "--fast", action="store_true", help="use tiny zoos (a smoke test, not a benchmark)"
    )
    parser.add_argument("--seed", type=int, default=0, help="zoo seed")
    parser.add_argument("--fqe-seed", type=int, default=0)
    parser.add_argument(
        "--fqe-seeds",
        type=int,
        default=1,
        help="refit FQE with this many seeds (fqe-seed, fqe-seed+1, ...): values averaged, "
        "the spread across seeds added to the stderr",
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--fqe-steps", type=int, default=None, help="FQE num_steps (default: FQE's own default)"
    )
    parser.add_argument("--fqe-bootstrap", type=int, default=None, help="FQE num_bootstrap")
    parser.add_argument("--no-early-stopping", action="store_true", help="FQE early_stopping=False")
    parser.add_argument(
        "--fqe-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other FQE keyword argument (VALUE parsed as a Python literal, else a string); "
        "repeatable, e.g. --fqe-option lr=3e-4 --fqe-option hidden_sizes=(128,128)",
    )
    parser.add_argument(
        "--save", default=None, metavar="PATH", help="write every fit's values and stderrs as JSON"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from torchrl_aops.offline.fqe import FQE

    rows = []
    saved: dict[str, dict] = {}
    for name in ALL_ZOO_NAMES if args.zoo == "all" else (args.zoo,):
        t = time.perf_counter()
        if name in (OFFLINE_ZOO_NAME, NOISY_OFFLINE_ZOO_NAME):
            variant = "noisy" if name == NOISY_OFFLINE_ZOO_NAME else "deterministic"
            zoo = get_offline_zoo(seed=args.seed, fast=args.fast, variant=variant, log=print)
        else:
            zoo = get_zoo(name, seed=args.seed, fast=args.fast, log=print)
        t_zoo = time.perf_counter() - t
        truth = zoo.true_values.numpy()
        t = time.perf_counter()
        options = {}
        if args.fqe_steps is not None:
            options["num_steps"] = args.fqe_steps
        if args.fqe_bootstrap is not None:
            options["num_bootstrap"] = args.fqe_bootstrap
        if args.no_early_stopping:
            options["early_stopping"] = False
        options.update(_parse_options(args.fqe_option))
        fits = []
        for s in range(args.fqe_seeds):
            t_fit = time.perf_counter()
            fits.append(
                FQE(
                    zoo.policies, gamma=zoo.gamma, seed=args.fqe_seed + s, progress=False, **options
                ).fit(zoo.dataset)
            )
            c = coverage(fits[-1].value.numpy(), fits[-1].stderr.numpy(), truth)
            print(
                f"FQE seed {args.fqe_seed + s}: {time.perf_counter() - t_fit:.1f}s, bootstrap "
                f"stderr within 1 / 2: {c['cover1']:.2f} / {c['cover2']:.2f}",
                flush=True,
            )
        result = fits[0]
        t_fqe = time.perf_counter() - t
        q = quality(result.value.numpy(), truth)
        cov = coverage(result.value.numpy(), result.stderr.numpy(), truth)
        if len(fits) > 1:
            values = torch.stack([f.value for f in fits])  # (S, K)
            boot = torch.stack([f.stderr for f in fits]).pow(2).mean(0)
            multi_value = values.mean(0)
            # stderr of the mean over seeds: within-fit and across-seed spreads together
            multi_err = (boot + values.var(0)).sqrt()
            cov_multi = coverage(multi_value.numpy(), multi_err.numpy(), truth)
            q_multi = quality(multi_value.numpy(), truth)
        baseline = behaviour_value(zoo.dataset, zoo.gamma)
        sel = selection_metrics(result.value.numpy(), truth, baseline)
        fc = fingerprint_cost(zoo)
        rows.append((name, q, fc, cov))
        saved[name] = {
            "truth": truth.tolist(),
            "names": list(zoo.policy_names),
            "fqe_options": {k: repr(v) for k, v in options.items()},
            "seeds": [args.fqe_seed + s for s in range(len(fits))],
            "values": [f.value.tolist() for f in fits],
            "stderrs": [f.stderr.tolist() for f in fits],
            "fqe_s": t_fqe,
            "behaviour_value": baseline,
            "selection": sel,
        }
        print(f"\n== {name}: K={len(zoo.policies)}, dataset {len(zoo.dataset)} transitions ==")
        print(f"zoo ready in {t_zoo:.1f}s (build times in zoo.json: {zoo.info['timings']})")
        print(
            f"true values {truth.min():.3f}..{truth.max():.3f}, "
            f"max stderr {zoo.true_stderr.max():.4f} over {int(zoo.n_episodes.min())} episodes"
        )
        print(
            f"FQE {options or 'defaults'} fit in {t_fqe:.1f}s, "
            f"steps {result.num_steps.min().item()}..{result.num_steps.max().item()}"
        )
        for i, n in enumerate(zoo.policy_names):
            print(
                f"  {n:<22} true {truth[i]:8.3f} ± {zoo.true_stderr[i]:.3f}   "
                f"FQE {result.value[i]:8.3f} ± {result.stderr[i]:.3f}"
            )
        print(
            f"spearman {q['spearman']:.3f} (target >= 0.8)  regret@1 {q['regret@1']:.3f} "
            f"(target <= 0.1)  nMAE {q['nmae']:.3f}  FQE pick {zoo.policy_names[q['pick']]}"
        )
        print(
            "OPE selection (SCOPE-RL's metrics; behaviour value "
            f"{baseline:.3f}): " + "  ".join(f"{k} {v:.3f}" for k, v in sel.items())
        )
        print(
            f"stderr coverage over {cov['n']} policies: within 1 stderr {cov['cover1']:.2f} "
            f"(nominal 0.68), within 2 {cov['cover2']:.2f} (nominal 0.95), median "
            f"|FQE - true| / stderr {cov['median_z']:.2f}"
        )
        if len(fits) > 1:
            print(
                f"{len(fits)} FQE seeds (mean value; stderr with the across-seed spread): "
                f"within 1 stderr {cov_multi['cover1']:.2f}, within 2 {cov_multi['cover2']:.2f}, "
                f"median z {cov_multi['median_z']:.2f}; spearman {q_multi['spearman']:.3f}, "
                f"regret@1 {q_multi['regret@1']:.3f}"
            )
        print(
            f"fingerprint: {len(zoo.policies)} policies x {fc['num_states']} states in "
            f"{fc['actions_s']:.3f}s (fit {fc['fit_s']:.3f}s, distances {fc['distances_s']:.3f}s)"
        )
    if args.save:
        import json

        with open(args.save, "w") as f:
            json.dump(saved, f, indent=1)
    print("\nzoo                 spearman  regret@1  nMAE   cover1  cover2  fingerprint_s")
    for name, q, fc, cov in rows:
        print(
            f"{name:<18} {q['spearman']:9.3f} {q['regret@1']:9.3f} {q['nmae']:6.3f} "
            f"{cov['cover1']:7.2f} {cov['cover2']:7.2f} {fc['actions_s']:10.3f}"
        )


if __name__ == "__main__":
    main()
