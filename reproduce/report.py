"""Tables and learning curves from a sweep directory (see reproduce/__main__.py).

The report is built so that it cannot overclaim:

* **The paper's number stands beside ours by the same measure only** (``paper_measure``). In
  target stacking the paper counts success over the episodes *finished* in a test epoch and
  reports its best agent: ours is the paper SR of the best test epoch by paper SR
  (common/results.py), with that epoch's OR. In the grid world its success ratio counts
  *every* test episode, the strict kind: ours is the strict SR of the best epoch.
* **Our steady measure** stands in a table of its own, labelled as ours: the final agent's
  strict SR on its final test (hundreds of episodes, ``final_test.json``) with its 95% Wilson
  interval, which neither picks the luckiest epoch nor forgives loops.
* **Over seeds**: mean and IQM with stratified-bootstrap 95% intervals (reproduce/stats.py,
  which says how little an interval over 2 or 3 seeds means), and how many seeds went in.
* **Comparisons** as probabilities of improvement (GDQN over DQN, reward shaping over sparse
  GDQN), per task and over tasks; ablation variants of a cell as differences from it.
* **Test-time aids** (a greedy final agent, the loop breaker) are listed apart, never beside
  the paper.

Everything is first gathered into one dict, written as ``results.json``; ``results.md`` is
rendered from that dict alone, so the JSON holds every number the Markdown shows.
"""
from __future__ import annotations

import json
import os
import shutil
import statistics

import matplotlib

from common.results import TRUNCATED, best_evaluation, paper_sr, read_evaluations, read_final_test, test_table, trained, wilson_interval
from reproduce import stats

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# Per run, each a number in [0, 1] or None (no final test; no OR in the grid world).
MEASURES = {
    "best_paper_SR": "paper SR of the best test epoch by paper SR",
    "best_paper_OR": "OR of the best test epoch by paper SR",
    "best_strict_SR": "strict SR of the best test epoch by strict SR (the evaluator's best agent)",
    "last3_strict_SR": "mean strict SR of the last three test epochs",
    "final_strict_SR": "final agent's strict SR on its final test",
    "final_paper_SR": "final agent's paper SR on its final test",
}
STEADY = "final_strict_SR"  # our steady measure
# A target counts as solved by the final agent at this strict SR or more. At the paper profile
# a target's SR is nearly all or nothing (125 of 130 at 0.75 or more, or 0.15 or less): the count says how many of the
# task's targets the agent learned at all, which a mean SR over targets hides.
SOLVED_SR = 0.5
# (X, Y) pairs of columns of one table, compared on the same task as P(X > Y).
IMPROVEMENTS = (("GDQN", "DQN"), ("GDQN+OR", "GDQN"), ("GDQN+DT", "GDQN"))
TABLES = {"grid": "Table 1: grid world, shortest-path success ratio",
          "stacking": "Table 2: target stacking, overlap ratio (OR) and success rate (SR)"}
# The agents of final_test.json this report measures; any other is a test-time aid.
MEASURED_AGENTS = ("final", "best")


def paper_measure(table: str) -> str:
    """Which of our MEASURES is the one the paper reports in ``table`` ("grid" or "stacking").

    Target stacking: the paper's SR is success over the episodes finished in a test epoch, of
    its best agent, so the paper SR of the best epoch by paper SR. Grid world: its success
    ratio is the share of all test episodes that reach the goal by the shortest path (our
    paper SR there counts only the episodes that reached the goal at all, and a goal-blind
    DQN that rarely does, but then directly, scores 1.00), so the best epoch's strict SR.
    """
    return "best_strict_SR" if table == "grid" else "best_paper_SR"


def _other_best_measure(table: str) -> str:
    """The best-epoch measure that is *not* the paper's in ``table``: ours, shown apart."""
    return "best_paper_SR" if paper_measure(table) == "best_strict_SR" else "best_strict_SR"


def _variant(cell) -> str:
    return getattr(cell, "variant", "") or ""


def _base(cell) -> str:
    return getattr(cell, "base", "") or cell.name


