"""The seams between the parts: what a policy, an episode observer and a service must offer.

These are ``typing.Protocol`` s, checked by shape only (after Acme's ``core.Actor`` and
``VariableSource``): nothing inherits from them, and nothing checks them at run time. They
say what ``EnvironmentLoop``, the evaluator's test agents and ``common.service.serve`` rely
on, in one place, so that a new policy, observer or service knows what to provide.

* ``ActingPolicy``: ``common.policy.Policy`` (weights from the learner or a saved agent), and
  the evaluator's test-time agents ``Ensemble`` and ``LoopBreaker`` (``evaluator.testing``).
* ``EpisodeObserver``: the actor's ``ChunkPublisher`` (the n-step adder),
  ``common.episode_buffer.EpisodeBuffer`` (the episode log) and ``LoopBreaker``.
* ``Service``: ``ActorService``, ``LearnerService``, ``ReplayServer``, ``Evaluator``,
  ``Recorder``.
"""
from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

if TYPE_CHECKING:
    from common.environment_loop import Step


class ActingPolicy(Protocol):
    """Chooses actions; called once per environment step by ``EnvironmentLoop``."""

    @property
    def version(self) -> int:
        """The version of the weights it acts with now (the learner's count of published
        weights; a saved agent's when it was saved; 0 for untrained weights or an agent with no
        single version, such as an ensemble). Read when an episode ends, into its result's
        ``weight_version``: a policy may load newer weights between steps."""
        ...

    def act(self, obs: np.ndarray, goal: np.ndarray, epsilon: float,
            rng: np.random.Generator) -> tuple[int, np.ndarray]:
        """``(action, q)`` for the observation ``obs`` and the desired goal ``goal`` (images of
        the contract's shape). ``epsilon``: the probability of a uniformly random action;
        otherwise the policy's own choice (``Policy``: the greedy action, ties to the lowest).
        Randomness comes from ``rng`` only (the loop's, seeded). ``q``: the Q-values of every
        action the choice was made on, also when it was random (the observers log them)."""
        ...


class EpisodeObserver(Protocol):
    """Sees every episode of an ``EnvironmentLoop`` as it happens.

    There is no ``end``: an episode ends with the ``step`` whose ``terminated`` or
    ``truncated`` is set, and the observer keeps what it gathered until the next ``begin``
    (the loop's caller reads it there, e.g. the episode log it publishes). A ``begin`` before
    the episode ended abandons it (the loop was reset), and the observer starts afresh.
    """

    def begin(self, obs: dict) -> None:
        """The first observation of an episode, as ``env.reset`` returns it: a dict with
        ``observation``, ``desired_goal`` and ``achieved_goal``."""
        ...

    def step(self, step: Step) -> None:
        """One environment step: the action taken, the Q-values it was chosen on, and what the
        environment returned (``next_obs`` is the dict of the next observation)."""
        ...


class Service(Protocol):
    """One role of a run (replay, learner, actor, evaluator, recorder), run by
    ``common.service.serve`` in its own process or by ``launcher.together`` as a thread.
    ``serve`` also sends a last ``heartbeat.beat(stats, force=True)`` after ``run`` returns
    when the service has both attributes (every service here does)."""

    def run(self, stop: threading.Event, check_control: Callable[[], bool] = ...) -> None:
        """Work until ``stop`` is set or ``check_control()`` returns True (it reads the run's
        control messages, sets ``stop`` on a stop command and says whether it is set), or
        until the service's own work is done (an actor's budget, the evaluator's final test).
        Call both from every loop that can last, waiting loops included, and beat the
        service's ``StatsPublisher`` there too: a loop that does not is taken for hung and
        restarted. On its way out it saves and closes what it must (the learner's checkpoint,
        replay's snapshot, the recorder's files); the bus is its caller's to close.
        ``check_control`` defaults to one that never stops."""
        ...
