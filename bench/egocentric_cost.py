"""What the egocentric view costs: learner updates/s and acting Q-calls/s, plain MLP against it.

    python -m bench.egocentric_cost [--rounds 4] [--updates 200] [--calls 3000]

Same GDQN MLP 2x64, pool 4, batch 128 of stacking-like 16x16 frames (a structure, a moving
block at a random column, a goal), one torch thread, rounds interleaved. The learner figure
is a whole double-DQN update (``QLearner.update``); the acting figure is one
``q_function`` call on a 64x64 observation, with the goal fixed for the episode as it is.
"""
from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch

from bench.common import calls_per_second, machine
from common.config import TrainConfig
from common.networks import QNetwork, q_function
from learner.gdqn import QLearner


def frames(rng, n: int) -> np.ndarray:
    """n 16x16 observations: a random floor structure (255) and a lying block (128) at the top."""
    out = np.zeros((n, 16, 16), np.uint8)
    out[:, 13:, :] = rng.integers(0, 2, (n, 3, 16), dtype=np.uint8) * 255
    for i, x in enumerate(rng.integers(0, 12, n)):
        out[i, 0, x:x + 5] = 128
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--calls", type=int, default=3000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    obs = frames(rng, 128)
    batch = {"obs": obs, "next_obs": frames(rng, 128), "goals": frames(rng, 4) // 128 * 255,
             "goal_index": rng.integers(0, 4, 128), "actions": rng.integers(0, 3, 128).astype(np.uint8),
             "rewards": rng.normal(size=128).astype(np.float32), "discounts": np.full(128, 0.95, np.float32), "ids": np.arange(128), "weights": np.ones(128, np.float32)}
    config = TrainConfig(batch_size=128).resolve()
    learners = {ego: QLearner(QNetwork((64, 64), 3, True, pool=4, egocentric=ego), config, torch.device("cpu"))
                for ego in (False, True)}
    acting_obs = [np.kron(o, np.ones((4, 4), np.uint8)) for o in frames(rng, 64)]
    goal = np.kron(batch["goals"][0], np.ones((4, 4), np.uint8))
    updates = {False: [], True: []}
    calls = {False: [], True: []}
    print(machine())
    for _ in range(args.rounds):
        for ego, learner in learners.items():
            updates[ego].append(calls_per_second(lambda _: learner.update(batch), args.updates, warmup=10))
            q = q_function(learner.online)
            calls[ego].append(calls_per_second(lambda i: q(acting_obs[i % len(acting_obs)], goal), args.calls))
    print("| network | learner updates/s (batch 128) | acting Q-calls/s |\n|---|---|---|")
    for ego in (False, True):
        print(f"| {'egocentric' if ego else 'plain'} MLP 2x64 | {statistics.median(updates[ego]):,.0f} | "
              f"{statistics.median(calls[ego]):,.0f} |")
    print(f"egocentric / plain: learner {statistics.median(updates[True]) / statistics.median(updates[False]):.2f}x, "
          f"acting {statistics.median(calls[True]) / statistics.median(calls[False]):.2f}x")


if __name__ == "__main__":
    main()