def table_of(cell, cells) -> str:
    """The paper's table whose measures a cell's runs are read by: a variant's is its base
    cell's (a sweep may file variants under a table of their own, e.g. "ablation")."""
    base = next((c for c in cells if c.name == _base(cell)), cell) if _variant(cell) else cell
    return base.table


# --- one run ---------------------------------------------------------------------------------


def _shown_path(path: str) -> str:
    """A path as a command line in the report shows it: relative when under the working
    directory (so the line can be pasted from the repository root), absolute otherwise
    (a chain of ../ from a worktree or another folder helps no one)."""
    relative = os.path.relpath(path)
    return path if relative.startswith("..") else relative


def _command_line(argv: list[str] | None) -> str | None:
    """The launcher command of a run as one can paste it: ``python -m launcher ...``."""
    if not argv:
        return None
    argv = list(argv[1:])
    if "--listen" in argv:  # a free port picked for that run
        i = argv.index("--listen")
        del argv[i : i + 2]
    return "python " + " ".join(_shown_path(a) if a.startswith("/") else a for a in argv)


def best_by_paper_sr(evaluations: list[dict]) -> dict:
    """The test epoch the paper would report: highest paper SR, then OR; ties to the earlier;
    of the epochs that tested trained weights (``common.results.trained``), when there are any."""
    candidates = [e for e in evaluations if trained(e)] or evaluations
    return max(candidates, key=lambda e: (paper_sr(e), e["OR"] if e["OR"] is not None else 0.0))


def _with_intervals(test: dict) -> dict:
    """A final test result with its paper SR and 95% Wilson intervals, recomputed where a file
    written before they were recorded lacks them."""
    test = dict(test, SR_paper=paper_sr(test))
    if "SR_CI" not in test:
        test["SR_CI"] = list(wilson_interval(test["successes"], test["episodes"]))
    if "SR_paper_CI" not in test:
        finished = test.get("finished", test["episodes"] - test.get("reasons", {}).get(TRUNCATED, 0))
        test["SR_paper_CI"] = list(wilson_interval(test["successes"], finished))
    return test


