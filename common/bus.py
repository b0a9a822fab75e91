"""The Zenoh bus: sessions, key expressions, and the safe way to send and receive.

Keys of a run live under ``tgs/<run>/``. Each process opens one session in peer mode that
connects to a hub (a router: the launcher's embedded one, or the official ``eclipse/zenoh``
router in Docker). Multicast scouting is off: peers find each other through the hub only.

Traps handled here (measured on Zenoh 1.10): every ``put`` uses congestion control BLOCK and
reliable delivery (the default DROP lost 39% of messages at full speed); receiving uses pull
handlers drained by the service's own loop (callbacks that block or publish can deadlock
Zenoh); sessions are closed explicitly from the main thread.
"""
from __future__ import annotations

import collections
import logging
import os
import time
from typing import Iterator

import zenoh
import zenoh.ext

from common import wire

log = logging.getLogger(__name__)

ENDPOINT_ENV = "TGS_CONNECT"  # comma-separated endpoints, used when --connect is not given
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class Keys:
    """Key expressions of one run."""

    def __init__(self, run: str):
        if not run or any(c in run for c in "/*$?#"):
            raise ValueError(f"run name {run!r} must be non-empty and free of / * $ ? #")
        p = f"tgs/{run}"
        self.transitions = f"{p}/transitions"
        self.sample = f"{p}/replay/sample"
        self.flow = f"{p}/replay/flow"
        self.weights = f"{p}/weights"
        self.weights_latest = f"{p}/weights/latest"
        self.episodes = f"{p}/episodes"
        self.episode_logs = f"{p}/episode_logs"
        self.evaluation = f"{p}/evaluation"
        self.control = f"{p}/control"
        self.stats = f"{p}/stats"
        self.alive = f"{p}/alive"
        self.config = f"{p}/config"

    def stats_of(self, role: str, source: str) -> str:
        return f"{self.stats}/{role}/{source}"

    def alive_of(self, role: str, source: str) -> str:
        return f"{self.alive}/{role}/{source}"


def endpoints(text: str | None) -> list[str]:
    """Endpoints from a flag, else from $TGS_CONNECT, else the local default."""
    text = text or os.environ.get(ENDPOINT_ENV) or DEFAULT_ENDPOINT
    items = [e.strip() for e in text.split(",") if e.strip()]
    for item in items:
        if "/" not in item:
            raise ValueError(f"endpoint {item!r} must look like tcp/HOST:PORT")
    return items


def make_config(mode: str, connect: list[str] = (), listen: list[str] = (), lease_ms: int = 3000) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", f'"{mode}"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "true")
    # A smaller lease notices a frozen peer in ~lease instead of ~9 s.
    config.insert_json5("transport/link/tx/lease", str(lease_ms))
    # Advanced publishers (a cache that a restarted subscriber can query) need timestamps.
    config.insert_json5("timestamping/enabled", "true")
    if connect:
        config.insert_json5("connect/endpoints", str(list(connect)).replace("'", '"'))
    if listen:
        config.insert_json5("listen/endpoints", str(list(listen)).replace("'", '"'))
    return config


