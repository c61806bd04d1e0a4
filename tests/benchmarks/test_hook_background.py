"""`benchmarks/hook_background.py`: the hook's protocol replayed, with and without waiting."""

from __future__ import annotations

import numpy as np
import torch
from conftest import load_benchmark

hb = load_benchmark("hook_background")
Task = hb.Task


def test_snapshots_arrive_in_training_order():
    names = ["b_step02000", "a_step00500", "b_step00500", "a_step01000"]
    assert [names[i] for i in hb.training_order(names)] == [
        "a_step00500", "b_step00500", "a_step01000", "b_step02000",
    ]  # fmt: skip


def _task(k: int = 6, ope_sign: float = 1.0):
    rng = np.random.default_rng(0)
    truth = np.linspace(0.0, 10.0, k)
    x = rng.normal(size=(k, 3))
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    returns = truth[:, None] + rng.normal(scale=0.5, size=(k, 40))
    draws = rng.integers(0, 40, size=(k, 40))
    return Task("toy", d, ope_sign * truth, returns, truth, draws)


def test_the_background_replay_chooses_each_round_without_its_snapshots_estimate():
    torch.manual_seed(0)
    task = _task()
    order = list(range(6))
    wait = hb.replay(task, order, episodes=2, seed=0, background=False)
    late = hb.replay(task, order, episodes=2, seed=0, background=True)
    assert len(wait) == len(late) == 6
    assert all(0.0 <= r <= 1.0 for r in wait + late)
    # The first round is the same (the first snapshot waits); with a good estimate and two
    # episodes a round both end on the best, the last estimate joined before the pick.
    assert wait[0] == late[0] and wait[-1] == late[-1] == 0.0
    # An estimate that lies (the ranking reversed) enters only in the waiting run's rounds
    # before their episodes: the two runs choose differently.
    liar = _task(ope_sign=-1.0)
    assert hb.replay(liar, order, 1, 0, False) != hb.replay(liar, order, 1, 0, True)
