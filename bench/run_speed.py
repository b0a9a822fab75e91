"""Whole-run throughput of `make run`, this tree against another commit (or against itself
with extra flags), side by side.

    python -m bench.run_speed --baseline d10ff4e [--rounds 2] [--total-steps 80000] [launcher flags]
    python -m bench.run_speed --with-flags=--secure [...]      # the cost of the secure profile

Checks the baseline commit out into a temporary git worktree and, round after round,
alternates a launcher run of each tree with the same flags (same venv, fresh run directory
and port each time). A run's rate is its environment steps (summary.json) over the launcher's
whole wall clock, start-up and shutdown included, as a user would time it. Prints each run and
the median per tree; the ratio of medians is the figure to quote. Round k runs seed k in both
trees (unless ``--seed`` is given), so the test SR by epoch beside each rate compares learning
per step across seeds, pair by pair, and so does the final agent's strict SR on its final
test (the mean over the rounds' seeds is printed per tree).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from bench.common import ROOT, checked_out, free_port, machine



def final_sr(run_dir: str) -> float | None:
    """The final agent's strict SR on its final test (``final_test.json``; the first target
    set's, 200 episodes at the defaults), or None without one."""
    try:
        tests = json.load(open(os.path.join(run_dir, "final_test.json")))["agents"]["final"]["tests"]
    except (OSError, KeyError, ValueError):
        return None
    return next(iter(tests.values()))["SR"] if tests else None


def one_run(tree: str, flags: list[str]) -> tuple[float, int, float, str, float | None]:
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
    evaluations = [json.loads(line) for line in open(os.path.join(run_dir, "run", "evaluations.jsonl"))]
    sr = ", ".join(f"{e['SR']:.2f}" for e in evaluations)  # learning per step, beside the rate
    final = final_sr(os.path.join(run_dir, "run"))
    shutil.rmtree(run_dir, ignore_errors=True)
    return steps / wall, steps, wall, sr, final


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default=None, help="commit to compare against")
    parser.add_argument("--with-flags", default=None,
                        help="instead of a commit: this tree with these extra launcher flags against it without them")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--total-steps", type=int, default=80_000)
    args, flags = parser.parse_known_args(argv)
    if (args.baseline is None) == (args.with_flags is None):
        parser.error("give one of --baseline COMMIT or --with-flags FLAGS")
    flags = ["--total-steps", str(args.total_steps), *flags]
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    with contextlib.ExitStack() as stack:
        if args.baseline:
            variants = [(args.baseline, stack.enter_context(checked_out(args.baseline)), flags), (head, ROOT, flags)]
        else:
            variants = [(f"{head}", ROOT, flags), (f"{head} {args.with_flags}", ROOT, flags + args.with_flags.split())]
        print(machine())
        print(f"launcher flags: {' '.join(flags)}; " + " against ".join(name for name, _, _ in variants)
              + " (+ uncommitted changes, if any)")
        rates: dict[str, list[float]] = {name: [] for name, _, _ in variants}
        finals: dict[str, list[float]] = {name: [] for name, _, _ in variants}
        for k in range(args.rounds):
            seeded = [] if "--seed" in flags else ["--seed", str(k)]
            for name, tree, variant_flags in variants:
                rate, steps, wall, sr, final = one_run(tree, variant_flags + seeded)
                rates[name].append(rate)
                if final is not None:
                    finals[name].append(final)
                print(f"  round {k + 1}{f' (seed {k})' if seeded else ''}, {name}: {steps:,} steps in {wall:.0f} s = {rate:,.0f} steps/s; "
                      f"test SR by epoch {sr}; final agent's strict SR {'-' if final is None else f'{final:.3f}'}", flush=True)
    (first, _, _), (second, _, _) = variants
    base, this = statistics.median(rates[first]), statistics.median(rates[second])
    print(f"| {first} (baseline) | {base:,.0f} steps/s |\n| {second} | {this:,.0f} steps/s |\n"
          f"| ratio (median of {args.rounds} interleaved rounds) | {this / base:.2f} |")
    for name, values in finals.items():
        if values:
            print(f"final agent's strict SR, {name}: mean {statistics.mean(values):.3f} over {len(values)} seeds "
                  f"({', '.join(f'{v:.3f}' for v in values)})")


if __name__ == "__main__":
    main()
