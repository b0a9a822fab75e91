"""Whole-run throughput of `make run`, this tree against another commit, side by side.

    python -m bench.run_speed --baseline d10ff4e [--rounds 2] [--total-steps 80000] [launcher flags]

Checks the baseline commit out into a temporary git worktree and, round after round,
alternates a launcher run of each tree with the same flags (same venv, fresh run directory
and port each time). A run's rate is its environment steps (summary.json) over the launcher's
whole wall clock, start-up and shutdown included, as a user would time it. Prints each run and
the median per tree; the ratio of medians is the figure to quote.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from bench.common import free_port, machine

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def one_run(tree: str, flags: list[str]) -> tuple[float, int, float]:
    run_dir = tempfile.mkdtemp(prefix="tgs-speed-")
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=run_dir)
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{free_port()}",
                             "--run-dir", os.path.join(run_dir, "run"), *flags],
                            cwd=tree, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.monotonic() - started
    if result.returncode != 0:
        raise SystemExit(f"error: the run in {tree} failed (code {result.returncode}):\n{result.stderr[-2000:]}")
    steps = json.load(open(os.path.join(run_dir, "run", "summary.json")))["env_steps"]
    shutil.rmtree(run_dir, ignore_errors=True)
    return steps / wall, steps, wall


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", required=True, help="commit to compare against")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--total-steps", type=int, default=80_000)
    args, flags = parser.parse_known_args(argv)
    flags = ["--total-steps", str(args.total_steps), *flags]
    worktree = tempfile.mkdtemp(prefix="tgs-baseline-")
    subprocess.run(["git", "worktree", "add", "--detach", worktree, args.baseline], cwd=ROOT, check=True,
                   capture_output=True)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    print(machine())
    print(f"launcher flags: {' '.join(flags)}; baseline {args.baseline}, this tree {head} (+ uncommitted changes, if any)")
    rates: dict[str, list[float]] = {args.baseline: [], head: []}
    try:
        for k in range(args.rounds):
            for name, tree in ((args.baseline, worktree), (head, ROOT)):
                rate, steps, wall = one_run(tree, flags)
                rates[name].append(rate)
                print(f"  round {k + 1}, {name}: {steps:,} steps in {wall:.0f} s = {rate:,.0f} steps/s", flush=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", worktree], cwd=ROOT, capture_output=True)
    base, this = statistics.median(rates[args.baseline]), statistics.median(rates[head])
    print(f"| {args.baseline} (baseline) | {base:,.0f} steps/s |\n| {head} | {this:,.0f} steps/s |\n"
          f"| ratio (median of {args.rounds} interleaved rounds) | {this / base:.2f} |")


if __name__ == "__main__":
    main()
