"""What prioritized replay costs the replay server: insert, sample and priority update, side by side.

    python -m bench.prioritized_cost [--capacity 200000] [--batch 32 128] [--rounds 3]

A buffer of ``--capacity`` transitions is filled with real 2-block chunks (episodes' first
chunks, up to 32 transitions, frames pooled as the actors send them), then timed, uniform and prioritized in turn, each
round: inserting a chunk, sampling a batch, and (prioritized only) applying one priorities
message of four batches, as the learner sends them. Rates are per second, the median of
``--rounds`` interleaved rounds.
"""
from __future__ import annotations

import argparse
import statistics

import numpy as np

from bench.common import calls_per_second, machine, realistic_chunks
from common import wire
from replay.buffer import ReplayBuffer


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capacity", type=int, default=200_000)
    parser.add_argument("--batch", type=int, nargs="+", default=[32, 128])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args(argv)
    # first chunks only: each goes in as a one-chunk episode of its own
    chunks = [c for c in map(wire.decode, realistic_chunks(600)) if c["chunk"] == 0]
    for i, chunk in enumerate(chunks):  # made-up priorities with a spread, as TD errors have
        chunk["priorities"] = np.random.default_rng(i).exponential(0.3, len(chunk["actions"])).astype(np.float32)
    buffers = {}
    for prioritized in (False, True):
        buffer = ReplayBuffer(args.capacity, prioritized=prioritized)
        episode = 0
        while len(buffer) < args.capacity:  # every chunk as its own one-chunk episode
            for chunk in chunks:
                buffer.insert_chunk(dict(chunk, source="bench", episode=episode, last=True))
                episode += 1
        buffers[prioritized] = (buffer, episode)
    rng = np.random.default_rng(0)
    results: dict[tuple, list[float]] = {}
    for _ in range(args.rounds):
        for prioritized, (buffer, first) in buffers.items():
            name = "prioritized" if prioritized else "uniform"

            def insert(i, buffer=buffer, first=first):
                chunk = chunks[i % len(chunks)]
                buffer.insert_chunk(dict(chunk, source="bench", episode=first + i, last=True))

            results.setdefault((name, "insert a chunk (<= 32)"), []).append(calls_per_second(insert, args.calls, warmup=50))
            buffers[prioritized] = (buffer, first + args.calls + 50)
            for batch in args.batch:
                results.setdefault((name, f"sample {batch}"), []).append(
                    calls_per_second(lambda _: buffer.sample(batch, rng), args.calls, warmup=50))
                if prioritized:
                    ids = buffer.tail + rng.integers(0, len(buffer), 4 * batch)
                    values = rng.exponential(0.3, 4 * batch).astype(np.float32)
                    results.setdefault((name, f"update 4 x {batch} priorities"), []).append(
                        calls_per_second(lambda _: buffer.update_priorities(ids, values), args.calls, warmup=50))
    print(machine())
    print(f"capacity {args.capacity}, median of {args.rounds} rounds")
    print("| operation | uniform (per s) | prioritized (per s) | prioritized / uniform |")
    print("|---|---|---|---|")
    operations = dict.fromkeys(op for _, op in results)
    for op in operations:
        uniform = results.get(("uniform", op))
        prioritized = statistics.median(results[("prioritized", op)])
        if uniform:
            u = statistics.median(uniform)
            print(f"| {op} | {u:,.0f} | {prioritized:,.0f} | {prioritized / u:.2f}x |")
        else:
            print(f"| {op} | – | {prioritized:,.0f} | – |")


if __name__ == "__main__":
    main()
