"""What a replay snapshot costs: size, seconds to write (the replay server's loop stands still
meanwhile) and to restore, for a full buffer of the default `make run`.

    python -m bench.replay_snapshot [--capacity 80000] [--repeats 3]

The buffer is filled with real 2-block episodes (random policy, frames pooled as the actors
send them) until it holds ``capacity`` transitions, then written with ``ReplayServer``'s own
snapshot code into a temporary directory.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from bench.common import machine, realistic_chunks
from common import wire
from common.bus import Bus
from common.config import TrainConfig
from replay.server import ReplayServer


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capacity", type=int, default=80_000, help="transitions (default: make run's replay capacity)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    config = TrainConfig(task="stacking-2", replay_capacity=args.capacity, min_replay=100).resolve()
    chunks = [wire.decode(c) for c in realistic_chunks(args.capacity // 20)]
    bus = Bus("bench-snapshot")  # no endpoints: only the server's buffer and snapshot code are used
    try:
        with tempfile.TemporaryDirectory(prefix="tgs-bench-") as run_dir:
            server = ReplayServer(config, bus, run_dir=run_dir)
            while len(server.buffer) < args.capacity:
                for chunk in chunks:  # a chunk 0 starts its episode afresh, so repeating them is valid
                    server.insert(chunk)
            writes, reads = [], []
            for _ in range(args.repeats):
                started = time.perf_counter()
                server.save_snapshot()
                writes.append(time.perf_counter() - started)
                started = time.perf_counter()
                ReplayServer(config, bus, run_dir=run_dir)
                reads.append(time.perf_counter() - started)
            size = server.snapshot_info["bytes"]
    finally:
        bus.close()
    print(machine())
    print(f"| replay capacity | {args.capacity:,} transitions ({len(server.buffer):,} stored, "
          f"{server.buffer.frames.shape[1]}x{server.buffer.frames.shape[2]} frames) |")
    print(f"| snapshot size | {size / 2**20:.1f} MiB |")
    print(f"| write (fsync included), median of {args.repeats} | {statistics.median(writes) * 1e3:.0f} ms |")
    print(f"| restore (a new server reading it), median of {args.repeats} | {statistics.median(reads) * 1e3:.0f} ms |")
    every = config.replay_snapshot_every
    print(f"| share of the replay loop spent writing, at one snapshot every {every:.0f} s | "
          f"{statistics.median(writes) / every:.2%} |")


if __name__ == "__main__":
    main()
