"""What travels on the bus of a default run, key by key, and what an idle replay server costs.

    python -m bench.bus_traffic [--seconds 10] [--skip 15] [launcher flags, e.g. --total-steps 300000]

1. A hub and a replay server alone (no actor, no learner) for ``--seconds``: the replay
   server's CPU while it has nothing to do (its polling loop's cost).
2. A default run (``python -m launcher``, as ``make run`` starts it, plus the flags given):
   after ``--skip`` seconds a client subscribes to every key of the run for ``--seconds`` and
   counts messages and bytes per key (actor ids folded into ``actor-N``), with the run's
   environment steps over the same window (replay's stats), so rates can be read per step.
   Queries (the learner's sample requests and their batches) are not counted: a subscriber
   does not see them.

Each message wakes threads in its sender, the hub and every receiver (``bench.message_cost``
puts a price on that), so the busiest keys are where fewer, larger messages pay.
"""
from __future__ import annotations

import argparse
import collections
import os
import re
import signal
import subprocess
import sys
import tempfile
import time

import psutil
import zenoh

from bench.common import ROOT, end_process, free_port, machine
from common.bus import make_config, open_bus


def idle_replay_cores(seconds: float) -> float:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tempfile.mkdtemp(prefix="tgs-idle-")
    env = dict(os.environ, PYTHONPATH=ROOT)
    hub = subprocess.Popen([sys.executable, "-m", "launcher.hub", "--listen", endpoint], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    replay = None
    try:
        time.sleep(1.5)
        replay = subprocess.Popen([sys.executable, "-m", "replay", "--connect", endpoint, "--run-dir", run_dir], cwd=ROOT,
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(6)  # started, torch-free but numpy and Zenoh loaded
        process = psutil.Process(replay.pid)
        before = sum(process.cpu_times()[:2])
        time.sleep(seconds)
        return (sum(process.cpu_times()[:2]) - before) / seconds
    finally:
        for child in (replay, hub):
            if child is not None:
                end_process(child)


def traffic(seconds: float, skip: float, flags: list[str]) -> tuple[dict, dict, float]:
    """({key: messages/s}, {key: mean bytes}, environment steps/s) over the window."""
    port = free_port()
    run_dir = tempfile.mkdtemp(prefix="tgs-traffic-")
    launcher = subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{port}",
                                 "--run-dir", os.path.join(run_dir, "run"), *flags], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, HOME=run_dir))
    counts, sizes = collections.Counter(), collections.Counter()
    try:
        bus = open_bus("run", connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
        stats = bus.subscribe(bus.keys.stats + "/replay/**", "stats", capacity=256)
        time.sleep(skip)

        def env_steps() -> int:
            steps = None
            for _, message in stats.poll():
                steps = message["fields"]["env_steps"]
            return steps

        config, _ = make_config("client", connect=[f"tcp/127.0.0.1:{port}"])
        session = zenoh.open(config)

        def count(sample) -> None:  # (only counting: no Zenoh call, no blocking, in Zenoh's thread)
            key = re.sub(r"actor-\d+", "actor-N", str(sample.key_expr))
            counts[key] += 1
            sizes[key] += len(sample.payload.to_bytes())

        first = env_steps()
        subscriber = session.declare_subscriber(bus.keys.prefix + "/**", count)
        started = time.monotonic()
        time.sleep(seconds)
        subscriber.undeclare()
        window = time.monotonic() - started
        time.sleep(1.0)  # a stats message of replay's after the window
        last = env_steps()
        session.close()
        bus.close()
        rate = (last - first) / (window + 1.0) if first is not None and last is not None else float("nan")
        return ({k: c / window for k, c in counts.items()}, {k: sizes[k] / c for k, c in counts.items()}, rate)
    finally:
        end_process(launcher, signal.SIGINT, 60)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--skip", type=float, default=15.0, help="seconds of the run before counting starts")
    args, flags = parser.parse_known_args(argv)
    flags = flags or ["--total-steps", "300000"]
    print(machine())
    print(f"idle replay server: {idle_replay_cores(args.seconds):.3f} cores")
    rates, sizes, steps = traffic(args.seconds, args.skip, flags)
    print(f"launcher flags: {' '.join(flags)}; {steps:,.0f} environment steps/s over the window")
    print("| key | messages/s | per 1,000 environment steps | mean size |\n|---|---|---|---|")
    for key, rate in sorted(rates.items(), key=lambda kv: -kv[1]):
        print(f"| {key} | {rate:,.1f} | {1000 * rate / steps:,.1f} | {sizes[key] / 1024:,.1f} KiB |")


if __name__ == "__main__":
    main()
