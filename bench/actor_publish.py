"""Actor steps/s with publishing against the same loop without it.

    python -m bench.actor_publish [--seconds 6] [--repeats 3]

Four variants of the real ``ActorService`` loop, rounds interleaved:
  local       the bus replaced by a stand-in that accepts everything and sends nothing;
  publish     a real Zenoh session, transitions to a real replay server (its rate limiter
              wide open, so the actor is never throttled);
  publish+log as publish, plus each finished episode to a real recorder process;
  publish+log+spool  as publish+log, plus each episode log appended to the actor's spool on
              disk (common/episode_spool.py), as a launcher's actors do.
Goal: publishing costs at most 10%; logging at most 10% more.
"""
from __future__ import annotations

import argparse
import collections
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import torch

from actors.service import ActorService
from bench.common import free_port, machine
from common.bus import Keys, open_bus
from common.config import TrainConfig


class _Inbox:
    def __init__(self, message=None):
        self.message = message

    def latest(self):
        return self.message

    def poll(self, limit=1 << 30):
        return iter(())


class LocalBus:
    """Accepts everything, sends nothing: the actor loop without the network."""

    def __init__(self):
        self.keys = Keys("bench")
        self.dropped = collections.Counter()

    def subscribe(self, key, kind, latest_only=False, capacity=256):
        return _Inbox({"inserts": 0, "env_steps": 0, "credit": 10**12, "actors": 1} if kind == "flow" else None)

    def send(self, key, kind, **fields):
        pass

    def put_cached(self, key, payload, cache):
        pass

    def drop(self, reason, detail=""):
        self.dropped[reason] += 1

    def ask(self, *args, **kwargs):
        return None


def steps_per_second(config, bus, log_episodes: bool, seconds: float, spool_dir: str | None = None) -> float:
    actor = ActorService(config, bus, 0, "actor-0", log_episodes=log_episodes, spool_dir=spool_dir)
    stop = threading.Event()
    threading.Timer(seconds + 1.0, stop.set).start()
    start_steps, started = None, None  # the first second warms up; count the rest

    def mark():
        nonlocal start_steps, started
        start_steps, started = actor.loop.steps, time.perf_counter()

    threading.Timer(1.0, mark).start()
    actor.run(stop)
    return (actor.loop.steps - start_steps) / (time.perf_counter() - started)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--task", default="stacking-2")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    config = TrainConfig(task=args.task, reward="overlap", total_steps=10**9, min_replay=200000, replay_capacity=200000, rate_error_buffer=1e12).resolve()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tempfile.mkdtemp(prefix="tgs-bench-")  # fresh: no snapshot or episode files of an earlier run
    flags = ["--run", "bench", "--run-dir", run_dir, "--task", args.task, "--reward", "overlap", "--replay-snapshot-every", "0",
             "--replay-capacity", "200000", "--min-replay", "200000", "--rate-error-buffer", "1e12"]
    replay = subprocess.Popen([sys.executable, "-m", "launcher.together", "replay", "--listen", endpoint, *flags],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = subprocess.Popen([sys.executable, "-m", "recorder", "--connect", endpoint, *flags],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus = open_bus("bench", connect=[endpoint], timeout=60)
    try:
        deadline = time.monotonic() + 60
        while not {"replay/0", "recorder/0"} <= set(bus.alive(timeout=0.5)):
            assert time.monotonic() < deadline, "replay/recorder did not start"
        print(machine())
        results = collections.defaultdict(list)
        for _ in range(args.repeats):
            results["local"].append(steps_per_second(config, LocalBus(), False, args.seconds))
            results["publish"].append(steps_per_second(config, bus, False, args.seconds))
            results["publish+log"].append(steps_per_second(config, bus, True, args.seconds))
            spool = tempfile.mkdtemp(prefix="tgs-spool-")  # fresh each round: no predecessors to answer for
            results["publish+log+spool"].append(steps_per_second(config, bus, True, args.seconds, spool))
            shutil.rmtree(spool, ignore_errors=True)
            print("  round: " + ", ".join(f"{k} {v[-1]:,.0f}" for k, v in results.items()), flush=True)
        base = statistics.median(results["local"])
        for name, values in results.items():
            m = statistics.median(values)
            print(f"| {name} | {m:,.0f} steps/s | {m / base:.0%} of local |")
    finally:
        bus.close()
        for proc in (recorder, replay):
            proc.send_signal(2)
            proc.wait(timeout=30)
        shutil.rmtree(run_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