class Bus:
    """A Zenoh session with this project's conventions; one per process."""

    def __init__(self, run: str, connect: list[str] = (), listen: list[str] = (), mode: str = "peer"):
        self.keys = Keys(run)
        self.connect = list(connect)
        self.session = zenoh.open(make_config(mode, connect, listen))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared = []
        self.dropped: collections.Counter = collections.Counter()
        self._closed = False

    # -- what went wrong ------------------------------------------------------------------------
    def drop(self, reason: str, detail: str = "") -> None:
        """Count a rejected message; the first of each reason is logged, the rest only counted."""
        self.dropped[reason] += 1
        if self.dropped[reason] == 1:
            log.warning("dropped a message (%s): %s; further ones are counted in stats", reason, detail or reason)

    def connected(self) -> bool:
        """Whether this session reaches anyone (a router or a peer) right now."""
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))

    def wait_connected(self, stop, first_warning: float = 2.0) -> bool:
        """Block until the session reaches the hub; say so, with backoff, while it does not.

        Zenoh keeps retrying the connect endpoints by itself; this only makes the wait
        visible. True once connected, False if ``stop`` was set first. A session with no
        connect endpoints (it is the hub) returns at once.
        """
        if not self.connect:
            return True
        started, next_warning = time.monotonic(), first_warning
        while not stop.is_set():
            if self.connected():
                if time.monotonic() - started > first_warning:
                    log.info("reached the router at %s after %.0f s", ", ".join(self.connect), time.monotonic() - started)
                return True
            waited = time.monotonic() - started
            if waited >= next_warning:
                log.warning("cannot reach the router at %s for %.0f s; retrying", ", ".join(self.connect), waited)
                next_warning = min(next_warning * 2, waited + 60)
            stop.wait(0.1)
        return False

    # -- sending -------------------------------------------------------------------------------
    def put(self, key: str, payload: bytes) -> None:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[key] = publisher
        publisher.put(payload)

    def send(self, key: str, kind: str, **fields) -> None:
        self.put(key, wire.encode(kind, **fields))

    def send_cached(self, key: str, kind: str, cache: int, **fields) -> None:
        """``send`` through a Zenoh advanced publisher that keeps the last ``cache`` messages
        of ``key``: a subscriber that (re)starts later and asks for history gets them."""
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = zenoh.ext.declare_advanced_publisher(
                self.session, key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                cache=zenoh.ext.CacheConfig(cache, replies_config=zenoh.ext.RepliesConfig(
                    congestion_control=zenoh.CongestionControl.BLOCK)),
                publisher_detection=True,
            )
            self._publishers[key] = publisher
        publisher.put(wire.encode(kind, **fields))

    # -- receiving -----------------------------------------------------------------------------
    def subscribe(self, key: str, kind, latest_only: bool = False, capacity: int = 256, history: int = 0) -> "Inbox":
        """A pull inbox of decoded messages. ``latest_only`` keeps just the newest one.
        ``history``: also ask every ``send_cached`` publisher of ``key``, now and whenever
        one appears, for up to that many of its cached messages (they may repeat ones seen)."""
        handler = zenoh.handlers.RingChannel(1) if latest_only else zenoh.handlers.FifoChannel(capacity)
        if history:
            subscriber = zenoh.ext.declare_advanced_subscriber(
                self.session, key, handler,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=history))
        else:
            subscriber = self.session.declare_subscriber(key, handler)
        self._declared.append(subscriber)
        return Inbox(subscriber, kind, self.dropped)

    def queryable(self, key: str, capacity: int = 64):
        queryable = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity))
        self._declared.append(queryable)
        return queryable

    def request(self, key: str, payload: bytes, timeout: float = 2.0):
        """Start a query; returns the pending reply handler (iterate or ``try_recv``)."""
        return self.session.get(key, payload=payload, timeout=timeout)

    def ask(self, key: str, kind, payload: bytes = b"", timeout: float = 2.0) -> dict | None:
        """Query and wait: the first valid decoded reply, or None (nobody answered)."""
        for reply in self.request(key, payload, timeout):
            if reply.ok is None:
                continue
            try:
                return wire.decode(reply.ok.payload.to_bytes(), kind)
            except wire.WireError as error:
                self.dropped[error.reason] += 1
        return None

    def declare_alive(self, role: str, source: str):
        token = self.session.liveliness().declare_token(self.keys.alive_of(role, source))
        self._declared.append(token)
        return token

    def watch_alive(self) -> "AliveWatcher":
        """Who holds a liveliness token, kept up to date from the token events."""
        subscriber = self.session.liveliness().declare_subscriber(
            self.keys.alive + "/**", zenoh.handlers.FifoChannel(1024), history=True)
        self._declared.append(subscriber)
        return AliveWatcher(subscriber, self.keys.alive + "/")

    def alive(self, timeout: float = 1.0) -> list[str]:
        """Who holds a liveliness token now, as ``role/id`` strings."""
        prefix = self.keys.alive + "/"
        found = []
        for reply in self.session.liveliness().get(self.keys.alive + "/**", timeout=timeout):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr)[len(prefix):])
        return sorted(found)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with its session: nothing left to release
                pass
        for publisher in self._publishers.values():
            try:
                publisher.undeclare()
            except Exception:
                pass
        self.session.close()


class Inbox:
    """Decoded messages from a pull subscriber; malformed ones are dropped and counted."""

    def __init__(self, subscriber, kind, dropped: collections.Counter):
        self.subscriber, self.kind, self.dropped = subscriber, kind, dropped

    def _decode(self, sample) -> dict | None:
        try:
            return wire.decode(sample.payload.to_bytes(), self.kind)
        except wire.WireError as error:
            self.dropped[error.reason] += 1
            if self.dropped[error.reason] == 1:
                log.warning("dropped a message on %s (%s); further ones are counted in stats", sample.key_expr, error)
            return None

    def poll(self, limit: int = 1 << 30) -> Iterator[tuple[str, dict]]:
        """Yield up to ``limit`` (key, message) pairs that are waiting; never blocks."""
        for _ in range(limit):
            sample = self.subscriber.try_recv()
            if sample is None:
                return
            message = self._decode(sample)
            if message is not None:
                yield str(sample.key_expr), message

    def latest(self) -> dict | None:
        """The newest waiting message, or None."""
        newest = None
        for _, message in self.poll():
            newest = message
        return newest

    def wait(self, timeout: float, stop=None) -> dict | None:
        """Block (polling) up to ``timeout`` s for the next valid message."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            for _, message in self.poll(1):
                return message
            time.sleep(0.002)
        return None


class AliveWatcher:
    """The set of ``role/id`` liveliness tokens, updated by ``poll()`` (never blocks)."""

    def __init__(self, subscriber, prefix: str):
        self.subscriber, self.prefix = subscriber, prefix
        self.alive: set[str] = set()

    def poll(self) -> set[str]:
        while (sample := self.subscriber.try_recv()) is not None:
            name = str(sample.key_expr)[len(self.prefix):]
            if sample.kind == zenoh.SampleKind.DELETE:
                self.alive.discard(name)
            else:
                self.alive.add(name)
        return self.alive
