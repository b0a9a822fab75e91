"""The learner service: batches from replay in, versioned weights out.

Loop: ask the replay server for ``batches_per_request`` batches in one request (the next
request goes out before the updates on the current one, so transfer and compute overlap),
update on each, and every ``publish_every`` updates
broadcast the weights on ``weights`` as a new version (with the network's ``arch`` string and
a checksum). Late joiners ask ``weights/latest``. Every ``checkpoint_every`` updates, and on
stop, a checkpoint goes to ``<run-dir>/checkpoints``; on start the newest one there is loaded,
so a restarted learner resumes where it stopped. A new run can start from another run's saved
agent instead of random weights (``init_weights``: a curriculum or fine-tuning).

Versions across restarts. A restarted learner resumes an older checkpoint than the weights it
last broadcast, so its version numbers repeat ones the actors already hold. Each weights
message therefore carries the learner's ``incarnation`` (its start time in ns, and always
above the checkpoint's): receivers order weights by (incarnation, version), and a restarted
learner's first broadcast replaces whatever they had.

Priorities. With prioritized replay the learner sends each trained-on transition's new
priority (its |TD error|) back to the replay server on ``replay/priorities``, the updates of
``PRIORITY_FLUSH_EVERY`` batches in one message, so the bus carries a few small messages a
second; a transition sampled again before its update arrives is drawn by its older priority.

Learning rate. With ``lr_final`` (config) below ``lr`` the rate falls with the run's
environment steps, which the learner takes from the replay server's ``flow`` messages (the
clock the actors' exploration follows too), so a restarted learner picks the schedule up where
the run is.

Batches are checked against the run's data contract before training on them; a bad one is
dropped and counted, and the next is asked for.
"""
from __future__ import annotations

import collections
import logging
import os
import time

import numpy as np
import torch
import zenoh

from common import wire
from common.bus import Bus
from common.config import TrainConfig
from common.contract import DataContract
from common.networks import build_network, export_weights
from common import checkpoint
from common.service import StatsPublisher, refuse_configuration
from learner.gdqn import QLearner

log = logging.getLogger(__name__)
PRIORITY_FLUSH_EVERY = 4  # updates per priorities message


