"""python -m evaluator.evaluate: test saved agents on any target sets and print a table.

    python -m evaluator.evaluate runs/RUN                      # its best.pt and final.pt
    python -m evaluator.evaluate runs/RUN/best.pt --targets random-2-heldout paper-2
    python -m evaluator.evaluate runs/RUN/checkpoints/learner-00012000.pt --episodes-per-target 20

An agent is ``best.pt`` or ``final.pt`` (the evaluator's), a learner checkpoint, or a run
directory (its ``best.pt`` and ``final.pt``). Each agent carries the configuration it was
trained with; the test uses it (reward, image size, network), on the target sets named by
``--targets`` (default: the set it trained on, and its run's held-out set or else the one of its block
count, ``random-N-heldout``). Every target of a set gets the same number of episodes
(``--episodes-per-target``, or enough for ``--episodes`` a set), at the run's test
exploration unless ``--epsilon`` says otherwise. ``--break-loops`` tests the agent with a
per-episode memory that stops it repeating an action in a state it already left that way
(evaluator/testing.py, ``LoopBreaker``): a different agent, labelled so in the table.
``--ensemble`` tests all the agents named as one, greedy on the mean of their Q-values
(``Ensemble``; they must share the task's reward, discount and image size; the first one's
configuration sets the test). No
bus, no other process: this runs on its own. The table gives strict SR and the paper's SR (common/results.py) with 95% Wilson
intervals; ``--json`` also writes every figure, per target included.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys

import numpy as np

from common.cli import program_name


def agent_paths(arguments: list[str]) -> list[str]:
    """Saved-agent files from the command line: run directories become their best.pt and final.pt."""
    paths = []
    for argument in arguments:
        if os.path.isdir(argument):
            found = [os.path.join(argument, name) for name in ("best.pt", "final.pt")
                     if os.path.exists(os.path.join(argument, name))]
            if not found:
                raise SystemExit(f"error: {argument} is a directory without best.pt or final.pt")
            paths += found
        elif os.path.isfile(argument):
            paths.append(argument)
        else:
            raise SystemExit(f"error: no saved agent at {argument!r} (a .pt file or a run directory)")
    return paths


def default_target_sets(config) -> list[str]:
    """The set the agent trained on, and a held-out one: its run's, else ``random-N-heldout``
    of its block count."""
    from envs.targets import target_set_names

    heldout = config.heldout_targets
    if heldout == "none":
        n_blocks = re.search(r"\d+", config.target_set)
        heldout = f"random-{n_blocks.group()}-heldout" if n_blocks else "none"
    return [config.target_set] + ([heldout] if heldout in target_set_names() and heldout != config.target_set else [])


def load_agent(path: str, targets_given: bool):
    """(path, label, config, policy) of a saved agent; exits with a message naming what is wrong."""
    from common import checkpoint
    from common.config import TrainConfig
    from common.policy import Policy

    try:
        agent = checkpoint.load_agent(path)
    except (OSError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None
    if agent.config is None:
        raise SystemExit(f"error: {path} is not a saved agent (it holds no training configuration, 'config')")
    try:
        config = TrainConfig.from_json(agent.config).resolve()
    except Exception as error:  # anything that is not a saved agent of this project
        raise SystemExit(f"error: {path} is not a saved agent ({type(error).__name__}: {error})") from None
    if config.is_grid and targets_given:
        raise SystemExit(f"error: {path} is a grid-world agent; --targets is for stacking agents")
    policy = Policy(config, bus=None)
    try:
        policy.load_state(agent)
    except (ValueError, RuntimeError) as error:
        raise SystemExit(f"error: {path}: {error}") from None
    label = os.path.basename(path) + (f" (epoch {agent.epoch})" if agent.epoch is not None else "")
    return path, label, config, policy


def ensemble_of(agents):
    """The agents as one (path, label, config, policy) entry; exits naming what they disagree on."""
    from evaluator.testing import Ensemble

    if len(agents) < 2:
        raise SystemExit(f"error: --ensemble needs at least two agents, got {len(agents)}")
    first = agents[0][2]
    for path, _, config, _ in agents[1:]:
        for field in ("is_grid", "reward", "gamma", "grid_size" if first.is_grid else "image_size"):
            if getattr(config, field) != getattr(first, field):
                raise SystemExit(f"error: {path} has {field} = {getattr(config, field)!r}, "
                                 f"{agents[0][0]} has {getattr(first, field)!r}: an ensemble's agents must agree")
    label = f"ensemble of {len(agents)} (" + ", ".join(os.path.relpath(path) for path, *_ in agents) + ")"
    return agents[0][0], label, first, Ensemble([policy for *_, policy in agents])


def parse(argv):
    parser = argparse.ArgumentParser(prog=program_name(), description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+", metavar="AGENT", help="best.pt, final.pt, a checkpoint, or a run directory")
    parser.add_argument("--targets", nargs="+", default=None, metavar="SET",
                        help="target sets to test on (default: the training set and random-N-heldout)")
    count = parser.add_mutually_exclusive_group()
    count.add_argument("--episodes-per-target", type=int, default=None, help="episodes of every target")
    count.add_argument("--episodes", type=int, default=200,
                       help="at least this many episodes a set, spread evenly over its targets (default 200)")
    parser.add_argument("--epsilon", type=float, default=None, help="exploration during the test (default: the run's eval_epsilon)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the test's environments and exploration")
    parser.add_argument("--steps-per-block", type=int, default=None, metavar="N",
                        help="test with this step limit per block instead of the agent's own (stacking): agents "
                             "trained with different limits compared on one test")
    parser.add_argument("--break-loops", action="store_true",
                        help="in a state met before in the episode, take the best action not yet taken there")
    parser.add_argument("--ensemble", action="store_true",
                        help="test all the agents as one, acting on the mean of their Q-values")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write every result to this JSON file")
    args = parser.parse_args(argv)
    if args.episodes_per_target is not None and args.episodes_per_target < 1:
        parser.error(f"--episodes-per-target must be >= 1, got {args.episodes_per_target}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.epsilon is not None and not 0 <= args.epsilon <= 1:
        parser.error(f"--epsilon must be in [0, 1], got {args.epsilon}")
    if args.steps_per_block is not None and args.steps_per_block < 1:
        parser.error(f"--steps-per-block must be >= 1, got {args.steps_per_block}")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    paths = agent_paths(args.agents)
    import torch
    from tqdm import tqdm

    from common.results import test_table
    from envs.targets import target_set_names
    from evaluator.testing import agent_loop, episodes_per_target_for, run_test, summarize, target_names

    torch.set_num_threads(1)
    for name in args.targets or ():
        if name not in target_set_names():
            raise SystemExit(f"error: unknown target set {name!r}; allowed: {', '.join(target_set_names())}")
    agents = [load_agent(path, bool(args.targets)) for path in paths]  # every one checked before any test runs
    if args.ensemble:
        agents = [ensemble_of(agents)]
    if args.steps_per_block is not None:
        if any(config.is_grid for _, _, config, _ in agents):
            raise SystemExit("error: --steps-per-block is for stacking agents")
        agents = [(path, f"{label}, step limit {args.steps_per_block}/block",
                   dataclasses.replace(config, steps_per_block=args.steps_per_block), policy)
                  for path, label, config, policy in agents]
    rows, results, interrupted = [], [], False
    try:
        for path, label, config, policy in agents:
            epsilon = config.eval_epsilon if args.epsilon is None else args.epsilon
            for set_name in ([config.task] if config.is_grid else args.targets or default_target_sets(config)):
                env = config.make_env(target_set=None if config.is_grid else set_name)
                try:
                    targets = target_names(env)
                    per_target = args.episodes_per_target or episodes_per_target_for(args.episodes, max(1, len(targets)))
                    total = per_target * max(1, len(targets))
                    loop = agent_loop(env, policy, np.random.default_rng(args.seed), args.break_loops)
                    with tqdm(total=total, unit="episode", desc=f"{os.path.basename(path)} on {set_name}",
                              leave=False, dynamic_ncols=True) as bar:
                        episodes = run_test(loop, epsilon, seed=args.seed, episodes_per_target=per_target,
                                            targets=targets, tick=lambda: bar.update(1))
                finally:
                    env.close()
                summary = dict(summarize(episodes, with_or=not config.is_grid), episodes_per_target=per_target)
                if args.break_loops:
                    summary["loop_breaks"] = loop.policy.breaks
                rows.append((label + (" + loop breaker" if args.break_loops else ""), set_name, summary))
                results.append({"agent": label if args.ensemble else path, "trained_on": config.task,
                                "targets": set_name, "epsilon": epsilon, "seed": args.seed, "break_loops": args.break_loops,
                                "steps_per_block": None if config.is_grid else config.steps_per_block, **summary})
    except KeyboardInterrupt:
        print("interrupted: the table holds the tests that finished", file=sys.stderr)
        interrupted = True
    print("\n".join(test_table(rows)))
    print("strict SR: successes / every episode, step-limit ones included; paper SR: successes / episodes "
          "that finished (not cut off by the step limit)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
        print(f"every figure: {args.json}")
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