def _read_json(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def load_run(run_dir: str) -> dict | None:
    """A run's figures (MEASURES and more), its test epochs under ``evals``; None before its
    first test epoch."""
    evals = read_evaluations(os.path.join(run_dir, "evaluations.jsonl"))
    if not evals:
        return None
    meta = _read_json(os.path.join(run_dir, "cell.json"))
    by_paper, by_strict, last = best_by_paper_sr(evals), best_evaluation(evals) or evals[-1], evals[-3:]
    agents = (read_final_test(run_dir) or {}).get("agents", {})
    final_tests = agents.get("final", {}).get("tests", {})
    final_targets = next(iter(final_tests), None)  # the training set comes first
    final = _with_intervals(final_tests[final_targets]) if final_targets else {}
    return {
        "best_paper_epoch": by_paper["epoch"], "best_paper_SR": paper_sr(by_paper), "best_paper_OR": by_paper["OR"],
        # How few episodes may stand behind it: the best of 100 epochs of a handful of finished
        # episodes each is often 1.00 (k of k) for an agent that mostly loops to the step limit.
        "best_paper_successes": by_paper.get("successes"), "best_paper_finished": by_paper.get("finished"),
        "best_strict_epoch": by_strict["epoch"], "best_strict_SR": by_strict["SR"], "best_strict_OR": by_strict["OR"],
        "last3_strict_SR": statistics.mean(e["SR"] for e in last),
        "final_targets": final_targets, "final_episodes": final.get("episodes"),
        "final_strict_SR": final.get("SR"), "final_strict_SR_CI": final.get("SR_CI"),
        "final_paper_SR": final.get("SR_paper"), "final_OR": final.get("OR"),
        "final_SR_by_target": final.get("SR_by_target"),
        "final_targets_solved": (None if final.get("SR_by_target") is None
                                 else sum(sr >= SOLVED_SR for sr in final["SR_by_target"].values())),
        # How many test episodes ran into the step limit (greedy loops), over the whole run.
        "step_limit_share": sum(e["reasons"].get(TRUNCATED, 0) for e in evals) / max(1, sum(e["episodes"] for e in evals)),
        "env_steps": evals[-1]["env_steps"], "wall_s": meta.get("wall_s"), "finished": run_finished(run_dir),
        "command": meta.get("command"), "command_line": _command_line(meta.get("command")),
        "commit": meta.get("commit"), "machine": meta.get("machine"),
        "other_agents": [dict(_with_intervals(test), agent=name, label=agent.get("label", name), targets=targets)
                         for name, agent in agents.items() if name not in MEASURED_AGENTS
                         for targets, test in agent.get("tests", {}).items()],
        "evals": evals,
    }


def run_finished(run_dir: str) -> bool:
    """A run that ended by itself: its summary says neither failed nor interrupted, and it has
    its final test epoch."""
    summary = _read_json(os.path.join(run_dir, "summary.json"))
    return not summary.get("failed") and not summary.get("interrupted") and summary.get("final_evaluation") is not None


def seeds_on_disk(root: str, cells) -> set[int]:
    """The seeds of every run directory of these cells in the sweep directory."""
    names = {c.name for c in cells}
    found = set()
    for entry in os.listdir(root) if os.path.isdir(root) else ():
        name, _, seed = entry.rpartition("-s")
        if name in names and seed.isdigit():
            found.add(int(seed))
    return found


# --- over seeds, tasks and cells --------------------------------------------------------------


def _values(runs: list[dict], measure: str) -> list[float]:
    return [r[measure] for r in runs if r[measure] is not None]


def mean_and_iqm(strata: list[list[float]]) -> dict | None:
    """Mean and IQM over every run of these strata (one cell's seeds, or several tasks' runs),
    with their stratified-bootstrap intervals; None without a run."""
    strata = [values for values in strata if values]
    if not strata:
        return None
    return {"mean": stats.aggregate(stats.mean, strata).as_json(), "IQM": stats.aggregate(stats.iqm, strata).as_json()}


def _mean_or_none(values):
    values = [v for v in values if v is not None]
    return statistics.mean(values) if values else None


def _paper_numbers(cell, paper_grid: dict, paper_stacking: dict) -> dict | None:
    """The paper's figures for a cell: {"SR"} in the grid world, {"OR", "SR"} in stacking."""
    if _variant(cell):
        return None  # an ablation variant is not the paper's setting
    if cell.table == "grid":
        sr = paper_grid.get(cell.task, {}).get(cell.column.lower())
        return None if sr is None else {"SR": sr}
    if cell.table != "stacking":
        return None
    numbers = paper_stacking.get(int(cell.task.rpartition("-")[2]), {}).get(cell.column)
    return None if numbers is None else {"OR": numbers[0], "SR": numbers[1]}


def cell_summary(cell, table: str, runs: list[dict], paper: dict | None) -> dict:
    return {
        "name": cell.name, "table": table, "task": cell.task, "column": cell.column,
        "variant": _variant(cell), "base": _base(cell), "description": getattr(cell, "description", "") or "",
        "paper": paper, "seeds": [r["seed"] for r in runs],
        "measures": {m: mean_and_iqm([_values(runs, m)]) for m in MEASURES},
        "step_limit_share": _mean_or_none(r["step_limit_share"] for r in runs),
        "targets_solved": _mean_or_none(r.get("final_targets_solved") for r in runs),
        "targets": max((len(r["final_SR_by_target"] or {}) for r in runs), default=None),
        "env_steps": round(statistics.mean(r["env_steps"] for r in runs)) if runs else None,
        "wall_min": None if not runs or any(r["wall_s"] is None for r in runs) else statistics.mean(r["wall_s"] for r in runs) / 60,
    }


def _main_cells(cells) -> dict:
    """The cells of the paper's tables (no ablation variant) by (table, task, column)."""
    return {(c.table, c.task, c.column): c for c in cells if not _variant(c)}


def over_tasks(cells, runs: dict) -> list[dict]:
    """Per table and column: mean and IQM over every run of every task that has runs."""
    rows = []
    main = _main_cells(cells)
    for table in TABLES:
        for column in dict.fromkeys(col for t, _, col in main if t == table):
            tasks = [task for t, task, col in main if t == table and col == column and runs[main[t, task, col].name]]
            if not tasks:
                continue
            task_runs = [runs[main[table, task, column].name] for task in tasks]
            rows.append({"table": table, "column": column, "tasks": tasks, "runs": sum(map(len, task_runs)),
                         "measures": {m: mean_and_iqm([_values(rs, m) for rs in task_runs]) for m in (paper_measure(table), STEADY)}})
    return rows


def improvements(cells, runs: dict) -> list[dict]:
    """P(X > Y) per task and over the tasks where both X and Y ran, for each pair of
    IMPROVEMENTS, on the paper's measure and on our steady one."""
    rows = []
    main = _main_cells(cells)
    for table in TABLES:
        for x, y in IMPROVEMENTS:
            tasks = [task for t, task, col in main if t == table and col == x and (table, task, y) in main
                     and runs[main[t, task, x].name] and runs[main[t, task, y].name]]
            if not tasks:
                continue
            for scope in [[task] for task in tasks] + ([tasks] if len(tasks) > 1 else []):
                row = {"table": table, "x": x, "y": y, "tasks": scope, "measures": {},
                       "seeds_x": sum(len(runs[main[table, t, x].name]) for t in scope),
                       "seeds_y": sum(len(runs[main[table, t, y].name]) for t in scope)}
                for measure in (paper_measure(table), STEADY):
                    pairs = [(xs, ys) for t in scope if (xs := _values(runs[main[table, t, x].name], measure))
                             and (ys := _values(runs[main[table, t, y].name], measure))]
                    row["measures"][measure] = None if not pairs else (
                        stats.probability_of_improvement(*zip(*pairs)).as_json())
                rows.append(row)
    return rows


def ablation(cells, runs: dict) -> list[dict]:
    """One row per variant that ran, the base cells' own runs ("profile as is") first: per base
    cell the variant's cell and its difference of means from the base, on the paper's measure
    and on our steady one. Empty when no variant ran (a sweep lists variants it did not run)."""
    variants = [c for c in cells if _variant(c) and runs[c.name]]
    if not variants:
        return []
    by_name = {c.name: c for c in cells}
    bases = list(dict.fromkeys(_base(c) for c in variants))
    rows = [{"variant": "", "label": "profile as is", "description": "",
             "cells": {b: b if b in by_name else None for b in bases}, "difference": {}}]
    for name in dict.fromkeys(_variant(c) for c in variants):
        of_variant = [c for c in variants if _variant(c) == name]
        row = {"variant": name, "label": name, "cells": {b: None for b in bases}, "difference": {},
               "description": next((d for c in of_variant if (d := getattr(c, "description", ""))), "")}
        for c in of_variant:
            base = _base(c)
            row["cells"][base] = c.name
            if base not in by_name:
                continue
            row["difference"][base] = {}
            for measure in (paper_measure(table_of(c, cells)), STEADY):
                xs, ys = _values(runs[c.name], measure), _values(runs[base], measure)
                row["difference"][base][measure] = stats.difference_of_means(xs, ys).as_json() if xs and ys else None
        rows.append(row)
    return rows


def write_report(root: str, cells, seeds, profile: str, paper_grid: dict, paper_stacking: dict, publish: str | None,
                 command: str | None = None) -> dict:
    """The report covers every run in the sweep directory, not only this invocation's seeds:
    a sweep run in pieces (``--only``, one seed at a time, across sessions) reports as a whole.
    ``command``: the sweep's own command line, printed at the top. Returns results.json's dict."""
    seeds = sorted(set(seeds) | seeds_on_disk(root, cells))
    loaded = {c.name: [dict(r, seed=s) for s in seeds if (r := load_run(c.run_dir(root, s)))] for c in cells}
    # Only finished runs count: a run still going (or stopped, to be continued) would enter
    # every figure with its early epochs. Those are listed, and nothing else.
    runs = {name: [r for r in rs if r["finished"]] for name, rs in loaded.items()}
    results = {
        "profile": profile, "seeds": seeds, "command": command,
        "unfinished": [{"cell": name, "seed": r["seed"], "env_steps": r["env_steps"]}
                       for name, rs in loaded.items() for r in rs if not r["finished"]],
        "measures": MEASURES, "paper_measure": {table: paper_measure(table) for table in TABLES},
        "bootstrap": {"resamples": stats.RESAMPLES, "seed": stats.SEED, "confidence": stats.CONFIDENCE},
        "runs": {name: [{k: v for k, v in r.items() if k != "evals"} for r in rs] for name, rs in runs.items()},
        "cells": {c.name: cell_summary(c, table_of(c, cells), runs[c.name], _paper_numbers(c, paper_grid, paper_stacking))
                  for c in cells},
        "over_tasks": over_tasks(cells, runs),
        "probability_of_improvement": improvements(cells, runs),
        "ablation": ablation(cells, runs),
    }
    with open(os.path.join(root, "results.md"), "w") as f:
        f.write("\n".join(render_markdown(results)) + "\n")
    with open(os.path.join(root, "results.json"), "w") as f:
        json.dump(results, f, indent=1)
    plots = plot_curves(root, [c for c in cells if not _variant(c)], runs)  # ablations would crowd the paper's curves
    if publish:
        os.makedirs(publish, exist_ok=True)
        for plot in plots:
            shutil.copy(plot, publish)
    return results


# --- Markdown, from results.json's dict alone -------------------------------------------------


def _number(value, signed: bool = False) -> str:
    return "–" if value is None else format(value, "+.2f" if signed else ".2f")


def _estimate(e: dict | None, runs: int | None = None, signed: bool = False) -> str:
    """``0.52 [0.40, 0.63]``; ``0.25 (1 seed)``; with fewer values than the row has runs
    (a run without a final test), how many went in."""
    if e is None:
        return "–"
    text = _number(e["value"], signed)
    if e["CI"] is not None:
        text += f" [{_number(e['CI'][0], signed)}, {_number(e['CI'][1], signed)}]"
    else:
        text += " (1 seed)" if e["n"] == 1 else " (no interval: a stratum of 1 seed)"
    if runs is not None and e["n"] < runs:
        text += f" ({e['n']} of {runs} runs)"
    return text


def _of(summary: dict, measure: str, statistic: str = "mean") -> dict | None:
    return (summary["measures"].get(measure) or {}).get(statistic)


def _solved(solved, targets) -> str:
    """Targets the final agent solved, "k of n" (a mean over seeds may be fractional)."""
    if solved is None or not targets:
        return "–"
    return f"{solved:.3g} of {targets}"


def _markdown_table(header: list[str], rows: list[list[str]], empty: str = "") -> list[str]:
    """A Markdown table; without rows, the sentence ``empty`` instead (where one is given)."""
    if not rows and empty:
        return [empty]
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def _task_label(table: str, task: str) -> str:
    size = task.rpartition("-")[2]
    return f"{size}x{size}" if table == "grid" else size


def _shown_cells(results: dict, table: str) -> list[dict]:
    """A table's rows: the paper's cells, and those beyond the paper that ran."""
    return [s for s in results["cells"].values() if s["table"] == table and not s["variant"] and (s["paper"] or s["seeds"])]


def _header_lines(results: dict) -> list[str]:
    runs = results["runs"]
    final_episodes = [r["final_episodes"] for rs in runs.values() for r in rs if r["final_episodes"]]
    by_seeds: dict[str, list[str]] = {}
    for name, summary in results["cells"].items():
        if summary["seeds"]:
            by_seeds.setdefault(", ".join(map(str, summary["seeds"])), []).append(f"`{name}`")
    command = (f"`{results['command']}`" if results["command"] else
               f"`python -m reproduce --profile {results['profile']} ...` (the full command was not given to the report)")
    b = results["bootstrap"]
    return [
        f"# Results: profile `{results['profile']}`, seeds {', '.join(map(str, results['seeds']))}", "",
        f"Generated by: {command}", "",
        "**Measures.** *Strict SR*: successes over every test episode, those cut off at the step limit "
        "counted as failures. *Paper SR*: successes over the episodes that finished, as the paper counts "
        "(episodes at the step limit left out; in the grid world: shortest-path successes over the episodes "
        "that reached the goal). Per run: *best epoch by paper SR* = the test epoch with the highest paper SR "
        "(then OR, then the earlier), with that epoch's *OR*; *best epoch by strict SR* = the evaluator's best "
        "agent (highest strict SR, then OR); *last 3* = mean strict SR of the last three test epochs; *final "
        f"agent* = the end-of-training agent on its final test of {min(final_episodes) if final_episodes else 'hundreds of'}+ "
        "episodes of the training targets, strict SR with its 95% Wilson interval, and its paper SR; *step "
        "limit* = share of the run's test episodes cut off at the step limit. **The paper's measure**, the "
        "only one beside the paper's figures: in target stacking the paper SR of the best epoch by paper SR; "
        "in the grid world, whose success ratio counts every test episode, the strict SR of the best epoch. "
        "**Our steady measure** (the final agent's strict SR) stands in tables of its own and is not "
        "comparable with the paper's. **Over seeds**: the mean and the IQM (mean of the middle 50% of the "
        f"runs; with fewer than 4 it is the mean) with 95% stratified-bootstrap percentile intervals "
        f"({b['resamples']:,} resamples, seed {b['seed']}); with 2 or 3 seeds such an interval is just the "
        "range of the seeds, crude (reproduce/stats.py); with 1 seed there is none. *P(X > Y)*: the chance "
        "that a run of X beats a run of Y on the same task (ties count half), averaged over tasks.", "",
        "Seeds per cell: " + ("; ".join(f"seed{'s' if ',' in k else ''} {k}: {', '.join(v)}" for k, v in by_seeds.items())
                              or "no runs yet") + ".", "",
    ] + _unfinished_lines(results["unfinished"])


def _unfinished_lines(unfinished: list[dict]) -> list[str]:
    if not unfinished:
        return []
    runs = ", ".join(f"`{u['cell']}` seed {u['seed']} ({u['env_steps']:,} steps)" for u in unfinished)
    return [f"Not finished, so in no figure: {runs}.", ""]


def _paper_table_lines(results: dict, table: str) -> list[str]:
    measure = paper_measure(table)
    rows = []
    for s in _shown_cells(results, table):
        n, paper = len(s["seeds"]), s["paper"] or {}
        ours = [_estimate(_of(s, measure), n), _estimate(_of(s, measure, "IQM"), n)]
        if table == "grid":
            rows.append([_task_label(table, s["task"]), s["column"], _number(paper.get("SR")), *ours, str(n)])
        else:
            rows.append([_task_label(table, s["task"]), s["column"], _number(paper.get("OR")),
                         _estimate(_of(s, "best_paper_OR"), n), _number(paper.get("SR")), *ours, str(n)])
    if table == "grid":
        intro = ("Beside the paper's figure, ours by the same measure: its success ratio counts every test "
                 "episode (the strict kind), so ours is the **strict SR of the best test epoch**, not our paper "
                 "SR, which in the grid world counts only the episodes that reached the goal.")
        header = ["grid", "agent", "paper SR", "ours: best-epoch strict SR, mean [95% CI]", "ours: IQM [95% CI]", "seeds"]
    else:
        intro = ("Beside the paper's figures, ours by the same measures: the **paper SR of the best test epoch "
                 "by paper SR** (success over finished episodes) and that epoch's OR.")
        header = ["blocks", "variant", "paper OR", "ours: OR of the best epoch by paper SR, mean [95% CI]", "paper SR",
                  "ours: best-epoch paper SR, mean [95% CI]", "ours: IQM [95% CI]", "seeds"]
    return [f"## {TABLES[table]}", "", intro, "", *_markdown_table(header, rows), ""]


def _steady_table_lines(results: dict, table: str) -> list[str]:
    other = _other_best_measure(table)
    rows = []
    for s in _shown_cells(results, table):
        n = len(s["seeds"])
        if not n:
            continue
        rows.append([_task_label(table, s["task"]), s["column"], _estimate(_of(s, STEADY), n),
                     _estimate(_of(s, STEADY, "IQM"), n), _estimate(_of(s, "final_paper_SR"), n),
                     _estimate(_of(s, other), n), _estimate(_of(s, "last3_strict_SR"), n),
                     *([_solved(s["targets_solved"], s["targets"])] if table == "stacking" else []),
                     "–" if s["step_limit_share"] is None else f"{s['step_limit_share']:.0%}",
                     "–" if s["env_steps"] is None else f"{s['env_steps']:,}",
                     "–" if s["wall_min"] is None else f"{s['wall_min']:.1f} min", str(n)])
    other_label = "best-epoch paper SR" if other == "best_paper_SR" else "best-epoch strict SR"
    header = ["grid" if table == "grid" else "blocks", "agent" if table == "grid" else "variant",
              "final agent strict SR, mean [95% CI]", "final agent strict SR, IQM [95% CI]",
              "final agent paper SR, mean [95% CI]", f"{other_label}, mean [95% CI]",
              "last 3 strict SR, mean [95% CI]", *([f"targets solved (final SR ≥ {SOLVED_SR}), mean"] if table == "stacking" else []),
              "step limit", "env steps", "wall", "seeds"]
    return ["### Steady measure (ours, not comparable with the paper's column)", "",
            *_markdown_table(header, rows, "No run yet."), ""]


def _over_tasks_lines(results: dict) -> list[str]:
    rows = [[TABLES[r["table"]].split(":")[0], r["column"], ", ".join(r["tasks"]), str(r["runs"]),
             *(_estimate(((r["measures"][m] or {}).get(statistic))) for m in r["measures"] for statistic in ("IQM", "mean"))]
            for r in results["over_tasks"]]
    header = ["table", "variant", "tasks", "runs", "paper's measure (ours): IQM [95% CI]", "paper's measure (ours): mean [95% CI]",
              "steady (ours, final agent strict SR): IQM [95% CI]", "steady (ours): mean [95% CI]"]
    return ["## Over tasks", "",
            "Every run of every task of one variant pooled, intervals by the stratified bootstrap (each task's "
            "runs resampled on their own). Variants that ran on different tasks are not comparable here.", "",
            *_markdown_table(header, rows, "No run yet."), ""]


def _improvement_lines(results: dict) -> list[str]:
    rows = [[TABLES[r["table"]].split(":")[0], f"{r['x']} > {r['y']}",
             r["tasks"][0] if len(r["tasks"]) == 1 else f"mean over {', '.join(r['tasks'])}",
             f"{r['seeds_x']} / {r['seeds_y']}", *(_estimate(e) for e in r["measures"].values())]
            for r in results["probability_of_improvement"]]
    header = ["table", "P(X > Y)", "task", "runs X / Y", "on the paper's measure (ours) [95% CI]",
              "on the steady measure (ours) [95% CI]"]
    return ["## Probability of improvement", "",
            "P(X > Y): the chance that a run of X scores above a run of Y on the same task (all pairs of "
            "seeds, ties count half); 0.50 = neither is better. Over tasks: the mean of the tasks' P, with a "
            "stratified bootstrap interval (the runs of X and of Y resampled within each task). The paper's "
            "measure is the best-epoch strict SR in the grid world and the best-epoch paper SR in target "
            "stacking; the steady measure is the final agent's strict SR.", "",
            *_markdown_table(header, rows, "None yet: no pair of X and Y ran on the same task."), ""]


def _ablation_lines(results: dict) -> list[str]:
    if not results["ablation"]:
        return []
    cells = results["cells"]
    bases = list(results["ablation"][0]["cells"])
    header = ["variant", "description"]
    for base in bases:
        header += [f"`{base}`: paper's measure, mean [95% CI]", "IQM [95% CI]", "steady (final strict SR), mean [95% CI]",
                   "targets solved, mean", "seeds", "Δ paper's measure [95% CI]", "Δ steady [95% CI]"]
    rows = []
    for r in results["ablation"]:
        row = [r["label"], r["description"]]
        for base in bases:
            s = cells.get(r["cells"][base]) if r["cells"][base] else None
            if s is None:
                row += ["–"] * 7
                continue
            measure, n = paper_measure(s["table"]), len(s["seeds"])
            difference = r["difference"].get(base, {})
            row += [_estimate(_of(s, measure), n), _estimate(_of(s, measure, "IQM"), n), _estimate(_of(s, STEADY), n),
                    _solved(s["targets_solved"], s["targets"]), str(n), _estimate(difference.get(measure), signed=True) if r["variant"] else "–",
                    _estimate(difference.get(STEADY), signed=True) if r["variant"] else "–"]
        rows.append(row)
    return ["## Sensitivity (ablation)", "",
            "Each variant changes one thing of the profile in a base cell. Δ = the variant's mean minus the "
            "base cell's (*profile as is*), its interval from resampling the seeds of each on their own.", "",
            *_markdown_table(header, rows), ""]


def _runs_lines(results: dict, table: str) -> list[str]:
    measure, stacking = paper_measure(table), table == "stacking"
    mark = {m: " (the paper's measure)" if m == measure else "" for m in MEASURES}
    header = ["cell", "seed", "best epoch by paper SR", f"paper SR{mark['best_paper_SR']} (successes of finished episodes)", *(["OR"] if stacking else []),
              "best epoch by strict SR", f"strict SR{mark['best_strict_SR']}", "last 3 strict SR",
              "final agent strict SR [95% Wilson]", "final agent paper SR",
              *([f"targets solved (final SR ≥ {SOLVED_SR})"] if stacking else []), "final test episodes", "step limit",
              "env steps", "wall"]
    rows = []
    for s in results["cells"].values():
        if s["table"] != table:
            continue
        for r in results["runs"][s["name"]]:
            ci = r["final_strict_SR_CI"]
            finished = (f" ({r['best_paper_successes']} of {r['best_paper_finished']})"
                        if None not in (r.get("best_paper_successes"), r.get("best_paper_finished")) else "")
            rows.append([f"`{s['name']}`", str(r["seed"]), str(r["best_paper_epoch"]), _number(r["best_paper_SR"]) + finished,
                         *([_number(r["best_paper_OR"])] if stacking else []), str(r["best_strict_epoch"]),
                         _number(r["best_strict_SR"]), _number(r["last3_strict_SR"]),
                         _number(r["final_strict_SR"]) + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""),
                         _number(r["final_paper_SR"]),
                         *([_solved(r.get("final_targets_solved"), len(r.get("final_SR_by_target") or {}))] if stacking else []),
                         str(r["final_episodes"] or "–"), f"{r['step_limit_share']:.0%}",
                         f"{r['env_steps']:,}", "–" if r["wall_s"] is None else f"{r['wall_s'] / 60:.1f} min"])
    if not rows:
        return []
    return [f"### Runs: {TABLES[table].split(': ')[1] if table in TABLES else table}", "", *_markdown_table(header, rows), ""]


