"""What a test is: which episodes the evaluator runs, and what it reports about them.

A test runs an agent on one target set at a fixed exploration (``eval_epsilon``), in one of
two ways:

* **by steps** (``episodes_per_target = 0``, the paper's protocol): ``steps`` environment
  steps, each episode's target drawn at random. Every episode that ends counts; one still
  running when the steps run out is dropped. A 1,000-step stacking test holds only 10-25
  episodes, so its SR moves by 0.2-0.4 from one test epoch to the next.
* **by episodes** (``episodes_per_target = k``): ``k`` episodes of every target of the set,
  in the set's order: the same targets the same number of times in every test, each episode
  run to its end (success, failure or the step limit). The grid world has no named targets:
  there, ``k`` episodes with random goals.

``summarize`` turns the ended episodes into a test result: both success rates
(``common.results``: strict ``SR`` and the paper's ``SR_paper``) with 95% Wilson intervals,
OR (the mean final overlap ratio, stacking only), mean return and length, the count of each
way an episode ended (``reasons``) and the strict SR of each target.

``LoopBreaker`` is an optional test-time change to the agent itself (``python -m
evaluator.evaluate --break-loops``), not to how it is measured: a greedy policy in this
deterministic task that comes back to a state it was in will go round the same loop until
the step limit, so the breaker remembers, per episode, the actions taken in each state and on
a return takes the best-valued action not yet tried there.

``Ensemble`` is another test-time agent (``--ensemble``): several saved agents of the same
task acting together, greedy on the mean of their Q-values, the usual way to combine
value-based agents. Its cost is the training of every member; a table that reports one says
how many members it has.
"""
from __future__ import annotations

import collections
import math
from typing import Callable

import numpy as np

from common.environment_loop import EnvironmentLoop, EpisodeResult
from common.interfaces import ActingPolicy
from common.results import success_rates, wilson_interval


class LoopBreaker:
    """A policy (``act``) and an observer (``begin``) around a ``Policy``: greedy choices avoid
    actions already taken in the same state of this episode (its observation: the goal stays
    the same within an episode, and ``begin`` forgets), best Q-value first; when every action
    was tried there, the greedy one. Exploration (epsilon) is the wrapped policy's, unchanged.
    ``breaks`` counts the choices it changed."""

    def __init__(self, policy: ActingPolicy):
        self.policy, self.tried, self.breaks = policy, {}, 0

    @property
    def version(self) -> int:
        return self.policy.version

    def begin(self, obs) -> None:
        self.tried = {}

    def step(self, step) -> None:
        pass

    def act(self, obs, goal, epsilon: float, rng):
        action, q = self.policy.act(obs, goal, epsilon, rng)
        tried = self.tried.setdefault(obs.tobytes(), set())
        if action in tried:
            untried = [a for a in sorted(range(len(q)), key=lambda a: -q[a]) if a not in tried]
            if untried:
                action = untried[0]
                self.breaks += 1
        tried.add(action)
        return action, q


class Ensemble:
    """A policy that acts on the mean of its members' Q-values (``Policy`` objects of one
    task: the same actions and the same reward, so their values are on one scale); epsilon
    exploration as a single policy does. The loop breaker can wrap it like any policy."""

    def __init__(self, members):
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two agents, got {len(members)}")
        counts = {m.n_actions for m in members}
        if len(counts) > 1:
            raise ValueError(f"ensemble members have different numbers of actions: {sorted(counts)}")
        self.members, self.n_actions, self.version = list(members), members[0].n_actions, 0

    def act(self, obs, goal, epsilon: float, rng):
        q = np.mean([member.q(obs, goal) for member in self.members], axis=0)
        if rng.random() < epsilon:
            return int(rng.integers(self.n_actions)), q
        return int(np.argmax(q)), q


def agent_loop(env, policy: ActingPolicy, rng, break_loops: bool = False) -> EnvironmentLoop:
    """The loop a test runs ``policy`` in; with ``break_loops`` the policy wrapped in a fresh
    ``LoopBreaker``, which acts and observes (its count: ``loop.policy.breaks``)."""
    if not break_loops:
        return EnvironmentLoop(env, policy, rng)
    breaker = LoopBreaker(policy)
    return EnvironmentLoop(env, breaker, rng, observers=[breaker])


def target_names(env) -> tuple[str, ...]:
    """The names of a stacking environment's targets, in order; () for the grid world (no named targets)."""
    return tuple(t.name for t in getattr(env.unwrapped, "targets", ()))


def episodes_per_target_for(episodes: int, n_targets: int) -> int:
    """Episodes per target so that a test of every target holds at least ``episodes``."""
    if episodes < 1 or n_targets < 1:
        raise ValueError(f"need episodes >= 1 and targets >= 1, got {episodes} and {n_targets}")
    return math.ceil(episodes / n_targets)


def run_test(loop: EnvironmentLoop, epsilon: float, *, seed: int, steps: int = 0, episodes_per_target: int = 0,
             targets: tuple[str, ...] = (), on_episode: Callable[[EpisodeResult], None] | None = None,
             tick: Callable[[], None] | None = None) -> list[dict]:
    """Run one test (see the module docstring); the ended episodes' fields, in order.

    ``on_episode`` sees each ended episode while the loop's observers still hold it (the
    evaluator publishes it there); ``tick`` is called after every episode (a heartbeat).
    """
    if (steps > 0) == (episodes_per_target > 0):
        raise ValueError(f"give steps or episodes_per_target (one of them > 0), got {steps} and {episodes_per_target}")
    ended: list[dict] = []

    def finish(result: EpisodeResult) -> None:
        ended.append(result.fields())
        if on_episode is not None:
            on_episode(result)
        if tick is not None:
            tick()

    if steps:
        loop.reset(seed=seed)  # an episode left over from the last test is dropped
        for _ in range(steps):
            result = loop.step(epsilon)
            if result is not None:
                finish(result)
                loop.reset()
        return ended
    schedule = [name for name in targets for _ in range(episodes_per_target)] or [None] * episodes_per_target
    for i, target in enumerate(schedule):
        loop.reset(seed=seed if i == 0 else None, options=None if target is None else {"target": target})
        result = None
        while result is None:  # every environment here has a step limit: the episode ends
            result = loop.step(epsilon)
        finish(result)
    return ended


def summarize(episodes: list[dict], with_or: bool) -> dict:
    """A test's result from its ended episodes (see the module docstring)."""
    rates = success_rates(episodes)
    n = rates["episodes"]
    per_target = collections.defaultdict(list)
    for e in episodes:
        per_target[e["target"]].append(e["success"])
    ors = [e["OR"] for e in episodes if e["OR"] is not None]
    return {
        **rates,
        "SR_CI": list(wilson_interval(rates["successes"], n)),
        "SR_paper_CI": list(wilson_interval(rates["successes"], rates["finished"])),
        "OR": (sum(ors) / len(ors) if ors else 0.0) if with_or else None,
        "mean_return": sum(e["return"] for e in episodes) / n if n else 0.0,
        "mean_length": sum(e["length"] for e in episodes) / n if n else 0.0,
        "reasons": dict(collections.Counter(e["reason"] for e in episodes)),
        "SR_by_target": {t: sum(v) / len(v) for t, v in sorted(per_target.items())},
    }
