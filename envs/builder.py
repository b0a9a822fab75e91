"""A scripted builder that knows the target: the upper bound for any learned policy.

For each block it moves sideways over the target column, then straight down. It reads the
moving block's grid pose from the environment, so it is not an image-based policy; it proves
that every target is buildable and gives the benchmarks a best case.
"""
from __future__ import annotations

from envs.stacking import DOWN, LEFT, RIGHT, TargetStackingEnv


def builder_action(env: TargetStackingEnv) -> int:
    """The builder's next action for the environment's current state."""
    env = env.unwrapped
    block = env._moving
    goal = env.target.blocks[len(env._placed)]
    if block.x < goal.x:
        return RIGHT
    if block.x > goal.x:
        return LEFT
    return DOWN


def build(env: TargetStackingEnv, seed: int | None = None, target=None):
    """Run one scripted episode; return (final info, list of observations, total reward)."""
    obs, _ = env.reset(seed=seed, options=None if target is None else {"target": target})
    frames, total = [obs["observation"]], 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(builder_action(env))
        frames.append(obs["observation"])
        total += reward
        if terminated or truncated:
            return info, frames, total
