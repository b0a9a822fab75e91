"""Soak: a long `make run`, every process's memory (RSS) sampled each minute, every liveliness
token watched, every episode log counted.

    python -m bench.soak [--minutes 60] [--every 60] [launcher flags, e.g. --total-steps 1500000]

Starts the launcher with its defaults (episode logs on) and the flags given, samples the RSS
of the launcher and of each of its children every ``--every`` seconds, then stops the run
with Ctrl-C (SIGINT) and prints one row per sample: minutes, environment steps, replay size,
and each process's RSS in MiB. Flat rows once replay is full mean bounded memory.

Throughout, a liveliness subscriber of its own (the answer `make status` gives) notes every
service token that goes missing once all were present, and for how long; at the end it prints
those, the launcher's own record of token losses and restarts (summary.json), and the episodes
missing from the run's episode index (numbers skipped per source, the recorder's
``episodes_lost``). It exits 1 when any of those is not empty.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import time

import psutil

from bench.common import free_port, machine
from bench.recovery import find_child, start_launcher
from common.bus import open_bus

NAMES = ("launcher", "hub", "replay", "learner", "evaluator", "recorder", "actor-0", "actor-1")
TOKENS = {"replay/0", "learner/0", "evaluator/0", "recorder/0", "actor/actor-0", "actor/actor-1"}


class TokenWatch:
    """Every service token that goes missing after all were first present: when, and for how long."""

    def __init__(self, watcher, started: float):
        self.watcher, self.started = watcher, started
        self.all_present = False
        self.missing_since: dict[str, float] = {}
        self.losses: list[dict] = []

    def poll(self) -> None:
        alive, now = self.watcher.poll(), time.monotonic()
        self.all_present |= TOKENS <= alive
        if not self.all_present:
            return
        for name in TOKENS - alive:
            self.missing_since.setdefault(name, now)
        for name in [n for n in self.missing_since if n in alive]:
            since = self.missing_since.pop(name)
            self.losses.append({"token": name, "at_min": round((since - self.started) / 60, 2), "seconds": round(now - since, 1)})

    def ongoing(self) -> list[dict]:
        now = time.monotonic()
        return [{"token": n, "at_min": round((t - self.started) / 60, 2), "seconds": round(now - t, 1), "ongoing": True}
                for n, t in self.missing_since.items()]


def episodes_missing(run_dir: str) -> dict[str, int]:
    """Per source process (a restarted source numbers its episodes from 0 again:
    ``source_start``), how many episode numbers are skipped in the episode index, first to
    last seen."""
    from recorder.episode_files import read_index

    numbers: dict[tuple[str, int | None], set[int]] = {}
    path = os.path.join(run_dir, "episodes", "index.jsonl")
    for entry in read_index(path) if os.path.exists(path) else []:
        numbers.setdefault((entry["source"], entry.get("source_start")), set()).add(entry["episode"])
    return {f"{source} (started {start})": max(seen) - min(seen) + 1 - len(seen)
            for (source, start), seen in numbers.items()}


def rss_mib(process: psutil.Process | None) -> str:
    try:
        return f"{process.memory_info().rss / 2**20:.0f}" if process is not None else "–"
    except psutil.Error:
        return "–"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=60.0)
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
    tokens = TokenWatch(bus.watch_alive(), time.monotonic())
    replay: dict = {}
    print("| min | env steps | replay size | " + " | ".join(f"{n} MiB" for n in NAMES) + " |")
    print("|---|---|---|" + "---|" * len(NAMES))
    started = time.monotonic()
    try:
        for k in range(int(args.minutes * 60 / args.every) + 1):
            while time.monotonic() < started + k * args.every:
                replay = stats.latest() or {"fields": replay.get("fields", {})}
                tokens.poll()
                assert launcher.poll() is None, f"the run ended early (code {launcher.returncode}); see {run_dir}"
                time.sleep(0.5)
            fields = replay.get("fields", {})
            me = psutil.Process(launcher.pid)
            processes = [me] + [find_child(launcher.pid, name) for name in NAMES[1:]]
            print(f"| {(time.monotonic() - started) / 60:.0f} | {fields.get('env_steps', 0):,} | {fields.get('size', 0):,} | "
                  + " | ".join(rss_mib(p) for p in processes) + " |", flush=True)
    finally:
        token_losses = tokens.losses + tokens.ongoing()
        bus.close()
        launcher.send_signal(signal.SIGINT)
        launcher.wait(timeout=180)
    print(f"stopped with Ctrl-C: launcher exit code {launcher.returncode} (130 = interrupted, as asked)")
    with open(os.path.join(run_dir, "summary.json")) as f:
        summary = json.load(f)
    recorder = summary.get("final_stats", {}).get("recorder/0", {})
    missing = {s: n for s, n in episodes_missing(run_dir).items() if n}
    findings = {
        "tokens missing as this soak's liveliness subscriber saw them": token_losses,
        "token losses the launcher recorded": summary.get("token_losses"),
        "restarts": summary.get("restarts"),
        "episode numbers missing from the index, per source": missing,
        "the recorder's episodes_lost": recorder.get("episodes_lost"),
    }
    for what, value in findings.items():
        print(f"{what}: {value if value else 'none'}")
    print(f"messages dropped (per service): {summary.get('dropped') or 'none'}")
    if any(findings.values()) or not tokens.all_present:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
