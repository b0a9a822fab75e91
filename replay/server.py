"""The replay server: transitions in from the actors, batches out to the learner.

* subscribes to ``transitions`` and inserts each chunk into a ``ReplayBuffer``;
* answers ``replay/sample`` queries with a ``batch`` when the ``SampleToInsertRatio``
  limiter allows it, else with ``refused`` (``min_size`` or ``rate_limited``); the learner
  retries;
* publishes ``flow`` (the insert credit actors obey) whenever it changes, and ``stats``
  every half second;
* drops and counts malformed messages; never crashes on them.
"""
from __future__ import annotations

import collections
import logging
import time

import numpy as np

from common import wire
from common.bus import Bus
from common.config import TrainConfig
from replay.buffer import ReplayBuffer
from replay.rate_limiter import SampleToInsertRatio

log = logging.getLogger(__name__)
MAX_BATCH = 4096


class ReplayServer:
    def __init__(self, config: TrainConfig, bus: Bus, ident: str = "0"):
        self.config, self.bus, self.ident = config, bus, ident
        self.buffer = ReplayBuffer(config.replay_capacity)
        self.limiter = SampleToInsertRatio(config.samples_per_insert, config.min_replay, config.rate_error_buffer)
        self.rng = np.random.default_rng(config.seed + 7)
        self.inbox = bus.subscribe(bus.keys.transitions, "transitions", capacity=512)
        self.queries = bus.queryable(bus.keys.sample)
        self.dropped = bus.dropped  # decode failures and rejected chunks share one counter
        self.actor_seen: dict[str, float] = {}
        self.refusals: collections.Counter = collections.Counter()
        self.batches_served = 0
        self._last_flow = None
        self._last_flow_time = 0.0
        self._rates = _Rates()

    def insert(self, message: dict) -> None:
        try:
            n = self.buffer.insert_chunk(message)
        except ValueError as error:
            self.dropped["bad_chunk"] += 1
            log.warning("dropped a chunk from %s: %s", message.get("actor"), error)
            return
        self.limiter.record_insert(n)
        self.actor_seen[message["actor"]] = time.monotonic()

    def serve(self, query) -> None:
        try:
            request = wire.decode(query.payload.to_bytes() if query.payload is not None else b"", "sample_request")
            batch_size = request["batch_size"]
            if not 1 <= batch_size <= MAX_BATCH:
                raise wire.WireError("bad_field", f"batch_size {batch_size} outside 1..{MAX_BATCH}")
        except wire.WireError as error:
            self.dropped[error.reason] += 1
            query.reply(self.bus.keys.sample, wire.encode("refused", reason=f"bad_request:{error.reason}", size=len(self.buffer)))
            return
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
        flow = (self.limiter.inserts, self.limiter.insert_credit(), self.active_actors())
        now = time.monotonic()
        if force or (flow != self._last_flow and now - self._last_flow_time > 0.005) or now - self._last_flow_time > 0.25:
            self.bus.send(self.bus.keys.flow, "flow", inserts=flow[0], credit=flow[1], actors=flow[2])
            self._last_flow, self._last_flow_time = flow, now

    def stats(self) -> dict:
        inserts, samples = self.limiter.inserts, self.limiter.samples
        insert_rate, sample_rate = self._rates.update(inserts, samples)
        return {
            "size": len(self.buffer), "capacity": self.buffer.capacity, "inserts": inserts,
            "samples": samples, "batches": self.batches_served, "insert_rate": insert_rate,
            "sample_rate": sample_rate, "episodes": self.buffer.episodes_completed,
            "credit": self.limiter.insert_credit(), "actors": self.active_actors(),
            "memory_mb": round(self.buffer.nbytes / 2**20, 1), "dropped": dict(self.dropped),
            "refused": dict(self.refusals),
        }

    def run(self, stop, check_control=lambda: False) -> None:
        last_stats = 0.0
        while not stop.is_set() and not check_control():
            busy = False
            for _, message in self.inbox.poll(64):
                self.insert(message)
                busy = True
            for _ in range(64):
                query = self.queries.try_recv()
                if query is None:
                    break
                self.serve(query)
                del query  # the reply is final when the query object is released
                busy = True
            self.publish_flow()
            now = time.monotonic()
            if now - last_stats > 0.5:
                self.bus.send(self.bus.keys.stats_of("replay", self.ident), "stats", role="replay", id=self.ident, fields=self.stats())
                last_stats = now
            if not busy:
                time.sleep(0.0005)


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
