"""The replay server: transitions in from the actors, batches out to the learner.

* subscribes to ``transitions/<source>`` (the sender is the key's); each chunk is checked against the run's data contract
  (``common.contract``) and inserted into a ``ReplayBuffer``;
* with prioritized replay, takes the learner's new priorities from ``replay/priorities``;
* answers ``replay/sample`` queries with a ``batch`` when the ``SampleToInsertRatio``
  limiter allows it, else with ``refused`` (``min_size`` or ``rate_limited``); the learner
  retries;
* publishes ``flow`` (the insert credit actors obey, and the run's environment-step clock)
  when it changes, at most every ``FLOW_EVERY_S`` (and at least every ``FLOW_AT_LEAST_EVERY_S``), and ``stats``
  every half second;
* snapshots buffer and counters to ``<run-dir>/replay-snapshot.npz`` every
  ``replay_snapshot_every`` seconds and at stop, and restores the newest one at start
  (``replay/snapshot.py``: what is kept, what can be lost);
* answers ``config`` queries with the run's whole configuration (an actor that joins with
  only ``--connect`` and ``--run`` takes it from there);
* drops and counts malformed messages; never crashes on them.
"""
from __future__ import annotations

import collections
import logging
import os
import time

import numpy as np

from common import wire
from common.bus import Bus
from common.config import TrainConfig
from common.contract import DataContract
from common.service import IdleWait, StatsPublisher, refuse_configuration, run_turns
from replay import snapshot
from replay.buffer import OrphanChunk, ReplayBuffer
from replay.rate_limiter import SampleToInsertRatio

log = logging.getLogger(__name__)
MAX_TRACKED_ACTORS = 1024


# A message costs a few tenths of a millisecond of CPU across sender, hub and receivers on a
# 2-core machine (bench.message_cost), and each flow goes to every actor and the learner: at one
# per change (up to 200/s) flow was the bus's second busiest key. 50/s still gives an actor fresh
# credit long before its share of the limiter's slack (thousands of inserts) is spent.
FLOW_EVERY_S = 0.02
FLOW_AT_LEAST_EVERY_S = 0.25  # unchanged, flow still goes out: an actor's flow age says it hears the run

# Chunks of transitions waiting to be inserted; a full inbox holds the actors back.
TRANSITIONS_INBOX = 512


