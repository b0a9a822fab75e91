"""The Zenoh bus: sessions, key expressions, and the safe way to send and receive.

Keys of a run live under ``tgs/<run>/``. Each process opens one session that connects to a
hub (a router: the launcher's embedded one, or the official ``eclipse/zenoh`` router in
Docker), as a client of that router: every message goes through it, and only the hub
listens (``make_config``). Multicast scouting is off: sessions find each other
through the hub only. ``--zenoh-config`` files (TLS, credentials; the secure profile's) are
merged over these settings.

Traps handled here (measured on Zenoh 1.10): every ``put`` uses congestion control BLOCK and
reliable delivery (the default DROP lost 39% of messages at full speed); receiving uses pull
handlers drained by the service's own loop (callbacks that block or publish can deadlock
Zenoh); sessions are closed explicitly from the main thread.
"""
from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from typing import Iterator

import zenoh
import zenoh.ext

from common import roles, wire

log = logging.getLogger(__name__)

ENDPOINT_ENV = "TGS_CONNECT"  # comma-separated endpoints, used when --connect is not given
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# Zenoh's framing on top of the largest payload the wire accepts.
RX_MESSAGE_LIMIT = wire.MAX_MESSAGE_BYTES + (1 << 20)
UNIX_SOCKET = "unixsock-stream/"  # Zenoh's Unix socket transport; its endpoint is a path
ACCEPT_PENDING, ACCEPT_TIMEOUT_MS = 4096, 5000  # handshakes under way at once, and how long one may take
MISS_HEARTBEAT_S = 1.0  # how often a cached publisher tells its subscribers its last sequence number


# Messages whose key names their sender: kind -> (the Keys attribute they live under, the
# key chunks after it). Receivers take the sender from the key, never from the payload: the
# key is what the hub's access control checked (docs/SECURITY.md). ``transitions`` come from
# actors only, so their key names the actor alone.
SENDER_KEYS = {
    "transitions": ("transitions", ("source",)),
    "episode": ("episodes", ("role", "source")),
    "episode_log": ("episode_logs", ("role", "source")),
    "stats": ("stats", ("role", "source")),
}


class Keys:
    """Key expressions of one run. Everything a receiver needs to know the sender of is put
    under the sender's own key: ``transitions/<source>``, ``episodes/<role>/<source>``,
    ``episode_logs/<role>/<source>``, ``stats/<role>/<source>``, ``alive/<role>/<source>``."""

    def __init__(self, run: str):
        if not run or any(c in run for c in "/*$?#"):
            raise ValueError(f"run name {run!r} must be non-empty and free of / * $ ? #")
        p = self.prefix = f"tgs/{run}"
        self.transitions = f"{p}/transitions"  # + /<source>
        self.sample = f"{p}/replay/sample"
        self.flow = f"{p}/replay/flow"
        self.priorities = f"{p}/replay/priorities"
        self.weights = f"{p}/weights"
        self.weights_latest = f"{p}/weights/latest"
        self.episodes = f"{p}/episodes"
        self.episode_logs = f"{p}/episode_logs"
        self.evaluation = f"{p}/evaluation"
        self.control = f"{p}/control"
        self.stats = f"{p}/stats"
        self.alive = f"{p}/alive"
        self.config = f"{p}/config"

    def transitions_of(self, source: str) -> str:
        return f"{self.transitions}/{source}"

    def episodes_of(self, role: str, source: str) -> str:
        return f"{self.episodes}/{role}/{source}"

    def episode_logs_of(self, role: str, source: str) -> str:
        return f"{self.episode_logs}/{role}/{source}"

    def stats_of(self, role: str, source: str) -> str:
        return f"{self.stats}/{role}/{source}"

    def alive_of(self, role: str, source: str) -> str:
        return f"{self.alive}/{role}/{source}"

    def sender(self, kind: str, key: str) -> dict[str, str] | None:
        """Who sent a message of ``kind`` on ``key``, from the key alone: ``{"role": ...,
        "source": ...}`` (``transitions``: role ``actor``), or None for kinds whose key names
        no sender. Raises ``WireError``: ``bad_name`` for a chunk that is no sender id (a
        wildcard, too long), ``sender_mismatch`` for a key that names no single sender or a
        source id that claims another role (``evaluator-x`` under ``actor``: the recorder's
        directories, status and summaries are by source id)."""
        spec = SENDER_KEYS.get(kind)
        if spec is None:
            return None
        attribute, names = spec
        base = getattr(self, attribute) + "/"
        parts = key[len(base):].split("/") if key.startswith(base) else []
        if len(parts) != len(names):
            raise wire.WireError("sender_mismatch", f"{key[:120]!r} names no single sender of {kind}")
        sender = dict(zip(names, parts))
        sender.setdefault("role", "actor")
        check_sender(sender["role"], sender["source"])
        return sender


