"""A built-in synthetic policy set, for demos and for timing at any K.

Policies are points in a latent space; their action fingerprints are a smooth
random function of the latent point on shared states, so policies that are
close in latent space act alike; their true values are a smooth function of the
latent point too; OPE estimates are the truth plus noise; a rollout returns the
truth plus per-policy noise. It has the structure A-OPS exploits (similar
actions, similar values) without needing any data or simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SyntheticPolicySet", "make_policy_set"]


@dataclass
class SyntheticPolicySet:
    """K synthetic policies.

    Attributes:
        actions: `(K, S, action_dim)` actions on S shared states.
        true_values: `(K,)` the value a deployed policy would have.
        ope: `(K,)` noisy off-policy estimates of the values.
        return_std: `(K,)` standard deviation of one episodic return.
    """

    actions: np.ndarray
    true_values: np.ndarray
    ope: np.ndarray
    return_std: np.ndarray
    seed: int

    @property
    def num_policies(self) -> int:
        return self.true_values.shape[0]

    def rollout(self, k: int, rng: np.random.Generator) -> float:
        """One episodic return of policy `k`."""
        return float(self.true_values[k] + self.return_std[k] * rng.standard_normal())


def make_policy_set(
    num_policies: int = 50,
    *,
    num_states: int = 200,
    action_dim: int = 2,
    latent_dim: int = 3,
    ope_noise: float = 1.0,
    seed: int = 0,
) -> SyntheticPolicySet:
    """A seeded synthetic policy set with values in about [0, 100].

    Examples:
        >>> ps = make_policy_set(10, seed=1)
        >>> ps.actions.shape, ps.true_values.shape
        ((10, 200, 2), (10,))
    """
    rng = np.random.default_rng(seed)
    # Policies cluster around a few "training runs", like snapshots of several runs.
    centres = rng.normal(size=(max(2, num_policies // 8), latent_dim))
    z = centres[rng.integers(len(centres), size=num_policies)] + 0.35 * rng.normal(
        size=(num_policies, latent_dim)
    )
    states = rng.normal(size=(num_states, 4))
    w_in = rng.normal(size=(4 + latent_dim, 16))
    w_out = rng.normal(size=(16, action_dim)) / 4.0
    feats = np.concatenate(
        [np.repeat(states[None], num_policies, 0), np.repeat(z[:, None], num_states, 1)], -1
    )
    actions = np.tanh(np.tanh(feats @ w_in) @ w_out).astype(np.float32)
    w_val = rng.normal(size=latent_dim)
    raw = np.sin(z @ w_val) + 0.3 * np.cos(z[:, 0] * 2.0)
    true = 50.0 + 30.0 * (raw - raw.mean()) / (raw.std() + 1e-9)
    ope = true + ope_noise * true.std() * rng.normal(size=num_policies)
    return_std = rng.uniform(2.0, 15.0, size=num_policies)
    return SyntheticPolicySet(actions, true, ope, return_std, seed)
