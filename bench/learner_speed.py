"""Learner updates/s against a bare torch loop of the same network and batch, and the
latency of a weight broadcast from the learner's publish to an actor's load.

    python -m bench.learner_speed [--seconds 8] [--repeats 3] [--batch-size N] [--batches-per-request 1,2,4]

bare     the learner's own update (QLearner.update: GDQN MLP of make run's size, goal as
         a second input, Huber TD loss, fused Adam) on one batch already in memory (make run's batch size
         unless --batch-size), at the resolution replay serves (16x16, pooled by the actors).
service  the real LearnerService pulling batches from a real replay server process (filled
         with real 2-block transitions, rate limiter wide open; double-DQN targets like the
         bare loop and make run), publishing weights every 50
         updates, with each --batches-per-request in turn (default: make run's). A third
         process holds a Policy, as an actor does, and reports how long
         each broadcast took from publish to loaded weights.
Goal: service >= 90% of bare.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import torch

from bench.common import free_port, machine, realistic_chunks
from common.bus import open_bus
from common.config import TrainConfig
from common.networks import QNetwork
from learner.gdqn import QLearner
from learner.service import LearnerService

LISTENER = r"""
import sys, time, statistics
sys.path.insert(0, ".")
from common.bus import open_bus
from common.config import TrainConfig
from common.policy import Policy
config = TrainConfig(task="stacking-2", reward="overlap").resolve()
bus = open_bus("bench", connect=[{endpoint!r}], timeout=60)
policy = Policy(config, bus)
bus.declare_alive("listener", "0")
latencies, version, deadline = [], 0, time.monotonic() + {seconds}
while time.monotonic() < deadline:
    if policy.refresh() and policy.version > version:
        version = policy.version
        latencies.append(policy.load_latency * 1e3)
    time.sleep(0.0002)  # about one actor step
print("latencies", " ".join(f"{{x:.3f}}" for x in latencies), flush=True)
bus.close()
"""


def bench_config(batch_size: int | None = None, per_request: int | None = None) -> TrainConfig:
    # make run's update (double DQN, 3-step returns, its batch size), on both sides
    extra = {} if per_request is None else {"batches_per_request": per_request}
    return TrainConfig(task="stacking-2", reward="overlap", min_replay=100, publish_every=50, double_dqn=True,
                       checkpoint_every=10**9, samples_per_insert=1e9, rate_error_buffer=1e12,
                       batch_size=batch_size, **extra).resolve()


def bare_updates_per_second(seconds: float, config: TrainConfig) -> float:
    """The service's own update (QLearner.update) on one batch already in memory."""
    torch.manual_seed(0)
    learner = QLearner(QNetwork((64, 64), 3, True, hidden=config.hidden, pool=4), config, torch.device("cpu"))
    rng = np.random.default_rng(0)
    n = config.batch_size
    obs = rng.integers(0, 2, (n, 16, 16), dtype=np.uint8) * 255  # what replay serves: pooled frames
    batch = {"obs": obs, "next_obs": np.roll(obs, 1, axis=2), "goals": obs[:4], "goal_index": rng.integers(0, 4, n),
             "actions": rng.integers(0, 3, n).astype(np.uint8), "rewards": rng.random(n, np.float32),
             "discounts": np.full(n, 0.97, np.float32), "ids": np.arange(n), "weights": np.ones(n, np.float32)}
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        learner.update(batch)
        n += 1
    return n / (time.perf_counter() - start)


def service_updates_per_second(endpoint: str, seconds: float, config: TrainConfig) -> tuple[float, list[float]]:
    bus = open_bus("bench", connect=[endpoint], timeout=60)
    listener = subprocess.Popen([sys.executable, "-c", LISTENER.format(endpoint=endpoint, seconds=seconds + 4)],
                                stdout=subprocess.PIPE, text=True)
    while "listener/0" not in bus.alive(timeout=0.5):
        time.sleep(0.2)
    # A fresh run directory per round: resuming the previous round's checkpoint is not what is measured.
    service = LearnerService(config, bus, tempfile.mkdtemp(prefix="tgs-bench-learner-"), torch.device("cpu"))
    stop = threading.Event()
    marks = {}
    mark = lambda: (service.learner.updates, time.perf_counter(), service.wait_seconds)  # noqa: E731
    threading.Timer(1.0, lambda: marks.update(start=mark())).start()
    threading.Timer(1.0 + seconds, lambda: (marks.update(end=mark()), stop.set())).start()
    service.run(stop)
    (u0, t0, w0), (u1, t1, w1) = marks["start"], marks["end"]
    print(f"  {config.batches_per_request} per request: waited {w1 - w0:.2f} s of {t1 - t0:.1f} s for batches", flush=True)
    out = listener.communicate(timeout=60)[0]
    latencies = [float(x) for x in out.split()[1:]]
    bus.close()
    return (u1 - u0) / (t1 - t0), latencies


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=None, help="default: make run's")
    parser.add_argument("--batches-per-request", default=None, help="comma-separated values to compare (default: make run's)")
    args = parser.parse_args(argv)
    config = bench_config(args.batch_size)
    per_request = ([int(d) for d in args.batches_per_request.split(",")] if args.batches_per_request
              else [config.batches_per_request])
    torch.set_num_threads(1)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    replay = subprocess.Popen(
        [sys.executable, "-m", "launcher.together", "replay", "--listen", endpoint, "--run", "bench", "--run-dir", tempfile.mkdtemp(prefix="tgs-bench-"),
         "--replay-snapshot-every", "0", "--task", "stacking-2", "--replay-capacity", "50000", "--min-replay", "100", "--samples-per-insert", "1e9",
         "--rate-error-buffer", "1e12"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus = open_bus("bench", connect=[endpoint], timeout=60)
    try:
        while "replay/0" not in bus.alive(timeout=0.5):
            time.sleep(0.2)
        for payload in realistic_chunks(800):
            bus.put(bus.keys.transitions_of("bench"), payload)  # the chunks' source (bench.common)
        print(machine())
        print(f"batch {config.batch_size}")
        bare, latencies = [], []
        service: dict[int, list[float]] = {k: [] for k in per_request}
        for _ in range(args.repeats):
            bare.append(bare_updates_per_second(args.seconds, config))
            line = f"  round: bare {bare[-1]:,.0f} updates/s"
            for k in per_request:
                rate, lat = service_updates_per_second(endpoint, args.seconds, bench_config(args.batch_size, k))
                service[k].append(rate)
                latencies += lat
                line += f", service ({k} per request) {rate:,.0f} updates/s, {len(lat)} broadcasts"
            print(line, flush=True)
        b = statistics.median(bare)
        print(f"| bare torch loop | {b:,.0f} updates/s |")
        for k, rates in service.items():
            s = statistics.median(rates)
            print(f"| learner service, {k} per request | {s:,.0f} updates/s | {s / b:.0%} of bare (goal >= 90%) |")
        if latencies:
            latencies.sort()
            print(f"| weight broadcast, publish -> loaded | median {statistics.median(latencies):.2f} ms, "
                  f"p95 {latencies[int(0.95 * (len(latencies) - 1))]:.2f} ms over {len(latencies)} broadcasts |")
    finally:
        bus.close()
        replay.send_signal(2)
        replay.wait(timeout=30)


if __name__ == "__main__":
    main()
