"""What the launcher's memory is made of, one mechanism at a time (each in a fresh process).

A soak's launcher grows by ~0.3-0.5 MiB a minute. Split by mapping (``/proc/<pid>/smaps``) and
by what the grown pages hold, that growth is two things, neither of them a leak of ours:

- **ring**: a Zenoh ``RingChannel(N)`` allocates its N slots at once (a ``VecDeque`` of
  samples, ~384 bytes each), and the pages of that buffer become resident only as the ring's
  head first walks over them. The launcher's ``stats/**`` inbox holds 8,192: 3 MiB, touched
  at the rate heartbeats arrive (a few a second), so over the first ~20-30 minutes of a run,
  and flat after. Measured here: RSS as samples go through a ring, then as many again.
- **rrd**: an ``.rrd`` file sink keeps an index entry for every chunk it writes (the file's
  footer: the manifest Rerun writes when the file is closed), in the Rerun SDK's own
  allocator. A chunk is written per entity path per batcher flush, so the curves' memory
  grows with flushes, for as long as the file is open. Measured here: RSS per chunk, each
  log call made its own chunk (``flush_num_rows=1``), and the same rows 100 to a chunk.

    python -m bench.launcher_memory [--ring 8192] [--rows 50000]
"""
from __future__ import annotations

import argparse
import datetime
import os
import statistics
import subprocess
import sys
import tempfile
import time

from bench.common import free_port, machine


SEGMENTS = 4  # equal parts of the .rrd case, each measured after the one before
SETTLE_S = 2.0


def rss_kib() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def ring(capacity: int) -> None:
    import zenoh

    port = free_port()
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    subscriber = session.declare_subscriber("bench/ring/**", zenoh.handlers.RingChannel(capacity))
    publisher = session.declare_publisher("bench/ring/x")
    payload = b"x" * 200  # about a heartbeat's size
    time.sleep(0.5)
    before = rss_kib()
    rows = []
    for lap in range(2):
        for i in range(capacity):
            publisher.put(payload)
            while subscriber.try_recv() is not None:  # drained as the launcher drains it
                pass
        rows.append(rss_kib())
    print(f"ring of {capacity:,}: RSS {before:,} KiB before; +{rows[0] - before:,} KiB after {capacity:,} samples "
          f"({(rows[0] - before) * 1024 / capacity:.0f} B a slot); +{rows[1] - rows[0]:,} KiB after {capacity:,} more")
    session.close()


def rrd(rows: int, rows_per_chunk: int) -> None:
    import rerun as rr

    with tempfile.TemporaryDirectory() as tmp:
        # Each entity's batch is flushed as a chunk once it has rows_per_chunk rows (never by time here).
        stream = rr.RecordingStream("bench", recording_id="bench-rrd", batcher_config=rr.ChunkBatcherConfig(
            flush_num_rows=rows_per_chunk, flush_tick=datetime.timedelta(seconds=600)))
        stream.set_sinks(rr.FileSink(os.path.join(tmp, "bench.rrd")))
        paths = [f"curve/{k}" for k in range(10)]

        def log(n: int, start: int) -> None:
            for i in range(start, start + n):
                stream.set_time("env_steps", sequence=i)
                stream.log(paths[i % len(paths)], rr.Scalars(float(i)))
            stream.flush()
            time.sleep(SETTLE_S)  # the sink's write buffers freed and returned before RSS is read

        log(5000, 0)  # warm-up: allocator pools, the sink's buffers
        rss = [rss_kib()]
        for k in range(SEGMENTS):
            log(rows, 5000 + k * rows)
            rss.append(rss_kib())
        size = os.path.getsize(os.path.join(tmp, "bench.rrd"))
        stream.disconnect()
    grown = [b - a for a, b in zip(rss, rss[1:])]
    per_chunk = statistics.median(grown) * 1024 / (rows / rows_per_chunk)
    print(f"rrd file sink, {rows_per_chunk} row(s) a chunk: RSS +{', +'.join(f'{g:,}' for g in grown)} KiB over "
          f"{SEGMENTS} x {rows:,} rows ({rows // rows_per_chunk:,} chunks each); median {per_chunk:,.0f} B kept a chunk, "
          f"{per_chunk / rows_per_chunk:,.0f} B a row (file {size / 1e6:.1f} MB)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ring", type=int, default=8192, help="ring capacity (the launcher's stats inbox: 8192)")
    parser.add_argument("--rows", type=int, default=50000, help="scalars logged to the .rrd in each of its parts")
    parser.add_argument("--rows-per-chunk", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--only", choices=("ring", "rrd"), help=argparse.SUPPRESS)  # one mechanism, in this process
    args = parser.parse_args(argv)
    if args.only == "ring":
        return ring(args.ring)
    if args.only == "rrd":
        return rrd(args.rows, args.rows_per_chunk)
    print(machine())
    # Each in a fresh process, so that no case's pages count for another. The same rows in 100x
    # fewer chunks is the control: what is kept follows the chunks, not the data.
    # Rerun's allocator (mimalloc) gives freed pages back after a delay; without one, RSS follows
    # what Rerun keeps rather than what its allocator has not returned yet (far less noise).
    env = dict(os.environ, MIMALLOC_PURGE_DELAY="0")
    for what, per_chunk in (("ring", 1), ("rrd", 1), ("rrd", 100)):
        subprocess.run([sys.executable, "-m", "bench.launcher_memory", "--only", what, "--ring", str(args.ring),
                        "--rows", str(args.rows), "--rows-per-chunk", str(per_chunk)], check=True, env=env)


if __name__ == "__main__":
    main()