def _other_agents_lines(results: dict) -> list[str]:
    rows = [(f"`{name}` seed {r['seed']}: {a['label']}", a["targets"], a)
            for name, rs in results["runs"].items() for r in rs for a in r["other_agents"]]
    if not rows:
        return []
    return ["## Other agents (test-time aids; not compared with the paper)", "", *test_table(rows), ""]


def _commands_lines(results: dict) -> list[str]:
    lines = ["## Commands", ""]
    for name, rs in results["runs"].items():
        for r in rs:
            if r["command_line"]:
                wall = "" if r["wall_s"] is None else f" ({r['wall_s'] / 60:.1f} min)"
                made = f", commit `{r['commit']}`" if r.get("commit") else ""
                made += f", {r['machine']}" if r.get("machine") else ""
                lines.append(f"- `{name}` seed {r['seed']}: `{r['command_line']}`{wall}{made}")
    return lines


def render_markdown(results: dict) -> list[str]:
    lines = _header_lines(results)
    for table in TABLES:
        lines += _paper_table_lines(results, table) + _steady_table_lines(results, table)
    lines += _over_tasks_lines(results) + _improvement_lines(results) + _ablation_lines(results)
    lines += ["## Runs", ""]
    for table in dict.fromkeys([*TABLES, *(s["table"] for s in results["cells"].values())]):  # and any other a sweep has
        lines += _runs_lines(results, table)
    return lines + _other_agents_lines(results) + _commands_lines(results)


# --- learning curves --------------------------------------------------------------------------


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
