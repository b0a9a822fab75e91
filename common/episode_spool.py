"""A source's episode logs on its own disk, so that they outlive its process.

An actor or the evaluator sends each finished episode's log through a Zenoh advanced
publisher whose cache (its last ``episode_log_cache`` episodes) answers a recorder that missed
some. That cache lives in the process: a source that died while the recorder was down took
with it every episode the recorder had not received yet (measured: ~50 at the defaults,
docs/RELIABILITY.md). So each source also appends every episode log it sends, the encoded
message itself, to a spool under its run directory (``spool/<role>-<source>/``), keeping
at least its last ``keep`` episodes, as the cache does, and every episode of its last
``KEEP_S`` seconds however many that is, up to ``capacity(keep)``: the cache is a count, and a
recorder that stays away longer (restarted with a growing back-off) would lose what an actor
sent fast beyond it.

Every source answers the recorder's asks for its spooled episodes (``spool_ask`` on
``episode_logs/<role>/<source>/@spool``) with the messages as they were sent, on the source's
own key, so the recorder checks them like any other episode log and skips those it wrote
already: a source's own episodes that fell out of its cache, and its predecessors'.

A restarted source finds its predecessors' files (another ``source_start``: they stay until
its own episodes push them out of ``keep``) and then

names them in every episode log it sends (the ``spooled`` field: ``[start, first, last]`` for
each predecessor process), so that the recorder knows those episodes exist even where it never
saw one of them (recorder/gaps.py ``expect``), and answers for them as for its own.

The spool costs a source one buffered write per episode and a look at its queryable's inbox.

Files: ``<start>-<first episode, 9 digits>.spool``, a run of records (8-byte episode number,
4-byte length, the encoded ``episode_log`` message), a new file every ``segment`` episodes. A
record cut short (the process killed during a write) ends its file. Each record is flushed to
the operating system as it is written: a SIGKILL loses none (a machine's crash may: no fsync).
"""
from __future__ import annotations

import dataclasses
import logging
import os
import re
import struct
import time

from common import wire

log = logging.getLogger(__name__)

_RECORD = struct.Struct("<qI")
_FILE = re.compile(r"(\d+)-(\d{9})\.spool")
MAX_PREDECESSORS = 8  # spooled claims one episode log may carry
SEGMENT = 128  # episodes per spool file
MAX_ANSWER = 1024  # episodes one ask is answered with (the recorder asks again for the rest)
KEEP_S = 60.0  # a spool also keeps every episode of its last minute, however many ...
KEEP_AT_MOST = 4  # ... up to this many times its ``keep`` (disk: ~12 KB an episode at cell resolution)


def capacity(keep: int) -> int:
    """The most episodes (beyond a file being filled) a spool of ``keep`` holds: it bounds the
    spans a source may claim."""
    return KEEP_AT_MOST * keep


@dataclasses.dataclass
class _Segment:
    path: str
    start: int
    first: int
    last: int
    count: int
    written: float  # when its newest record was (time.time(); a file found at start: its mtime)


def _records(path: str):
    """(episode, message) of each whole record of a spool file, in order."""
    try:
        with open(path, "rb") as f:
            while len(header := f.read(_RECORD.size)) == _RECORD.size:
                episode, size = _RECORD.unpack(header)
                payload = f.read(size)
                if len(payload) < size:
                    return  # cut short by a kill: the file ends here
                yield episode, payload
    except FileNotFoundError:  # trimmed meanwhile
        return


