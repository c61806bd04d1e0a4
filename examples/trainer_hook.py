"""A-OPS inside a TorchRL `Trainer`: snapshot DQN while it trains, keep the best snapshot.

`ActivePolicySelectorHook` is a `TrainerHookBase`: every `snapshot_every`
batches it copies the greedy policy, estimates its value with FQE on the
trainer's own replay buffer, fingerprints its actions, adds it to the GP over
snapshots and spends `episodes_per_round` evaluation episodes where the
posterior says they are most useful. It logs `aops/...` scalars through the
trainer, is saved in the trainer's checkpoints, and `hook.recommendation()`
returns the snapshot to deploy, which need not be the last one.

Run: `python examples/trainer_hook.py` (about 20 s on one core).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer
from torchrl.envs import GymEnv, InitTracker, TransformedEnv
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate
from torchrl.trainers import ReplayBufferTrainer, Trainer

from torchrl_aops.workflow.hook import ActivePolicySelectorHook


@dataclass
class Args:
    seed: int = 0
    """Seed of torch, the environments and the selector."""
    total_frames: int = 5_000
    """DQN training frames."""
    frames_per_batch: int = 100
    """Frames per collected batch (one trainer step)."""
    optim_steps_per_batch: int = 10
    """Gradient steps per batch."""
    batch_size: int = 128
    """Transitions per DQN minibatch sampled from the replay buffer."""
    lr: float = 2.5e-3
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount of DQN, FQE and the evaluation returns."""
    snapshot_every: int = 8
    """Batches between snapshots (`total_frames / (frames_per_batch * snapshot_every)` of them)."""
    episodes_per_round: int = 2
    """Evaluation episodes the hook spends after each snapshot."""
    max_steps: int = 200
    """Cap on the length of an evaluation episode."""
    num_states: int = 300
    """Replay-buffer states per fingerprint."""
    fqe_steps: int = 400
    """FQE gradient steps per snapshot (warm-started from the previous critic)."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        parser.add_argument(
            f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default
        )
    return Args(**vars(parser.parse_args()))


def make_env():
    """CartPole-v1 with `is_init`, which FQE reads to find episode starts in the buffer."""
    return TransformedEnv(GymEnv("CartPole-v1"), InitTracker())


def make_policy() -> nn.Module:
    """Greedy Q-value actor (one-hot actions)."""
    net = MLP(in_features=4, out_features=2, num_cells=[64, 64])
    return QValueActor(net, in_keys=["observation"], spec=OneHot(2))


if __name__ == "__main__":
    args = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    # torchrl's own Trainer(optimizer=...) and ReplayBufferTrainer use stages it deprecates.
    warnings.filterwarnings("ignore", "The '(optimizer|post_loss)' hook stage", FutureWarning)
    t0 = time.perf_counter()

    policy = make_policy()
    egreedy = EGreedyModule(
        make_env().action_spec,
        eps_init=1.0,
        eps_end=0.05,
        annealing_num_steps=args.total_frames // 2,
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
    loss = DQNLoss(policy, action_space="one-hot", delay_value=True)
    loss.make_value_estimator(gamma=args.gamma)
    target = SoftUpdate(loss, eps=0.99)
    trainer = Trainer(
        collector=collector,
        total_frames=args.total_frames,
        frame_skip=1,
        optim_steps_per_batch=args.optim_steps_per_batch,
        loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=args.lr),
        progress_bar=False,
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(args.total_frames))
    ReplayBufferTrainer(buffer, batch_size=args.batch_size).register(trainer)
    trainer.register_op("post_optim", target.step)
    trainer.register_op("post_steps", lambda: egreedy.step(args.frames_per_batch))

    hook = ActivePolicySelectorHook(
        {"seed": args.seed},  # ActivePolicySelector options: model, acquisition, sqrt_beta...
        make_env,
        buffer,  # FQE and fingerprints read the trainer's replay buffer
        every=args.snapshot_every,
        policy_getter=lambda trainer: policy,
        episodes_per_round=args.episodes_per_round,
        gamma=args.gamma,
        max_steps=args.max_steps,
        num_states=args.num_states,
        fqe_kwargs={
            "num_steps": args.fqe_steps,
            "hidden_sizes": (64,),
            "num_bootstrap": 3,
            "min_steps": args.fqe_steps // 2,
            "lstd_every": 100,
        },
        seed=args.seed,
    )
    hook.register(trainer)  # after the replay buffer: it sees this batch's transitions

    shown = 0

    def print_aops_scalars(*_batch):
        """Print the hook's `aops/...` scalars after each snapshot round."""
        global shown
        logs = hook.logs()
        if logs and logs["aops/num_candidates"] > shown:
            shown = logs["aops/num_candidates"]
            print(
                f"frames {trainer.collected_frames:5d}  "
                + "  ".join(f"{k}={v:.4g}" for k, v in logs.items())
            )

    trainer.register_op("post_steps_log", print_aops_scalars)
    trainer.train()

    mean, std = hook.selector.posterior()
    print(f"{'snapshot':<12} {'posterior':>16} {'rollouts':>8}")
    for k, name in enumerate(hook.selector.names):
        print(f"{name:<12} {mean[k]:8.2f} ± {std[k]:5.2f} {int(hook.selector.counts[k]):8d}")
    rec = hook.recommendation()
    print(
        f"recommended snapshot: {rec.name} (frames {rec.frames}, posterior mean "
        f"{rec.posterior_mean:.2f}, P(best) {rec.probability_best:.2f})"
    )
    hook.close()
    print(f"total time: {time.perf_counter() - t0:.1f} s")
