"""Tables and learning curves from a sweep directory (see reproduce/__main__.py).

Per run: the *best* test epoch (highest SR, then OR), which is what the paper reports, and
the mean of the *last three* test epochs, which says whether the policy stayed good; SR both
strict and as the paper counts it (common/results.py; the paper's *best* is the highest
paper SR of any test epoch); and, where the run has one, the final agent's strict SR on its
final test (``final_test.json``, hundreds of episodes). Per cell: the mean over seeds with
the spread (min-max) beside it.
"""
from __future__ import annotations

import json
import os
import shutil
import statistics

import matplotlib

from common.results import best_evaluation, paper_sr, read_evaluations, read_final_test

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _shown_path(path: str) -> str:
    """A path as a command line in the report shows it: relative when under the working
    directory (so the line can be pasted from the repository root), absolute otherwise
    (a chain of ../ from a worktree or another folder helps no one)."""
    relative = os.path.relpath(path)
    return path if relative.startswith("..") else relative


def load_run(run_dir: str) -> dict | None:
    evals = read_evaluations(os.path.join(run_dir, "evaluations.jsonl"))
    if not evals:
        return None
    meta = {}
    if os.path.exists(os.path.join(run_dir, "cell.json")):
        with open(os.path.join(run_dir, "cell.json")) as f:
            meta = json.load(f)
    best = best_evaluation(evals)  # the evaluator's choice: highest SR, then OR; ties to the earlier
    last = evals[-3:]
    final = (read_final_test(run_dir) or {}).get("agents", {}).get("final", {}).get("tests", {})
    final_train = next(iter(final.values()), None)  # the training set comes first
    return {
        "evals": evals, "best_SR": best["SR"], "best_OR": best["OR"], "best_epoch": best["epoch"],
        "best_SR_paper": max(paper_sr(e) for e in evals),
        "last3_SR": statistics.mean(e["SR"] for e in last),
        "last3_SR_paper": statistics.mean(paper_sr(e) for e in last),
        "final_SR": final_train["SR"] if final_train else None,
        "final_SR_CI": final_train["SR_CI"] if final_train else None,
        "last3_OR": statistics.mean(e["OR"] for e in last) if last[0]["OR"] is not None else None,
        "wall_s": meta.get("wall_s"), "command": meta.get("command"), "env_steps": evals[-1]["env_steps"],
        # How many test episodes ran into the step limit (greedy loops), over the whole run.
        "truncated": sum(e["reasons"].get("truncated", 0) for e in evals) / max(1, sum(e["episodes"] for e in evals)),
    }


