"""Acting with the learner's latest weights: what actors and the evaluator share.

``Policy`` holds a local copy of the Q network, follows the ``weights`` broadcast (keeping
only the newest message: a slow actor skips versions rather than queueing them), and acts
epsilon-greedily. Weights that do not fit (another architecture, tensors of other names or
shapes, NaN or inf, a bad checksum) are dropped and counted, and the policy keeps the weights
it had. Weights are ordered by (incarnation, version): a restarted learner's count starts
again from its checkpoint, under a newer incarnation (see learner/service.py). An
incarnation is the learner's start time, so one from further ahead than clocks drift apart
(``MAX_CLOCK_AHEAD_NS``) is dropped and counted: followed, a forged 2^62 would win over every
real broadcast forever. (Where anyone may publish weights, a forger with a plausible
incarnation still wins until the learner restarts: docs/SECURITY.md.)

Without a bus (``bus=None``) a policy acts with the weights of a saved agent (``load_state`` of a
``common.checkpoint.SavedAgent`` from ``best.pt``, ``final.pt`` or a learner checkpoint), as
``python -m evaluator.evaluate`` does.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from common.bus import Bus
from common.checkpoint import SavedAgent
from common.contract import DataContract
from common.networks import build_network, load_weights, q_function

log = logging.getLogger(__name__)

MAX_CLOCK_AHEAD_NS = 10 * 60 * 10**9  # ten minutes: more than hosts' clocks drift apart


class Policy:
    def __init__(self, config, bus: Bus | None):
        contract = DataContract.from_config(config)
        self.net = build_network(config, contract.observation_shape, contract.n_actions).eval()
        self.q = q_function(self.net)
        self.n_actions = contract.n_actions
        self.bus = bus
        self.version = 0
        self.incarnation = -1
        self.updates = 0
        self.load_latency: float | None = None
        self.inbox = None if bus is None else bus.subscribe(bus.keys.weights, "weights", latest_only=True)

    def load_state(self, agent: SavedAgent) -> None:
        """Act with a saved agent's weights (``agent.online``, checked against ``agent.arch``)."""
        if agent.arch != self.net.arch:
            raise ValueError(f"the saved agent is a {agent.arch}, this configuration builds a {self.net.arch}")
        self.net.load_state_dict(agent.online)
        self.q = q_function(self.net)
        self.version = agent.version

    def _load(self, message: dict) -> bool:
        if (message["incarnation"], message["version"]) <= (self.incarnation, self.version):
            return False
        ahead = message["incarnation"] - time.time_ns()
        if ahead > MAX_CLOCK_AHEAD_NS:
            self.bus.drop("future_incarnation", f"weights of a learner started {ahead / 1e9:,.0f} s from now")
            return False
        try:
            load_weights(self.net, message)
            self.q = q_function(self.net)
        except ValueError as error:
            self.bus.drop("bad_weights", f"weights version {message['version']}: {error}")
            return False
        self.incarnation, self.version, self.updates = message["incarnation"], message["version"], message["updates"]
        self.load_latency = time.time() - message["sent_at"]
        return True

    def fetch_latest(self, timeout: float = 1.0) -> bool:
        """Ask the learner for its current weights (for a late joiner)."""
        if self.bus is None:
            return False
        message = self.bus.ask(self.bus.keys.weights_latest, "weights", timeout=timeout)
        return message is not None and self._load(message)

    def refresh(self) -> bool:
        """Load the newest broadcast weights, if any arrived; True when they changed."""
        message = None if self.inbox is None else self.inbox.latest()
        return message is not None and self._load(message)

    def act(self, obs: np.ndarray, goal: np.ndarray, epsilon: float, rng: np.random.Generator):
        """(action, Q-values): random with probability epsilon, else greedy (ties: lowest)."""
        q = self.q(obs, goal)
        if rng.random() < epsilon:
            return int(rng.integers(self.n_actions)), q
        return int(np.argmax(q)), q
