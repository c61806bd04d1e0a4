"""A-OPS where the off-policy estimate lies: the offline-trained zoo, its hardness and regret.

On the ``"cartpole_swingup_offline"`` zoo (built on first use into the cache,
see :mod:`torchrl_aops.integrations.zoo.offline`) this

1. fits ``FQE(policies, gamma=0.99)`` on the zoo's dataset (cached in
   ``--out``), fingerprints the candidates (``PolicyFingerprint(num_states=1000)``)
   and measures each one's distance from the data's support
   (:func:`torchrl_aops.offline.support.support_distances`);
2. reports the zoo's hardness: the best-worst gap of the true values, the
   candidates within 10% of the gap from the best, FQE's Spearman correlation
   with the truth and the normalised regret of FQE's arg-max;
3. runs selection experiments: experiment ``i`` (seed ``--seed-offset + i``)
   draws the j-th episode of candidate k as one of its stored paired
   per-episode returns (common random numbers across methods), and reports
   the normalised simple regret ``(best true - true of the pick) / gap`` at
   budgets K/2 .. 4K for OPE alone (FQE arg-max), uniform allocation (the
   same episodes spread evenly in a seeded random order, best mean return
   wins), and A-OPS with each ``ope_trust``.

Run::

    python benchmarks/offline_zoo.py                         # 20 experiments, seeds 0-19
    python benchmarks/offline_zoo.py --seed-offset 100 --experiments 40
    python benchmarks/offline_zoo.py --trust shared,support  # a subset of the models
    python benchmarks/offline_zoo.py --variant noisy         # the stochastic-task zoo
    python benchmarks/offline_zoo.py --variant noisy --feature stderr  # FQE's spread as feature
    python benchmarks/offline_zoo.py --ope fqe,model --feature support,disagreement
    python benchmarks/offline_zoo.py --zoo cartpole_swingup --ope fqe,model  # the TD3 zoo

``--ope`` picks the OPE sources handed to the selector: ``fqe``, ``model``
(:class:`torchrl_aops.offline.model_based.ModelBasedOPE`, cached in ``--out`` like
FQE) or both, as two sources with a fitted noise each; every source's
Spearman, regret@1 and wall time is printed, and ``--feature disagreement``
is the model's disagreement along each candidate's rollouts. ``--zoo
cartpole_swingup`` runs on the TD3 snapshot zoo instead (replayed A-OPS where
it stores per-episode returns).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from torchrl_aops.integrations.zoo.suite import best_minus_second_z

from torchrl_aops import ActivePolicySelector
from torchrl_aops.selection.models.trust import TRUST_NAMES

OPE_SOURCES = ("fqe", "model")


def spearman(x, y) -> float:
    """Spearman rank correlation (average ranks for ties), scipy's."""
    return float(spearmanr(np.asarray(x, float), np.asarray(y, float)).statistic)


