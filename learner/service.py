"""The learner service: batches from replay in, versioned weights out.

Loop: ask the replay server for a batch (the next request goes out before the update on the
current batch, so transfer and compute overlap), update, and every ``publish_every`` updates
broadcast the weights on ``weights`` as a new version (with the network's ``arch`` string and
a checksum). Late joiners ask ``weights/latest``. Every ``checkpoint_every`` updates, and on
stop, a checkpoint goes to ``<run-dir>/checkpoints``; on start the newest one there is loaded,
so a restarted learner resumes where it stopped.
"""
from __future__ import annotations

import collections
import logging
import os
import time

import torch
import zenoh

from common import wire
from common.bus import Bus
from common.config import TrainConfig
from common.networks import export_weights, network_for_env
from common import checkpoint
from learner.gdqn import GDQNLearner

log = logging.getLogger(__name__)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda was asked for but no CUDA device is available")
    return torch.device(name)


class LearnerService:
    def __init__(self, config: TrainConfig, bus: Bus, run_dir: str, device: torch.device):
        self.config, self.bus, self.run_dir = config, bus, run_dir
        env = config.make_env()
        net = network_for_env(config, env)
        env.close()
        self.learner = GDQNLearner(net, config, device)
        self.version = 0
        self.checkpoint_dir = os.path.join(run_dir, "checkpoints")
        newest = checkpoint.newest_checkpoint(self.checkpoint_dir)
        if newest:
            state = checkpoint.load(newest, device)
            if state.get("arch") != net.arch:
                raise SystemExit(f"error: checkpoint {newest} is for {state.get('arch')}, this run builds {net.arch}")
            self.learner.load_state(state)
            self.version = int(state["version"])
            log.info("resumed from %s (updates %d, weights version %d)", newest, self.learner.updates, self.version)
        self.weights_queries = bus.queryable(bus.keys.weights_latest)
        self._latest = b""
        self.metrics = collections.deque(maxlen=200)
        self.wait_seconds = 0.0

    def publish_weights(self) -> None:
        self.version += 1
        tensors = export_weights(self.learner.online)
        self._latest = wire.encode(
            "weights", version=self.version, updates=self.learner.updates, arch=self.learner.online.arch,
            checksum=wire.checksum(tensors), sent_at=time.time(), tensors=tensors,
        )
        self.bus.put(self.bus.keys.weights, self._latest)

    def save(self) -> str:
        state = self.learner.state()
        state.update(version=self.version, arch=self.learner.online.arch, config=self.config.to_json())
        return checkpoint.save_checkpoint(self.checkpoint_dir, self.learner.updates, state)

    def _request(self):
        return self.bus.request(self.bus.keys.sample, wire.encode("sample_request", batch_size=self.config.batch_size), timeout=5.0)

    def _receive(self, pending) -> dict | None:
        """The reply to a sample request: a batch, a refusal, or None if nobody answered."""
        try:
            reply = pending.recv()
        except zenoh.ZError:
            return None
        if reply.ok is None:
            return None
        try:
            return wire.decode(reply.ok.payload.to_bytes(), ("batch", "refused"))
        except wire.WireError as error:
            self.bus.dropped[error.reason] += 1
            return None

    def _answer_weight_queries(self) -> None:
        while (query := self.weights_queries.try_recv()) is not None:
            if self._latest:
                query.reply(self.bus.keys.weights_latest, self._latest)
            del query

    def stats(self, rate: float) -> dict:
        recent = list(self.metrics)
        mean = lambda key: round(sum(m[key] for m in recent) / len(recent), 5) if recent else None  # noqa: E731
        return {
            "updates": self.learner.updates, "version": self.version, "loss": mean("loss"),
            "q_mean": mean("q_mean"), "updates_per_s": round(rate, 1), "device": str(self.learner.device),
            "wait_s": round(self.wait_seconds, 1), "dropped": dict(self.bus.dropped),
        }

    def run(self, stop, check_control=lambda: False) -> None:
        self.publish_weights()
        pending = self._request()
        last_stats, last_updates = time.monotonic(), self.learner.updates
        try:
            while not stop.is_set() and not check_control():
                self._answer_weight_queries()
                waited = time.monotonic()
                answer = self._receive(pending)
                if answer is None or answer["kind"] == "refused":
                    time.sleep(0.2 if answer is None else 0.002)
                    self.wait_seconds += time.monotonic() - waited
                    pending = self._request()
                    continue
                self.wait_seconds += time.monotonic() - waited
                pending = self._request()  # prefetch the next batch while this one trains
                self.metrics.append(self.learner.update(answer))
                updates = self.learner.updates
                if updates % self.config.publish_every == 0:
                    self.publish_weights()
                if updates % self.config.checkpoint_every == 0:
                    self.save()
                now = time.monotonic()
                if now - last_stats >= 1.0:
                    rate = (updates - last_updates) / (now - last_stats)
                    self.bus.send(self.bus.keys.stats_of("learner", "0"), "stats", role="learner", id="0", fields=self.stats(rate))
                    last_stats, last_updates = now, updates
        finally:
            if self.learner.updates:
                path = self.save()
                self.publish_weights()
                log.info("stopped after %d updates; checkpoint %s", self.learner.updates, path)
