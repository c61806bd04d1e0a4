"""A-OPS piece by piece on a discrete-action gymnasium task (CartPole-v1, integer actions).

No pipeline: the library's building blocks, one after the other.

1. Candidates: snapshots of a short DQN run (TorchRL `Collector` + `DQNLoss`).
2. Offline data: episodes of an epsilon-greedy behaviour policy in a `ReplayBuffer`.
3. `FQE`: one off-policy value per candidate, with a bootstrap standard error.
4. `PolicyFingerprint`: each candidate's greedy action on the same offline
   states; with integer actions the distance is Hamming (the fraction of
   states where two policies act differently).
5. `ActivePolicySelector`: a GP over the candidates whose kernel is a function
   of those distances, with the FQE values as noisy prior observations; UCB
   suggests which candidate to roll out next.
6. `RolloutRunner`: plays the suggested candidate's episode; its discounted
   return goes back to the selector.

Run: `python examples/discrete_gymnasium.py` (about 20 s on one core).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer
from torchrl.envs import GymEnv, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_aops import FQE, ActivePolicySelector, RolloutRunner
from torchrl_aops.offline.fingerprint import PolicyFingerprint


@dataclass
class Args:
    seed: int = 0
    """Seed of torch, the environments, FQE, the fingerprint states and the selector."""
    env_id: str = "CartPole-v1"
    """A gymnasium env with a discrete action space and a flat observation."""
    total_frames: int = 6_000
    """DQN training frames."""
    num_candidates: int = 6
    """Snapshots taken at evenly spaced points of training (the candidates)."""
    frames_per_batch: int = 200
    """Frames collected between optimisation phases."""
    optim_steps_per_batch: int = 20
    """DQN gradient steps per batch."""
    lr: float = 2.5e-3
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount of DQN, FQE and the online returns."""
    dataset_frames: int = 2_000
    """Offline transitions (epsilon-greedy behaviour policy: the last snapshot)."""
    behaviour_eps: float = 0.3
    """Exploration rate of the behaviour policy."""
    fqe_steps: int = 600
    """FQE gradient steps (upper bound: FQE stops early)."""
    num_states: int = 300
    """Offline states per fingerprint."""
    budget: int = 12
    """Online episodes A-OPS may spend."""
    max_steps: int = 200
    """Cap on the length of an episode."""
    reference_episodes: int = 3
    """Extra episodes per candidate for a reference value (not used to select; 0: off)."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        parser.add_argument(
            f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default
        )
    return Args(**vars(parser.parse_args()))


if __name__ == "__main__":
    args = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()

    def make_env():
        """The env with integer actions and `is_init` (episode starts, for FQE)."""
        base = GymEnv(args.env_id, categorical_action_encoding=True)
        return TransformedEnv(base, InitTracker())

    env = make_env()
    obs_dim = env.observation_spec["observation"].shape[-1]
    num_actions = env.action_spec.n

    def make_policy() -> nn.Module:
        """Greedy Q-value actor writing an integer action."""
        net = MLP(in_features=obs_dim, out_features=num_actions, num_cells=[64, 64])
        return QValueActor(net, in_keys=["observation"], spec=Categorical(num_actions))

    # ------------------------------------------------- 1. candidates from DQN
    policy = make_policy()
    egreedy = EGreedyModule(
        env.action_spec, eps_init=1.0, eps_end=0.05, annealing_num_steps=args.total_frames // 2
    )
    collector = Collector(
        make_env,
        TensorDictSequential(policy, egreedy),
        frames_per_batch=args.frames_per_batch,
        total_frames=args.total_frames,
        auto_register_policy_transforms=False,
    )
    collector.set_seed(args.seed)
    collector.reset()  # its env was reset, unseeded, when the collector was built
    buffer = ReplayBuffer(storage=LazyTensorStorage(args.total_frames), batch_size=128)
    loss = DQNLoss(policy, action_space="categorical", delay_value=True)
    loss.make_value_estimator(gamma=args.gamma)
    target = SoftUpdate(loss, eps=0.99)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    snapshot_every = args.total_frames // args.num_candidates
    policies, names, frames = [], [], 0
    for batch in collector:
        buffer.extend(batch.reshape(-1))
        frames += batch.numel()
        egreedy.step(batch.numel())
        for _ in range(args.optim_steps_per_batch):
            loss_td = loss(buffer.sample())
            optim.zero_grad()
            loss_td["loss"].backward()
            optim.step()
            target.step()
        if frames // snapshot_every > len(policies):
            policies.append(copy.deepcopy(policy).eval())
            names.append(f"dqn-{frames}")
    collector.shutdown()
    print(f"{len(policies)} candidates: {', '.join(names)}")

    # ------------------------------------------------------- 2. offline data
    behaviour = TensorDictSequential(
        policies[-1],
        EGreedyModule(env.action_spec, eps_init=args.behaviour_eps, eps_end=args.behaviour_eps),
    )
    env.set_seed(args.seed + 1)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        data = env.rollout(
            args.dataset_frames, behaviour, auto_reset=True, break_when_any_done=False
        )
    env.close()
    offline = ReplayBuffer(storage=LazyTensorStorage(args.dataset_frames))
    offline.extend(data.reshape(-1))
    episodes = int(data["is_init"].sum())
    print(f"offline data: {len(offline)} transitions, {episodes} episode starts")

    # --------------------------------------------------------------- 3. FQE
    fqe = FQE(
        policies,
        gamma=args.gamma,
        num_steps=args.fqe_steps,
        hidden_sizes=(64,),
        num_bootstrap=3,
        min_steps=args.fqe_steps // 3,
        lstd_every=100,
        seed=args.seed,
        progress=False,
    )
    ope = fqe.fit(offline)

    # ------------------------------------------------ 4. fingerprints, Hamming
    fingerprint = PolicyFingerprint(num_states=args.num_states, seed=args.seed, metric="hamming")
    fingerprint.fit(offline)
    actions = fingerprint(policies)  # (K, S) integer actions
    distances = fingerprint.distances(actions)  # (K, K) fraction of states acted on differently
    print(f"fingerprints {tuple(actions.shape)} ({actions.dtype}); Hamming distances:")
    print("            " + " ".join(f"{n:>9}" for n in names))
    for name, row in zip(names, distances.tolist(), strict=True):
        print(f"{name:>11} " + " ".join(f"{v:9.2f}" for v in row))

    # ----------------------------------------- 5-6. active selection, rollouts
    value = torch.nan_to_num(ope.value, nan=float(ope.value.nanmean()))  # a diverged FQE: no info
    stderr = torch.nan_to_num(ope.stderr, nan=0.0)
    selector = ActivePolicySelector(
        distances, ope=value, ope_stderr=stderr, names=names, seed=args.seed
    )
    with RolloutRunner(make_env, gamma=args.gamma, max_steps=args.max_steps) as runner:
        for episode in range(args.budget):
            k = selector.suggest()
            result = runner.run(policies[k], seed=args.seed * 100_003 + episode)
            selector.observe(k, result.discounted_return)
            print(
                f"episode {episode:2d}: {names[k]:<9} return {result.discounted_return:6.2f} "
                f"({result.length} steps) -> recommend {selector.recommend_name()}"
            )
        reference = None
        if args.reference_episodes:  # an expensive check, for the demo only
            seeds = range(10**6, 10**6 + args.reference_episodes)
            reference = [
                sum(runner.run(p, seed=s).discounted_return for s in seeds) / len(seeds)
                for p in policies
            ]

    mean, std = selector.posterior()
    p_best = selector.probability_best()
    print(
        f"{'candidate':<10} {'FQE':>14} {'posterior':>15} {'P(best)':>7} {'rollouts':>8}"
        + (f" {'reference':>9}" if reference else "")
    )
    for k, name in enumerate(names):
        line = (
            f"{name:<10} {ope.value[k]:7.2f} ± {ope.stderr[k]:4.1f} {mean[k]:7.2f} ± "
            f"{std[k]:5.2f} {p_best[k]:7.2f} {int(selector.counts[k]):8d}"
        )
        print(line + (f" {reference[k]:9.2f}" if reference else ""))
    best = selector.recommend()
    print(
        f"choice: {names[best]} (posterior mean {mean[best]:.2f} ± {std[best]:.2f}, "
        f"P(best) {p_best[best]:.2f}; FQE alone would pick {names[int(value.argmax())]})"
    )
    if reference:
        print(f"reference regret of the choice: {max(reference) - reference[best]:.2f}")
    print(f"total time: {time.perf_counter() - t0:.1f} s")
