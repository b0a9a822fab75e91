"""The evaluator: test epochs with the current weights, the run's best agent, a final test.

A training epoch is ``epoch_steps`` environment steps counted over all actors (the replay
server's ``env_steps``, from ``flow``). At every epoch boundary, and at ``total_steps``, the
evaluator runs a test epoch with the newest weights at ``eval_epsilon`` (0.05 by default, as
DQN was tested; 0 is greedy): a test (evaluator/testing.py: ``test_steps`` steps, or a fixed
number of episodes of every target) on the training targets and, when the run has a
``heldout_targets`` set, one on those. It reports strict SR and the paper's SR (see
common/results.py), OR (mean final overlap ratio, stacking only), the mean return and SR per
target, the held-out set's under ``heldout``; appends the result to
``<run-dir>/evaluations.jsonl`` and publishes it on ``evaluation``.

The best epoch (highest strict SR on the *training* targets, then OR; the held-out set never
chooses) keeps its weights in ``<run-dir>/best.pt``: the paper reports its best agent. The
final epoch's weights go to ``final.pt``. If training outruns evaluation, boundaries that
passed during a test epoch are skipped (and logged); the next test epoch is for the newest
boundary. After the final test epoch comes the final test: the final and the best agent on at
least ``final_test_episodes`` episodes of each test set, with 95% intervals, in
``<run-dir>/final_test.json`` (with ``final_test_greedy``, the final agent also at epsilon 0,
and at epsilon 0 with the loop breaker); the best epoch's SR is the maximum of many noisy tests
and overstates its agent, which the final test measures without that bias. Then the evaluator
publishes a control stop: the run is over.

A restarted evaluator resumes: the epochs in ``evaluations.jsonl`` are done and the best of
them is the best so far. One started after the final epoch runs the final test if
``final_test.json`` lacks it, publishes the stop again and ends (the launcher also ends the
run by itself once it sees the final epoch and the final test).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import time

import numpy as np

from common import checkpoint
from common.bus import Bus
from common.config import TrainConfig
from common.environment_loop import EnvironmentLoop
from common.episode_spool import EpisodeSender
from common.episode_buffer import EpisodeBuffer, pixels_per_cell
from common.files import atomic_write
from common.policy import Policy
from common.results import FINAL_TEST_FILE, describe_test_epoch, final_test_done, rank, read_evaluations, trained
from common.service import IdleWait, StatsPublisher, run_turns
from evaluator.testing import agent_loop, episodes_per_target_for, run_test, summarize, target_names

log = logging.getLogger(__name__)

# The agents of a final test (``final_test.json``'s ``agents``), as tables name them.
TRAINED_WEIGHTS_WAIT_S = 30.0  # a learner's start (torch, a checkpoint) takes a few seconds
AGENT_LABELS = {"final": "final agent", "best": "best agent", "final_greedy": "final agent, greedy",
                "final_greedy_loop_breaker": "final agent, greedy + loop breaker"}


class Evaluator:
    def __init__(self, config: TrainConfig, bus: Bus, run_dir: str, log_episodes: bool = True):
        self.config, self.bus, self.run_dir = config, bus, run_dir
        self.policy = Policy(config, bus)
        self.flow_inbox = bus.subscribe(bus.keys.flow, "flow", latest_only=True)
        self.rng = np.random.default_rng(config.seed + 999)
        # One loop per test set, each with its own episode numbering: the held-out set's
        # episodes are logged as another source, so their numbers never collide.
        self.tests: dict[str, TestSet] = {}
        for i, name in enumerate(config.test_sets):
            env = config.make_env(target_set=None if config.is_grid else name)
            episode_log = EpisodeBuffer(pixels_per_cell(env)) if log_episodes else None
            start, source = time.time_ns(), "evaluator" if i == 0 else "evaluator-heldout"
            loop = EnvironmentLoop(env, self.policy, self.rng, [episode_log], source_start=start)
            sender = EpisodeSender(bus, "evaluator", source, config.episode_log_cache,
                                   os.path.join(run_dir, "spool") if log_episodes else None, start)
            self.tests["train" if i == 0 else "heldout"] = TestSet(name, env, loop, episode_log, sender)
        self.results_path = os.path.join(run_dir, "evaluations.jsonl")
        self.final_test_path = os.path.join(run_dir, FINAL_TEST_FILE)
        self.best: dict | None = None
        self.last: dict | None = None
        self.done_epochs: set[int] = set()
        self.heartbeat = StatsPublisher(bus, "evaluator", "0")
        self._resume()

    def _resume(self) -> None:
        """Pick up this evaluator's own results after a restart."""
        for result in read_evaluations(self.results_path):
            self.done_epochs.add(result["epoch"])
            self.last = result
            if self._better(result):
                self.best = result

    def _better(self, result: dict) -> bool:
        return trained(result) and (self.best is None or rank(result) > rank(self.best))

    def boundary(self, env_steps: int) -> int:
        """The newest epoch boundary reached (the final one is at total_steps)."""
        c = self.config
        if env_steps >= c.total_steps:
            return c.final_epoch
        return env_steps // c.epoch_steps

    def _beat(self) -> None:
        """The heartbeat, and the recorder's asks for a predecessor's spooled episodes."""
        self.heartbeat.beat(self.stats)
        for test in self.tests.values():
            test.sender.answer()

    def _test(self, test: "TestSet", episodes: int = 0, steps: int = 0, on_episode=None, loop=None,
              epsilon: float | None = None) -> dict:
        """One test of a set: ``steps`` steps, or at least ``episodes`` spread evenly over its
        targets; with the set's own loop unless ``loop`` (another policy's) is given, at
        ``eval_epsilon`` unless ``epsilon`` is given."""
        targets = target_names(test.env)
        per_target = episodes_per_target_for(episodes, max(1, len(targets))) if episodes else 0
        epsilon = self.config.eval_epsilon if epsilon is None else epsilon
        ended = run_test(loop or test.loop, epsilon, seed=int(self.rng.integers(2**31)), steps=steps,
                         episodes_per_target=per_target, targets=targets, on_episode=on_episode, tick=self._beat)
        result = dict(summarize(ended, with_or=not self.config.is_grid), targets=test.name)
        if per_target:
            result["episodes_per_target"] = per_target
        return result

    def _wait_for_trained_weights(self) -> None:
        """Early in a run (the learner still starting) the evaluator may hold only the
        untrained network: wait up to ``TRAINED_WEIGHTS_WAIT_S`` for weights that have seen an
        update. Past that the epoch is tested as it is; its ``learner_updates`` of 0 keeps it
        from ever being the best agent (common/results.py ``trained``)."""
        deadline = time.monotonic() + TRAINED_WEIGHTS_WAIT_S
        while self.policy.updates == 0 and time.monotonic() < deadline:
            self._beat()
            if not self.policy.refresh():
                self.policy.fetch_latest(timeout=0.5)
            time.sleep(0.05)
        if self.policy.updates == 0:
            log.warning("testing untrained weights: no weights with an update arrived within %.0f s",
                        TRAINED_WEIGHTS_WAIT_S)

    def test_epoch(self, epoch: int, env_steps: int) -> dict:
        """Every test set once with the newest weights; the training set's figures at the top
        level (they choose the best agent), the held-out set's under ``heldout``."""
        if not self.policy.fetch_latest():  # ask: a broadcast may have gone by unseen
            self.policy.refresh()
        if env_steps >= self.config.min_replay:  # before that the learner cannot have trained
            self._wait_for_trained_weights()
        c = self.config
        sets = {}
        for role, test in self.tests.items():
            def publish(result, role=role, test=test):
                result.extra["epoch"] = epoch
                if role == "heldout":
                    result.extra["test_set"] = test.name
                test.sender.send(result, test.episode_log)
            sets[role] = self._test(test, c.test_episodes, 0 if c.test_episodes else c.test_steps, publish)
        result = {"epoch": epoch, "env_steps": env_steps, "weight_version": self.policy.version,
                  "learner_updates": self.policy.updates, **sets["train"], "time": time.time()}
        if "heldout" in sets:
            result["heldout"] = sets["heldout"]
        return result

    def _saved_agent(self, result: dict) -> checkpoint.SavedAgent:
        """The weights just tested, as ``best.pt`` and ``final.pt`` keep them."""
        return checkpoint.SavedAgent(
            online={k: v.clone() for k, v in self.policy.net.state_dict().items()}, arch=self.policy.net.arch,
            config=self.config.to_json(), version=result["weight_version"], epoch=result["epoch"],
            env_steps=result["env_steps"], SR=result["SR"], OR=result["OR"] or 0.0)

    def record(self, result: dict) -> None:
        with open(self.results_path, "a") as f:
            f.write(json.dumps(result) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.last = result
        if self._better(result):
            self.best = result
            checkpoint.save_agent(os.path.join(self.run_dir, "best.pt"), self._saved_agent(result))
        if result["epoch"] >= self.config.final_epoch:  # the end-of-training agent, for the final test
            checkpoint.save_agent(os.path.join(self.run_dir, "final.pt"), self._saved_agent(result))
        best = self.best or {}  # none yet while every epoch so far tested untrained weights
        message = dict(result, best_epoch=best.get("epoch"), best_SR=best.get("SR"), best_OR=best.get("OR"))
        self.bus.send(self.bus.keys.evaluation, "evaluation", fields=message)
        log.info("%s", describe_test_epoch(result, weights=True))

    def final_test(self) -> dict:
        """The final agent and the best one, each on every test set, at least
        ``final_test_episodes`` episodes a set spread evenly over its targets; with
        ``final_test_greedy`` the final agent also greedily, and greedily with the loop
        breaker (evaluator/testing.py). Written to ``final_test.json`` (atomically: a
        restarted evaluator that finds it does not rerun it)."""
        c = self.config
        variants = [("final", "final", c.eval_epsilon, False), ("best", "best", c.eval_epsilon, False)]
        if c.final_test_greedy:
            variants += [("final_greedy", "final", 0.0, False), ("final_greedy_loop_breaker", "final", 0.0, True)]
        agents, policies = {}, {}
        for name, saved, epsilon, break_loops in variants:
            path = os.path.join(self.run_dir, f"{saved}.pt")
            if not os.path.exists(path):
                continue
            if saved not in policies:  # the final agent serves up to three variants: load it once
                saved_agent = checkpoint.load_agent(path)
                policy = Policy(c, bus=None)
                policy.load_state(saved_agent)
                policies[saved] = policy, saved_agent
            policy, saved_agent = policies[saved]
            tests = {}
            for test in self.tests.values():
                log.info("final test: %s (epoch %d, epsilon %g) on %s", AGENT_LABELS[name], saved_agent.epoch, epsilon,
                         test.name)
                loop = agent_loop(test.env, policy, self.rng, break_loops)
                tests[test.name] = self._test(test, c.final_test_episodes, loop=loop, epsilon=epsilon)
                if break_loops:
                    tests[test.name]["loop_breaks"] = loop.policy.breaks
            agents[name] = {"label": AGENT_LABELS[name], "epoch": saved_agent.epoch,
                            "env_steps": saved_agent.env_steps, "weight_version": saved_agent.version,
                            "epsilon": epsilon, "break_loops": break_loops, "tests": tests}
        report = {"epoch": c.final_epoch, "epsilon": c.eval_epsilon, "min_episodes": c.final_test_episodes,
                  "agents": agents, "time": time.time()}
        with atomic_write(self.final_test_path, "w") as f:
            json.dump(report, f, indent=1)
        for name, agent in agents.items():
            for set_name, t in agent["tests"].items():
                log.info("final test, %s on %s: SR %.3f [%.3f, %.3f] (paper %.3f) over %d episodes", agent["label"],
                         set_name, t["SR"], *t["SR_CI"], t["SR_paper"], t["episodes"])
        return report

    def stats(self) -> dict:
        return {"epochs": len(self.done_epochs), "best": _brief(self.best), "last": _brief(self.last),
                "weight_version": self.policy.version}

    def close(self) -> None:
        for test in self.tests.values():
            test.sender.close()
            test.env.close()

    def finish(self) -> None:
        """After the final test epoch: the final test (unless done already), then stop the run."""
        if self.config.final_test_episodes and not final_test_done(self.run_dir, self.config.final_epoch):
            self.final_test()
        self.bus.send(self.bus.keys.control, "control", command="stop")

    def run(self, stop, check_control=lambda: False) -> None:
        final = self.config.final_epoch
        if final in self.done_epochs:
            log.info("the final test epoch (%d) is already in %s: the run is over", final, self.results_path)
            over = True
        else:
            over = run_turns(stop, check_control, self._turn, self._beat,
                             IdleWait(0.02, 0.02), finished=lambda: final in self.done_epochs)
        if over:
            self.finish()
        self.close()

    def _turn(self) -> bool:
        """A test epoch when training has reached the next boundary; True when it ran one."""
        flow = self.flow_inbox.latest()
        if flow is None:
            return False
        steps = flow["env_steps"]
        epoch = self.boundary(steps)
        if epoch < 1 or epoch in self.done_epochs:
            return False
        skipped = [e for e in range(max(self.done_epochs, default=0) + 1, epoch)]
        if skipped:
            log.warning("skipped test epochs %s: training outran evaluation", skipped)
        self.record(self.test_epoch(epoch, steps))
        self.done_epochs.add(epoch)
        return True

@dataclasses.dataclass
class TestSet:
    """A target set the evaluator tests on: its environment and acting loop, the episode log
    observer, and the sender of its episodes (under a source name of its own)."""

    name: str
    env: object
    loop: EnvironmentLoop
    episode_log: EpisodeBuffer | None
    sender: EpisodeSender


def _brief(result: dict | None) -> dict | None:
    """A test result without its per-target map (stats go out every second; 200+ targets)."""
    if result is None:
        return None
    brief = {k: v for k, v in result.items() if k != "SR_by_target"}
    if isinstance(brief.get("heldout"), dict):
        brief["heldout"] = _brief(brief["heldout"])
    return brief