def check_sender(role: str, source: str) -> None:
    """A sender's role and id as keys may name them (``Keys.sender``): both valid key chunks
    (``wire.check_name``: ``bad_name``), and an id that does not take another role's name
    (``evaluator`` or ``learner-2`` for an actor: ``sender_mismatch``), since the recorder's
    directories, ``make status`` and summaries go by id."""
    wire.check_name(role, "role")
    wire.check_name(source)
    claimed = source.split("-", 1)[0]
    if claimed in roles.NAMES and claimed != role:
        raise wire.WireError("sender_mismatch", f"{role} {source[:40]!r} takes the name of the {claimed} role")


def config_user(zenoh_config: str | None) -> str | None:
    """The user a Zenoh config file authenticates as (``transport/auth/usrpwd/user``), if any."""
    if not zenoh_config:
        return None
    tree = load_zenoh_config(zenoh_config)
    user = (((tree.get("transport") or {}).get("auth") or {}).get("usrpwd") or {}).get("user")
    return user if isinstance(user, str) and user else None


def endpoints(text: str | None, default: bool = True) -> list[str]:
    """Endpoints from a flag, else from $TGS_CONNECT, else (``default``) the local hub."""
    text = text or os.environ.get(ENDPOINT_ENV) or (DEFAULT_ENDPOINT if default else "")
    items = [e.strip() for e in text.split(",") if e.strip()]
    for item in items:
        if "/" not in item:
            raise ValueError(f"endpoint {item!r} must look like tcp/HOST:PORT, tls/HOST:PORT or unixsock-stream/PATH")
    return items


class ZenohConfigError(ValueError):
    """A ``--zenoh-config`` file that cannot be read or that Zenoh refuses; names file and key."""


def load_zenoh_config(path: str) -> dict:
    """A Zenoh configuration file (json5, as ``zenohd -c`` takes) as a dict."""
    import json5

    try:
        with open(path) as f:
            tree = json5.load(f)
    except OSError as error:
        raise ZenohConfigError(f"cannot read the Zenoh config {path}: {error.strerror}") from None
    except ValueError as error:
        raise ZenohConfigError(f"the Zenoh config {path} is not valid json5: {error}") from None
    if not isinstance(tree, dict):
        raise ZenohConfigError(f"the Zenoh config {path} must hold an object, not {type(tree).__name__}")
    # A file named by a relative path in it is the one beside it (zenohd, which does not do
    # this, takes it from its working directory): a profile's directory can be copied anywhere.
    for section, keys in FILE_KEYS.items():
        values = tree
        for chunk in section.split("/"):
            values = values.get(chunk) if isinstance(values, dict) else None
        for key in keys if isinstance(values, dict) else ():
            if isinstance(values.get(key), str) and not os.path.isabs(values[key]):
                values[key] = os.path.join(os.path.dirname(os.path.abspath(path)), values[key])
    return tree


# The Zenoh config's keys that name files.
FILE_KEYS = {
    "transport/auth/usrpwd": ["dictionary_file"],
    "transport/link/tls": ["root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
                           "connect_private_key"],
}