def _agg(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    mean = statistics.mean(values)
    if len(values) == 1:
        return f"{mean:.2f}"
    return f"{mean:.2f} ({min(values):.2f}–{max(values):.2f})"


def _percent(values) -> str:
    values = list(values)
    return f"{statistics.mean(values):.0%}" if values else "–"


def seeds_on_disk(root: str, cells) -> set[int]:
    """The seeds of every run directory of these cells in the sweep directory."""
    names = {c.name for c in cells}
    found = set()
    for entry in os.listdir(root) if os.path.isdir(root) else ():
        name, _, seed = entry.rpartition("-s")
        if name in names and seed.isdigit():
            found.add(int(seed))
    return found


def write_report(root: str, cells, seeds, profile: str, paper_grid: dict, paper_stacking: dict, publish: str | None) -> dict:
    """The report covers every run in the sweep directory, not only this invocation's seeds:
    a sweep run in pieces (``--only``, one seed at a time, across sessions) reports as a whole."""
    seeds = sorted(set(seeds) | seeds_on_disk(root, cells))
    runs = {c.name: [dict(r, seed=s) for s in seeds if (r := load_run(c.run_dir(root, s)))] for c in cells}
    lines = [f"# Results: profile `{profile}`, seeds {', '.join(map(str, seeds))}", "",
             "Each cell: mean over seeds, (min–max) beside it. *best* = the best test epoch of a run (the paper's",
             "figure); *last 3* = mean of its last three test epochs; *step limit* = share of all test",
             "episodes that ran into the step limit (greedy loops). *strict* SR counts those as failures;",
             "*paper* SR leaves them out, as the paper counts success over finished episodes (its best: the",
             "highest paper SR of any test epoch). *final*: the end-of-training agent's strict SR on its final",
             "test of 200+ episodes (mean over seeds).", ""]
    lines += ["## Grid world: shortest-path success ratio", "",
              "| grid | agent | paper | ours best (strict) | ours best (paper) | ours last 3 (strict) | ours last 3 (paper) | final (strict) |",
              "|---|---|---|---|---|---|---|---|"]
    for size in ("grid-5", "grid-7"):
        for agent in ("dqn", "gdqn"):
            rs = runs.get(f"{size}-{agent}", [])
            lines.append(f"| {size[5:]}x{size[5:]} | {agent.upper()} | {paper_grid[size][agent]:.2f} | "
                         f"{_agg(r['best_SR'] for r in rs)} | {_agg(r['best_SR_paper'] for r in rs)} | "
                         f"{_agg(r['last3_SR'] for r in rs)} | {_agg(r['last3_SR_paper'] for r in rs)} | "
                         f"{_agg(r['final_SR'] for r in rs)} |")
    lines += ["", "## Target stacking: overlap ratio (OR) and success rate (SR)", "",
              "| blocks | variant | paper OR | paper SR | ours OR best | ours SR best (strict) | ours SR best (paper) | "
              "ours OR last 3 | ours SR last 3 (strict) | ours SR last 3 (paper) | final SR (strict) | step limit | steps | wall |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    columns = list(dict.fromkeys(c.column for c in cells if c.table == "stacking"))
    for n in (2, 3, 4):
        for column in columns:
            name = f"stacking-{n}-{column.lower().replace('+', '-')}"
            rs = runs.get(name, [])
            if column not in paper_stacking[n] and not rs:
                continue  # a variant beyond the paper that was not run
            p_or, p_sr = (f"{v:.2f}" for v in paper_stacking[n][column]) if column in paper_stacking[n] else ("–", "–")
            steps = f"{rs[0]['env_steps']:,}" if rs else "–"
            wall = f"{statistics.mean(r['wall_s'] for r in rs if r['wall_s']) / 60:.1f} min" if rs and all(r["wall_s"] for r in rs) else "–"
            lines.append(f"| {n} | {column} | {p_or} | {p_sr} | {_agg(r['best_OR'] for r in rs)} | "
                         f"{_agg(r['best_SR'] for r in rs)} | {_agg(r['best_SR_paper'] for r in rs)} | "
                         f"{_agg(r['last3_OR'] for r in rs)} | {_agg(r['last3_SR'] for r in rs)} | "
                         f"{_agg(r['last3_SR_paper'] for r in rs)} | {_agg(r['final_SR'] for r in rs)} | "
                         f"{_percent(r['truncated'] for r in rs)} | {steps} | {wall} |")
    lines += ["", "## Commands", ""]
    for c in cells:
        for r in runs.get(c.name, []):
            if r.get("command"):
                argv = list(r["command"][1:])
                if "--listen" in argv:  # a free port picked for that run
                    i = argv.index("--listen")
                    del argv[i : i + 2]
                argv = [_shown_path(a) if a.startswith("/") else a for a in argv]
                lines.append(f"- `{c.name}` seed {r['seed']}: `python {' '.join(argv)}` ({r['wall_s'] / 60:.1f} min)")
    text = "\n".join(lines) + "\n"
    with open(os.path.join(root, "results.md"), "w") as f:
        f.write(text)
    summary = {name: [{k: v for k, v in r.items() if k != "evals"} for r in rs] for name, rs in runs.items()}
    with open(os.path.join(root, "results.json"), "w") as f:
        json.dump(summary, f, indent=1)
    plots = plot_curves(root, cells, runs)
    if publish:
        os.makedirs(publish, exist_ok=True)
        for plot in plots:
            shutil.copy(plot, publish)
    return summary


def plot_curves(root: str, cells, runs: dict) -> list[str]:
    """One PNG per table: SR (and OR) per test epoch, one line per run."""
    written = []
    for table, groups in (("grid", ("grid-5", "grid-7")), ("stacking", ("stacking-2", "stacking-3", "stacking-4"))):
        metrics = ("SR",) if table == "grid" else ("SR", "OR")
        fig, axes = plt.subplots(len(metrics), len(groups), figsize=(4.5 * len(groups), 3.2 * len(metrics)), squeeze=False)
        for col, group in enumerate(groups):
            for c in cells:
                if c.task != group:
                    continue
                for i, r in enumerate(runs.get(c.name, [])):
                    for row, metric in enumerate(metrics):
                        xs = [e["env_steps"] for e in r["evals"]]
                        ys = [e[metric] for e in r["evals"]]
                        ax = axes[row][col]
                        ax.plot(xs, ys, alpha=0.8, lw=1.2, label=c.column if i == 0 else None,
                                color=_colour(c.column), ls=_LINE_STYLES[r["seed"] % len(_LINE_STYLES)])
            for row, metric in enumerate(metrics):
                ax = axes[row][col]
                ax.set_title(f"{group}: {metric}", fontsize=9)
                ax.set_ylim(-0.02, 1.02)
                ax.set_xlabel("environment steps", fontsize=8)
                ax.grid(alpha=0.3)
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=7)
        fig.suptitle("Test epochs (seed 0 solid, 1 dashed, 2 dotted, 3 dash-dot)", fontsize=10)
        fig.tight_layout()
        path = os.path.join(root, f"curves-{table}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


_LINE_STYLES = ("-", "--", ":", "-.")  # by seed, so one seed keeps its style in every plot


def _colour(column: str) -> str:
    return {"DQN": "tab:gray", "GDQN": "tab:blue", "GDQN+OR": "tab:orange", "GDQN+DT": "tab:green",
            "GDQN+PER": "tab:red", "GDQN+HER": "tab:purple"}.get(column, "tab:blue")
