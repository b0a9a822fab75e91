"""An actor's own steps/s with a trained policy, this tree against another commit.

    python -m bench.acting_speed --weights RUN_DIR/best.pt [--baseline ae103da] [--rounds 3] [--seconds 6]

The real ``ActorService`` loop (environment, policy, n-step adder, episode buffer) with the
bus replaced by ``bench.actor_publish.LocalBus`` (accepts everything, sends nothing), at
epsilon 0.1. A trained policy matters: its episodes place blocks, and each placement runs
the physics stability check, where a random policy mostly ends its episodes early against a
wall. ``--weights`` takes a ``best.pt`` of a 2-block run (without it the network keeps its
random initial weights). With ``--baseline``, that commit is checked out into a temporary
git worktree and the two trees run in alternating rounds, each in a fresh process.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import subprocess
import sys

from bench.common import ROOT, checked_out, machine

CHILD = """
import sys, threading, time
sys.path.insert(0, {tree!r})
import torch
torch.set_num_threads(1)
from actors.service import ActorService
from bench.actor_publish import LocalBus
from common.config import TrainConfig
from common.networks import q_function
config = TrainConfig(task="stacking-2", reward="overlap", total_steps=10**9).resolve()
actor = ActorService(config, LocalBus(), 0, "actor-0", log_episodes=True)
if {weights!r}:
    actor.policy.net.load_state_dict(torch.load({weights!r}, weights_only=True)["online"])
    actor.policy.q, actor.policy.version = q_function(actor.policy.net), 1
actor.epsilon = lambda: 0.1
stop = threading.Event()
threading.Timer({seconds}, stop.set).start()
started = time.perf_counter()
actor.run(stop)
print(actor.loop.steps / (time.perf_counter() - started), actor.loop.steps / max(1, actor.loop.finished))
"""


def one_round(tree: str, weights: str | None, seconds: float) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", CHILD.format(tree=tree, weights=weights, seconds=seconds)],
                         cwd=tree, capture_output=True, text=True, timeout=120 + seconds)
    if out.returncode != 0:
        raise SystemExit(f"error: the actor in {tree} failed:\n{out.stderr[-2000:]}")
    rate, length = map(float, out.stdout.split()[-2:])
    return rate, length


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=None, help="a best.pt of a 2-block run")
    parser.add_argument("--baseline", default=None, help="commit to compare against")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=6.0)
    args = parser.parse_args(argv)
    weights = os.path.abspath(args.weights) if args.weights else None
    if weights and not os.path.exists(weights):
        parser.error(f"--weights {args.weights}: no such file")
    with contextlib.ExitStack() as stack:
        trees = {"this tree": ROOT}
        if args.baseline:
            trees = {args.baseline: stack.enter_context(checked_out(args.baseline)), **trees}
        print(machine())
        rates = {name: [] for name in trees}
        for _ in range(args.rounds):
            for name, tree in trees.items():
                rate, length = one_round(tree, weights, args.seconds)
                rates[name].append(rate)
                print(f"  {name}: {rate:,.0f} steps/s (mean episode length {length:.1f})", flush=True)
    for name, values in rates.items():
        print(f"| {name} | {' / '.join(f'{v:,.0f}' for v in values)} | median {statistics.median(values):,.0f} steps/s |")


if __name__ == "__main__":
    main()
