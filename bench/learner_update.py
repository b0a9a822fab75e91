"""The double-DQN update with inputs prepared once against preparing them per network call.

    python -m bench.learner_update [--rounds 4]

Same learner, same fixed batch (32 transitions of 64x64 images), rounds interleaved. The
"per call" variant is the update as first written: each of the three network calls scaled
and pooled its own 64x64 input.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.nn import functional as F

from bench.common import machine
from common.config import TrainConfig
from common.networks import QNetwork
from learner.gdqn import GDQNLearner


def per_call_loss(self, b):
    q = self.online(b["obs"], b["goal"]).gather(1, b["action"].unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        next_target = self.target(b["next_obs"], b["goal"])
        best = self.online(b["next_obs"], b["goal"]).argmax(1, keepdim=True)
        y = b["reward"] + b["discount"] * next_target.gather(1, best).squeeze(1)
    return F.smooth_l1_loss(q, y), q


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--updates", type=int, default=300)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 2, (32, 64, 64), dtype=np.uint8) * 255
    batch = {"obs": obs, "next_obs": np.roll(obs, 1, axis=2), "goals": obs[:3], "goal_index": rng.integers(0, 3, 32),
             "actions": rng.integers(0, 3, 32).astype(np.uint8), "rewards": rng.normal(size=32).astype(np.float32),
             "discounts": np.full(32, 0.97, np.float32)}
    learner = GDQNLearner(QNetwork((64, 64), 3, True, pool=4), TrainConfig(double_dqn=True).resolve(), torch.device("cpu"))
    variants = {"per call": per_call_loss, "prepared once": GDQNLearner.loss}
    results = {name: [] for name in variants}
    print(machine())
    for _ in range(args.rounds):
        for name, loss in variants.items():
            learner.loss = loss.__get__(learner)
            for _ in range(20):
                learner.update(batch)
            start = time.perf_counter()
            for _ in range(args.updates):
                learner.update(batch)
            results[name].append(args.updates / (time.perf_counter() - start))
    base = statistics.median(results["per call"])
    for name, values in results.items():
        print(f"| {name} | {statistics.median(values):,.0f} updates/s | {statistics.median(values) / base:.2f}x |")


if __name__ == "__main__":
    main()
