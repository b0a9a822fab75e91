"""What pinning a run's processes to CPUs buys, measured inside one run: windows pinned and unpinned in turn.

    python -m bench.placement [--window 10] [--windows 16] [launcher flags]

The layout tried (``LAYOUT``): on two CPUs, the learner and the last actor on one, the
launcher, the hub, replay, the evaluator, the recorder and the other actors on the other: the
chatty services' wakeups kept off the learner's core, the load about even. A default run
starts unpinned and, once it trains, its processes move every ``--window`` seconds between
that layout and no pinning (every CPU allowed), starting unpinned. Each
window's environment steps/s comes from replay's stats on the bus. Alternating windows
within one run cancel this machine's slow swings of speed (the same commit runs 30-60%
faster or slower from one run to the next on a shared 2-core VM), which whole runs side by
side cannot: each pinned window is compared with the mean of the unpinned windows on either
side of it, and the median of those ratios is the figure to quote.

Moving a running process between CPUs is not the same as starting it in place (its memory
stays where it was first touched: one NUMA node here, so that does not matter on this VM).
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import psutil

from bench.common import free_port, machine
from common.bus import open_bus

ROLE_OF_MODULE = {"launcher.hub": "hub", "replay": "replay", "learner": "learner", "evaluator": "evaluator",
                  "recorder": "recorder", "actors": "actor", "launcher": "launcher", "launcher.web": "web"}


def layout(names: list[str], cpus: list[int]) -> dict[str, int]:
    """{process name: CPU}: the learner and the last actor on the second CPU, the rest on the first."""
    actors = sorted((n for n in names if n.startswith("actor-")), key=lambda n: int(n.split("-")[1]))
    second = {"learner", *actors[-1:]}
    return {name: cpus[1] if name in second else cpus[0] for name in names}


def pin(pid: int, cpus) -> None:
    """Every thread of ``pid`` onto ``cpus`` (threads it starts later inherit them)."""
    for thread in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(thread), cpus)
        except (ProcessLookupError, FileNotFoundError):
            pass


def processes_of(launcher_pid: int) -> dict[str, tuple[str, int]]:
    """{name as the launcher names it: (role, pid)} for the launcher and its children."""
    found = {}
    for process in [psutil.Process(launcher_pid), *psutil.Process(launcher_pid).children()]:
        try:
            command = process.cmdline()
        except psutil.Error:
            continue
        module = command[command.index("-m") + 1] if "-m" in command else ""
        role = ROLE_OF_MODULE.get(module)
        if role is None:
            continue
        name = f"actor-{command[command.index('--index') + 1]}" if role == "actor" else role
        found[name] = (role, process.pid)
    return found


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--window", type=float, default=10.0, help="seconds per window")
    parser.add_argument("--windows", type=int, default=16, help="windows in all (half pinned)")
    parser.add_argument("--warmup", type=float, default=20.0, help="seconds of training before the first window")
    args, flags = parser.parse_known_args(argv)
    if args.windows < 3:
        parser.error(f"--windows must be >= 3, got {args.windows}")
    cpus = sorted(os.sched_getaffinity(0))
    port, run_dir = free_port(), tempfile.mkdtemp(prefix="tgs-placement-")
    budget = int((args.warmup + args.window * args.windows) * 9000) + 200_000  # never ends before the windows do
    print(machine())
    print(f"launcher flags: {' '.join(flags) or '(defaults)'}; {args.windows} windows of {args.window:g} s, "
          f"unpinned and pinned in turn, on CPUs {cpus}", flush=True)
    if len(cpus) < 2:
        raise SystemExit(f"needs two CPUs or more; this process may use {cpus}")
    launcher = subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{port}",
                                 "--run-dir", os.path.join(run_dir, "run"), "--total-steps", str(budget), *flags],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, HOME=run_dir))
    bus = open_bus("run", connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    stats = bus.subscribe(bus.keys.stats + "/**", "stats", capacity=4096)
    env_steps = [0]

    def steps_after(seconds: float) -> int:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            for key, m in stats.poll():
                if key.endswith("/replay/0"):
                    env_steps[0] = m["fields"]["env_steps"]
            time.sleep(0.1)
        return env_steps[0]

    rates = {False: [], True: []}
    order: list[tuple[bool, float]] = []
    try:
        while steps_after(1.0) < 5_000:  # training under way
            if launcher.poll() is not None:
                raise SystemExit(f"the run ended before it trained (exit {launcher.returncode}); see {run_dir}")
        steps_after(args.warmup)
        shown = None
        for window in range(args.windows):
            pinned = window % 2 == 1
            found = processes_of(launcher.pid)
            plan = layout(list(found), cpus)
            for name, (_, pid) in found.items():
                pin(pid, {plan[name]} if pinned else cpus)
            if pinned and shown is None:
                shown = "; ".join(f"cpu {c}: {', '.join(n for n in found if plan[n] == c)}" for c in cpus[:2])
                print(f"pinned windows: {shown}", flush=True)
            start_steps, started = env_steps[0], time.monotonic()
            end_steps = steps_after(args.window)
            rate = (end_steps - start_steps) / (time.monotonic() - started)
            rates[pinned].append(rate)
            order.append((pinned, rate))
            print(f"window {window + 1:2d} {'pinned  ' if pinned else 'unpinned'} {rate:8,.0f} steps/s", flush=True)
    finally:
        launcher.send_signal(2)
        try:
            launcher.wait(90)
        except subprocess.TimeoutExpired:
            launcher.kill()
        bus.close()
    ratios = [order[i][1] / ((order[i - 1][1] + order[i + 1][1]) / 2)
              for i in range(1, len(order) - 1) if order[i][0]]
    print(f"| unpinned (median of {len(rates[False])} windows) | {statistics.median(rates[False]):,.0f} steps/s |")
    print(f"| pinned (median of {len(rates[True])} windows) | {statistics.median(rates[True]):,.0f} steps/s |")
    print(f"| each pinned window against its unpinned neighbours | {', '.join(f'{r:.2f}' for r in ratios)}; "
          f"median **{statistics.median(ratios):.2f}** |")


if __name__ == "__main__":
    main()