def offline_inputs(
    zoo,
    out: Path,
    *,
    fqe_seed: int = 0,
    num_states: int = 1000,
    fqe: bool = True,
    log=print,
    fqe_kwargs=None,
):
    """FQE values and stderr, fingerprint distances and support distances (cached in `out`).

    `fqe_kwargs` overrides FQE's settings (e.g. ``{"num_steps": 50}`` for a smoke test); the
    cache file names them, so estimates with other settings are kept apart. With `fqe=False`
    (no FQE source asked for) only the fingerprint inputs, cached apart.
    """
    from torchrl_aops.offline.fingerprint import PolicyFingerprint
    from torchrl_aops.offline.fqe import FQE
    from torchrl_aops.offline.support import behaviour_actions, support_distances

    out.mkdir(parents=True, exist_ok=True)
    fqe_kwargs = dict(fqe_kwargs or {})
    tag = f"{zoo.name}{'_fast' if zoo.info.get('fast') else ''}_seed{zoo.info.get('seed')}"
    tag += (f"_fqe{fqe_seed}" if fqe else "_nofqe") + "".join(
        f"_{k}{v}" for k, v in sorted(fqe_kwargs.items())
    )
    cache = out / f"offline_zoo_inputs_{tag}.json"
    stamp = zoo.info.get("timings", {}).get("total_s")
    if cache.is_file():
        saved = json.loads(cache.read_text())
        if saved.get("zoo_stamp") == stamp and saved.get("names") == zoo.policy_names:
            return {k: np.asarray(v) for k, v in saved.items() if k not in ("zoo_stamp", "names")}
    inputs = {}
    if fqe:
        t = time.perf_counter()
        fit = FQE(zoo.policies, gamma=zoo.gamma, seed=fqe_seed, progress=False, **fqe_kwargs)
        result = fit.fit(zoo.dataset)
        fqe_seconds = time.perf_counter() - t
        log(
            f"FQE of {len(zoo.policies)} policies in {fqe_seconds:.1f}s "
            f"(load {os.getloadavg()[0]:.1f})"
        )
        inputs["fqe"] = result.value.double().numpy()
        inputs["fqe_stderr"] = result.stderr.double().numpy()
        inputs["fqe_seconds"] = np.asarray(fqe_seconds)
    fp = PolicyFingerprint(num_states=num_states, seed=0).fit(zoo.dataset)
    actions = fp(zoo.policies)
    inputs["distances"] = fp.distances(actions).double().numpy()
    inputs["support"] = support_distances(actions, behaviour_actions(fp, zoo.dataset)).numpy()
    cache.write_text(
        json.dumps(
            {
                "zoo_stamp": stamp,
                "names": zoo.policy_names,
                **{k: v.tolist() for k, v in inputs.items()},
            }
        )
    )
    return inputs


def model_inputs(zoo, out: Path, *, seed: int = 0, steps: int | None = None, log=print) -> dict:
    """The model-based estimate, its stderr and disagreement, and its wall time (cached;
    `steps`: the model's `num_steps`, for smoke tests)."""
    from torchrl_aops.offline.model_based import ModelBasedConfig, ModelBasedOPE

    cfg = ModelBasedConfig(gamma=zoo.gamma, seed=seed, progress=False)
    if steps is not None:
        cfg = dataclasses.replace(cfg, num_steps=steps)
    out.mkdir(parents=True, exist_ok=True)
    fast = "_fast" if zoo.info.get("fast") else ""
    cache = out / f"offline_zoo_model_{zoo.name}{fast}_seed{zoo.info.get('seed')}_mb{seed}.json"
    stamp = zoo.info.get("timings", {}).get("total_s")
    if cache.is_file():
        saved = json.loads(cache.read_text())
        if (
            saved.get("zoo_stamp") == stamp
            and saved.get("names") == zoo.policy_names
            and saved.get("settings") == cfg.cache_dict()
        ):
            return {k: np.asarray(v) for k, v in saved["inputs"].items()}
    t = time.perf_counter()
    result = ModelBasedOPE(zoo.policies, cfg).fit(zoo.dataset)
    seconds = time.perf_counter() - t
    log(
        f"model-based OPE of {len(zoo.policies)} policies in {seconds:.1f}s "
        f"(load {os.getloadavg()[0]:.1f}; held-out model RMSE {result.model_error.tolist()})"
    )
    inputs = {
        "model": result.value.numpy(),
        "model_stderr": result.stderr.numpy(),
        "disagreement": result.disagreement.numpy() / result.data_disagreement,
        "model_seconds": np.asarray(seconds),
    }
    payload = {"zoo_stamp": stamp, "names": zoo.policy_names, "settings": cfg.cache_dict()}
    payload["inputs"] = {k: v.tolist() for k, v in inputs.items()}
    cache.write_text(json.dumps(payload))
    return inputs


