"""One acting loop for actors and the evaluator (after Acme's ``EnvironmentLoop``).

policy -> environment -> observers. ``step(epsilon)`` acts once with the ``Policy``, steps the
environment and hands the ``Step`` to every observer; when the step ends the episode it
returns the episode's one typed ``EpisodeResult`` (and ``None`` otherwise). The caller then
publishes what it wants about the episode and calls ``reset()`` for the next one, so the
observers still hold the finished episode while it does.

Observers are objects with ``begin(obs)`` (the first observation of an episode, a dict with
``observation``, ``desired_goal``, ``achieved_goal``) and ``step(step)``: the actor's n-step
adder and the episode log (``common.episode_buffer``) are two. What a policy and an observer
must offer is declared in ``common.interfaces`` (``ActingPolicy``, ``EpisodeObserver``).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Iterable, NamedTuple

import numpy as np

from common.interfaces import ActingPolicy, EpisodeObserver


class Step(NamedTuple):
    """One environment step as observers see it."""

    action: int
    reward: float
    next_obs: dict
    terminated: bool
    truncated: bool
    info: dict
    q: np.ndarray  # the Q-values the policy acted on


@dataclasses.dataclass
class EpisodeResult:
    """How an episode went; ``fields()`` is its wire form (``wire.EPISODE_FIELDS``).

    number: finished episodes of this loop before this one (0, 1, 2, ...).
    OR: the final overlap ratio (stacking), None where the task has none (grid world).
    epsilon: the exploration of the episode's last step.
    source_start: when this process started (ns): tells its episodes from a predecessor's.
    extra: what the caller adds (``global_step`` for actors, ``epoch`` for the evaluator).
    """

    number: int
    return_: float
    length: int
    success: bool
    OR: float | None
    reason: str
    target: str
    epsilon: float
    weight_version: int
    source_start: int
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    def fields(self) -> dict[str, Any]:
        return {"return": self.return_, "length": self.length, "success": self.success, "OR": self.OR,
                "reason": self.reason, "target": self.target, "epsilon": self.epsilon,
                "weight_version": self.weight_version, "source_start": self.source_start, **self.extra}


class EnvironmentLoop:
    def __init__(self, env, policy: ActingPolicy, rng: np.random.Generator,
                 observers: Iterable[EpisodeObserver | None] = (), source_start: int = 0):
        self.env, self.policy, self.rng = env, policy, rng
        self.observers = [o for o in observers if o is not None]
        self.source_start = source_start
        self.finished = 0  # episodes ended so far
        self.steps = 0  # environment steps so far
        self.obs: dict | None = None

    def reset(self, seed: int | None = None, options: dict | None = None) -> None:
        """Start an episode (an unfinished one is dropped); ``options`` go to ``env.reset``
        (``{"target": name}`` picks a stacking target)."""
        self.obs, _ = self.env.reset(seed=seed, options=options)
        self._return, self._length = 0.0, 0
        for observer in self.observers:
            observer.begin(self.obs)

    def step(self, epsilon: float) -> EpisodeResult | None:
        obs = self.obs
        action, q = self.policy.act(obs["observation"], obs["desired_goal"], epsilon, self.rng)
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        step = Step(action, float(reward), next_obs, bool(terminated), bool(truncated), info, q)
        for observer in self.observers:
            observer.step(step)
        self._return += step.reward
        self._length += 1
        self.steps += 1
        self.obs = next_obs
        if not (terminated or truncated):
            return None
        result = EpisodeResult(
            number=self.finished, return_=self._return, length=self._length, success=bool(info.get("success")),
            OR=None if info.get("OR") is None else float(info["OR"]), reason=str(info.get("reason", "")),
            target=str(info.get("target", "")), epsilon=float(epsilon), weight_version=self.policy.version,
            source_start=self.source_start)
        self.finished += 1
        return result

