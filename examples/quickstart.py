"""Quick start: pick the best of 30 synthetic policies with at most 30 rollouts (the README example)."""

import numpy as np
from torchrl_aops import ActivePolicySelector
from torchrl_aops.selection.synthetic import make_policy_set

ps = make_policy_set(30, seed=0)        # actions (K, S, A), OPE (K,), a simulator
sel = ActivePolicySelector.from_fingerprints(ps.actions, ope=ps.ope, seed=0)
rng = np.random.default_rng(0)
for step in range(30):                   # 30 online rollouts
    k = sel.suggest()                    # which policy to roll out next
    sel.observe(k, ps.rollout(k, rng))   # its episodic return
    if sel.probability_best()[sel.recommend()] > 0.95:
        break                            # confident enough: stop early
best = sel.recommend()                   # arg-max of the posterior mean
mean, std = sel.posterior()
print(f"deploy policy {best}: {mean[best]:.1f} ± {std[best]:.1f} "
      f"(true {ps.true_values[best]:.1f}, best {ps.true_values.max():.1f}, OPE pick {ps.true_values[ps.ope.argmax()]:.1f})")
