"""Whole-run throughput with the actors behind a second router, against all on one router,
side by side on one machine.

    python -m bench.second_router [--rounds 2] [--total-steps 200000] [--actors 2] [launcher flags]

Round after round, alternating:

- *one router*: one launcher with every role (`make run`): the actors' sessions go to its hub;
- *second router*: a home launcher with replay, learner, evaluator and recorder (its hub is the
  run's main router), and a second launcher with the actors and a hub of its own linked to the
  first (`--router-link`, as a host of actors does): every transition, episode and weights
  broadcast crosses two routers and the link between them.

Both on loopback, so the figure is the cost of the extra router hop and of the second hub's
process, not of a network. A run's rate is the home's environment steps (summary.json) over
the home launcher's whole wall clock, start-up and the final test included. Prints each run and
the median of each way; the ratio of medians is the figure to quote (docs/BENCHMARKS.md).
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

from bench.common import ROOT, free_port, machine
from tests.helpers import stop


def launcher(run_dir: str, argv: list[str], log: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=os.path.dirname(run_dir))
    with open(log, "wb") as out:
        return subprocess.Popen([sys.executable, "-m", "launcher", "--run-dir", run_dir, *argv], cwd=ROOT, env=env,
                                stdout=out, stderr=subprocess.STDOUT)


def one_run(way: str, actors: int, flags: list[str]) -> tuple[float, int, float]:
    work = tempfile.mkdtemp(prefix="tgs-router-")
    port = free_port()
    home_dir = os.path.join(work, "home")
    common = ["--run", "bench", "--actors", str(actors)]
    started = time.monotonic()
    joined = None
    if way == "one router":
        home = launcher(home_dir, ["--listen", f"tcp/127.0.0.1:{port}", *common, *flags], os.path.join(work, "home.log"))
    else:
        home = launcher(home_dir, ["--listen", f"tcp/127.0.0.1:{port}", "--roles", "replay,learner,evaluator,recorder",
                                   *common, *flags], os.path.join(work, "home.log"))
        joined = launcher(os.path.join(work, "actors"), ["--router-link", f"tcp/127.0.0.1:{port}", "--roles", "actor",
                                                         *common], os.path.join(work, "actors.log"))
    try:
        code = home.wait(timeout=3600)
        wall = time.monotonic() - started
        if joined is not None:
            joined_code = joined.wait(timeout=120)
            if joined_code != 0:
                raise SystemExit(f"error: the actors' launcher exited {joined_code}; see {work}/actors.log")
    finally:
        for proc in (joined, home):
            if proc is not None:
                stop(proc, timeout=30)
    if code != 0:
        raise SystemExit(f"error: the {way} run failed (code {code}); see {work}/home.log")
    steps = json.load(open(os.path.join(home_dir, "summary.json")))["env_steps"]
    shutil.rmtree(work, ignore_errors=True)
    return steps / wall, steps, wall


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--total-steps", type=int, default=200_000)
    parser.add_argument("--actors", type=int, default=2)
    args, flags = parser.parse_known_args(argv)
    if args.rounds < 1 or args.total_steps < 1 or args.actors < 1:
        parser.error(f"--rounds ({args.rounds}), --total-steps ({args.total_steps}) and --actors ({args.actors}) "
                     "must be positive")
    flags = ["--total-steps", str(args.total_steps), *flags]
    print(machine())
    print(f"launcher flags: {' '.join(flags)}; {args.actors} actors")
    rates: dict[str, list[float]] = {"one router": [], "second router": []}
    for k in range(args.rounds):
        for way in rates:
            rate, steps, wall = one_run(way, args.actors, [*flags, "--seed", str(k)])
            rates[way].append(rate)
            print(f"round {k + 1}, {way}: {steps:,} steps in {wall:.1f} s = {rate:,.0f} steps/s", flush=True)
    one, two = (statistics.median(rates[w]) for w in rates)
    print(f"\n| way | steps/s (median of {args.rounds}) |\n|---|---|\n| one router | {one:,.0f} |\n"
          f"| actors behind a second router | {two:,.0f} |\n\nratio (second / one): {two / one:.2f}")


if __name__ == "__main__":
    main()