def endpoints_of(value) -> list[str]:
    """A Zenoh config's ``connect/endpoints`` (or ``listen/endpoints``) as one list: it may be
    a list, one list per mode, or absent."""
    if isinstance(value, dict):
        return [endpoint for per_mode in value.values() for endpoint in per_mode]
    return list(value or [])


def _insert(config: zenoh.Config, key: str, value, source: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as error:  # zenoh raises a bare ZError naming neither file nor key
        raise ZenohConfigError(f"{source}: Zenoh refuses {key} = {json.dumps(value)[:200]}: {error}") from None


def _insert_tree(config: zenoh.Config, tree: dict, source: str, prefix: str = "") -> None:
    """Leaf by leaf, so that a file setting ``transport/link/tls`` keeps our lease setting.
    Lists and free-form sections (plugins, access control) go in whole."""
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value and path not in ("plugins", "access_control"):
            _insert_tree(config, value, source, path + "/")
        else:
            _insert(config, path, value, source)


def make_config(mode: str | None = None, connect: list[str] = (), listen: list[str] = (),
                zenoh_config: str | None = None, lease_ms: int = 3000) -> tuple[zenoh.Config, str]:
    """A session's configuration and mode: the project's settings, then the ``zenoh_config``
    file's (its keys win), then ``connect``/``listen`` and an explicit ``mode`` (they win).

    Mode, when neither ``mode`` nor the file sets one: ``client`` of the hub, so that every
    message goes through the router: the router's access control sees all of it, sessions
    on other machines need nothing but the router's address, and no session but the hub
    opens a listener. (Zenoh 1.x peers need a full mesh of direct links, which did not always
    form under load; routing through the hub measured the same run rate: BENCHMARKS.md.) A
    session with nowhere to connect (unit tests) is a peer with no listener.
    """
    tree = load_zenoh_config(zenoh_config) if zenoh_config else {}
    source = zenoh_config or "bus settings"
    reach = list(connect) or endpoints_of((tree.get("connect") or {}).get("endpoints"))
    mode = mode or tree.get("mode") or ("client" if reach else "peer")
    config = zenoh.Config()
    _insert(config, "scouting/multicast/enabled", False, source)
    _insert(config, "scouting/gossip/enabled", True, source)
    # A smaller lease notices a frozen peer in ~lease instead of ~9 s.
    _insert(config, "transport/link/tx/lease", lease_ms, source)
    # Advanced publishers (a cache that a restarted subscriber can query) need timestamps.
    _insert(config, "timestamping/enabled", True, source)
    # A message larger than the wire ever carries is dropped by Zenoh as it arrives, before it
    # is reassembled and copied (the default limit is 1 GiB: a 100 MiB put cost the hub 120 MB).
    _insert(config, "transport/link/rx/max_message_size", RX_MESSAGE_LIMIT, source)
    # No shared-memory transport: nothing here puts payloads in shared memory, and each session
    # that negotiates it cost the hub a mapping; ~350 idle sessions of one client made it
    # refuse every new one, the learner's included (measured; without it, 600 and more got in).
    _insert(config, "transport/shared_memory/enabled", False, source)
    # Connections that never finish their handshake (a flood of bare TCP sockets) hold one of
    # the hub's pending slots until the accept timeout: 200 of them made it refuse new
    # sessions at once under Zenoh's defaults (100 slots, 10 s).
    _insert(config, "transport/unicast/accept_pending", ACCEPT_PENDING, source)
    _insert(config, "transport/unicast/accept_timeout", ACCEPT_TIMEOUT_MS, source)
    if mode == "peer" and not listen and "listen" not in tree:
        _insert(config, "listen/endpoints", [], source)  # Zenoh's default for a peer: tcp/[::]:0, every interface
    _insert_tree(config, tree, source)
    if connect:
        _insert(config, "connect/endpoints", list(connect), source)
    if listen:
        _insert(config, "listen/endpoints", list(listen), source)
    _insert(config, "mode", mode, source)
    return config, mode


def config_endpoints(config: zenoh.Config, mode: str) -> list[str]:
    """The connect endpoints a configuration ends up with (a list, or one list per mode)."""
    value = json.loads(config.get_json("connect/endpoints"))
    return value.get(mode, []) if isinstance(value, dict) else value


class Unreachable(ConnectionError):
    """A client session could not open: its router is down, unreachable, or refused it."""


def open_bus(run: str, stop=None, connect: list[str] = (), listen: list[str] = (), zenoh_config: str | None = None,
             mode: str | None = None, timeout: float | None = None, say=None) -> "Bus | None":
    """A ``Bus`` that has reached its hub, saying so (``say``, default a log warning) with
    a doubling interval while it has not. Zenoh retries by itself once a session is open;
    a client session cannot open without its router, so that is retried here. None if
    ``stop`` (an Event; None: never) is set first; SystemExit naming the endpoint after
    ``timeout`` seconds."""
    say = say or log.warning
    stop = stop or threading.Event()
    started, next_warning, bus = time.monotonic(), 2.0, None
    config, chosen_mode = make_config(mode, connect, listen, zenoh_config)
    where = ", ".join(config_endpoints(config, chosen_mode)) + (f" (from {zenoh_config})" if zenoh_config else "")
    while not stop.is_set():
        if bus is None:
            try:
                bus = Bus(run, connect, listen, mode, zenoh_config)
            except Unreachable:
                pass
        waited = time.monotonic() - started
        if bus is not None and (not bus.connect or bus.connected()):
            if waited > next_warning / 2 and waited > 2.0:
                log.info("reached the router at %s after %.0f s", where, waited)
            return bus
        if timeout is not None and waited > timeout:
            if bus is not None:
                bus.close()
            raise SystemExit(f"error: cannot reach the router at {where} within {timeout:.0f} s "
                             "(is it running, is the address right" + (", are the credentials right?)" if zenoh_config else "?)"))
        if waited >= next_warning:
            say(f"cannot reach the router at {where} for {waited:.0f} s; retrying"
                + (" (or it refuses this service's credentials)" if zenoh_config else ""))
            next_warning = min(next_warning * 2, waited + 60)
        stop.wait(0.1 if bus is not None else 0.5)
    if bus is not None:
        bus.close()
    return None


class Bus:
    """A Zenoh session with this project's conventions; one per process."""

    def __init__(self, run: str, connect: list[str] = (), listen: list[str] = (), mode: str | None = None,
                 zenoh_config: str | None = None):
        self.keys = Keys(run)
        config, self.mode = make_config(mode, connect, listen, zenoh_config)
        self.connect = list(connect) or config_endpoints(config, self.mode)
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as error:
            if self.mode != "client":
                raise
            raise Unreachable(str(error).split(" at /")[0]) from None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared = []
        self.dropped: collections.Counter = collections.Counter()
        self._closed = False

    # -- what went wrong ------------------------------------------------------------------------
    def drop(self, reason: str, detail: str = "", count: int = 1, warn: bool = True) -> bool:
        """Count ``count`` rejected (or lost) messages; the first time of each reason is logged,
        later ones only counted. ``warn=False`` counts without logging, for a drop expected in
        normal operation or one its caller logs in its own way. Returns whether this was the
        first time of its reason."""
        first = not self.dropped[reason]
        self.dropped[reason] += count
        if first and warn:
            log.warning("dropped a message (%s): %s; further ones are counted in stats", reason, detail or reason)
        return first

    def connected(self) -> bool:
        """Whether this session reaches anyone (a router or a peer) right now."""
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))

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
        of ``key``: a subscriber that (re)starts later and asks for history gets them, and one
        that missed some (the hub restarted between them) notices the gap in the publisher's
        sequence numbers, from its next message or its heartbeat (``MISS_HEARTBEAT_S``,
        sent when something new went out), and asks for what it missed."""
        self.put_cached(key, wire.encode(kind, **fields), cache)

    def put_cached(self, key: str, payload: bytes, cache: int) -> None:
        """``send_cached`` of a message already encoded."""
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = zenoh.ext.declare_advanced_publisher(
                self.session, key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                cache=zenoh.ext.CacheConfig(cache, replies_config=zenoh.ext.RepliesConfig(
                    congestion_control=zenoh.CongestionControl.BLOCK)),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=MISS_HEARTBEAT_S),
                publisher_detection=True,
            )
            self._publishers[key] = publisher
        publisher.put(payload)

    # -- receiving -----------------------------------------------------------------------------
    def subscribe(self, key: str, kind, latest_only: bool = False, capacity: int = 256, history: int = 0,
                  drop_oldest: bool = False) -> "Inbox":
        """A pull inbox of decoded messages. ``latest_only`` keeps just the newest one.
        ``history``: also ask every ``send_cached`` publisher of ``key``, now and whenever
        one appears, for up to that many of its cached messages (they may repeat ones seen).

        A full inbox holds its senders (back-pressure: nothing is lost), unless
        ``drop_oldest``: then it drops its oldest message and never holds anyone. Take that
        for monitoring, and for every subscription whose keys this process publishes on
        itself: Zenoh delivers a local put in the putting thread, so a put into a full inbox
        that the same thread drains waits forever (a flood of junk on ``stats/**`` froze the
        launcher's loop that way, in its own heartbeat's put)."""
        if latest_only:
            handler = zenoh.handlers.RingChannel(1)
        else:
            handler = zenoh.handlers.RingChannel(capacity) if drop_oldest else zenoh.handlers.FifoChannel(capacity)

        if not history:
            subscriber = self.session.declare_subscriber(key, handler)
            self._declared.append(subscriber)
            return Inbox(subscriber, None, kind, self)

        subscriber = zenoh.ext.declare_advanced_subscriber(
            self.session, key, handler,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=history),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True))
        # What recovery could not fetch (gone from the publisher's cache) is counted.
        misses = subscriber.sample_miss_listener(zenoh.handlers.FifoChannel(256))
        self._declared += [subscriber, misses]  # (the misses undeclared first: the list closes in reverse)
        return Inbox(subscriber, misses, kind, self)

    def undeclare(self, *entities) -> None:
        """Undeclare entities this bus declared."""
        for entity in entities:
            self._declared = [e for e in self._declared if e is not entity]
            try:
                entity.undeclare()
            except Exception:  # already gone with its session: nothing left to release
                pass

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
                self.drop(error.reason, warn=False)  # counted, not logged: to the caller it is no answer
        return None

    def declare_alive(self, role: str, source: str):
        token = self.session.liveliness().declare_token(self.keys.alive_of(role, source))
        self._declared.append(token)
        return token

    def watch_alive(self, which: str = "**") -> "AliveWatcher":
        """Who holds a liveliness token, kept up to date from the token events (``which``: a
        key expression under alive/, as in ``alive``)."""
        subscriber = self.session.liveliness().declare_subscriber(
            f"{self.keys.alive}/{which}", zenoh.handlers.FifoChannel(1024), history=True)
        self._declared.append(subscriber)
        return AliveWatcher(subscriber, self.keys.alive + "/")

    def alive(self, timeout: float = 1.0, which: str = "**") -> list[str]:
        """Who holds a liveliness token now, as ``role/id`` strings (``which``: a key
        expression under alive/, e.g. one ``role/id``)."""
        prefix = self.keys.alive + "/"
        found = []
        for reply in self.session.liveliness().get(f"{prefix}{which}", timeout=timeout):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr)[len(prefix):])
        return sorted(found)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.undeclare(*reversed(self._declared), *self._publishers.values())
        self.session.close()


class Inbox:
    """Decoded messages from a pull subscriber; malformed ones are dropped and counted.

    A message of a kind whose key names its sender (``SENDER_KEYS``) carries the sender the
    key names: a payload whose own ``role`` or ``source`` disagrees is dropped and counted
    (``sender_mismatch``), so what a receiver reads in those fields is always the key's."""

    def __init__(self, subscriber, misses, kind, bus: "Bus"):
        self.subscriber, self.misses, self.kind, self.bus = subscriber, misses, kind, bus
        self.dropped = bus.dropped
        self._asked: list = []  # reply channels of ask_cached, read before the subscription

    def ask_cached(self, key: str, first: int, last: int, timeout: float = 10.0) -> None:
        """Ask the cached publishers of ``key`` (``Bus.send_cached``) for their messages
        number ``first`` to ``last``, inclusive (each publisher numbers what it sends 0, 1,
        2, ...). What they still hold arrives through ``poll``, checked like any other message
        (it may repeat messages seen before). For a gap Zenoh's recovery left open: a history
        reply cut off by a router restart is never asked again (recorder/gaps.py)."""
        self._ask_range(f"{key}/@adv/pub/**?_sn={first}..{last}", first, last, None, timeout)

    def ask_spool(self, key: str, start: int, first: int, last: int, timeout: float = 10.0) -> None:
        """Ask the source of ``key`` for episodes ``first`` to ``last`` of its earlier process
        ``start`` from its spool (common/episode_spool.py): for a process that is gone, whose
        cache went with it. What it still holds arrives through ``poll``, on ``key``."""
        self._ask_range(f"{key}/@spool", first, last, wire.encode("spool_ask", start=start, first=first, last=last),
                        timeout)

    def _ask_range(self, selector: str, first: int, last: int, payload: bytes | None, timeout: float) -> None:
        """A query for messages ``first``..``last``, its replies read by ``poll`` before live ones."""
        if not 0 <= first <= last:
            raise ValueError(f"need 0 <= first <= last, got first={first}, last={last}")
        self._asked.append(self.bus.session.get(
            selector, zenoh.handlers.FifoChannel(min(last - first + 1, 1024)), payload=payload,
            # Every message of the range, not the newest per key (they all share the key).
            consolidation=zenoh.ConsolidationMode.NONE, accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=timeout))

    def _count_misses(self) -> None:
        while self.misses is not None and (miss := self.misses.try_recv()) is not None:
            # Zenoh's own recovery gave up on these; a receiver may still fetch them by number
            # (ask_cached: the recorder does, and counts what stays lost as episodes_lost).
            self.bus.drop("missed", f"{miss.nb} message(s) of a cached publisher that Zenoh's recovery did not bring",
                          miss.nb)

    def _next_sample(self):
        """The next waiting sample: replies to ``ask_cached`` first."""
        while self._asked:
            try:
                reply = self._asked[0].try_recv()
            except zenoh.ZError:  # "empty and closed": the query is over and all of it read
                self._asked.pop(0)
                continue
            if reply is None:
                break  # still under way
            if reply.ok is not None:
                return reply.ok
        return self.subscriber.try_recv()

    def _decode(self, sample) -> dict | None:
        key = str(sample.key_expr)
        try:
            message = wire.decode(sample.payload.to_bytes(), self.kind)
            sender = self.bus.keys.sender(message["kind"], key)
            for name, value in (sender or {}).items():  # (every such kind has source, all but transitions role)
                if name in message and message[name] != value:
                    raise wire.WireError("sender_mismatch", f"its {name} says {str(message[name])[:40]!r}")
        except wire.WireError as error:
            self.bus.drop(error.reason, f"on {key[:120]}: {error}")
            return None
        return message

    def poll(self, limit: int = 1 << 30) -> Iterator[tuple[str, dict]]:
        """Yield up to ``limit`` (key, message) pairs that are waiting; never blocks."""
        self._count_misses()
        for _ in range(limit):
            sample = self._next_sample()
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