class ReplayServer:
    def __init__(self, config: TrainConfig, bus: Bus, source: str = "0", run_dir: str | None = None):
        self.config, self.bus, self.source = config, bus, source
        self.contract = DataContract.from_config(config)
        self.buffer = ReplayBuffer(config.replay_capacity, prioritized=config.prioritized,
                                   priority_exponent=config.priority_exponent,
                                   importance_exponent=config.importance_exponent,
                                   priority_limit=self.contract.max_priority)
        self.limiter = SampleToInsertRatio(config.samples_per_insert, config.min_replay, config.rate_error_buffer)
        self.rng = np.random.default_rng(config.seed + 7)
        self.snapshot_path = os.path.join(run_dir, snapshot.FILE) if run_dir else None
        self.snapshot_info: dict = {}
        self._last_snapshot = time.monotonic()
        self._restore()
        # transitions/<source>: the source is the key's (a chunk whose payload names another is
        # dropped by the inbox, sender_mismatch), and so is the per-source episode tracking.
        self.inbox = bus.subscribe(bus.keys.transitions + "/*", "transitions", capacity=TRANSITIONS_INBOX)
        self.priority_inbox = bus.subscribe(bus.keys.priorities, "priorities", capacity=256)
        self.queries = bus.queryable(bus.keys.sample)
        self.config_queries = bus.queryable(bus.keys.config, capacity=16)
        self._config_reply = wire.encode("config", json=config.to_json())
        self.dropped = bus.dropped  # decode failures and rejected chunks share one counter
        self.actor_seen: collections.OrderedDict[str, float] = collections.OrderedDict()
        self.refusals: collections.Counter = collections.Counter()
        self.batches_served = 0
        self._last_flow = None
        self._last_flow_time = 0.0
        self._rates = _Rates()
        self.heartbeat = StatsPublisher(bus, "replay", source, every=0.5)

    # -- snapshots ------------------------------------------------------------------------------
    def _restore(self) -> None:
        if self.snapshot_path is None:
            return
        try:
            arrays = snapshot.load(self.snapshot_path, self.contract.tag)
            if arrays is None:
                return
            self.buffer.restore(arrays)
        except ValueError as error:  # a restart would meet the same file: refuse, do not loop
            refuse_configuration(f"{error}; move it away to start this run's replay empty")
        self.limiter.inserts, self.limiter.samples = int(arrays["limiter_inserts"]), int(arrays["limiter_samples"])
        log.info("restored %s: %d transitions, %d environment steps, %d inserts, %d samples", self.snapshot_path,
                 len(self.buffer), self.buffer.env_steps, self.limiter.inserts, self.limiter.samples)
        self.snapshot_info = {"restored": True}

    def save_snapshot(self) -> None:
        """Write a snapshot; a failure (a full disk) is logged and counted, and serving goes on."""
        self._last_snapshot = time.monotonic()
        if self.snapshot_path is None:
            return
        started = time.perf_counter()
        arrays = dict(self.buffer.state(), limiter_inserts=np.int64(self.limiter.inserts),
                      limiter_samples=np.int64(self.limiter.samples))
        try:
            size = snapshot.save(self.snapshot_path, arrays, self.contract.tag)
        except OSError as error:
            self.snapshot_info = dict(self.snapshot_info, failures=self.snapshot_info.get("failures", 0) + 1)
            log.warning("could not write the replay snapshot %s: %s", self.snapshot_path, error)
            return
        self.snapshot_info = dict(self.snapshot_info, bytes=size, seconds=round(time.perf_counter() - started, 3),
                                  at_env_steps=self.buffer.env_steps, time=time.time())

    # -- transitions in -------------------------------------------------------------------------
    def insert(self, message: dict) -> None:
        try:
            self.contract.check_transitions(message)
            if self.limiter.over_credit(len(message["actions"])):  # a sender ignoring its credit
                raise wire.WireError("over_credit", f"{len(message['actions'])} transitions with the credit spent")
            n = self.buffer.insert_chunk(message)
        except wire.WireError as error:
            self.bus.drop(error.reason, f"a chunk from {message['source'][:40]!r}: {error}")
            return
        except OrphanChunk as error:  # expected after a restart of either side: count, do not warn
            self.bus.drop("orphan_chunk", warn=False)
            log.debug("%s", error)
            return
        except ValueError as error:
            self.bus.drop("bad_chunk", f"a chunk from {message['source'][:40]!r}: {error}")
            return
        self.limiter.record_insert(n)
        self.actor_seen.pop(message["source"], None)
        self.actor_seen[message["source"]] = time.monotonic()
        while len(self.actor_seen) > MAX_TRACKED_ACTORS:
            self.actor_seen.popitem(last=False)

    def update_priorities(self, message: dict) -> None:
        """The learner's new |TD errors| (``priorities``); ignored with uniform sampling."""
        if self.buffer.tree is not None:
            self.buffer.update_priorities(message["ids"], message["priorities"])

    # -- batches out ----------------------------------------------------------------------------
    def serve(self, query) -> None:
        try:
            request = wire.decode(query.payload.to_bytes() if query.payload is not None else b"", "sample_request")
        except wire.WireError as error:
            self.bus.drop(error.reason, warn=False)  # the refusal tells the asker why
            query.reply(self.bus.keys.sample, wire.encode("refused", reason=f"bad_request:{error.reason}", size=len(self.buffer)))
            return
        batch_size = request["batch_size"]
        ok, reason = self.limiter.can_sample(batch_size, len(self.buffer))
        if not ok:
            self.refusals[reason] += 1
            query.reply(self.bus.keys.sample, wire.encode("refused", reason=reason, size=len(self.buffer)))
            return
        batch = self.buffer.sample(batch_size, self.rng)
        self.limiter.record_sample(batch_size)
        self.batches_served += 1
        query.reply(self.bus.keys.sample, wire.encode("batch", **batch))

    def active_actors(self) -> int:
        now = time.monotonic()
        return max(1, sum(1 for t in self.actor_seen.values() if now - t < 10.0))

    def publish_flow(self, force: bool = False) -> None:
        flow = (self.limiter.inserts, self.buffer.env_steps, self.limiter.insert_credit(), self.active_actors())
        now = time.monotonic()
        if force or (flow != self._last_flow and now - self._last_flow_time > FLOW_EVERY_S) or now - self._last_flow_time > FLOW_AT_LEAST_EVERY_S:
            self.bus.send(self.bus.keys.flow, "flow", inserts=flow[0], env_steps=flow[1], credit=flow[2], actors=flow[3])
            self._last_flow, self._last_flow_time = flow, now

    def stats(self) -> dict:
        inserts, samples = self.limiter.inserts, self.limiter.samples
        insert_rate, sample_rate = self._rates.update(inserts, samples)
        return {
            "size": len(self.buffer), "capacity": self.buffer.capacity, "inserts": inserts,
            "env_steps": self.buffer.env_steps, "samples": samples, "batches": self.batches_served,
            "insert_rate": insert_rate, "sample_rate": sample_rate, "episodes": self.buffer.episodes_completed,
            "open_episodes": self.buffer.open_episodes, "credit": self.limiter.insert_credit(),
            "actors": self.active_actors(), "memory_mb": round(self.buffer.nbytes / 2**20, 1),
            "refused": dict(self.refusals), "snapshot": self.snapshot_info,
            "priority_updates": self.buffer.priority_updates, "stale_priority_updates": self.buffer.stale_priority_updates,
            "clamped_priorities": self.buffer.clamped_priorities,
        }

    def run(self, stop, check_control=lambda: False) -> None:
        try:
            run_turns(stop, check_control, self._turn, lambda: self.heartbeat.beat(self.stats), IdleWait())
            for _, message in self.inbox.poll(TRANSITIONS_INBOX):  # what had arrived goes into the snapshot
                self.insert(message)
        finally:
            self.save_snapshot()

    def _turn(self) -> bool:
        """What has arrived (transitions, priorities, sample and config queries), the flow
        message when due, a snapshot when due; True when anything came in."""
        busy = False
        for _, message in self.inbox.poll(64):
            self.insert(message)
            busy = True
        for _, message in self.priority_inbox.poll(16):
            self.update_priorities(message)
            busy = True
        for _ in range(64):
            query = self.queries.try_recv()
            if query is None:
                break
            self.serve(query)
            del query  # the reply is final when the query object is released
            busy = True
        while (query := self.config_queries.try_recv()) is not None:
            query.reply(self.bus.keys.config, self._config_reply)
            del query
        self.publish_flow()
        every = self.config.replay_snapshot_every
        if every > 0 and time.monotonic() - self._last_snapshot >= every:
            self.save_snapshot()
        return busy

class _Rates:
    """Inserts/s and samples/s over the last few seconds."""

    def __init__(self):
        self.history = collections.deque(maxlen=8)

    def update(self, inserts: int, samples: int) -> tuple[float, float]:
        now = time.monotonic()
        self.history.append((now, inserts, samples))
        t0, i0, s0 = self.history[0]
        if now - t0 < 1e-6:
            return 0.0, 0.0
        return round((inserts - i0) / (now - t0), 1), round((samples - s0) / (now - t0), 1)