def pick_device(name: str) -> torch.device:
    """The learner's torch device for ``--device`` (auto, cpu, cuda); ValueError if unusable."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device cuda was asked for, but this torch ({torch.__version__}) sees no CUDA device")
    return torch.device(name)


def learner_for(config: TrainConfig, bus: Bus, run_dir: str) -> "LearnerService":
    """The run's learner service, however it is started (``python -m learner``,
    ``launcher.together``), or the refusal of a configuration it cannot start from (a device
    this torch cannot use, initial weights it cannot load: ``refuse_configuration``, exit 78,
    which a supervisor does not restart: restarting would not help)."""
    try:
        device = pick_device(config.device)
        if device.type == "cpu":
            torch.set_num_threads(1)  # small networks; several processes share the cores
        return LearnerService(config, bus, run_dir, device)
    except ValueError as error:
        refuse_configuration(str(error))


class LearnerService:
    def __init__(self, config: TrainConfig, bus: Bus, run_dir: str, device: torch.device):
        self.config, self.bus, self.run_dir = config, bus, run_dir
        self.contract = DataContract.from_config(config)
        net = build_network(config, self.contract.observation_shape, self.contract.n_actions)
        self.learner = QLearner(net, config, device)
        self.version = 0
        self.incarnation = time.time_ns()
        self.checkpoint_dir = os.path.join(run_dir, "checkpoints")
        newest, state, self.unreadable_checkpoints = checkpoint.newest_readable(self.checkpoint_dir, device, log)
        if self.unreadable_checkpoints and newest is None:  # a restart would fail the same way
            refuse_configuration(f"no checkpoint in {self.checkpoint_dir} can be read "
                                 f"({', '.join(self.unreadable_checkpoints)}); move them away to start the learner afresh")
        if newest:
            if state.get("arch") != net.arch:
                raise SystemExit(f"error: checkpoint {newest} is for {state.get('arch')}, this run builds {net.arch}")
            self.learner.load_state(state)
            self.version = int(state["version"])
            self.incarnation = max(self.incarnation, int(state.get("incarnation", 0)) + 1)
            log.info("resumed from %s (updates %d, weights version %d)", newest, self.learner.updates, self.version)
        elif config.init_weights:
            checkpoint.load_initial_weights(config.init_weights, self.learner.online)  # ValueError: refused
            self.learner.target.load_state_dict(self.learner.online.state_dict())
            log.info("started from the weights of %s", config.init_weights)
        self.weights_queries = bus.queryable(bus.keys.weights_latest)
        self._latest = b""
        self.metrics = collections.deque(maxlen=200)
        self.wait_seconds = 0.0
        self.heartbeat = StatsPublisher(bus, "learner", "0")
        self._rate = _Rate()
        self._priorities: list[tuple] = []  # (ids, |δ|) not yet sent
        self._request_rows = config.batch_size * config.batches_per_request
        # The learning-rate schedule follows the run's environment steps, which the replay
        # server announces on ``flow``.
        self.flow = bus.subscribe(bus.keys.flow, "flow", latest_only=True) if config.lr_final != config.lr else None
        self.env_steps = 0

    def publish_weights(self) -> None:
        self.version += 1
        tensors = export_weights(self.learner.online)
        self._latest = wire.encode(
            "weights", incarnation=self.incarnation, version=self.version, updates=self.learner.updates, arch=self.learner.online.arch,
            checksum=wire.checksum(tensors), sent_at=time.time(), tensors=tensors,
        )
        self.bus.put(self.bus.keys.weights, self._latest)

    def save(self) -> str:
        state = self.learner.state()
        state.update(version=self.version, incarnation=self.incarnation, arch=self.learner.online.arch,
                     config=self.config.to_json())
        return checkpoint.save_checkpoint(self.checkpoint_dir, self.learner.updates, state)

    def _send_priorities(self, force: bool = False) -> None:
        if self._priorities and (force or len(self._priorities) >= PRIORITY_FLUSH_EVERY):
            ids = np.concatenate([i for i, _ in self._priorities])
            priorities = np.concatenate([p for _, p in self._priorities]).astype(np.float32)
            self._priorities.clear()
            self.bus.send(self.bus.keys.priorities, "priorities", ids=ids, priorities=priorities)

    def _request(self):
        return self.bus.request(self.bus.keys.sample, wire.encode("sample_request", batch_size=self._request_rows), timeout=5.0)

    def _receive(self, pending) -> dict | None:
        """The reply to a sample request: a batch, a refusal, or None if nobody answered."""
        try:
            reply = pending.recv()
        except zenoh.ZError:
            return None
        if reply.ok is None:
            return None
        try:
            answer = wire.decode(reply.ok.payload.to_bytes(), ("batch", "refused"))
            if answer["kind"] == "batch":
                if len(answer["actions"]) != self._request_rows:
                    raise wire.WireError("bad_batch", f"{len(answer['actions'])} rows, asked for {self._request_rows}")
                self.contract.check_batch(answer)
            return answer
        except wire.WireError as error:
            self.bus.drop(error.reason, f"a sample reply: {error}")
            return None

    def _answer_weight_queries(self) -> None:
        while (query := self.weights_queries.try_recv()) is not None:
            if self._latest:
                query.reply(self.bus.keys.weights_latest, self._latest)
            del query

    def stats(self) -> dict:
        recent = list(self.metrics)
        mean = lambda key: round(sum(m[key] for m in recent) / len(recent), 5) if recent else None  # noqa: E731
        return {
            "updates": self.learner.updates, "version": self.version, "incarnation": self.incarnation,
            "loss": mean("loss"), "q_mean": mean("q_mean"), "updates_per_s": self._rate.update(self.learner.updates),
            "device": str(self.learner.device), "wait_s": round(self.wait_seconds, 1),
            "lr": self.learner.optimizer.param_groups[0]["lr"],
            "unreadable_checkpoints": len(self.unreadable_checkpoints),
        }

    def _follow_schedule(self) -> None:
        flow = self.flow.latest() if self.flow is not None else None
        if flow is not None:
            self.env_steps = max(self.env_steps, flow["env_steps"])
            self.learner.set_learning_rate(self.config.learning_rate(self.env_steps))

    def run(self, stop, check_control=lambda: False) -> None:
        self.publish_weights()
        pending = self._request()
        try:
            while not stop.is_set() and not check_control():
                self._answer_weight_queries()
                self.heartbeat.beat(self.stats)
                waited = time.monotonic()
                answer = self._receive(pending)
                if answer is None or answer["kind"] == "refused":
                    time.sleep(0.2 if answer is None else 0.002)
                    self.wait_seconds += time.monotonic() - waited
                    pending = self._request()
                    continue
                self.wait_seconds += time.monotonic() - waited
                self._follow_schedule()
                pending = self._request()  # prefetch the next request while this one trains
                for batch in split_batches(answer, self.config.batches_per_request):
                    self._train(batch)
        finally:
            self._send_priorities(force=True)
            if self.learner.updates:
                path = self.save()
                self.publish_weights()
                log.info("stopped after %d updates; checkpoint %s", self.learner.updates, path)

    def _train(self, batch: dict) -> None:
        metrics = self.learner.update(batch)
        if "td_abs" in metrics:
            self._priorities.append((batch["ids"], metrics.pop("td_abs")))
            self._send_priorities()
        self.metrics.append(metrics)
        updates = self.learner.updates
        if updates % self.config.publish_every == 0:
            self.publish_weights()
        if updates % self.config.checkpoint_every == 0:
            self.save()


def split_batches(answer: dict, k: int) -> list[dict]:
    """A batch reply of k x batch_size rows as k batches: rows i, i+k, i+2k, ... make batch i
    (a prioritized draw is stratified over the tree in row order, so a slice of consecutive
    rows would see only part of the buffer); every batch keeps the reply's goals table."""
    if k == 1:
        return [answer]
    return [dict(answer, **{name: answer[name][i::k] for name in wire.BATCH_ROWS}) for i in range(k)]


class _Rate:
    """Updates per second since the previous call."""

    def __init__(self):
        self.last = (time.monotonic(), None)

    def update(self, count: int) -> float:
        now = time.monotonic()
        then, before = self.last
        self.last = (now, count)
        return 0.0 if before is None or now <= then else round((count - before) / (now - then), 1)
