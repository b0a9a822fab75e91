"""How long a Ctrl-C'd `make run` takes to stop: this tree against another commit, side by side.

    python -m bench.stop_time --baseline bf03def [--rounds 3]

Round after round, in each tree: a default 2-block run (two actors, episode logs on) is
started, SIGINT is sent to the launcher once the first test epoch is in, and each child
process is timed from that signal until it is gone (psutil). Prints, per run, every child's
time and the time until the last one was gone (the run's stop, as a user waits for it), and
per tree the median of those; the ratio of medians is the figure to quote.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time

import psutil

from bench.common import ROOT, checked_out, free_port, machine


def one_stop(tree: str) -> tuple[float, dict[str, float]]:
    """Seconds from the SIGINT until the last child was gone, and each child's."""
    run_dir = tempfile.mkdtemp(prefix="tgs-stop-")
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=run_dir)
    log = open(os.path.join(run_dir, "launcher.log"), "wb")
    proc = subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{free_port()}",
                             "--run-dir", os.path.join(run_dir, "run"), "--task", "stacking-2", "--total-steps",
                             "1000000", "--epoch-steps", "1000", "--test-steps", "100", "--min-replay", "300"],
                            cwd=tree, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300
        while not os.path.exists(os.path.join(run_dir, "run", "evaluations.jsonl")):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise SystemExit(f"error: no first test epoch in {tree} (see {run_dir}/launcher.log)")
            time.sleep(0.2)
        children = psutil.Process(proc.pid).children()
        names = {c.pid: c.cmdline()[2] + (f" {c.cmdline()[c.cmdline().index('--index') + 1]}"
                                          if "--index" in c.cmdline() else "") for c in children}
        signalled = time.monotonic()
        proc.send_signal(signal.SIGINT)
        gone: dict[int, float] = {}
        while len(gone) < len(children) and time.monotonic() - signalled < 120:
            for child in children:
                if child.pid not in gone and (not child.is_running() or child.status() == psutil.STATUS_ZOMBIE):
                    gone[child.pid] = time.monotonic() - signalled
            time.sleep(0.02)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    shutil.rmtree(run_dir, ignore_errors=True)
    times = {names[pid]: round(seconds, 2) for pid, seconds in gone.items()}
    return max(gone.values()), times


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", required=True, help="the commit to compare with (checked out into a temporary worktree)")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    if args.rounds < 1:
        raise SystemExit(f"error: --rounds must be >= 1, got {args.rounds}")
    print(machine(), flush=True)
    stops: dict[str, list[float]] = {"this tree": [], args.baseline: []}
    with checked_out(args.baseline) as baseline:
        try:
            for k in range(args.rounds):
                for label, tree in (("this tree", ROOT), (args.baseline, baseline)):
                    last, times = one_stop(tree)
                    stops[label].append(last)
                    print(f"round {k + 1}/{args.rounds} {label}: all gone {last:.2f} s after SIGINT; {times}", flush=True)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
    for label, values in stops.items():
        if values:
            print(f"{label}: median {statistics.median(values):.2f} s over {len(values)} stops", flush=True)
    if stops["this tree"] and stops[args.baseline]:
        print(f"ratio (baseline / this tree): {statistics.median(stops[args.baseline]) / statistics.median(stops['this tree']):.1f}x")


if __name__ == "__main__":
    main()
