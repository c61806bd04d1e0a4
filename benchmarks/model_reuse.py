"""What a candidate added later costs the model-based estimate: rolled out in the ensemble
already trained, against trained anew.

The ensemble reads no policy, so a resumed run with a new checkpoint (`select --resume`, its
ensemble kept in ``OUT/model_ensemble.pt``) and the Trainer hook's next snapshot only roll the
newcomer out. This fits the estimate of the zoo's first ``K - 1`` candidates (training
included), then the last one in that ensemble (``ModelBasedOPE.fit(data, ensemble=...)``) and
alone with an ensemble of its own; it prints the CPU time of each (one thread) and the two
values, which agree.

    python benchmarks/model_reuse.py                       # the noisy offline zoo
    python benchmarks/model_reuse.py --variant deterministic
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import time

import torch


def main(argv=None) -> dict:
    from torchrl_aops.integrations.zoo.offline import get_offline_zoo

    from torchrl_aops.offline.model_based import ModelBasedConfig, ModelBasedOPE

    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--variant", default="noisy", choices=("noisy", "deterministic"))
    p.add_argument("--seed", type=int, default=0, help="the model's seed")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    zoo = get_offline_zoo(variant=args.variant, log=print)
    cfg = ModelBasedConfig(gamma=zoo.gamma, seed=args.seed, progress=False)
    first, last = zoo.policies[:-1], zoo.policies[-1:]

    def timed(policies, **kwargs):
        t = time.process_time()
        result = ModelBasedOPE(policies, cfg).fit(zoo.dataset, **kwargs)
        return result, time.process_time() - t

    trained, t_first = timed(first)
    reused, t_reused = timed(last, ensemble=trained.model)
    fresh, t_fresh = timed(last)
    out = {
        "first_s": t_first,
        "later_reused_s": t_reused,
        "later_fresh_s": t_fresh,
        "reused_value": float(reused.value[0]),
        "fresh_value": float(fresh.value[0]),
    }
    print(
        f"{zoo.name}: the first {len(first)} candidates with the training {t_first:.1f}s of CPU; "
        f"the last rolled out in that ensemble {t_reused:.1f}s, alone with its own "
        f"{t_fresh:.1f}s; its value {out['reused_value']:.4f} / {out['fresh_value']:.4f}"
    )
    return out


if __name__ == "__main__":
    main()
