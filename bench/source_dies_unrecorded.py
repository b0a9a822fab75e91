"""What is lost when an episode's source dies while the recorder is down: measured.

    python -m bench.source_dies_unrecorded [--tries 2] [--gap 1.0] [--total-steps 200000] [launcher flags]

Episode logs put while the recorder is down wait in their source's cache (an advanced
publisher's, ``--episode-log-cache`` episodes) until the restarted recorder fetches them. A
source that dies before that takes its cache with it. This starts a default run per try,
waits for its first test epoch, SIGKILLs the recorder, then ``--gap`` seconds later actor-0
(the supervisor restarts both), lets the run end by itself, and counts, for the killed actor
process (by its ``source_start``), the episodes its last heartbeat said it had finished and
those of it in the run's episode index: the difference is at least what was lost (it may have
finished a few more after its last heartbeat, never fewer). The other actor, alive throughout,
is the control: nothing of it may be missing. docs/RELIABILITY.md quotes the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import time

from bench.common import end_process, free_port, machine
from bench.recovery import find_child, start_launcher, wait_for_first_epoch
from common.bus import open_bus
from recorder.episode_files import read_index


def one_try(total_steps: int, gap: float, flags: list[str]) -> dict:
    run_dir = tempfile.mkdtemp(prefix="tgs-unrecorded-")
    port = free_port()
    launcher = start_launcher(run_dir, port, ["--total-steps", str(total_steps), *flags],
                              os.path.join(run_dir, "launcher.out"))
    bus = open_bus(os.path.basename(run_dir), connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    try:
        stats = bus.subscribe(bus.keys.stats_of("actor", "actor-0"), "stats", latest_only=True)
        wait_for_first_epoch(launcher, run_dir, 400)
        recorder, actor = find_child(launcher.pid, "recorder"), find_child(launcher.pid, "actor-0")
        assert recorder is not None and actor is not None, "no recorder or actor-0 to kill"
        recorder.send_signal(signal.SIGKILL)
        time.sleep(gap)
        last = stats.latest()  # its newest heartbeat, a moment before its death
        actor.send_signal(signal.SIGKILL)
        finished = last["fields"]["episodes"] if last else None
        code = launcher.wait(timeout=3600)
    finally:
        bus.close()
        if launcher.poll() is None:
            end_process(launcher, signal.SIGINT, 60)
    entries = read_index(os.path.join(run_dir, "episodes", "index.jsonl"))
    by_process: dict[tuple[str, int], list[int]] = {}
    for e in entries:
        by_process.setdefault((e["source"], e["source_start"]), []).append(e["episode"])
    starts = sorted(start for source, start in by_process if source == "actor-0")
    killed = sorted(by_process[("actor-0", starts[0])]) if starts else []
    control = [sorted(v) for (source, _), v in by_process.items() if source == "actor-1"]
    control_missing = sum(len(set(range(v[0], v[-1] + 1)) - set(v)) for v in control)
    return {"code": code, "finished_by_heartbeat": finished, "indexed": len(killed),
            "highest_indexed": killed[-1] if killed else None,
            "lost_at_least": None if finished is None else max(0, finished - len(killed)),
            "actor_0_processes": len(starts), "control_missing": control_missing, "run_dir": run_dir}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tries", type=int, default=2)
    parser.add_argument("--gap", type=float, default=1.0, help="seconds between the recorder's kill and the actor's")
    parser.add_argument("--total-steps", type=int, default=200_000)
    args, flags = parser.parse_known_args(argv)
    if args.tries < 1 or args.gap < 0:
        parser.error(f"--tries must be >= 1 and --gap >= 0, got {args.tries} and {args.gap}")
    print(machine())
    print(f"flags: --total-steps {args.total_steps} {' '.join(flags)}; recorder SIGKILLed, actor-0 {args.gap:g} s later")
    for k in range(args.tries):
        result = one_try(args.total_steps, args.gap, flags)
        print(f"  try {k + 1}: " + json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
