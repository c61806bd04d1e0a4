"""Train DQN on CartPole with TorchRL, then pick the checkpoint to deploy with A-OPS.

1. DQN (TorchRL `Collector` + `DQNLoss`) saves a snapshot of the greedy policy
   every `save_every` frames with `torchrl.checkpoint.CheckpointRotation`;
2. an epsilon-greedy behaviour policy collects a small offline dataset, saved
   with `ReplayBuffer.dumps`;
3. `select_checkpoints` estimates every checkpoint's value with FQE,
   fingerprints their actions on offline states, spends `budget` online
   episodes where the GP posterior says they are most useful, and writes
   `report.json` / `report.png`.

Run: `python examples/select_after_training.py` (about 30 s on one core).
`examples/ci/evaluate.sh` then gates on what this script writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from policies import make_env, make_policy
from tensordict.nn import TensorDictSequential
from torchrl.checkpoint import Checkpoint, CheckpointRotation
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_aops.workflow.run.front import select_checkpoints


@dataclass
class Args:
    seed: int = 0
    """Seed of torch, the environments and the selection."""
    run_dir: str = "runs/select_after_training"
    """Output folder: `checkpoints/`, `dataset/` and `selection/` (overwritten)."""
    total_frames: int = 6_000
    """DQN training frames."""
    frames_per_batch: int = 200
    """Frames collected between optimisation phases."""
    optim_steps_per_batch: int = 20
    """Gradient steps after each collected batch."""
    batch_size: int = 128
    """Transitions per DQN minibatch."""
    lr: float = 2.5e-3
    """Adam learning rate of the Q-network."""
    gamma: float = 0.99
    """Discount of DQN, FQE and the online returns."""
    eps_end: float = 0.05
    """Final exploration rate of DQN (annealed from 1 over half of training)."""
    save_every: int = 1_000
    """Frames between checkpoints (`total_frames // save_every` of them), rounded to a batch."""
    dataset_frames: int = 2_000
    """Transitions in the offline dataset."""
    behaviour_eps: float = 0.3
    """Exploration rate of the epsilon-greedy behaviour policy (the last checkpoint)."""
    budget: int = 12
    """Online evaluation episodes A-OPS may spend in total."""
    max_steps: int = 200
    """Cap on the length of an evaluation episode."""
    num_states: int = 300
    """Offline states per policy fingerprint."""
    fqe_steps: int = 600
    """FQE gradient steps (upper bound: FQE stops early)."""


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
    run_dir = Path(args.run_dir)
    ckpt_dir, data_dir, out_dir = (
        run_dir / "checkpoints",
        run_dir / "dataset",
        run_dir / "selection",
    )
    for d in (ckpt_dir, data_dir, out_dir):
        shutil.rmtree(d, ignore_errors=True)
    t0 = time.perf_counter()

    # ---------------------------------------------------------------- 1. DQN
    policy = make_policy()
    egreedy = EGreedyModule(
        make_env().action_spec,
        eps_init=1.0,
        eps_end=args.eps_end,
        annealing_num_steps=args.total_frames // 2,
    )
    explore = TensorDictSequential(policy, egreedy)
    collector = Collector(
        make_env,
        explore,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.total_frames,
        auto_register_policy_transforms=False,
    )
    collector.set_seed(args.seed)
    collector.reset()  # its env was reset, unseeded, when the collector was built
    buffer = ReplayBuffer(storage=LazyTensorStorage(args.total_frames), batch_size=args.batch_size)
    loss = DQNLoss(policy, action_space="one-hot", delay_value=True)
    loss.make_value_estimator(gamma=args.gamma)
    target = SoftUpdate(loss, eps=0.99)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    rotation = CheckpointRotation(ckpt_dir, keep_last=args.total_frames // args.save_every + 1)

    frames = saved = 0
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
        if frames // args.save_every > saved:  # crossed a multiple of save_every
            saved = frames // args.save_every
            path = rotation.save(Checkpoint(policy=policy), step=frames)
            ends = int(batch["next", "done"].sum())  # CartPole pays 1 a step: return = length
            shown = f"{batch.numel() / ends:.1f}" if ends else "n/a"
            print(f"frames {frames:6d}  frames per episode ended ~{shown:>6}  saved {path.name}")
    collector.shutdown()

    # ------------------------------------------------------ 2. offline dataset
    behaviour = TensorDictSequential(
        policy,
        EGreedyModule(
            make_env().action_spec, eps_init=args.behaviour_eps, eps_end=args.behaviour_eps
        ),
    )
    env = make_env()
    env.set_seed(args.seed + 1)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        data = env.rollout(
            args.dataset_frames, behaviour, auto_reset=True, break_when_any_done=False
        )
    env.close()
    dataset = ReplayBuffer(storage=LazyTensorStorage(args.dataset_frames))
    dataset.extend(data.reshape(-1))
    dataset.dumps(data_dir)
    print(f"offline dataset: {len(dataset)} transitions in {data_dir}")

    # ------------------------------------------------------------ 3. A-OPS
    result = select_checkpoints(
        ckpt_dir,
        policy_factory="policies:make_policy",  # what the CLI gets as --policy-factory
        env="gymnasium:CartPole-v1",
        dataset=data_dir,
        budget=args.budget,
        out_dir=out_dir,
        gamma=args.gamma,
        seed=args.seed,
        num_states=args.num_states,
        max_steps=args.max_steps,
        progress=False,
        fqe_kwargs={
            "num_steps": args.fqe_steps,
            "hidden_sizes": (64,),
            "num_bootstrap": 3,
            "min_steps": args.fqe_steps // 3,
            "lstd_every": 100,
        },
    )
    mean, std = result.selector.posterior()
    counts = result.selector.counts
    report = json.loads(result.report_path.read_text())
    print(f"{'checkpoint':<24} {'FQE':>7} {'posterior':>16} {'rollouts':>8}")
    for k, (cand, rec) in enumerate(zip(result.candidates, report["candidates"], strict=True)):
        ope = f"{rec['ope']:7.2f}" if rec["ope"] is not None else "    n/a"
        print(
            f"{Path(cand.path).name:<24} {ope} {mean[k]:8.2f} ± {std[k]:5.2f} {int(counts[k]):8d}"
        )
    print(
        f"recommended checkpoint: {result.recommended_path} "
        f"(posterior mean {result.posterior_mean:.2f} ± {result.posterior_std:.2f}, "
        f"P(best) {result.probability_best:.2f}, {result.num_rollouts} rollouts)"
    )
    print(f"report: {result.report_path}")
    print(f"total time: {time.perf_counter() - t0:.1f} s")
