"""Replay ingest (transitions/s) against raw Zenoh pub/sub of the same payloads.

    python -m bench.replay_ingest [--chunks 3000] [--repeats 3] [--senders 1] [--actor-rate 1900]

Both sides run the same publisher (this process, BLOCK + RELIABLE, as actors do) sending the
same encoded chunks of real 2-block episodes to a second process: either a raw subscriber
that only takes the bytes, or the real replay server (decode, validate, insert into the
ring, rate limiter wide open). Rounds alternate to share the machine's noise. Goal: replay
>= 80% of raw.

``--senders N``: a load generator of N simulated actors: the chunks are N actors' own streams
(each from its own episodes, under its own ``transitions/<id>`` key, interleaved chunk by
chunk), so replay keeps N senders' open episodes as it would for N actors. The last line
divides replay's ingest by ``--actor-rate`` (transitions a second one actor makes: at the
defaults, one per environment step) into how many such actors one replay server can take.
"""
from __future__ import annotations

import argparse
import os
import statistics
import shutil
import subprocess
import sys
import tempfile
import time

import msgpack

from bench.common import free_port, machine, realistic_chunks
from common.bus import Bus, open_bus

RAW_SUBSCRIBER = r"""
import sys, time, zenoh
sys.path.insert(0, {root!r})
from common.bus import make_config
session = zenoh.open(make_config("router", listen=[{endpoint!r}])[0])
sub = session.declare_subscriber({key!r}, zenoh.handlers.FifoChannel(512))
print("ready", flush=True)
count, first = 0, None
while count < {n}:
    sample = sub.recv()
    sample.payload.to_bytes()
    if first is None:
        first = time.perf_counter()
    count += 1
print("elapsed", time.perf_counter() - first, flush=True)
session.close()
"""


def publish(bus: Bus, chunks: list[tuple[str, bytes]]) -> None:
    for source, payload in chunks:
        bus.put(bus.keys.transitions_of(source), payload)


def raw_round(chunks: list[bytes], transitions: int) -> float:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    code = RAW_SUBSCRIBER.format(root=os.getcwd(), endpoint=endpoint, key="tgs/bench/transitions/*", n=len(chunks))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    bus = open_bus("bench", connect=[endpoint], timeout=60)
    time.sleep(1.0)
    publish(bus, chunks)
    elapsed = float(proc.stdout.readline().split()[1])
    proc.wait(timeout=30)
    bus.close()
    return transitions / elapsed


def replay_round(chunks: list[bytes], transitions: int) -> float:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tempfile.mkdtemp(prefix="tgs-bench-")  # fresh: a snapshot of the last round must not be restored
    proc = subprocess.Popen(
        [sys.executable, "-m", "launcher.together", "replay", "--listen", endpoint, "--run", "bench", "--run-dir", run_dir,
         "--replay-capacity", str(transitions + 10), "--min-replay", "10", "--rate-error-buffer", "1e12",
         "--replay-snapshot-every", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus = open_bus("bench", connect=[endpoint], timeout=60)
    flow = bus.subscribe(bus.keys.flow, "flow")  # the replay's insert count, every few ms
    deadline = time.monotonic() + 60
    while "replay/0" not in bus.alive(timeout=0.5):
        assert time.monotonic() < deadline, "replay server did not start"
    time.sleep(1.0)
    start = time.perf_counter()
    publish(bus, chunks)
    inserts = 0
    while inserts < transitions:
        for _, m in flow.poll():
            inserts = m["inserts"]
        time.sleep(0.0005)
        assert time.perf_counter() - start < 120, f"replay ingested only {inserts}/{transitions}"
    elapsed = time.perf_counter() - start
    proc.send_signal(2)
    proc.wait(timeout=30)
    bus.close()
    shutil.rmtree(run_dir, ignore_errors=True)
    return transitions / elapsed


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunks", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--senders", type=int, default=1, help="simulated actors, each its own stream and key")
    parser.add_argument("--actor-rate", type=float, default=None,
                        help="transitions/s one actor makes, to say how many one replay server takes")
    args = parser.parse_args(argv)
    if args.senders < 1 or args.chunks < args.senders:
        parser.error(f"--senders must be 1 to --chunks ({args.chunks}), got {args.senders}")
    names = [f"bench-{i}" for i in range(args.senders)] if args.senders > 1 else ["bench"]
    streams = [[(name, c) for c in realistic_chunks(args.chunks // args.senders, seed=i, source=name)]
               for i, name in enumerate(names)]
    chunks = [chunk for step in zip(*streams) for chunk in step]  # interleaved, each stream in its order
    transitions = sum(len(msgpack.unpackb(c)["actions"]["nd"][2]) for _, c in chunks)
    size = sum(len(c) for _, c in chunks) / len(chunks)
    print(machine())
    print(f"{len(chunks)} chunks from {args.senders} sender(s), {transitions} transitions, {size / 1024:.1f} KiB a chunk")
    raw, replay = [], []
    for _ in range(args.repeats):
        raw.append(raw_round(chunks, transitions))
        replay.append(replay_round(chunks, transitions))
        print(f"  round: raw {raw[-1]:,.0f} transitions/s, replay {replay[-1]:,.0f} transitions/s", flush=True)
    r, p = statistics.median(raw), statistics.median(replay)
    print(f"| raw Zenoh pub/sub | {r:,.0f} transitions/s |\n| replay server ingest | {p:,.0f} transitions/s |\n"
          f"| ratio (median of {args.repeats}) | {p / r:.0%} (goal >= 80%) |")
    if args.actor_rate:
        print(f"one replay server takes ~{p / args.actor_rate:,.0f} actors at {args.actor_rate:,.0f} transitions/s each "
              "(its ingest alone: the learner's sampling and the hub share its machine in a run)")


if __name__ == "__main__":
    main()
