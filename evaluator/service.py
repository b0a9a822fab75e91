"""The evaluator: test epochs with the current weights, and the run's best agent.

A training epoch is ``epoch_steps`` environment steps counted over all actors (the replay
server's ``env_steps``, from ``flow``). At every epoch boundary, and at ``total_steps``, the evaluator runs a
test epoch: ``test_steps`` environment steps with the newest weights at ``eval_epsilon``
(0.05 by default, as DQN was tested; 0 is greedy). Only finished episodes count, as in the
paper. It reports SR (success rate: exact reproduction, or the grid world's shortest path),
OR (mean final overlap ratio, stacking only), the mean return and SR per target; appends the
result to ``<run-dir>/evaluations.jsonl`` and publishes it on ``evaluation``.

The best epoch (highest SR, then OR) keeps its weights in ``<run-dir>/best.pt``: the paper
reports its best agent. If training outruns evaluation, boundaries that passed during a test
epoch are skipped (and logged); the next test epoch is for the newest boundary. After the
final test epoch the evaluator publishes a control stop: the run is over.

A restarted evaluator resumes: the epochs in ``evaluations.jsonl`` are done and the best of
them is the best so far. One started after the final epoch publishes the stop again and ends
(the launcher also ends the run by itself once it sees the final epoch).
"""
from __future__ import annotations

import collections
import json
import logging
import os
import time

import numpy as np

from common import checkpoint
from common.bus import Bus
from common.config import TrainConfig
from common.environment_loop import EnvironmentLoop, publish_episode
from common.episode_buffer import EpisodeBuffer
from common.policy import Policy
from common.results import rank, read_evaluations
from common.service import Heartbeat

log = logging.getLogger(__name__)


class Evaluator:
    def __init__(self, config: TrainConfig, bus: Bus, run_dir: str, log_episodes: bool = True):
        self.config, self.bus, self.run_dir = config, bus, run_dir
        self.env = config.make_env()
        self.policy = Policy(config, bus)
        self.flow_inbox = bus.subscribe(bus.keys.flow, "flow", latest_only=True)
        self.rng = np.random.default_rng(config.seed + 999)
        self.episode_log = EpisodeBuffer() if log_episodes else None
        self.loop = EnvironmentLoop(self.env, self.policy, self.rng, [self.episode_log], source_start=time.time_ns())
        self.results_path = os.path.join(run_dir, "evaluations.jsonl")
        self.best: dict | None = None
        self.last: dict | None = None
        self.done_epochs: set[int] = set()
        self.heartbeat = Heartbeat(bus, "evaluator", "0")
        self._resume()

    def _resume(self) -> None:
        """Pick up this evaluator's own results after a restart."""
        for result in read_evaluations(self.results_path):
            self.done_epochs.add(result["epoch"])
            self.last = result
            if self._better(result):
                self.best = result

    def _better(self, result: dict) -> bool:
        return self.best is None or rank(result) > rank(self.best)

    def boundary(self, env_steps: int) -> int:
        """The newest epoch boundary reached (the final one is at total_steps)."""
        c = self.config
        if env_steps >= c.total_steps:
            return c.final_epoch
        return env_steps // c.epoch_steps

    def test_epoch(self, epoch: int, env_steps: int) -> dict:
        if not self.policy.fetch_latest():  # ask: a broadcast may have gone by unseen
            self.policy.refresh()
        c = self.config
        finished = []
        self.loop.reset(seed=int(self.rng.integers(2**31)))  # an episode left over from the last epoch is dropped
        for _ in range(c.test_steps):
            result = self.loop.step(c.eval_epsilon)
            if result is not None:  # only finished episodes count, as in the paper
                result.extra["epoch"] = epoch
                finished.append(result.fields())
                publish_episode(self.bus, "evaluator", "evaluator", result, self.episode_log, c.episode_log_cache)
                self.loop.reset()
        n = len(finished)
        per_target = collections.defaultdict(list)
        for e in finished:
            per_target[e["target"]].append(e["success"])
        ors = [e["OR"] for e in finished if e["OR"] is not None]
        return {
            "epoch": epoch, "env_steps": env_steps, "weight_version": self.policy.version,
            "learner_updates": self.policy.updates, "episodes": n,
            "SR": sum(e["success"] for e in finished) / n if n else 0.0,
            "OR": (sum(ors) / len(ors) if ors else 0.0) if not c.is_grid else None,
            "mean_return": sum(e["return"] for e in finished) / n if n else 0.0,
            "mean_length": sum(e["length"] for e in finished) / n if n else 0.0,
            "reasons": dict(collections.Counter(e["reason"] for e in finished)),
            "SR_by_target": {t: sum(v) / len(v) for t, v in sorted(per_target.items())},
            "time": time.time(),
        }

    def record(self, result: dict) -> None:
        with open(self.results_path, "a") as f:
            f.write(json.dumps(result) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.last = result
        if self._better(result):
            self.best = result
            state = {"online": {k: v.clone() for k, v in self.policy.net.state_dict().items()},
                     "arch": self.policy.net.arch, "config": self.config.to_json(),
                     "epoch": result["epoch"], "SR": result["SR"], "OR": result["OR"] or 0.0,
                     "version": result["weight_version"]}
            checkpoint.save_atomic(os.path.join(self.run_dir, "best.pt"), state)
        result = dict(result, best_epoch=self.best["epoch"], best_SR=self.best["SR"], best_OR=self.best["OR"])
        self.bus.send(self.bus.keys.evaluation, "evaluation", fields=result)
        log.info("epoch %d at %d steps: SR %.3f OR %s (%d episodes, weights v%d)", result["epoch"], result["env_steps"],
                 result["SR"], None if result["OR"] is None else round(result["OR"], 3), result["episodes"],
                 result["weight_version"])

    def stats(self) -> dict:
        return {"epochs": len(self.done_epochs), "best": self.best, "last": self.last,
                "weight_version": self.policy.version}

    def run(self, stop, check_control=lambda: False) -> None:
        final = self.config.final_epoch
        if final in self.done_epochs:
            log.info("the final test epoch (%d) is already in %s: the run is over", final, self.results_path)
            self.bus.send(self.bus.keys.control, "control", command="stop")
            self.env.close()
            return
        while not stop.is_set() and not check_control():
            flow = self.flow_inbox.latest()
            if flow is not None:
                steps = flow["env_steps"]
                epoch = self.boundary(steps)
                if epoch >= 1 and epoch not in self.done_epochs:
                    skipped = [e for e in range(max(self.done_epochs, default=0) + 1, epoch)]
                    if skipped:
                        log.warning("skipped test epochs %s: training outran evaluation", skipped)
                    self.record(self.test_epoch(epoch, steps))
                    self.done_epochs.add(epoch)
                    if epoch >= final:
                        self.bus.send(self.bus.keys.control, "control", command="stop")
                        break
            self.heartbeat.beat(self.stats)
            time.sleep(0.02)
        self.env.close()


