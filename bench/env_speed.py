"""Environment steps per second, one process: random policy and scripted builder.

    python -m bench.env_speed [--seconds 3] [--reward sparse,distance]

Prints a Markdown table (paste it into docs/BENCHMARKS.md). Goal: >= 5,000 steps/s.
"""
from __future__ import annotations

import argparse
import platform
import subprocess
import time

import gymnasium as gym
import numpy as np

import envs
from envs.builder import builder_action

envs.register()  # the Gymnasium ids used below


def measure(target_set: str, reward: str, policy: str, seconds: float, image_size: int) -> tuple[float, float]:
    env = gym.make("TargetStacking-v0", target_set=target_set, reward=reward, image_size=image_size).unwrapped
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps = episodes = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            action = int(rng.integers(3)) if policy == "random" else builder_action(env)
            _, _, terminated, truncated, _ = env.step(action)
            steps += 1
            if terminated or truncated:
                env.reset()
                episodes += 1
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed, steps / max(episodes, 1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=3.0, help="per cell")
    parser.add_argument("--reward", default="sparse,distance")
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args(argv)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(f"commit {commit}, {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print("| blocks | reward | policy | steps/s | mean episode length |")
    print("|---|---|---|---|---|")
    for n in (2, 3, 4):
        for reward in args.reward.split(","):
            for policy in ("random", "builder"):
                rate, length = measure(f"paper-{n}", reward, policy, args.seconds, args.image_size)
                print(f"| {n} | {reward} | {policy} | {rate:,.0f} | {length:.1f} |", flush=True)


if __name__ == "__main__":
    main()
