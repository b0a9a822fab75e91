"""Wall-clock time from `make run` to a test success rate, as a user would time it.

    python -m bench.time_to_sr [--threshold 0.8 0.9] [--window 3] [--seeds 0 1] [--keep-going] [launcher flags]
    python -m bench.time_to_sr --threshold 0.8 --task stacking-3

Starts one launcher run per seed (fresh run directory and port, the launcher's flags as
given) and follows its ``evaluations.jsonl``. A threshold counts as reached at the first
test epoch whose mean SR over the last ``--window`` test epochs (that one included) is at or
above it; the time is from the launcher's start (start-up included) to that epoch's result.
Once the highest threshold is reached the run is stopped with Ctrl-C (SIGINT), unless
``--keep-going``. A threshold never reached is reported with the run's best window mean.
Prints a row per seed and threshold, and the median time over the seeds that reached it.

    python -m bench.time_to_sr --runs RUN_DIR ... [--threshold 0.5] [--metric SR_paper]

reads finished (or running) run directories instead: the time is from the run's start (when
the launcher wrote its ``config.json``; a run continued later counts from then) to the test
epoch's result. ``--metric`` picks the strict SR (default) or the paper's (``SR_paper``).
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
from common.results import paper_sr, read_evaluations


def minutes(seconds: float) -> str:
    """``1.2 min (70 s)``: whole-run times are a minute or two, where a tenth of a minute is
    too coarse for a ratio."""
    return f"{seconds / 60:.1f} min ({seconds:.0f} s)"


def window_means(results: list[dict], window: int, metric: str = "SR"):
    """(mean of ``metric`` over the ``window`` test epochs ending at each, that epoch's result)."""
    for i in range(window - 1, len(results)):
        yield statistics.fmean(paper_sr(r) if metric == "SR_paper" else r["SR"] for r in results[i - window + 1:i + 1]), results[i]


def first_reached(results: list[dict], thresholds: list[float], window: int, started_wall: float,
                  metric: str = "SR") -> tuple[dict, tuple]:
    """For each threshold, the first epoch whose window mean reaches it; and the best window."""
    reached, best = {}, (-1.0, None)
    for mean, result in window_means(results, window, metric):
        best = max(best, (mean, result["epoch"]), key=lambda b: b[0])
        for threshold in thresholds:
            if threshold not in reached and mean >= threshold:
                reached[threshold] = dict(epoch=result["epoch"], env_steps=result["env_steps"], mean=mean,
                                          seconds=result["time"] - started_wall)
    return reached, best


def from_runs(run_dirs: list[str], thresholds: list[float], window: int, metric: str) -> None:
    print(f"| run | {metric} >= | reached at | wall clock | best window mean |")
    print("|---|---|---|---|---|")
    for run in run_dirs:
        results = read_evaluations(os.path.join(run, "evaluations.jsonl"))
        if not results:
            raise SystemExit(f"error: no test epochs in {run}/evaluations.jsonl")
        started = os.path.getmtime(os.path.join(run, "config.json"))
        reached, best = first_reached(results, thresholds, window, started, metric)
        for threshold in thresholds:
            got = reached.get(threshold)
            where = (f"epoch {got['epoch']} ({got['env_steps']:,} steps) | **{minutes(got['seconds'])}**" if got else
                     f"not in {len(results)} epochs ({results[-1]['env_steps']:,} steps) | "
                     f"{minutes(results[-1]['time'] - started)} run")
            print(f"| {run} | {threshold} | {where} | {best[0]:.2f} (epoch {best[1]}) |")


def one_run(seed: int, flags: list[str], thresholds: list[float], window: int, keep_going: bool) -> dict:
    run_dir = tempfile.mkdtemp(prefix="tgs-time-to-sr-")
    run = os.path.join(run_dir, "run")
    started_wall, started = time.time(), time.monotonic()
    log_path = os.path.join(run_dir, "launcher.log")
    with open(log_path, "wb") as log:
        launcher = subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{free_port()}",
                                     "--run-dir", run, "--seed", str(seed), *flags],
                                    stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, HOME=run_dir))
    reached: dict[float, dict] = {}
    best, results = (-1.0, None), []
    try:
        while True:
            done = launcher.poll() is not None
            results = read_evaluations(os.path.join(run, "evaluations.jsonl"))
            reached, best = first_reached(results, thresholds, window, started_wall)
            if done or (len(reached) == len(thresholds) and not keep_going):
                break
            time.sleep(2.0)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            try:
                launcher.wait(120)
            except subprocess.TimeoutExpired:
                launcher.kill()
    if launcher.returncode not in (0, -signal.SIGINT, 130) and not results:
        with open(log_path, errors="replace") as f:
            raise SystemExit(f"error: the launcher (seed {seed}, flags {' '.join(flags)}) failed with code "
                             f"{launcher.returncode}:\n{f.read()[-2000:]}")
    return dict(seed=seed, reached=reached, best_mean=best[0], best_epoch=best[1], wall=time.monotonic() - started,
                epochs=len(results), run_dir=run)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threshold", type=float, nargs="+", default=[0.8, 0.9],
                        help="test SRs to reach (each a mean over --window epochs)")
    parser.add_argument("--window", type=int, default=3, help="consecutive test epochs averaged")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--keep-going", action="store_true", help="let each run finish its budget")
    parser.add_argument("--runs", nargs="+", default=None, help="read these run directories instead of starting runs")
    parser.add_argument("--metric", choices=("SR", "SR_paper"), default="SR", help="with --runs: strict or the paper's SR")
    args, flags = parser.parse_known_args(argv)
    thresholds = sorted(args.threshold)
    if not all(0 < t <= 1 for t in thresholds) or args.window < 1:
        parser.error(f"--threshold must be in (0, 1] and --window >= 1, got {args.threshold} and {args.window}")
    if args.runs:
        if flags:
            parser.error(f"--runs reads finished runs; launcher flags {flags} make no sense with it")
        from_runs(args.runs, thresholds, args.window, args.metric)
        return
    print(machine())
    print(f"launcher flags: {' '.join(flags) or '(defaults)'}; thresholds: mean SR of {args.window} test epochs "
          f">= {', '.join(map(str, thresholds))}", flush=True)
    times: dict[float, list[float]] = {t: [] for t in thresholds}
    for seed in args.seeds:
        r = one_run(seed, flags, thresholds, args.window, args.keep_going)
        for threshold in thresholds:
            got = r["reached"].get(threshold)
            if got:
                times[threshold].append(got["seconds"])
                print(f"| seed {seed} | SR >= {threshold} | epoch {got['epoch']} ({got['env_steps']:,} steps) after "
                      f"**{minutes(got['seconds'])}** (window mean {got['mean']:.2f}) |", flush=True)
            else:
                print(f"| seed {seed} | SR >= {threshold} | not reached in {r['epochs']} test epochs ({minutes(r['wall'])}); "
                      f"best window mean {r['best_mean']:.2f} at epoch {r['best_epoch']} |", flush=True)
    for threshold, found in times.items():
        if found:
            print(f"SR >= {threshold}: median {minutes(statistics.median(found))} over the {len(found)} of "
                  f"{len(args.seeds)} seeds that reached it")


if __name__ == "__main__":
    main()
