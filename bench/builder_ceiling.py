"""The best SR any agent can score at a test exploration: the scripted builder, epsilon-greedy.

    python -m bench.builder_ceiling --targets paper-2 random-2-heldout random-3-heldout --epsilon 0.05 0

The scripted builder (envs/builder.py) knows every target and always acts right; with
probability epsilon it takes a random action instead, as an agent does in a test epoch at
``eval_epsilon``. Its SR is the ceiling of a learned agent's test SR at that exploration:
a random sideways step next to a wall or the structure is a collision, a random ``down``
early places the block in the wrong column. Same tests as the evaluator's
(evaluator/testing.py): a fixed number of episodes of every target.
"""
from __future__ import annotations

import argparse

import numpy as np

from common.environment_loop import EnvironmentLoop
from common.results import test_table
from envs import make
from envs.builder import builder_action
from evaluator.testing import episodes_per_target_for, run_test, summarize, target_names


class BuilderPolicy:
    """The scripted builder as a policy of the acting loop (epsilon-greedy like the agent's)."""

    version = 0

    def __init__(self, env):
        self.env = env

    def act(self, obs, goal, epsilon, rng):
        if rng.random() < epsilon:
            return int(rng.integers(3)), np.zeros(3, np.float32)
        return builder_action(self.env), np.zeros(3, np.float32)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--targets", nargs="+", default=["paper-2", "random-2-heldout", "paper-3", "random-3-heldout",
                                                         "paper-4", "random-4-heldout"])
    parser.add_argument("--epsilon", nargs="+", type=float, default=[0.05, 0.0])
    parser.add_argument("--episodes", type=int, default=1000, help="at least this many episodes a set")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rows = []
    for epsilon in args.epsilon:
        for name in args.targets:
            env = make("TargetStacking-v0", target_set=name)
            try:
                targets = target_names(env)
                loop = EnvironmentLoop(env, BuilderPolicy(env), np.random.default_rng(args.seed))
                episodes = run_test(loop, epsilon, seed=args.seed, targets=targets,
                                    episodes_per_target=episodes_per_target_for(args.episodes, len(targets)))
            finally:
                env.close()
            rows.append((f"builder, epsilon {epsilon}", name, summarize(episodes, with_or=True)))
            print("\n".join(test_table(rows[-1:])[2:]), flush=True)
    print("\n".join(test_table(rows)))


if __name__ == "__main__":
    main()