def hardness(truth: np.ndarray, ope: np.ndarray, returns: np.ndarray | None = None) -> dict:
    """Gap, near-best candidates, FQE's rank quality and regret; with the `(K, E)` episode
    `returns`, also the spread of one episode's return (per-candidate sd) against the gaps."""
    gap = float(truth.max() - truth.min())
    pick = int(np.argmax(ope))
    norm = gap or 1.0  # no gap: every pick has regret 0
    extra = {}
    if returns is not None:
        sd = returns.std(1, ddof=1)
        top = np.sort(truth)[::-1]
        extra = {
            "return_sd_min": float(sd.min()),
            "return_sd_median": float(np.median(sd)),
            "return_sd_max": float(sd.max()),
            "return_sd_best": float(sd[int(np.argmax(truth))]),
            "best_minus_second": float(top[0] - top[1]),
            # The candidates that decide the regret: the best three's spread, and whether the
            # stored (paired, fixed-seed) episodes resolve the best from the second at all.
            "return_sd_top3": float(sd[np.argsort(-truth)[:3]].mean()),
            "best_minus_second_z": best_minus_second_z(returns),
            "best_minus_fifth": float(top[0] - top[min(4, len(top) - 1)]),
        }
    return {
        "K": len(truth),
        "gap": gap,
        "within_10pct": int((truth >= truth.max() - 0.1 * gap).sum()),
        "fqe_spearman": spearman(ope, truth) if gap else float("nan"),
        "fqe_regret": float((truth.max() - truth[pick]) / norm),
        "fqe_pick": pick,
        **extra,
    }


def uniform_curve(returns, draws, order, truth, budgets) -> list[float]:
    """Regret of spreading `b` episodes evenly (seeded random order); best mean return wins."""
    k = len(truth)
    gap = truth.max() - truth.min()
    out = []
    for b in budgets:
        counts = np.zeros(k, dtype=int)
        sums = np.zeros(k)
        for j in range(b):
            i = order[j % k]
            sums[i] += returns[i, draws[i, counts[i]]]
            counts[i] += 1
        means = np.where(counts > 0, sums / np.maximum(counts, 1), -np.inf)
        out.append(float((truth.max() - truth[int(np.argmax(means))]) / gap))
    return out


def aops_curve(dist, ope, returns, draws, truth, budgets, seed, **kw) -> list[float]:
    return aops_curves(dist, ope, returns, draws, truth, budgets, seed, **kw)["mean"]


