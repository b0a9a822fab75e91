"""The generalisation table: saved agents' tests on held-out targets and on new shapes.

    python -m tools.generalisation results/generalisation

Reads every ``*.json`` written by ``python -m evaluator.evaluate ... --json`` under the
directory (one test of one agent, or of an ensemble, on ``random-N-heldout`` and
``random-N-novel``) and prints a Markdown table: per test, strict SR with its 95% Wilson
interval on the held-out set, split into the held-out targets that are sideways translations
of training targets and those of shapes the training set lacks (``envs.targets.translations_of``),
and on the new-shape set ``random-N-novel``. The split uses the per-target SRs: every target of
a test had the same number of episodes, so a subset's SR is the mean of its targets' SRs.
Then, per recipe and test, the mean over seeds with its stratified-bootstrap interval
(``reproduce.stats``; over 2-3 seeds that interval is the seeds' range).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
from collections import defaultdict

from common.results import wilson_interval
from reproduce import stats


def _subset(result: dict, names: set[str]) -> tuple[float, int] | None:
    """SR and episodes of the result's targets in ``names`` (equal episodes per target)."""
    by_target = result["SR_by_target"]
    chosen = [sr for name, sr in by_target.items() if name in names]
    if not chosen:
        return None
    return sum(chosen) / len(chosen), result["episodes_per_target"] * len(chosen)


def _cell(sr_n: tuple[float, int] | None) -> str:
    if sr_n is None:
        return "–"
    sr, n = sr_n
    low, high = wilson_interval(round(sr * n), n)
    return f"{sr:.2f} ({low:.2f}-{high:.2f}), {n}"


def _test_name(result: dict) -> str:
    greedy = "greedy" if result["epsilon"] == 0 else f"ε {result['epsilon']:g}"
    return greedy + (" + loop breaker" if result["break_loops"] else "")


def _recipe(agent: str) -> tuple[str, str]:
    """(recipe, seeds) from an agent's path, ``<dir>/random-2-egocentric-s0/final.pt``, or from
    an ensemble's label, ``ensemble of 2 (<path>, <path>)``."""
    members = re.fullmatch(r"ensemble of \d+ \((.*)\)", agent)
    agents = members.group(1).split(", ") if members else [agent]
    runs = [os.path.basename(os.path.dirname(a)) for a in agents]
    found = [re.fullmatch(r"(.+)-s(\d+)", r) for r in runs]
    if not all(found):
        return " + ".join(runs), ""
    recipes = {m.group(1) for m in found}
    seeds = "+".join(m.group(2) for m in found)
    return (next(iter(recipes)) + (" (ensemble)" if len(found) > 1 else "")), seeds


def rows(directory: str):
    from envs.targets import get_target_set, translations_of

    shifted: dict[str, set[str]] = {}
    for path in sorted(glob.glob(os.path.join(directory, "**", "*.json"), recursive=True)):
        try:
            results = json.load(open(path))
        except (OSError, json.JSONDecodeError):
            continue
        if not (isinstance(results, list) and results and all("SR_by_target" in r for r in results)):
            continue  # not a test file
        by_set = {r["targets"]: r for r in results}
        held = next((r for name, r in by_set.items() if name.endswith("-heldout")), None)
        novel = next((r for name, r in by_set.items() if name.endswith("-novel")), None)
        if held is None or novel is None:
            continue
        n = re.search(r"random-(\d+)-", held["targets"]).group(1)
        if n not in shifted:
            train = get_target_set(f"random-{n}")
            shifted[n] = {t.name for t in translations_of(get_target_set(f"random-{n}-heldout"), train)}
        held_names = set(held["SR_by_target"])
        recipe, seed = _recipe(held["agent"])
        yield {
            "recipe": recipe, "seed": seed, "test": _test_name(held), "blocks": n,
            "heldout": (held["SR"], held["episodes"]),
            "heldout_shifted": _subset(held, shifted[n] & held_names),
            "heldout_new": _subset(held, held_names - shifted[n]),
            "novel": (novel["SR"], novel["episodes"]),
            "novel_targets": len(novel["SR_by_target"]),
        }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", help="a directory of evaluator.evaluate --json files (searched recursively)")
    args = parser.parse_args(argv)
    found = list(rows(args.directory))
    if not found:
        raise SystemExit(f"error: no test of random-N-heldout and random-N-novel under {args.directory}")
    print("Strict SR (95% Wilson interval), episodes. *shifts*: held-out targets that are sideways translations "
          "of training targets; *new shapes*: the other held-out targets; *novel*: `random-N-novel`.\n")
    print("| recipe | seed | test | held-out, all | held-out, shifts | held-out, new shapes | novel (targets) |")
    print("|---|---|---|---|---|---|---|")
    groups = defaultdict(list)
    for r in sorted(found, key=lambda r: (r["blocks"], r["recipe"], r["test"], r["seed"])):
        print(f"| {r['recipe']} | {r['seed']} | {r['test']} | {_cell(r['heldout'])} | {_cell(r['heldout_shifted'])} | "
              f"{_cell(r['heldout_new'])} | {_cell(r['novel'])} ({r['novel_targets']}) |")
        if "ensemble" not in r["recipe"]:
            groups[(r["recipe"], r["test"])].append(r)
    print("\nMean over seeds [95% stratified-bootstrap interval; over 2-3 seeds, the seeds' range]:\n")
    print("| recipe | test | seeds | held-out, all | held-out, shifts | held-out, new shapes | novel |")
    print("|---|---|---|---|---|---|---|")
    for (recipe, test), members in groups.items():
        cells = []
        for key in ("heldout", "heldout_shifted", "heldout_new", "novel"):
            scores = [m[key][0] for m in members if m[key] is not None]
            if not scores:
                cells.append("–")
                continue
            estimate = stats.aggregate(stats.mean, [scores])
            interval = "" if estimate.interval is None else f" [{estimate.interval[0]:.2f}, {estimate.interval[1]:.2f}]"
            cells.append(f"{estimate.value:.2f}{interval}")
        print(f"| {recipe} | {test} | {len(members)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
