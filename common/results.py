"""A run's test-epoch results (``<run-dir>/evaluations.jsonl``): reading them, and the best one.

The evaluator writes one JSON line per test epoch (fsynced before it is published); the
launcher, the report and a restarted evaluator read them back here, so they all agree on
which epoch is the best.
"""
from __future__ import annotations

import json
import os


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


def best_evaluation(results: list[dict]) -> dict | None:
    """The best of a run's test epochs, as the evaluator chose it."""
    best = None
    for result in results:
        if best is None or rank(result) > rank(best):
            best = result
    return best