def aops_curves(
    dist, ope, returns, draws, truth, budgets, seed, rules=("mean",), **kw
) -> dict[str, list[float]]:
    """A-OPS's normalised regret at each budget for each deploy rule, on the same episodes."""
    sel = ActivePolicySelector(dist, ope=ope, seed=seed, **kw)
    used = np.zeros(len(truth), dtype=int)
    gap = truth.max() - truth.min()
    out: dict[str, list[float]] = {r: [] for r in rules}
    n = 0
    for b in budgets:
        while n < b:
            k = sel.suggest()
            sel.observe(k, float(returns[k, draws[k, used[k]]]))
            used[k] += 1
            n += 1
        post = sel.joint_posterior()
        for r in rules:
            out[r].append(float((truth.max() - truth[post.deploy(r)]) / gap))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--zoo-dir", type=Path, default=None, help="zoo directory (default: cache)")
    p.add_argument("--experiments", type=int, default=20)
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument(
        "--trust", default=",".join(TRUST_NAMES), help=f"comma-separated, from {TRUST_NAMES}"
    )
    p.add_argument("--stderr", action="store_true", help="pass FQE's bootstrap stderr as known")
    p.add_argument(
        "--losses",
        default="all",
        help="comma-separated losses of the candidates to keep (bc, td3bc, iql), or 'all'; "
        "'bc,td3bc' is the sweep of the issue, where FQE's arg-max is a drifted TD3+BC",
    )
    p.add_argument(
        "--variant",
        choices=("deterministic", "noisy"),
        default="deterministic",
        help="the zoo: dm-control's task, or the stochastic one whose returns vary by episode",
    )
    p.add_argument(
        "--feature",
        default="support",
        help="comma-separated per-candidate features of the 'support' trust kinds: 'support' "
        "(distance from the data's actions), 'stderr' (FQE's bootstrap spread), 'excess' "
        "(how far FQE's value lies above the data's best episode return); each adds its rows",
    )
    p.add_argument(
        "--bound",
        action="store_true",
        help="also the identification bound: an oracle told the best m = 2, 3, 5 candidates "
        "(sequential halving over them, benchmarks/identification_bound.py)",
    )
    p.add_argument(
        "--ope",
        default="fqe",
        help=f"comma-separated OPE sources from {OPE_SOURCES}, each its own source of the "
        "selector with a fitted noise (the first is the one 'OPE alone' and 'excess' read)",
    )
    p.add_argument("--model-seed", type=int, default=0, help="seed of the model-based estimate")
    p.add_argument(
        "--zoo",
        choices=("offline", "cartpole_swingup"),
        default="offline",
        help="the offline-trained zoo (--variant), or the TD3 snapshot zoo (quality only: it "
        "stores no per-episode returns to replay)",
    )
    p.add_argument(
        "--deploy",
        default="mean",
        help="comma-separated deploy rules of every A-OPS row, read off the same posterior: "
        "'mean' (the paper's), 'lcb' (the highest 95%% lower bound); 'lcb' adds rows "
        "'A-OPS (<trust>), deploy lcb'",
    )
    p.add_argument("--fast", action="store_true", help="the tiny zoo (a smoke test)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument(
        "--oracle",
        action="store_true",
        help="also the bound: A-OPS told which candidates' OPE is wrong (support = |FQE - true|)",
    )
    args = p.parse_args(argv)
    rules = tuple(
        dict.fromkeys(["mean", *(r.strip() for r in args.deploy.split(",") if r.strip())])
    )
    if set(rules) - {"mean", "lcb"}:
        raise SystemExit(f"--deploy: expected rules from ('mean', 'lcb'), got {args.deploy!r}.")
    sources = [x.strip() for x in args.ope.split(",") if x.strip()]
    if not sources or set(sources) - set(OPE_SOURCES) or len(set(sources)) < len(sources):
        raise SystemExit(f"--ope: expected distinct names from {OPE_SOURCES}, got {args.ope!r}.")
    torch.set_num_threads(1)
    from torchrl_aops.integrations.zoo import get_offline_zoo, get_zoo

    if args.zoo == "offline":
        zoo = get_offline_zoo(args.zoo_dir, fast=args.fast, variant=args.variant, log=print)
    else:
        zoo = get_zoo(args.zoo, args.zoo_dir, fast=args.fast, log=print)
    inputs = offline_inputs(zoo, args.out, fqe="fqe" in sources)
    if "model" in sources or "disagreement" in args.feature:
        inputs |= model_inputs(zoo, args.out, seed=args.model_seed)
    seconds = {k: float(inputs.pop(k)) for k in list(inputs) if k.endswith("_seconds")}
    keep = np.arange(len(zoo.policies))
    if args.losses != "all":
        wanted = {x.strip() for x in args.losses.split(",")}
        keep = np.array([i for i, e in enumerate(zoo.info["policies"]) if e["loss"] in wanted])
        if keep.size < 2:
            raise SystemExit(f"--losses {args.losses!r} keeps {keep.size} candidates; need 2+.")
    inputs = {
        key: (v[np.ix_(keep, keep)] if key == "distances" else v[keep]) for key, v in inputs.items()
    }
    names = [zoo.policy_names[i] for i in keep]
    truth = zoo.true_values.numpy()[keep]
    stderr_true = zoo.true_stderr.numpy()[keep]
    returns = None if zoo.episode_returns is None else zoo.episode_returns.numpy()[keep]
    ope_by = {name: inputs[name] for name in sources}
    ope = ope_by[sources[0]]
    h = hardness(truth, ope, returns)
    k = h["K"]
    print(f"\n== {zoo.name}: K={k}, dataset {len(zoo.dataset)} transitions ==")
    first, first_se = sources[0], inputs[f"{sources[0]}_stderr"]
    for i, n in enumerate(names):
        extra = "".join(
            f"   {src} {ope_by[src][i]:8.3f} ± {inputs[src + '_stderr'][i]:.3f}" for src in sources
        )
        if "disagreement" in inputs:
            extra += f"   disagreement {inputs['disagreement'][i]:.2f}"
        print(
            f"  {n:<28} true {truth[i]:8.3f} ± {stderr_true[i]:.3f}{extra}   "
            f"support {inputs['support'][i]:.3f}"
        )
    err = np.abs(ope - truth)
    print(
        f"hardness: gap {h['gap']:.2f}, {h['within_10pct']} candidates within 10% of the gap, "
        f"{first} Spearman {h['fqe_spearman']:.3f}, {first}-alone regret {h['fqe_regret']:.3f} "
        f"(picks {names[h['fqe_pick']]}); Spearman with |{first} - true| of the support distance "
        f"{spearman(inputs['support'], err):.3f}, of {first}'s stderr {spearman(first_se, err):.3f}"
        + (
            f", of the model's disagreement {spearman(inputs['disagreement'], err):.3f}"
            if "disagreement" in inputs
            else ""
        )
    )
    for name in sources:
        hs = hardness(truth, ope_by[name])
        print(
            f"OPE source {name}: Spearman {hs['fqe_spearman']:.3f}, regret@1 "
            f"{hs['fqe_regret']:.3f} (picks {names[hs['fqe_pick']]}), wall time "
            f"{seconds.get(name + '_seconds', float('nan')):.1f}s"
        )
    if returns is None:
        print("\nThis zoo stores no per-episode returns: no selection experiments to replay.")
        return {"hardness": h, "sources": {n: hardness(truth, ope_by[n]) for n in sources}}
    if "return_sd_median" in h:
        print(
            f"one episode's return sd: {h['return_sd_min']:.2f}..{h['return_sd_max']:.2f} "
            f"(median {h['return_sd_median']:.2f}, the best's {h['return_sd_best']:.2f}); best - "
            f"second {h['best_minus_second']:.2f}, best - fifth {h['best_minus_fifth']:.2f}"
        )
    budgets = sorted({max(1, k // 2), k, 2 * k, 4 * k})
    kinds = [t.strip() for t in args.trust.split(",") if t.strip()]
    from torchrl_aops.offline.support import value_excess

    excess = value_excess(ope, zoo.dataset, gamma=zoo.gamma).numpy()
    print(
        f"FQE above the data's best episode: {int((excess > 0).sum())} candidates; Spearman "
        f"with |FQE - true| of that excess {spearman(excess, err):.3f}"
    )
    features = {"support": inputs["support"], "excess": excess}
    if "fqe_stderr" in inputs:
        features["stderr"] = inputs["fqe_stderr"]
    if "disagreement" in inputs:
        features["disagreement"] = inputs["disagreement"]
    wanted = [f.strip() for f in args.feature.split(",") if f.strip()]
    if unknown := set(wanted) - set(features):
        raise SystemExit(f"--feature: expected names from {tuple(features)}, got {unknown}.")
    methods = {}
    for t in kinds:
        if "support" not in t:
            methods[f"A-OPS ({t})"] = {"ope_trust": t}
            continue
        for f in wanted:
            label = t if f == "support" else t.replace("support", f"support[{f}]")
            methods[f"A-OPS ({label})"] = {"ope_trust": t, "feature": f}
    if args.oracle:
        methods["A-OPS (oracle support)"] = {"ope_trust": "support", "oracle": True}
    alone = {f"OPE alone ({n})": hardness(truth, ope_by[n])["fqe_regret"] for n in sources}
    curves = {**{m: [] for m in alone}, "uniform": [], **{m: [] for m in methods}}
    curves.update({f"{m}, deploy {r}": [] for m in methods for r in rules if r != "mean"})
    ope_sel = np.stack([ope_by[n] for n in sources]) if len(sources) > 1 else ope
    stderr_sel = np.stack([inputs[f"{n}_stderr"] for n in sources]) if len(sources) > 1 else None
    t0 = time.time()
    for e in range(args.experiments):
        seed = args.seed_offset + e
        rng = np.random.default_rng(seed)
        draws = rng.integers(0, returns.shape[1], size=(k, max(budgets)))
        order = rng.permutation(k)
        for m, r in alone.items():
            curves[m].append([r] * len(budgets))
        curves["uniform"].append(uniform_curve(returns, draws, order, truth, budgets))
        for m, opts in methods.items():
            kw = dict(opts)
            feature = features[kw.pop("feature", "support")]
            support = err if kw.pop("oracle", False) else feature
            if "support" in kw["ope_trust"]:
                kw["ope_support"] = support
            if args.stderr:
                kw["ope_stderr"] = (
                    inputs[f"{sources[0]}_stderr"] if stderr_sel is None else stderr_sel
                )
            by_rule = aops_curves(
                inputs["distances"], ope_sel, returns, draws, truth, budgets, seed, rules, **kw
            )
            for r, c in by_rule.items():
                curves[m if r == "mean" else f"{m}, deploy {r}"].append(c)
        print(f"  {e + 1}/{args.experiments} experiments, {time.time() - t0:.0f}s", flush=True)
    bound = {}
    if args.bound:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from identification_bound import oracle_top_m

        rng = np.random.default_rng(args.seed_offset)
        gap = h["gap"]
        for m in (2, 3, 5):
            bound[f"oracle told the best {m}"] = [
                oracle_top_m(returns, truth, m, b, 2000, rng, "halving") / gap for b in budgets
            ]
    print(
        f"\nNormalised regret (mean ± s.e. over {args.experiments} experiments, seeds "
        f"{args.seed_offset}-{args.seed_offset + args.experiments - 1}), budget in episodes:"
    )
    print(f"{'method':36s}" + "".join(f"{b:>14d}" for b in budgets))
    summary = {}
    for m, c in curves.items():
        arr = np.asarray(c)
        mean, se = arr.mean(0), arr.std(0, ddof=1) / np.sqrt(len(arr))
        summary[m] = {"mean": mean.tolist(), "se": se.tolist()}
        print(f"{m:36s}" + "".join(f"{mu:8.3f} ±{s:5.3f}" for mu, s in zip(mean, se, strict=True)))
    for m, c in bound.items():
        summary[m] = {"mean": c, "se": [0.0] * len(c)}
        print(f"{m:36s}" + "".join(f"{mu:8.3f}       " for mu in c))
    args.out.mkdir(parents=True, exist_ok=True)
    tag = "" if args.variant == "deterministic" else f"_{args.variant}"
    tag += "" if args.zoo == "offline" else f"_{args.zoo}"
    tag += "" if args.losses == "all" else "_" + args.losses.replace(",", "+")
    tag += "_stderr" if args.stderr else ""
    tag += "" if sources == ["fqe"] else "_ope-" + "+".join(sources)
    path = args.out / f"offline_zoo{tag}_s{args.seed_offset}_n{args.experiments}.json"
    path.write_text(
        json.dumps(
            {"hardness": h, "budgets": budgets, "regret": summary, "curves": curves}, indent=1
        )
    )
    print(f"\nSaved {path}")
    return {"hardness": h, "budgets": budgets, "regret": summary}


if __name__ == "__main__":
    main()
