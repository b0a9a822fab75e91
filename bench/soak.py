"""Soak: a long `make run`, every process's memory (RSS) sampled each minute.

    python -m bench.soak [--minutes 22] [--every 60] [launcher flags, e.g. --total-steps 1500000]

Starts the launcher with its defaults (episode logs on) and the flags given, samples the RSS
of the launcher and of each of its children every ``--every`` seconds, then stops the run
with Ctrl-C (SIGINT) and prints one row per sample: minutes, environment steps, replay size,
and each process's RSS in MiB. Flat rows once replay is full mean bounded memory.
"""
from __future__ import annotations

import argparse
import os
import signal
import tempfile
import time

import psutil

from bench.common import free_port, machine
from bench.recovery import find_child, start_launcher
from common.bus import open_bus

NAMES = ("launcher", "hub", "replay", "learner", "evaluator", "recorder", "actor-0", "actor-1")


def rss_mib(process: psutil.Process | None) -> str:
    try:
        return f"{process.memory_info().rss / 2**20:.0f}" if process is not None else "–"
    except psutil.Error:
        return "–"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=22.0)
    parser.add_argument("--every", type=float, default=60.0, help="seconds between samples")
    args, flags = parser.parse_known_args(argv)
    flags = flags or ["--total-steps", "1500000"]
    run_dir = tempfile.mkdtemp(prefix="tgs-soak-")
    port = free_port()
    launcher = start_launcher(run_dir, port, flags, os.path.join(run_dir, "launcher.out"))
    print(machine())
    print(f"run directory {run_dir}; launcher flags: {' '.join(flags)}")
    bus = open_bus(os.path.basename(run_dir), connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    stats = bus.subscribe(bus.keys.stats + "/replay/0", "stats", latest_only=True)
    replay: dict = {}
    print("| min | env steps | replay size | " + " | ".join(f"{n} MiB" for n in NAMES) + " |")
    print("|---|---|---|" + "---|" * len(NAMES))
    started = time.monotonic()
    try:
        for k in range(int(args.minutes * 60 / args.every) + 1):
            while time.monotonic() < started + k * args.every:
                replay = stats.latest() or {"fields": replay.get("fields", {})}
                assert launcher.poll() is None, f"the run ended early (code {launcher.returncode}); see {run_dir}"
                time.sleep(0.5)
            fields = replay.get("fields", {})
            me = psutil.Process(launcher.pid)
            processes = [me] + [find_child(launcher.pid, name) for name in NAMES[1:]]
            print(f"| {(time.monotonic() - started) / 60:.0f} | {fields.get('env_steps', 0):,} | {fields.get('size', 0):,} | "
                  + " | ".join(rss_mib(p) for p in processes) + " |", flush=True)
    finally:
        bus.close()
        launcher.send_signal(signal.SIGINT)
        launcher.wait(timeout=180)
    print(f"stopped with Ctrl-C: launcher exit code {launcher.returncode} (130 = interrupted, as asked)")


if __name__ == "__main__":
    main()
