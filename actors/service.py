"""An actor: steps its own environment with the latest weights and feeds the replay server.

Each step: take new weights if a broadcast arrived, act epsilon-greedily, step, hand the step
to the n-step adder, and publish a chunk every ``send_every`` transitions and at episode end.
At episode end it publishes the episode's result on ``episodes`` and, unless episode logs are
off, the whole episode on ``episode_logs`` for the recorder.

Flow control: the replay server's ``flow`` message says how many more transitions it accepts
(its rate limiter's credit). The actor takes its share (credit / actors) and pauses when it
has used it, so a slow learner slows the actors instead of being outrun. Before the first
flow message (no replay server yet) it waits rather than publish into the void. It stops when
the replay server reports the run's ``total_steps`` environment steps stored, on a control
stop, or on SIGINT/SIGTERM. A restarted actor starts a fresh episode.

Epsilon follows the paper's schedule on the global step count (the environment steps replay
has stored, from ``flow``), or is fixed per actor with ``apex_epsilons``.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from actors.adder import NStepAdder
from common.bus import Bus
from common.config import TrainConfig
from common.contract import DataContract, frame_pool
from common.envs import shaping
from common.episode_buffer import EpisodeBuffer
from common.policy import Policy
from common.service import Heartbeat

log = logging.getLogger(__name__)


class ActorService:
    def __init__(self, config: TrainConfig, bus: Bus, index: int, ident: str | None = None,
                 log_episodes: bool = True, role: str = "actor"):
        self.config, self.bus, self.index = config, bus, index
        self.ident = ident or f"actor-{index}"
        self.role = role
        self.env = config.make_env()
        self.policy = Policy(config, self.env, bus)
        relabel = None
        if config.her:
            relabel = lambda prev, nxt, goal: shaping.shaped_reward(config.reward, prev, nxt, goal)  # noqa: E731
        self.adder = NStepAdder(config.n_step, config.gamma, relabel, pool=frame_pool(config))
        self.contract_tag = DataContract.from_config(config).tag
        self.rng = np.random.default_rng(config.actor_seed(index))
        self.flow_inbox = bus.subscribe(bus.keys.flow, "flow", latest_only=True)
        self.episode_log = EpisodeBuffer() if log_episodes else None
        self.flow: dict | None = None
        self.steps_since_flow = 0
        self.steps = 0
        self.episodes = 0
        self.throttled_s = 0.0
        self.heartbeat = Heartbeat(bus, role, self.ident)
        self.started_ns = time.time_ns()  # tells this process's episodes from a predecessor's

    # -- flow control ---------------------------------------------------------------------------
    def _take_flow(self) -> None:
        message = self.flow_inbox.latest()
        if message is not None:
            self.flow, self.steps_since_flow = message, 0

    @property
    def global_step(self) -> int:
        return (self.flow["env_steps"] if self.flow else 0) + self.steps_since_flow

    def _budget_done(self) -> bool:
        return self.flow["env_steps"] >= self.config.total_steps

    def _may_step(self) -> bool:
        """Within this actor's share of the replay's insert credit, and the budget not spent."""
        credit = self.flow["credit"]
        share = max(1, credit // max(1, self.flow["actors"])) if credit > 0 else 0
        return self.steps_since_flow < share and not self._budget_done()

    def _wait_for_credit(self, stop, check_control) -> bool:
        """Block until the replay server lets this actor insert; False when told to stop."""
        started = time.monotonic()
        warned = False
        while not stop.is_set() and not check_control():
            self._take_flow()
            self.heartbeat.beat(self.stats)
            if self.flow is not None:
                if self._budget_done():
                    return False  # the run's budget is in replay
                if self._may_step():
                    self.throttled_s += time.monotonic() - started
                    return True
            elif not warned and time.monotonic() - started > 5:
                log.info("waiting for the replay server on %s", self.bus.keys.flow)
                warned = True
            time.sleep(0.001)
        return False

    # -- acting ---------------------------------------------------------------------------------
    def epsilon(self) -> float:
        return self.config.actor_epsilon(self.index, self.global_step)

    def _publish_chunk(self) -> None:
        self.bus.send(self.bus.keys.transitions, "transitions", contract=self.contract_tag, **self.adder.chunk(self.ident))

    def run(self, stop, check_control=lambda: False) -> None:
        if not self._wait_for_credit(stop, check_control):
            return
        self.policy.fetch_latest()
        obs, info = self.env.reset(seed=self.config.actor_seed(self.index))
        self._begin_episode(obs, info)
        while not stop.is_set() and not check_control():
            if not self._may_step() and not self._wait_for_credit(stop, check_control):
                break
            self.policy.refresh()
            epsilon = self.epsilon()
            action, q = self.policy.act(obs["observation"], obs["desired_goal"], epsilon, self.rng)
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            self.adder.add(action, reward, next_obs["observation"], terminated, truncated)
            if self.episode_log is not None:
                self.episode_log.step(next_obs["observation"], action, reward, q)
            self.steps += 1
            self.steps_since_flow += 1
            self.episode_return += reward
            if terminated or truncated:
                self._publish_chunk()
                self._end_episode(info, epsilon)
                obs, info = self.env.reset()
                self._begin_episode(obs, info)
            else:
                if self.adder.pending >= self.config.send_every:
                    self._publish_chunk()
                obs = next_obs
            self._take_flow()
            self.heartbeat.beat(self.stats)
        self.close()

    def _begin_episode(self, obs: dict, info: dict) -> None:
        self.adder.reset(obs["observation"], obs["desired_goal"])
        self.episode_return = 0.0
        self.episode_started = self.steps
        if self.episode_log is not None:
            self.episode_log.begin(obs["observation"], obs["desired_goal"])

    def _end_episode(self, info: dict, epsilon: float) -> None:
        fields = {
            "return": self.episode_return, "length": self.steps - self.episode_started,
            "success": bool(info.get("success")), "OR": float(info.get("OR", float(info.get("success", 0)))),
            "reason": info.get("reason", ""), "target": str(info.get("target", "")),
            "epsilon": epsilon, "weight_version": self.policy.version, "global_step": self.global_step,
            "source_start": self.started_ns,
        }
        ident = dict(role=self.role, actor=self.ident, episode=self.adder.episode, fields=fields)
        self.bus.send(f"{self.bus.keys.episodes}/{self.role}/{self.ident}", "episode", **ident)
        if self.episode_log is not None:
            self.bus.send_cached(f"{self.bus.keys.episode_logs}/{self.role}/{self.ident}", "episode_log",
                                 self.config.episode_log_cache, **ident, **self.episode_log.message_fields())
        self.episodes += 1

    def stats(self) -> dict:
        return {
            "steps": self.steps, "episodes": self.episodes, "weight_version": self.policy.version,
            "weight_load_latency_ms": None if self.policy.load_latency is None else round(self.policy.load_latency * 1e3, 2),
            "epsilon": round(self.epsilon(), 4), "throttled_s": round(self.throttled_s, 1),
        }

    def close(self) -> None:
        self.env.close()

