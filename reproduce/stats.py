"""Aggregates over seeds and tasks with bootstrap intervals, the way rliable computes them.

After Agarwal et al. 2021, "Deep Reinforcement Learning at the Edge of the Statistical
Precipice" (github.com/google-research/rliable), in numpy alone:

* **IQM**, the interquartile mean: the mean of the middle 50% of the scores, 25% cut from
  each end (``scipy.stats.trim_mean(x, 0.25)``: ``int(0.25 * n)`` scores off each end). With
  fewer than 4 scores nothing is cut, and the IQM *is* the mean.
* **Stratified bootstrap**: a task (a cell: one environment, one agent) is a stratum. One
  resample draws, with replacement, as many runs as each stratum has from that stratum alone,
  independently of the others, and computes the aggregate over all of them; for one cell this
  is the plain bootstrap over its seeds. A statistic of two samples (X against Y) resamples
  each sample's strata independently too. The interval is the percentile interval of
  ``RESAMPLES`` resamples, drawn from a generator seeded with ``SEED``, so the same runs
  always give the same report.
* **Probability of improvement**, P(X > Y) in a task: the share of all pairs (run i of X,
  run j of Y) with x_i > y_j, ties counting one half. Over several tasks: the mean of the
  tasks' P(X > Y). 0.5 = neither is better; it says how often, not by how much.

Aggregating over tasks pools their runs (rliable's IQM over a runs x tasks score matrix), so a
task with more seeds weighs more; runs of different tasks are best compared at the same count.

What an interval over a few seeds means: little. The bootstrap knows only the seeds it is
given. Over 2 or 3 seeds the 95% interval of the mean is exactly the range of the seeds'
values (a resample of all-lowest or all-highest runs has chance 1/n^n >= 1/27 > 2.5%), i.e.
the min-max spread under another name, and its true coverage is well under 95%: the seeds
never ran show up nowhere. Read it as "these seeds ranged so far", not as where the agent's
mean lies with 95% confidence. It grows honest only from some 5-10 seeds per cell. With a
single run in a stratum there is nothing to resample: no interval is given at all.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

RESAMPLES = 10_000
SEED = 0  # fixed, so that the report is reproducible
CONFIDENCE = 0.95

Scores = Sequence[float]


@dataclasses.dataclass(frozen=True)
class Estimate:
    value: float  # the statistic of the runs as they are
    interval: tuple[float, float] | None  # None: a stratum with a single run, nothing to resample
    runs: int  # the runs that went in, over every stratum of every sample

    def as_json(self) -> dict:
        return {"value": self.value, "CI": None if self.interval is None else list(self.interval), "n": self.runs}


def mean(scores: np.ndarray) -> np.ndarray:
    """The mean along the last axis (one row per resample)."""
    return np.mean(scores, axis=-1)


def iqm(scores: np.ndarray) -> np.ndarray:
    """The interquartile mean along the last axis, as ``scipy.stats.trim_mean(x, 0.25)``."""
    ordered = np.sort(np.asarray(scores, dtype=float), axis=-1)
    n = ordered.shape[-1]
    cut = int(0.25 * n)
    return ordered[..., cut : n - cut].mean(axis=-1)


def bootstrap(statistic: Callable[..., np.ndarray], samples: Sequence[Sequence[Scores]]) -> Estimate:
    """A statistic with its stratified-bootstrap percentile interval.

    ``samples``: one or more samples (X, Y, ...), each a list of strata (tasks), each the scores
    of its runs. ``statistic`` gets one argument per sample, a list of 2-D arrays (resamples x
    runs of that stratum), and returns one value per resample (row).
    """
    strata = [[np.asarray(runs, dtype=float) for runs in sample] for sample in samples]
    if not all(strata) or any(s.ndim != 1 or s.size == 0 for sample in strata for s in sample):
        raise ValueError("every sample needs at least one stratum, and every stratum at least one run")
    value = float(statistic(*[[s[None, :] for s in sample] for sample in strata])[0])
    runs = sum(s.size for sample in strata for s in sample)
    if min(s.size for sample in strata for s in sample) < 2:
        return Estimate(value, None, runs)
    rng = np.random.default_rng(SEED)
    resampled = [[s[rng.integers(0, s.size, size=(RESAMPLES, s.size))] for s in sample] for sample in strata]
    tail = 50 * (1 - CONFIDENCE)
    low, high = np.percentile(statistic(*resampled), [tail, 100 - tail])
    return Estimate(value, (float(low), float(high)), runs)


def aggregate(statistic: Callable[[np.ndarray], np.ndarray], tasks: Sequence[Scores]) -> Estimate:
    """``statistic`` (``mean``, ``iqm``) over every run of every task, with its interval."""
    return bootstrap(lambda strata: statistic(np.concatenate(strata, axis=-1)), [tasks])


def _improvement_in_task(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of one task, per resample: x (resamples x runs of X) against y (resamples x runs of Y)."""
    xs, ys = x[:, :, None], y[:, None, :]
    return ((xs > ys) + 0.5 * (xs == ys)).mean(axis=(1, 2))


def probability_of_improvement(x_tasks: Sequence[Scores], y_tasks: Sequence[Scores]) -> Estimate:
    """P(X > Y) averaged over tasks; ``x_tasks[k]`` and ``y_tasks[k]`` are the runs of task k."""
    if len(x_tasks) != len(y_tasks):
        raise ValueError(f"X has {len(x_tasks)} tasks, Y {len(y_tasks)}")
    return bootstrap(lambda xs, ys: np.mean([_improvement_in_task(x, y) for x, y in zip(xs, ys)], axis=0),
                     [x_tasks, y_tasks])


def difference_of_means(x: Scores, y: Scores) -> Estimate:
    """mean(x) - mean(y) of one task, the runs of each resampled independently."""
    return bootstrap(lambda xs, ys: mean(xs[0]) - mean(ys[0]), [[x], [y]])
