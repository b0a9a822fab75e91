"""What one double-DQN update costs, step by step from the update as first written.

    python -m bench.learner_update [--rounds 4] [--updates 300]

Same network (GDQN MLP 2x64, pool 4), same fixed batch of 32 transitions, rounds interleaved,
one torch thread. Variants, each adding one change to the one before:

- per call, 64x64: every network call scales and pools its own 64x64 input, stock Adam
  (the update as first written);
- prepared once: inputs scaled and pooled once per batch, shared by both networks;
- pooled on the wire: the batch arrives at 16x16 (the actors pool before publishing);
- fused Adam: ``torch.optim.Adam(fused=True)`` (the current update);
- one online call: the online network evaluates s and s' in one batched call (tried, slower:
  the backward pass then runs over both halves);
- numpy gradients: the forward and backward pass written out in numpy, torch's fused Adam
  (learner/mlp_gradients.py: the current update of the MLP on a CPU).

Then autograd and the numpy gradients at each preset's own stacking settings (the numpy
gradients twice: with the batch's few distinct goals, each one's part of the first layer
computed once, as the learner does since it was written so; and with a goal per transition,
each row's computed for it, as before and as a batch of hindsight goals can still need):
``paper`` (batch 32, 2 x 64, 1-step, no double DQN, one update per 4 environment steps) and
``fast`` (batch 128, 2 x 128, double DQN, one update per 16 steps), with the cost per
environment step that gives.
"""
from __future__ import annotations

import argparse
import statistics

import numpy as np
import threadpoolctl
import torch
from torch.nn import functional as F

from bench.common import calls_per_second, machine
from common.config import TrainConfig
from common.networks import QNetwork, pool_frames
from learner.gdqn import QLearner


def per_call_loss(self, b):
    q = self.online(b["obs"], b["goal"]).gather(1, b["action"].unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        next_target = self.target(b["next_obs"], b["goal"])
        best = self.online(b["next_obs"], b["goal"]).argmax(1, keepdim=True)
        y = b["reward"] + b["discount"] * next_target.gather(1, best).squeeze(1)
    return F.smooth_l1_loss(q, y), q, (y - q).detach().abs()


def three_call_loss(self, b):
    x, x_next = self.online.prepare(b["obs"], b["goal"]), self.online.prepare(b["next_obs"], b["goal"])
    q = self.online.body(x).gather(1, b["action"].unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        best = self.online.body(x_next).argmax(1, keepdim=True)
        y = b["reward"] + b["discount"] * self.target.body(x_next).gather(1, best).squeeze(1)
    return F.smooth_l1_loss(q, y), q, (y - q).detach().abs()


def one_call_loss(self, b):
    x, x_next = self.online.prepare(b["obs"], b["goal"]), self.online.prepare(b["next_obs"], b["goal"])
    q_all, q_next_online = self.online.body(torch.cat([x, x_next])).split(len(x))
    q = q_all.gather(1, b["action"].unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        best = q_next_online.argmax(1, keepdim=True)
        y = b["reward"] + b["discount"] * self.target.body(x_next).gather(1, best).squeeze(1)
    return F.smooth_l1_loss(q, y), q, (y - q).detach().abs()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--updates", type=int, default=300)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    threadpoolctl.threadpool_limits(1, user_api="blas")  # as every service (common/service.py)
    rng = np.random.default_rng(0)
    # Grid-aligned random frames, like the environment's (4x4-pixel cells).
    obs = np.kron(rng.integers(0, 2, (32, 16, 16), dtype=np.uint8) * 255, np.ones((4, 4), np.uint8))
    full = {"obs": obs, "next_obs": np.roll(obs, 4, axis=2), "goals": obs[:3], "goal_index": rng.integers(0, 3, 32),
            "actions": rng.integers(0, 3, 32).astype(np.uint8), "rewards": rng.normal(size=32).astype(np.float32),
            "discounts": np.full(32, 0.97, np.float32), "ids": np.arange(32), "weights": np.ones(32, np.float32)}
    pooled = dict(full, **{k: pool_frames(full[k], 4) for k in ("obs", "next_obs", "goals")})
    learner = QLearner(QNetwork((64, 64), 3, True, pool=4), TrainConfig(double_dqn=True).resolve(), torch.device("cpu"))
    fused, stock, numpy_gradients = learner.optimizer, torch.optim.Adam(learner.online.parameters(), lr=learner.config.lr), learner.gradients
    variants = {  # name: (loss, optimizer, numpy gradients, batch)
        "per call, 64x64": (per_call_loss, stock, None, full),
        "prepared once": (three_call_loss, stock, None, full),
        "pooled on the wire": (three_call_loss, stock, None, pooled),
        "fused Adam": (QLearner.loss, fused, None, pooled),
        "one online call": (one_call_loss, fused, None, pooled),
        "numpy gradients (now)": (QLearner.loss, fused, numpy_gradients, pooled),
    }
    results = {name: [] for name in variants}
    print(machine())
    for _ in range(args.rounds):
        for name, (loss, optimizer, gradients, batch) in variants.items():
            learner.loss, learner.optimizer, learner.gradients = loss.__get__(learner), optimizer, gradients
            results[name].append(calls_per_second(lambda _: learner.update(batch), args.updates, warmup=20))
    base = statistics.median(results["per call, 64x64"])
    print("| variant | updates/s | vs first |\n|---|---|---|")
    for name, values in results.items():
        print(f"| {name} | {statistics.median(values):,.0f} | {statistics.median(values) / base:.2f}x |")
    presets(args, pooled)


def presets(args, pooled: dict) -> None:
    """Autograd against numpy gradients at each preset's stacking settings, interleaved."""
    rng = np.random.default_rng(1)
    rows = {}
    for preset in ("paper", "fast"):
        config = TrainConfig(preset=preset, task="stacking-2", reward="sparse").resolve()
        n = config.batch_size
        pick = rng.integers(0, len(pooled["obs"]), n)
        batch = {k: (v[pick] if k not in ("goals",) else v) for k, v in pooled.items()}
        learner = QLearner(QNetwork((64, 64), 3, True, hidden=config.hidden, pool=4), config, torch.device("cpu"))
        steps_per_update = config.batch_size / config.samples_per_insert
        rows[preset] = (learner, learner.gradients, batch, steps_per_update, config)
    ways = ("autograd", "numpy gradients, a goal per transition", "numpy gradients")
    results = {(p, way): [] for p in rows for way in ways}
    for _ in range(args.rounds):
        for preset, (learner, gradients, batch, _, _) in rows.items():
            per_transition = dict(batch, goals=batch["goals"][batch["goal_index"]], goal_index=np.arange(len(batch["obs"])))
            for way in ways:
                learner.gradients = gradients if way != "autograd" else None
                given = per_transition if way == ways[1] else batch
                results[preset, way].append(calls_per_second(lambda _: learner.update(given), args.updates, warmup=20))
    print("\n| preset (batch, MLP) | update | updates/s | ms of a core per 1,000 environment steps | vs autograd |\n|---|---|---|---|---|")
    for (preset, way), values in results.items():
        _, _, _, steps_per_update, config = rows[preset]
        rate, base = statistics.median(values), statistics.median(results[preset, "autograd"])
        print(f"| {preset} ({config.batch_size}, {'x'.join(map(str, config.hidden))}) | {way} | {rate:,.0f} | "
              f"{1000 / steps_per_update / rate * 1000:.0f} | {rate / base:.2f}x |")


if __name__ == "__main__":
    main()
