"""An actor: steps its own environment with the latest weights and feeds the replay server.

Each step: take new weights if a broadcast arrived, then one step of the shared acting loop
(``common.environment_loop``: act epsilon-greedily, step, tell the observers). The observers
are the n-step adder, which publishes a chunk every ``send_every`` transitions and at
episode end, and the episode log. At episode end the actor publishes the episode's result on
``episodes`` and, unless episode logs are off, the whole episode on ``episode_logs`` for the
recorder.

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
from common.environment_loop import EnvironmentLoop
from common.episode_spool import EpisodeSender
from common.episode_buffer import EpisodeBuffer, pixels_per_cell
from common.policy import Policy
from common.service import IdleWait, StatsPublisher, run_turns

log = logging.getLogger(__name__)


class ChunkPublisher:
    """Loop observer: feeds the n-step adder and publishes its chunks, every ``send_every``
    complete transitions and at the end of each episode."""

    def __init__(self, adder: NStepAdder, publish, send_every: int):
        self.adder, self.publish, self.send_every = adder, publish, send_every

    def begin(self, obs: dict) -> None:
        self.adder.reset(obs["observation"], obs["desired_goal"], obs.get("achieved_goal"))

    def step(self, step) -> None:
        self.adder.add(step.action, step.reward, step.next_obs["observation"], step.terminated, step.truncated,
                       step.next_obs.get("achieved_goal"), step.info, step.q)
        if step.terminated or step.truncated or self.adder.pending >= self.send_every:
            self.publish(self.adder.chunk)


class ActorService:
    def __init__(self, config: TrainConfig, bus: Bus, index: int, source: str | None = None,
                 log_episodes: bool = True, role: str = "actor", stay: bool = False, spool_dir: str | None = None):
        self.config, self.bus, self.index = config, bus, index
        self.stay = stay  # after the budget, wait for the run's stop instead of returning
        self.source = source or f"actor-{index}"
        self.role = role
        self.env = config.make_actor_env()
        self.policy = Policy(config, bus)
        # Hindsight relabelling takes its rewards from the environment's own compute_reward.
        self.adder = NStepAdder(config.n_step, config.gamma, self.env.compute_reward if config.her else None,
                                pool=frame_pool(config), her_goals=config.her_goals,
                                rng=np.random.default_rng(config.actor_seed(index) + 1),
                                cell_aligned=config.frames_cell_aligned)
        contract = DataContract.from_config(config).tag
        key = bus.keys.transitions_of(self.source)  # the key names the sender: replay takes the source from it
        chunks = ChunkPublisher(self.adder, lambda chunk: bus.send(key, "transitions", contract=contract,
                                                                   **chunk(self.source)), config.send_every)
        self.episode_log = EpisodeBuffer(pixels_per_cell(self.env)) if log_episodes else None
        start = time.time_ns()
        self.loop = EnvironmentLoop(self.env, self.policy, np.random.default_rng(config.actor_seed(index)),
                                    [chunks, self.episode_log], source_start=start)
        # spool_dir: the episode logs also on this host's disk, for the recorder to ask a restarted actor for
        self.episodes = EpisodeSender(bus, role, self.source, config.episode_log_cache,
                                      spool_dir if log_episodes else None, start)
        self.flow_inbox = bus.subscribe(bus.keys.flow, "flow", latest_only=True)
        self.flow: dict | None = None
        self.flow_at: float | None = None  # when the newest flow message came (its age is in stats)
        self.steps_since_flow = 0
        self.throttled_s = 0.0
        self.heartbeat = StatsPublisher(bus, role, self.source)

    # -- flow control ---------------------------------------------------------------------------
    def _take_flow(self) -> bool:
        """The newest flow message, if one came; True when it did."""
        message = self.flow_inbox.latest()
        if message is None:
            return False
        self.flow, self.steps_since_flow, self.flow_at = message, 0, time.monotonic()
        return True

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
        """Block until the replay server lets this actor insert; False when told to stop or
        when the run's budget is in replay."""
        started = time.monotonic()
        warn_after = 5.0  # then doubling: a run that is over (or not yet up) is said, not waited on in silence

        def listen() -> bool:
            nonlocal warn_after
            self._take_flow()
            self.episodes.answer()
            waited = time.monotonic() - started
            if waited > warn_after and (self.flow is None or time.monotonic() - self.flow_at > warn_after):
                log.info("waiting for the replay server on %s for %.0f s (%s)", self.bus.keys.flow, waited,
                         "it has not answered yet" if self.flow is None else "it has not been heard since")
                warn_after *= 2
            return False

        answered = run_turns(stop, check_control, listen, lambda: self.heartbeat.beat(self.stats), IdleWait(),
                             finished=lambda: self.flow is not None and (self._budget_done() or self._may_step()))
        if not answered or self._budget_done():
            return False
        self.throttled_s += time.monotonic() - started
        return True

    # -- acting ---------------------------------------------------------------------------------
    def epsilon(self) -> float:
        return self.config.actor_epsilon(self.index, self.global_step)

    def run(self, stop, check_control=lambda: False) -> None:
        self._act(stop, check_control)
        if self.stay:  # the budget is spent: wait for the run's stop, beating, instead of exiting
            # (listening to the flow: its age in stats says this actor still hears the run)
            run_turns(stop, check_control, self._stay_turn, lambda: self.heartbeat.beat(self.stats), IdleWait(0.2, 0.2))
        self.close()

    def _stay_turn(self) -> bool:
        self.episodes.answer()
        return self._take_flow()

    def _act(self, stop, check_control) -> None:
        if not self._wait_for_credit(stop, check_control):
            return
        self.policy.fetch_latest()
        self.loop.reset(seed=self.config.actor_seed(self.index))
        while not stop.is_set() and not check_control():
            if not self._may_step() and not self._wait_for_credit(stop, check_control):
                break
            self.policy.refresh()
            result = self.loop.step(self.epsilon())
            self.steps_since_flow += 1
            if result is not None:
                result.extra["global_step"] = self.global_step
                self.episodes.send(result, self.episode_log)
                self.episodes.answer()
                self.loop.reset()
            self._take_flow()
            self.heartbeat.beat(self.stats)

    def stats(self) -> dict:
        return {
            "steps": self.loop.steps, "episodes": self.loop.finished, "weight_version": self.policy.version,
            "weight_load_latency_ms": None if self.policy.load_latency is None else round(self.policy.load_latency * 1e3, 2),
            "epsilon": round(self.epsilon(), 4), "throttled_s": round(self.throttled_s, 1),
            "flow_age_s": None if self.flow_at is None else round(time.monotonic() - self.flow_at, 1),
        }

    def close(self) -> None:
        self.episodes.close()
        self.env.close()
