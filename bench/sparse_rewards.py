"""Why sparse rewards learn slowly here: how often exploration finds the reward, and what replay holds.

    python -m bench.sparse_rewards [--targets paper-2 paper-3 paper-4] [--episodes 2000] [--runs RUN_DIR ...]

Part 1, exploration. The policy of the first ``epsilon_anneal_fraction`` of a run is close to
uniform random (epsilon 1 -> 0.1). For each target set this plays ``--episodes`` episodes with
uniformly random actions (and with epsilon 0.5 around the scripted builder, a stand-in for a
half-trained agent) and reports the share that complete their target, the completions per
1,000 environment steps, and the share of the transitions an actor would insert that carry
a reward, without and with hindsight relabelling (HER "future", k = 4; actors/adder.py), at
1-step (paper preset) and 3-step (fast preset) returns.

Part 2, runs (``--runs``): for each finished run directory, the share of its replay snapshot's
transitions with a reward, and the share of its test episodes that ended at the step limit
(loops) over the last ten test epochs.
"""
from __future__ import annotations

import argparse
import collections
import glob
import os

import numpy as np

from actors.adder import NStepAdder
from bench.common import machine
from common.results import read_evaluations
from envs import make
from envs.builder import builder_action


def explore(target_set: str, episodes: int, epsilon: float, seed: int) -> dict:
    env = make("TargetStacking-v0", target_set=target_set, reward="sparse")
    rng = np.random.default_rng(seed)
    adders = {(n, her): NStepAdder(n, 0.95, env.compute_reward if her else None, rng=np.random.default_rng(seed))
              for n in (1, 3) for her in (False, True)}
    inserted, rewarded = collections.Counter(), collections.Counter()
    steps, successes, reasons = 0, 0, collections.Counter()
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            for adder in adders.values():
                adder.reset(obs["observation"], obs["desired_goal"], obs["achieved_goal"])
            while True:
                action = int(rng.integers(3)) if rng.random() < epsilon else builder_action(env)
                obs, reward, terminated, truncated, info = env.step(action)
                steps += 1
                for adder in adders.values():
                    adder.add(action, reward, obs["observation"], terminated, truncated, obs["achieved_goal"], info)
                if terminated or truncated:
                    break
            successes += bool(info["success"])
            reasons[info["reason"]] += 1
            for key, adder in adders.items():
                rewards = adder.chunk("bench")["rewards"]
                inserted[key] += len(rewards)
                rewarded[key] += int((rewards > 0).sum())
    finally:
        env.close()
    share = {f"{n}-step{' + HER' if her else ''}": rewarded[n, her] / max(1, inserted[n, her]) for n, her in adders}
    return {"targets": target_set, "epsilon": epsilon, "episodes": episodes, "steps": steps,
            "success": successes / episodes, "per_1000_steps": 1000 * successes / steps,
            "mean_length": steps / episodes, "reasons": dict(reasons), "rewarded_share": share,
            "inserts_per_step_her": inserted[1, True] / steps}


def run_report(run_dir: str) -> dict:
    out = {"run": run_dir}
    snapshot = os.path.join(run_dir, "replay-snapshot.npz")
    if os.path.exists(snapshot):
        with np.load(snapshot, allow_pickle=False) as data:
            head, tail, capacity = int(data["head"]), int(data["tail"]), int(data["capacity"])
            slots = np.arange(tail, head) % capacity
            out["replay_rewarded_share"] = float((data["reward"][slots] > 0).mean()) if len(slots) else None
            out["replay_size"] = len(slots)
    evaluations = read_evaluations(os.path.join(run_dir, "evaluations.jsonl"))[-10:]
    if evaluations:
        episodes = sum(e["episodes"] for e in evaluations)
        out["test_step_limit_share"] = sum(e.get("reasons", {}).get("truncated", 0) for e in evaluations) / max(1, episodes)
        out["test_SR_last10"] = sum(e["SR"] for e in evaluations) / len(evaluations)
    return out


def explore_table(args) -> None:
    print("| targets | policy | success / episode | successes / 1,000 steps | mean length | inserts with a reward, per 10,000 "
          "(1-step / 1-step + HER / 3-step / 3-step + HER) | inserts / step with HER | ends |")
    print("|---|---|---|---|---|---|---|---|")
    for epsilon in args.epsilon:
        for name in args.targets:
            r = explore(name, args.episodes, epsilon, args.seed)
            share = r["rewarded_share"]
            policy = "uniform random" if epsilon == 1 else f"builder, epsilon {epsilon}"
            ends = ", ".join(f"{k} {v / r['episodes']:.0%}" for k, v in sorted(r["reasons"].items(), key=lambda kv: -kv[1]))
            print(f"| {name} | {policy} | {r['success']:.4f} | {r['per_1000_steps']:.2f} | {r['mean_length']:.1f} | "
                  + " / ".join(f"{1e4 * share[k]:.1f}" for k in ("1-step", "1-step + HER", "3-step", "3-step + HER"))
                  + f" | {r['inserts_per_step_her']:.2f} | {ends} |", flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--targets", nargs="*", default=["paper-2", "paper-3", "paper-4"],
                        help="target sets to explore (none: only --runs)")
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--epsilon", nargs="+", type=float, default=[1.0, 0.5],
                        help="random-action share around the scripted builder (1 = uniformly random)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", nargs="*", default=[], help="run directories (globs) to report on")
    args = parser.parse_args(argv)
    print(machine())
    if args.targets:
        explore_table(args)
    runs = sorted({d for pattern in args.runs for d in glob.glob(pattern) if os.path.isdir(d)})
    if runs:
        print("\n| run | replay transitions with a reward, per 10,000 | test episodes at the step limit (last 10 epochs) | test SR (last 10) |")
        print("|---|---|---|---|")
        for run in runs:
            r = run_report(run)
            share = r.get("replay_rewarded_share")
            label = os.path.join(*os.path.normpath(run).split(os.sep)[-2:])  # sweep/run: run names repeat across sweeps
            print(f"| {label} | {'–' if share is None else f'{1e4 * share:.1f}'} | "
                  f"{r.get('test_step_limit_share', float('nan')):.2f} | {r.get('test_SR_last10', float('nan')):.2f} |")
    if args.runs and not runs:
        raise SystemExit(f"error: no run directory matches {args.runs}")


if __name__ == "__main__":
    main()
