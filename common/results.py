"""A run's test results: success rates, reading ``evaluations.jsonl``, and the best epoch.

The evaluator writes one JSON line per test epoch (fsynced before it is published); the
launcher, the report and a restarted evaluator read them back here, so they all agree on
which epoch is the best.

Two success rates, because the paper and a step limit disagree on what an episode is:

* **strict SR** (``SR``): successes / every episode that ended in the test, episodes cut off
  at the step limit (``reason == "truncated"``) included, as failures. This is ours, and the
  one that chooses the best agent.
* **paper SR** (``SR_paper``): successes / episodes that *finished* (success, collision,
  collapse, mismatch; in the grid world, reaching the goal). The paper counts success "over the
  total number of episodes finished in the test epoch", and its stacking episodes have no
  step limit, so an episode that loops never finishes and never counts. Always >= strict SR.

An episode still running when a test epoch's step budget runs out counts in neither.
"""
from __future__ import annotations

import json
import math
import os

TRUNCATED = "truncated"  # the environments' reason for an episode cut off at the step limit


def success_rates(episodes) -> dict:
    """Strict and paper SR of ended episodes (dicts with ``success`` and ``reason``).

    Returns ``SR``, ``SR_paper``, ``episodes`` (all ended), ``finished`` (not truncated) and
    ``successes``; a rate with an empty denominator is 0.0.
    """
    n = finished = successes = 0
    for e in episodes:
        n += 1
        successes += bool(e["success"])
        finished += e["reason"] != TRUNCATED
    return {"SR": successes / n if n else 0.0, "SR_paper": successes / finished if finished else 0.0,
            "episodes": n, "finished": finished, "successes": successes}


def paper_sr(result: dict) -> float:
    """A test result's paper SR; recomputed from its reason counts for results written before
    ``SR_paper`` was recorded."""
    if "SR_paper" in result:
        return result["SR_paper"]
    n = result["episodes"]
    finished = n - result.get("reasons", {}).get(TRUNCATED, 0)
    return result["SR"] * n / finished if finished else 0.0


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95% at z = 1.96); (0, 1) when n = 0.

    Unlike the normal approximation it stays inside [0, 1] and is sensible at SR 0 or 1.
    """
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in 0..{n}, got {successes}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


FINAL_TEST_FILE = "final_test.json"


def final_test_done(run_dir: str, final_epoch: int) -> bool:
    """Whether ``<run-dir>/final_test.json`` holds the final test of a run whose final epoch is
    ``final_epoch`` (a run continued with a larger budget ends later, and tests again)."""
    try:
        with open(os.path.join(run_dir, FINAL_TEST_FILE)) as f:
            return json.load(f).get("epoch") == final_epoch
    except (OSError, ValueError, AttributeError):
        return False


def read_final_test(run_dir: str) -> dict | None:
    try:
        with open(os.path.join(run_dir, FINAL_TEST_FILE)) as f:
            report = json.load(f)
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) else None


def read_evaluations(path: str) -> list[dict]:
    """The test epochs recorded in an ``evaluations.jsonl`` (a line cut short by a crash is skipped)."""
    results = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    result = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(result, dict) and isinstance(result.get("epoch"), int):
                    results.append(result)
    return results


def rank(result: dict) -> tuple[float, float]:
    """Higher is better: SR, then OR. On a tie the earlier epoch stays the best."""
    return result["SR"], result["OR"] if result["OR"] is not None else 0.0


def trained(result: dict) -> bool:
    """Whether a test epoch tested weights the learner had trained (``learner_updates`` > 0):
    the evaluator tests whatever weights it holds, and early in a run, or after a restart,
    that can be the untrained network. Such an epoch stays on the curve but is never the best
    agent. (Results written before the field was recorded count as trained.)"""
    return result.get("learner_updates", 1) > 0


def best_evaluation(results: list[dict]) -> dict | None:
    """The best of a run's trained test epochs, as the evaluator chose it."""
    best = None
    for result in results:
        if trained(result) and (best is None or rank(result) > rank(best)):
            best = result
    return best


def test_table(rows) -> list[str]:
    """A Markdown table of tests: ``rows`` of (agent, target set, test result) with the fields
    ``evaluator.testing.summarize`` gives."""
    lines = ["| agent | targets | episodes | SR strict (95% CI) | SR paper (95% CI) | OR | step limit |",
             "|---|---|---|---|---|---|---|"]
    for agent, targets, t in rows:
        n = t["episodes"]
        truncated = t.get("reasons", {}).get(TRUNCATED, 0)
        lo, hi = t["SR_CI"]
        plo, phi = t["SR_paper_CI"]
        lines.append(f"| {agent} | {targets} | {n} | {t['SR']:.3f} ({lo:.2f}-{hi:.2f}) | "
                     f"{t['SR_paper']:.3f} ({plo:.2f}-{phi:.2f}) | "
                     f"{'-' if t.get('OR') is None else format(t['OR'], '.3f')} | {truncated / n if n else 0:.0%} |")
    return lines


# -- a test epoch in words: the launcher's end-of-run lines, launcher.status and the evaluator's log
def describe_rates(result: dict) -> str:
    """A test result's success rates and overlap: ``SR x (paper's SR y), OR z`` (strict SR, the
    paper's, and OR where the task measures one; the grid world does not)."""
    text = f"SR {result['SR']:.3f} (paper's SR {paper_sr(result):.3f})"
    return text if result.get("OR") is None else f"{text}, OR {result['OR']:.3f}"


def describe_test_epoch(result: dict, label: str = "epoch", weights: bool = False) -> str:
    """One test epoch (a line of ``evaluations.jsonl`` or an ``evaluation`` message) in words:
    ``<label> E at S steps: SR x (paper's SR y), OR z over N episodes``, then with ``weights``
    `` (weights vW)``, and ``; held-out T: SR ...`` where the run tests a held-out set too."""
    text = (f"{label} {result['epoch']} at {result['env_steps']:,} steps: {describe_rates(result)} "
            f"over {result['episodes']} episodes")
    if weights:
        text += f" (weights v{result['weight_version']})"
    held = result.get("heldout")
    if isinstance(held, dict) and isinstance(held.get("SR"), (int, float)):
        text += f"; held-out {held.get('targets')}: {describe_rates(held)}"
    return text


def describe_best(best: dict | None) -> str:
    """The best epoch (``best_evaluation``'s choice) in words; ``None``: no trained epoch yet."""
    if best is None:
        return "best epoch: none (no test epoch had trained weights)"
    return f"best epoch {best['epoch']}: {describe_rates(best)}"
