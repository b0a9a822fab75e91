"""What two cores could do: a run's environment steps/s if acting and learning cost nothing else.

    python -m bench.ceiling [--presets fast paper] [--seconds 8] [--rounds 3] [--run-steps 150000]

Per environment step of a run, at each preset's stacking settings (2 blocks, its network,
batch and samples per insert), in one process, one thread:

- *acting*: the environment's step plus the policy's Q-values (the actors' numpy MLP on the
  pooled frame) and an epsilon-greedy choice. The actions come from the scripted builder with
  a random action one time in ten (envs/builder.py): episodes that place blocks and run the
  physics check, as a trained agent's do (the builder's own choice is not timed); the
  Q-values are computed and thrown away, so the cost is the acting loop's whatever the weights;
- *learning*: one learner update on a batch of pooled frames (learner/gdqn.py, the path the
  learner service takes), divided by the environment steps per update
  (batch_size / samples_per_insert).

The ceiling is then cores / (acting + learning) environment steps/s: what the run would reach
if messaging, encoding, replay, the evaluator, the recorder and the launcher were free and
both cores did nothing but act and learn. A run's measured rate divided by it is the fraction
of the ceiling the service reaches (docs/BENCHMARKS.md): with ``--run-steps N`` each preset
then runs ``python -m launcher`` for N steps (2 blocks; episode logs on for the fast preset, as
``make run`` has them, off for the paper's, as ``reproduce`` runs it) and the fraction is printed,
the rate taken over the launcher's whole wall clock as ``bench.run_speed`` takes it.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import threadpoolctl
import torch

from bench.common import machine
from common.config import TrainConfig
from common.networks import build_network, pool_frames, q_function
from envs.builder import builder_action
from learner.gdqn import QLearner


def acting_seconds_per_step(config: TrainConfig, seconds: float, seed: int = 0) -> float:
    env = config.make_env()
    net = build_network(config, (config.image_size, config.image_size), 3)
    q = q_function(net)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    steps, spent, start = 0, 0.0, time.perf_counter()
    try:
        while time.perf_counter() - start < seconds:
            # The builder's choice is the stand-in for a trained agent's and is not timed.
            action = int(rng.integers(3)) if rng.random() < 0.1 else builder_action(env)
            tick = time.perf_counter()
            q(obs["observation"], obs["desired_goal"])  # what acting on the network costs
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
            spent += time.perf_counter() - tick
            steps += 1
        return spent / steps
    finally:
        env.close()


def learning_seconds_per_step(config: TrainConfig, seconds: float, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    n, size, cells = config.batch_size, config.image_size, config.image_size // config.pool
    frames = pool_frames(np.kron(rng.integers(0, 2, (n, cells, cells), dtype=np.uint8) * 255,
                                 np.ones((config.pool, config.pool), np.uint8)), config.pool)
    batch = {"obs": frames, "next_obs": np.roll(frames, 1, axis=2), "goals": frames[:5], "goal_index": rng.integers(0, 5, n),
             "actions": rng.integers(0, 3, n).astype(np.uint8), "rewards": rng.normal(size=n).astype(np.float32),
             "discounts": np.full(n, config.gamma, np.float32), "ids": np.arange(n), "weights": np.ones(n, np.float32)}
    learner = QLearner(build_network(config, (size, size), 3), config, torch.device("cpu"))
    for _ in range(20):
        learner.update(batch)
    updates, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        learner.update(batch)
        updates += 1
    steps_per_update = config.batch_size / config.samples_per_insert
    return (time.perf_counter() - start) / updates / steps_per_update


def ceilings(presets, seconds: float, rounds: int, cores: int) -> dict:
    """{preset: (acting s/step, learning s/step, ceiling steps/s)}, medians over rounds."""
    acting = {p: [] for p in presets}
    learning = {p: [] for p in presets}
    configs = {p: TrainConfig(preset=p, task="stacking-2").resolve() for p in presets}
    for _ in range(rounds):
        for p in presets:
            acting[p].append(acting_seconds_per_step(configs[p], seconds))
            learning[p].append(learning_seconds_per_step(configs[p], seconds))
    out = {}
    for p in presets:
        a, l = statistics.median(acting[p]), statistics.median(learning[p])
        out[p] = (a, l, cores / (a + l))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["fast", "paper"], choices=["fast", "paper"])
    parser.add_argument("--seconds", type=float, default=8.0, help="per measurement")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cores", type=int, default=os.cpu_count())
    parser.add_argument("--run-steps", type=int, default=0, help="also run each preset for this many steps (0: no run)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    threadpoolctl.threadpool_limits(1, user_api="blas")  # as every service (common/service.py)
    print(machine())
    print("| preset (2 blocks) | acting, us per step | learning, us per step | ceiling on "
          f"{args.cores} cores, steps/s |\n|---|---|---|---|")
    found = ceilings(args.presets, args.seconds, args.rounds, args.cores)
    for preset, (a, l, ceiling) in found.items():
        print(f"| {preset} | {a * 1e6:.0f} | {l * 1e6:.0f} | {ceiling:,.0f} |", flush=True)
    if args.run_steps:
        from bench.common import ROOT
        from bench.run_speed import one_run

        print("\n| preset (2 blocks) | run, steps/s (whole launcher) | fraction of the ceiling |\n|---|---|---|")
        for preset, (_, _, ceiling) in found.items():
            flags = ["--preset", preset, "--task", "stacking-2", "--total-steps", str(args.run_steps)]
            flags += ["--reward", "sparse", "--no-episode-logs"] if preset == "paper" else []
            rate, *_ = one_run(ROOT, flags)
            print(f"| {preset} | {rate:,.0f} | {rate / ceiling:.0%} |", flush=True)


if __name__ == "__main__":
    main()
