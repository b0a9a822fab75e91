"""Stable-Baselines3 on this task, without the service: DQN with hindsight relabelling.

    pip install .  stable-baselines3==2.9.2      # or: pip install -r requirements-test.txt
    python docs/examples/sb3_her.py --steps 200000 --out sb3-her.zip

The environment is the one the service trains on: ``gym.make("target_stacking:TargetStacking-v0")``
works in any program once the package is installed (Gymnasium imports ``target_stacking``,
which registers it; Gymnasium 1.x has no plugin entry points). Its
``Dict`` observation goes to SB3 as it is (``MultiInputPolicy``: the scene, the structure so
far and the target, each flattened), and its vectorised ``compute_reward`` is what
``HerReplayBuffer`` relabels goals with: under the sparse reward, an episode that built the
wrong structure still teaches the agent how to build that one.

The environment's own defaults differ from a training run's (docs/ENVIRONMENTS.md): its
reward is ``sparse`` (a run's fast preset uses ``overlap``) and its view 64 x 64 (here 16 x 16,
one pixel per grid cell, which keeps SB3's flattened inputs small). This is a starting point
for comparing with other libraries, not a tuned baseline: ``bench/sb3_dqn.py`` is the
measured comparison with the service's own settings.
"""
from __future__ import annotations

import argparse

import gymnasium as gym


def make_env(target_set: str, reward: str, seed: int) -> gym.Env:
    env = gym.make("target_stacking:TargetStacking-v0", target_set=target_set, reward=reward, image_size=16)
    env.reset(seed=seed)
    return env


def train(steps: int, target_set: str = "paper-2", reward: str = "sparse", seed: int = 0, out: str | None = None):
    from stable_baselines3 import DQN, HerReplayBuffer

    env = make_env(target_set, reward, seed)
    model = DQN(
        "MultiInputPolicy", env, seed=seed, verbose=0,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        learning_starts=min(1000, steps // 2), buffer_size=min(200_000, max(steps, 1000)),
        exploration_fraction=0.2, exploration_final_eps=0.1, gamma=0.95, learning_rate=5e-4,
        target_update_interval=2000, policy_kwargs={"net_arch": [128, 128]},
    )
    model.learn(total_timesteps=steps, progress_bar=False)
    if out:
        model.save(out)
    return model


def success_rate(model, episodes: int, target_set: str = "paper-2", reward: str = "sparse", seed: int = 1) -> float:
    """Strict success rate of the greedy agent (an episode cut off at the step limit fails)."""
    env = make_env(target_set, reward, seed)
    successes = 0
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(int(action))
            done = terminated or truncated
        successes += bool(info.get("is_success"))
    return successes / episodes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200_000, help="environment steps to train")
    parser.add_argument("--target-set", default="paper-2", help="paper-2, paper-3, paper-4, random-N, ...")
    parser.add_argument("--reward", default="sparse", choices=("sparse", "overlap", "distance"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--test-episodes", type=int, default=100)
    parser.add_argument("--out", default=None, help="save the trained model here (.zip)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    model = train(args.steps, args.target_set, args.reward, args.seed, args.out)
    rate = success_rate(model, args.test_episodes, args.target_set, args.reward, args.seed + 1)
    print(f"trained {model.num_timesteps} steps; greedy strict success rate {rate:.2f} over {args.test_episodes} episodes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
