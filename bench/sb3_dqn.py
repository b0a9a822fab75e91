"""The peer baseline: Stable-Baselines3's DQN, one process, on the same task and frames, with
the project's settings; time (training only) and steps to a test success rate.

    python -m bench.sb3_dqn [--task stacking-2] [--threshold 0.8] [--window 3] [--seed 0]
                            [--total-steps 400000] [--out bench-sb3.json]

What is the same as a `make run` of the project (read from the project's resolved default
``TrainConfig`` of the task, so the two cannot drift apart): the environment, its reward
(overlap), its step limit; the network's input (the frame and the target pooled to 16 x 16 by
the same ``pool``, concatenated, scaled to [0, 1]) and its hidden layers; the discount, the
learning rate and its linear decay, the batch, the replay ratio (one update of ``batch`` per
``batch / samples_per_insert`` steps), the target sync (in environment steps), the replay
capacity, the warm-up (``min_replay``), the exploration schedule, n-step returns and the
gradient-norm clip. What differs: SB3's DQN is not double DQN; one process acts and learns in
turn.

The test is the evaluator's: every ``epoch_steps`` environment steps, training pauses and the
agent plays ``test_steps`` steps at ε ``eval_epsilon`` on a separate environment; its strict SR
(successes over episodes begun, a step-limit episode a failure). The clock counts training only
(test time left out, as the issue that asked for this baseline says). A threshold is reached at
the first test whose mean over the last ``--window`` tests is at or above it.

Needs ``pip install -r requirements-test.txt`` (stable-baselines3, pinned; `make venv` installs it).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

from bench.common import machine
from common.config import TrainConfig


class PooledGoalFrames(gym.ObservationWrapper):
    """The Dict observation as the project's network sees it: frame and target average-pooled
    by ``pool``, concatenated, in [0, 1]."""

    def __init__(self, env: gym.Env, pool: int):
        super().__init__(env)
        self.pool = pool
        size = env.observation_space["observation"].shape[0] // pool
        self.observation_space = gym.spaces.Box(0.0, 1.0, (2 * size * size,), np.float32)

    def _pooled(self, image: np.ndarray) -> np.ndarray:
        h, w = image.shape
        k = self.pool
        return image.reshape(h // k, k, w // k, k).mean(axis=(1, 3)).ravel() / 255.0

    def observation(self, obs):
        return np.concatenate([self._pooled(obs["observation"]), self._pooled(obs["desired_goal"])]).astype(np.float32)


def make_env(config: TrainConfig) -> gym.Env:
    return PooledGoalFrames(config.make_env(), config.pool)


def test(model, env: gym.Env, steps: int, epsilon: float, rng: np.random.Generator) -> dict:
    """The evaluator's test: ``steps`` environment steps at ``epsilon``; strict SR."""
    episodes = successes = taken = 0
    obs, _ = env.reset()
    while taken < steps:
        if rng.random() < epsilon:
            action = int(rng.integers(env.action_space.n))
        else:
            action = int(model.predict(obs, deterministic=True)[0])
        obs, _, terminated, truncated, info = env.step(action)
        taken += 1
        if terminated or truncated:
            episodes += 1
            successes += bool(info.get("success"))
            obs, _ = env.reset()
    return {"episodes": episodes, "successes": successes, "SR": successes / episodes if episodes else 0.0}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="stacking-2")
    parser.add_argument("--threshold", type=float, default=0.8)
    parser.add_argument("--window", type=int, default=3, help="tests in the mean that must reach the threshold")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-steps", type=int, default=None, help="default: the project's budget for the task")
    parser.add_argument("--out", default=None, help="write every test and the result as JSON here")
    args = parser.parse_args(argv)
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError:
        print("error: stable-baselines3 is not installed; pip install -r requirements-test.txt", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    c = TrainConfig(task=args.task, seed=args.seed).resolve()
    total = args.total_steps or c.total_steps
    steps_per_update = max(1, round(c.batch_size / c.samples_per_insert))
    env, test_env = make_env(c), make_env(c)
    env.reset(seed=c.seed)
    test_env.reset(seed=c.seed + 10_000)
    lr_start, lr_end = c.lr, c.lr_final
    model = DQN(
        "MlpPolicy", env, seed=c.seed, device="cpu", verbose=0,
        learning_rate=lambda remaining: lr_end + (lr_start - lr_end) * remaining,
        buffer_size=c.replay_capacity, learning_starts=c.min_replay, batch_size=c.batch_size,
        gamma=c.gamma, n_steps=c.n_step, train_freq=steps_per_update, gradient_steps=1,
        target_update_interval=c.target_update_every * steps_per_update,
        exploration_fraction=c.epsilon_anneal_fraction, exploration_initial_eps=c.epsilon_start,
        exploration_final_eps=c.epsilon_end, max_grad_norm=c.grad_clip,
        policy_kwargs={"net_arch": list(c.hidden)},
    )
    print(machine())
    print(f"SB3 DQN on {c.task}, reward {c.reward}, seed {c.seed}: {total:,} steps, hidden {list(c.hidden)}, gamma {c.gamma}, "
          f"lr {lr_start:g} -> {lr_end:g}, batch {c.batch_size} every {steps_per_update} steps, target sync every "
          f"{c.target_update_every * steps_per_update:,} steps, {c.n_step}-step, replay {c.replay_capacity:,}", flush=True)
    rng = np.random.default_rng(c.seed)
    tests: list[dict] = []
    state = {"train_s": 0.0, "since": time.perf_counter(), "reached": None}

    class TestEveryEpoch(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % c.epoch_steps:
                return True
            state["train_s"] += time.perf_counter() - state["since"]
            result = dict(test(self.model, test_env, c.test_steps, c.eval_epsilon, rng),
                          env_steps=self.num_timesteps, train_s=round(state["train_s"], 1))
            tests.append(result)
            window = statistics.fmean(t["SR"] for t in tests[-args.window:]) if len(tests) >= args.window else None
            print(f"epoch {len(tests)}: {self.num_timesteps:,} steps, {state['train_s']:.0f} s of training, "
                  f"SR {result['SR']:.2f} over {result['episodes']} episodes"
                  + ("" if window is None else f", mean of the last {args.window} {window:.2f}"), flush=True)
            state["since"] = time.perf_counter()
            if window is not None and window >= args.threshold:
                state["reached"] = {"env_steps": self.num_timesteps, "train_s": round(state["train_s"], 1)}
                return False
            return True

    try:
        model.learn(total_timesteps=total, callback=TestEveryEpoch())
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    reached = state["reached"]
    print(f"threshold {args.threshold} (mean of {args.window} tests): "
          + (f"reached at {reached['env_steps']:,} steps after {reached['train_s']:.0f} s of training"
             if reached else f"not reached in {tests[-1]['env_steps'] if tests else 0:,} steps"))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"task": c.task, "seed": c.seed, "threshold": args.threshold, "window": args.window,
                       "reached": reached, "tests": tests, "machine": machine()}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
