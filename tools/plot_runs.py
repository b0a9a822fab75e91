"""Test-epoch curves of any runs side by side: SR on the training targets and on the held-out set.

    python -m tools.plot_runs runs/a runs/b --labels "plain MLP" egocentric --out docs/curves-generalisation.png
    python -m tools.plot_runs runs/a runs/b --wall-clock --out curves.png   # per step and per minute

One panel for the training targets, one for the held-out set (runs without one are left out
of it), strict SR against environment steps; with ``--wall-clock`` the second panel is the
training targets' SR against minutes since the run started (its ``config.json``) instead. With ``--smooth K`` each curve is the running
mean of K test epochs (a 1,000-step test epoch holds 10-25 episodes: single epochs are noisy).
"""
from __future__ import annotations

import argparse
import os

import matplotlib

from common.results import read_evaluations

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def running_mean(values: list[float], k: int) -> list[float]:
    return [sum(values[max(0, i - k + 1):i + 1]) / len(values[max(0, i - k + 1):i + 1]) for i in range(len(values))]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="run directories (with evaluations.jsonl)")
    parser.add_argument("--labels", nargs="+", default=None, help="one label per run (default: the directory names)")
    parser.add_argument("--smooth", type=int, default=3, help="running mean over this many test epochs (1 = none)")
    parser.add_argument("--wall-clock", action="store_true", help="second panel: SR against minutes, not held-out SR")
    parser.add_argument("--title", default="")
    parser.add_argument("--out", required=True, help="PNG to write")
    args = parser.parse_args(argv)
    labels = args.labels or [os.path.basename(os.path.normpath(r)) for r in args.runs]
    if len(labels) != len(args.runs):
        parser.error(f"{len(args.runs)} runs but {len(labels)} labels")
    if args.smooth < 1:
        parser.error(f"--smooth must be >= 1, got {args.smooth}")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for run, label in zip(args.runs, labels):
        evaluations = read_evaluations(os.path.join(run, "evaluations.jsonl"))
        if not evaluations:
            raise SystemExit(f"error: no test epochs in {run}/evaluations.jsonl")
        steps = [e["env_steps"] for e in evaluations]
        sr = running_mean([e["SR"] for e in evaluations], args.smooth)
        line, = axes[0].plot(steps, sr, label=label, lw=1.3)
        if args.wall_clock:
            started = os.path.getmtime(os.path.join(run, "config.json"))
            axes[1].plot([(e["time"] - started) / 60 for e in evaluations], sr, label=label, lw=1.3, color=line.get_color())
            continue
        held = [e["heldout"]["SR"] for e in evaluations if isinstance(e.get("heldout"), dict)]
        if len(held) == len(evaluations):
            axes[1].plot(steps, running_mean(held, args.smooth), label=label, lw=1.3, color=line.get_color())
    titles = ("training targets", "training targets, by wall clock" if args.wall_clock else "held-out targets")
    for ax, title in zip(axes, titles):
        ax.set_title(f"{args.title + ' — ' if args.title else ''}{title}: strict SR" + (f" (mean of {args.smooth} test epochs)" if args.smooth > 1 else ""),
                     fontsize=9)
        ax.set_xlabel("environment steps", fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    if args.wall_clock:
        axes[1].set_xlabel("minutes since the run started", fontsize=8)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