class EpisodeSpool:
    """The episode logs of one source (``role``/``source``) under ``directory``, its process
    started at ``start`` (``source_start``, ns). ``append`` each one sent; files are read when
    asked for (``read``), the predecessors' are named by ``predecessors``. It keeps at least
    ``keep`` episodes and those of the last ``keep_s`` seconds, up to ``capacity(keep)``."""

    def __init__(self, directory: str, start: int, keep: int, segment: int = SEGMENT, keep_s: float = KEEP_S,
                 clock=time.time):
        if keep < 1 or segment < 1 or keep_s < 0:
            raise ValueError(f"need keep >= 1, segment >= 1 and keep_s >= 0, got keep={keep}, segment={segment}, "
                             f"keep_s={keep_s}")
        self.directory, self.start, self.keep, self.segment = directory, start, keep, segment
        self.keep_s, self.clock = keep_s, clock
        os.makedirs(directory, exist_ok=True)
        self._segments: list[_Segment] = []
        for name in sorted(os.listdir(directory)):
            match = _FILE.fullmatch(name)
            if match is None:
                continue
            path = os.path.join(directory, name)
            episodes = [episode for episode, _ in _records(path)]
            if not episodes:
                os.remove(path)  # nothing whole in it
                continue
            self._segments.append(_Segment(path, int(match.group(1)), episodes[0], episodes[-1], len(episodes),
                                           os.path.getmtime(path)))
        self._segments.sort(key=lambda s: (s.start, s.first))
        self._file = None
        self.predecessors = self._predecessors()

    def _predecessors(self) -> list[list[int]]:
        """``[start, first, last]`` of each earlier process with episodes here, the newest last."""
        spans: dict[int, list[int]] = {}
        for s in self._segments:
            if s.start != self.start:
                span = spans.setdefault(s.start, [s.start, s.first, s.last])
                span[1], span[2] = min(span[1], s.first), max(span[2], s.last)
        return list(spans.values())[-MAX_PREDECESSORS:]

    def append(self, episode: int, message: bytes) -> None:
        current = self._segments[-1] if self._segments and self._file is not None else None
        if current is None or current.count >= self.segment:
            if self._file is not None:
                self._file.close()
            path = os.path.join(self.directory, f"{self.start}-{episode:09d}.spool")
            self._file = open(path, "ab")
            current = _Segment(path, self.start, episode, episode, 0, self.clock())
            self._segments.append(current)
        try:
            self._file.write(_RECORD.pack(episode, len(message)) + message)
            self._file.flush()
        except OSError:  # a record cut short ends its file: the next one starts a new file
            file, self._file = self._file, None
            try:
                file.close()
            except OSError:
                pass
            raise
        current.last, current.count, current.written = episode, current.count + 1, self.clock()
        self._trim()

    def _trim(self) -> None:
        """The oldest file goes while the rest still hold ``keep`` episodes and it is older than
        ``keep_s`` (or the rest hold ``capacity(keep)``)."""
        trimmed, now = False, self.clock()
        while len(self._segments) > 1:
            rest = sum(s.count for s in self._segments[1:])
            if rest < self.keep or (rest < capacity(self.keep) and now - self._segments[0].written < self.keep_s):
                break
            oldest = self._segments.pop(0)
            try:
                os.remove(oldest.path)
            except FileNotFoundError:
                pass
            trimmed = trimmed or oldest.start != self.start
        if trimmed:
            self.predecessors = self._predecessors()

    def read(self, start: int, first: int, last: int) -> list[bytes]:
        """The messages of process ``start``'s episodes ``first``..``last`` still here (at most
        ``MAX_ANSWER``), in order."""
        found = []
        for s in list(self._segments):
            if s.start != start or s.last < first or s.first > last:
                continue
            for episode, message in _records(s.path):
                if first <= episode <= last:
                    found.append(message)
                    if len(found) >= MAX_ANSWER:
                        return found
        return found

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def spooled_claims(fields: dict, keep: int) -> list[tuple[int, int, int]]:
    """The ``spooled`` field of an episode log's fields, checked: at most ``MAX_PREDECESSORS``
    spans ``[start, first, last]`` of integers with ``0 <= first <= last``, each of fewer than
    ``capacity(keep) + SEGMENT`` episodes (a spool of ``keep`` holds no more: its oldest file
    goes once the others hold ``capacity(keep)``). A ``wire.WireError`` otherwise."""
    claims = fields.get("spooled", [])
    most = capacity(keep) + SEGMENT
    if not isinstance(claims, list) or len(claims) > MAX_PREDECESSORS:
        raise wire.WireError("bad_episode_log", f"spooled must be a list of at most {MAX_PREDECESSORS} spans")
    checked = []
    for claim in claims:
        if not (isinstance(claim, list) and len(claim) == 3
                and all(isinstance(x, int) and not isinstance(x, bool) for x in claim)
                and 0 <= claim[1] <= claim[2] and claim[2] - claim[1] < most):
            raise wire.WireError("bad_episode_log", f"a spooled span must be [start, first, last] of fewer than "
                                                    f"{most} episodes, got {str(claim)[:80]}")
        checked.append(tuple(claim))
    return checked


class EpisodeSender:
    """Sends one source's finished episodes: the result on ``episodes``, and with an episode
    log the whole episode on ``episode_logs`` (cached, spooled). ``answer()`` serves the
    recorder's asks for spooled episodes (its own beyond the cache, its predecessors'): call
    it from the source's loop, once an episode and while waiting (with no ask waiting it
    returns at once; an ask waits up to 10 s for its answer)."""

    def __init__(self, bus, role: str, source: str, cache: int, spool_dir: str | None, start: int):
        self.bus, self.role, self.source, self.cache = bus, role, source, cache
        self.key = bus.keys.episode_logs_of(role, source)
        self.spool = None
        if spool_dir is not None:
            try:
                self.spool = EpisodeSpool(os.path.join(spool_dir, f"{role}-{source}"), start, keep=cache)
            except OSError as error:  # the episodes still go out, cached; only the spool's guarantee is gone
                log.warning("%s/%s: no episode spool (%s): episodes the recorder has not received when this "
                            "process dies will be lost", role, source, error)
        self._asks = None
        self._spool_failures = 0
        if self.spool is not None:
            if self.spool.predecessors:
                log.info("%s/%s: episodes of earlier processes in its spool (start, first, last): %s; the recorder "
                         "may ask for them", role, source, self.spool.predecessors)
            self._asks = bus.queryable(self.key + "/@spool", capacity=16)

    def send(self, result, episode_log=None) -> None:
        fields = result.fields()
        header = dict(role=self.role, source=self.source, episode=result.number, fields=fields)
        self.bus.send(self.bus.keys.episodes_of(self.role, self.source), "episode", **header)
        if episode_log is None:
            return
        if self.spool is not None and self.spool.predecessors:
            header["fields"] = dict(fields, spooled=self.spool.predecessors)
        message = wire.encode("episode_log", **header, **episode_log.message_fields())
        if self.spool is not None:
            try:
                self.spool.append(result.number, message)  # first: what went out is on disk
            except OSError as error:  # a full disk: the episode still goes out, cached
                self._spool_failures += 1
                if self._spool_failures == 1:
                    log.warning("%s/%s: could not spool episode %d (%s); further failures are counted in "
                                "silence", self.role, self.source, result.number, error)
        self.bus.put_cached(self.key, message, self.cache)

    def answer(self) -> None:
        if self._asks is None:
            return
        while (query := self._asks.try_recv()) is not None:
            try:
                ask = wire.decode(query.payload.to_bytes() if query.payload is not None else b"", "spool_ask")
            except wire.WireError as error:
                self.bus.drop(error.reason, f"a spool ask on {self.key}: {error}")
                del query
                continue
            for message in self.spool.read(ask["start"], ask["first"], ask["last"]):
                query.reply(self.key, message)
            del query  # the reply is final when the query object is released

    def close(self) -> None:
        if self.spool is not None:
            self.spool.close()
