"""Wall-clock time from `make run` to a test success rate, as a user would time it.

    python -m bench.time_to_sr [--threshold 0.9] [--window 3] [--seeds 0 1] [--keep-going] [launcher flags]
    python -m bench.time_to_sr --threshold 0.8 --task stacking-3 --total-steps 800000

Starts one launcher run per seed (fresh run directory and port, the launcher's flags as
given) and follows its ``evaluations.jsonl``. The threshold counts as reached at the first
test epoch whose mean SR over the last ``--window`` test epochs (that one included) is at or
above it; the time is from the launcher's start (start-up included) to that epoch's result.
The run is then stopped with Ctrl-C (SIGINT), unless ``--keep-going``. A run that ends
without reaching it reports its best window mean instead. Prints a row per seed and the
median time over the seeds that reached it.
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time

from bench.common import free_port, machine
from common.results import read_evaluations


def one_run(seed: int, flags: list[str], threshold: float, window: int, keep_going: bool) -> dict:
    run_dir = tempfile.mkdtemp(prefix="tgs-time-to-sr-")
    run = os.path.join(run_dir, "run")
    started_wall, started = time.time(), time.monotonic()
    launcher = subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{free_port()}",
                                 "--run-dir", run, "--seed", str(seed), *flags],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, HOME=run_dir))
    reached, best = None, (-1.0, None)
    try:
        while True:
            done = launcher.poll() is not None
            results = read_evaluations(os.path.join(run, "evaluations.jsonl"))
            for i in range(window - 1, len(results)):
                mean = statistics.fmean(r["SR"] for r in results[i - window + 1:i + 1])
                best = max(best, (mean, results[i]["epoch"]), key=lambda b: b[0])
                if reached is None and mean >= threshold:
                    reached = dict(epoch=results[i]["epoch"], env_steps=results[i]["env_steps"], mean=mean,
                                   seconds=results[i]["time"] - started_wall)
            if done or (reached and not keep_going):
                break
            time.sleep(2.0)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            try:
                launcher.wait(120)
            except subprocess.TimeoutExpired:
                launcher.kill()
    return dict(seed=seed, reached=reached, best_mean=best[0], best_epoch=best[1], wall=time.monotonic() - started,
                epochs=len(results), run_dir=run)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threshold", type=float, default=0.9, help="test SR to reach (mean over --window epochs)")
    parser.add_argument("--window", type=int, default=3, help="consecutive test epochs averaged")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--keep-going", action="store_true", help="let each run finish its budget")
    args, flags = parser.parse_known_args(argv)
    if not 0 < args.threshold <= 1 or args.window < 1:
        parser.error(f"--threshold must be in (0, 1] and --window >= 1, got {args.threshold} and {args.window}")
    print(machine())
    print(f"launcher flags: {' '.join(flags) or '(defaults)'}; threshold: mean SR of {args.window} test epochs "
          f">= {args.threshold}", flush=True)
    times = []
    for seed in args.seeds:
        r = one_run(seed, flags, args.threshold, args.window, args.keep_going)
        if r["reached"]:
            got = r["reached"]
            times.append(got["seconds"])
            print(f"| seed {seed} | reached at epoch {got['epoch']} ({got['env_steps']:,} steps) after "
                  f"**{got['seconds'] / 60:.1f} min** (window mean {got['mean']:.2f}) |", flush=True)
        else:
            print(f"| seed {seed} | not reached in {r['epochs']} test epochs ({r['wall'] / 60:.1f} min); best window mean "
                  f"{r['best_mean']:.2f} at epoch {r['best_epoch']} |", flush=True)
    if times:
        print(f"median over the {len(times)} of {len(args.seeds)} seeds that reached it: {statistics.median(times) / 60:.1f} min")


if __name__ == "__main__":
    main()
