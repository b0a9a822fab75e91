"""The recorder: every episode of every actor and of the evaluator, to MCAP and Rerun.

Why a service of its own and not the actors: writing an episode costs ~15 us a step for
MCAP (the Foxglove SDK's writer) and a Rerun recording ~2-3 ms to open and close (measured in
docs/BENCHMARKS.md), several times the 10% of an actor's step budget that logging may take.
So each source's episodes share one Rerun recording (a new file every ``EPISODES_PER_RRD``
episodes), sent in columns about once a second.
Actors instead publish each finished episode once (``episode_log``, one message per episode)
and this process writes the files; a slow recorder throttles the actors through Zenoh's
blocking congestion control rather than losing episodes. Files are described in
``recorder/episode_files.py``.

A restarted recorder loses no episode that finished while it was down, within limits: actors
and the evaluator publish episode logs through Zenoh advanced publishers that keep their last
``episode_log_cache`` episodes. The recorder's subscriber asks each of them for that history
when it starts (and when a publisher appears): at once, since a source's cache dies with it.
It also watches each source's episode numbers (``recorder/gaps.py``): a gap that stays open
(a hole Zenoh's recovery left, as when the router restarts in the middle of the history
replies; or history cut short by Zenoh's 10 s query timeout) is asked for by number, from
that source's cache and its spool (common/episode_spool.py: the same episodes on the source's
disk, at least its last ``episode_log_cache`` and every one of its last minute, up to four
times as many). The publisher's sequence number is the episode number, since every
finished episode's log goes out once, in order, through one cached publisher per process.
``(source, source_start, episode)`` identifies an episode (``source_start``: its process's
start time, since a restarted actor counts from 0 again), and those already in
``index.jsonl`` are skipped as repeats. An episode neither holds any more when asked for is
lost, counted (``episodes_lost`` in its stats) and logged. A source that died took its cache
with it, but not its spool: its restarted successor names what its predecessors spooled
(``spooled`` in each episode log), what of it the recorder lacks is a gap, and a gap of a
process that is not its source's newest is asked of the successor's spool alone.

Who sent an episode is the key it came on, ``episode_logs/<role>/<source>`` (in a secure run,
what the hub let that sender publish under): an episode whose payload names another role or
source is dropped and counted (``sender_mismatch``, in ``common.bus.Inbox``), so its files go
under the key's source. Each episode is checked against the run's data contract first (lengths, image shapes, action
ids, finite rewards): a bad one is dropped and counted, never written. At most
``MAX_OPEN_FILES`` MCAP files are open at a time; the least recently written one is closed
(finished, readable) when another source appears, and that source gets a new file if it
comes back.
"""
from __future__ import annotations

import collections
import functools
import logging
import os
import time

from common import wire
from common.bus import Bus
from common.config import TrainConfig
from common.contract import DataContract
from common.episode_spool import spooled_claims
from common.service import IdleWait, StatsPublisher, run_turns
from recorder.gaps import EpisodeGaps
from recorder.episode_files import (McapEpisodeWriter, RerunEpisodeWriter, append_index, new_mcap_path, read_index,
                                    save_blueprint, unused_path)

log = logging.getLogger(__name__)
MAX_OPEN_FILES = 64
EPISODES_PER_FILE = 10_000  # then a new MCAP file: a writer's in-memory index grows with its file
EPISODES_PER_RRD = 500  # then a new Rerun recording: each file stays small enough to open at once (~10 MB)
RRD_FLUSH_SECONDS = 1.0  # buffered episodes go to the Rerun file at least this often (a SIGKILL loses at most this)
GAP_WAIT_S, ASK_EVERY_S, MAX_ASKS = 2.0, 10.0, 3  # a gap open this long is asked for, at most this often, this many times
MAX_REMEMBERED = 20_000  # episode ids kept for telling repeats (history: up to episode_log_cache of each source) from new ones
EPISODE_INBOX = 256  # episode logs waiting to be written; a full inbox holds their senders back


class Recorder:
    def __init__(self, config: TrainConfig, bus: Bus, run: str, run_dir: str, rrd_every: int = 1):
        if rrd_every < 1:
            raise ValueError(f"rrd_every must be >= 1, got {rrd_every}")
        self.config, self.bus, self.run_name, self.rrd_every = config, bus, run, rrd_every
        self.root = os.path.join(run_dir, "episodes")
        os.makedirs(self.root, exist_ok=True)
        self.index_path = os.path.join(self.root, "index.jsonl")
        self.written: collections.OrderedDict[tuple, None] = collections.OrderedDict(
            (_episode_id(e), None) for e in read_index(self.index_path, last=MAX_REMEMBERED))
        self.gaps = EpisodeGaps(GAP_WAIT_S, ASK_EVERY_S, MAX_ASKS)
        self._newest_start: dict[str, int] = {}  # per source, its newest process's source_start
        for source, start, episode in self.written:
            if isinstance(episode, int):
                self.gaps.known(source, start, episode)
        self._lost_logged = 0
        self._next_gap_check = 0.0
        self.inbox = bus.subscribe(bus.keys.episode_logs + "/**", "episode_log", capacity=EPISODE_INBOX,
                                   history=config.episode_log_cache)
        self.repeats = 0
        self.writers: collections.OrderedDict[str, McapEpisodeWriter] = collections.OrderedDict()
        self.rrd_writers: collections.OrderedDict[str, RerunEpisodeWriter] = collections.OrderedDict()
        self._last_rrd_flush = time.monotonic()
        self.contract = DataContract.from_config(config)
        self.action_names = self.contract.action_names
        self.heartbeat = StatsPublisher(bus, "recorder", "0")
        save_blueprint(os.path.join(self.root, "episode.rbl"), self.action_names)
        self.episodes = 0
        self.steps = 0

    def _writer(self, source: str) -> McapEpisodeWriter:
        writer = self.writers.pop(source, None)
        if writer is not None and writer.episodes >= EPISODES_PER_FILE:
            writer.close()
            writer = None
        if writer is None:
            writer = McapEpisodeWriter(unused_path(new_mcap_path(os.path.join(self.root, source))), source)
            while len(self.writers) >= MAX_OPEN_FILES:
                self.writers.popitem(last=False)[1].close()
        self.writers[source] = writer  # last = most recently written
        return writer

    def _rrd_writer(self, source: str, start: int | None, episode: int, image_shape: tuple) -> RerunEpisodeWriter:
        """The source's open Rerun recording, or a new one: after ``EPISODES_PER_RRD``
        episodes, when the source restarted (its episode numbers begin again), and when its
        frames change shape (a recording's image format is fixed)."""
        writer = self.rrd_writers.pop(source, None)
        if writer is not None and (writer.episodes >= EPISODES_PER_RRD or writer.source_start != start
                                   or episode <= writer.last_episode or writer.image_shape != image_shape):
            writer.close()
            writer = None
        if writer is None:
            # A restarted source numbers its episodes from 0 again: never overwrite.
            name = f"episodes-{episode:06d}"
            path = unused_path(os.path.join(self.root, source, "rrd", f"{name}.rrd"))
            renamed = os.path.splitext(os.path.basename(path))[0][len(name):]  # "" or "-2", "-3", ...
            writer = RerunEpisodeWriter(path, f"{self.run_name}-{source}-from-ep{episode}{renamed}", self.action_names,
                                        image_shape, source_start=start)
            while len(self.rrd_writers) >= MAX_OPEN_FILES:
                self.rrd_writers.popitem(last=False)[1].close()
        self.rrd_writers[source] = writer
        return writer

    def flush_rrd(self) -> None:
        """Send the Rerun recordings' buffered episodes (the files are complete up to here)."""
        for writer in self.rrd_writers.values():
            try:
                writer.flush()
            except Exception as error:  # as in write_or_drop: count, log the first, go on
                if self.bus.drop("write_failed", warn=False):
                    log.exception("could not write episodes to %s: %s", writer.path, error)
        self._last_rrd_flush = time.monotonic()

    def write(self, message: dict) -> None:
        try:
            self.contract.check_episode_log(message)
        except wire.WireError as error:
            self.bus.drop(error.reason, f"an episode log from {message['source'][:40]!r}: {error}")
            return
        source, n = message["source"], len(message["actions"])
        f = message["fields"]
        try:
            spooled = spooled_claims(f, self.config.episode_log_cache)
        except wire.WireError as error:
            self.bus.drop(error.reason, f"an episode log from {source[:40]!r}: {error}")
            return
        start = f.get("source_start") if isinstance(f.get("source_start"), int) else None
        key = (source, start, message["episode"])
        now = time.monotonic()
        if start is not None:
            self._newest_start[source] = max(start, self._newest_start.get(source, start))
        for earlier, first, last in spooled:  # what its predecessors sent, in its spool: none may be missing
            self.gaps.expect(source, earlier, first, last, now, message["role"])
        self.gaps.seen(source, start, message["episode"], now, message["role"])
        if key in self.written:
            self.repeats += 1  # history a restarted recorder asked for: written before
            return
        writer = self._writer(source)
        meta = {"run": self.run_name, "source": source, "role": message["role"], "episode": message["episode"],
                "task": self.config.task, "target": f.get("target", ""), "weight_version": f.get("weight_version", 0),
                "epsilon": f.get("epsilon", 0.0), "reason": f.get("reason", ""), "OR": f.get("OR"),
                "success": bool(f.get("success")), "return": float(f.get("return", 0.0)), "length": n,
                "source_start": start, "frame_scale": message["frame_scale"]}
        if isinstance(f.get("epoch"), int):
            meta["epoch"] = f["epoch"]
        writer.write(meta, message, self.action_names)
        rrd = rrd_step = None
        if message["episode"] % self.rrd_every == 0:
            rrd_writer = self._rrd_writer(source, start, message["episode"], message["frames"].shape[1:])
            rrd, rrd_step = rrd_writer.path, rrd_writer.write(meta, message)
        append_index(self.index_path, dict(meta, mcap=_relative(writer.path, self.root),
                                           rrd=_relative(rrd, self.root) if rrd else None, rrd_step=rrd_step))
        self.written[key] = None
        while len(self.written) > MAX_REMEMBERED:
            self.written.popitem(last=False)
        self.episodes += 1
        self.steps += n

    def close(self) -> None:
        """Finish every file: buffered Rerun episodes sent, MCAP files finished."""
        for writer in [*self.rrd_writers.values(), *self.writers.values()]:
            try:
                writer.close()
            except Exception as error:  # one file failing to close must not keep the others open
                log.error("could not close %s: %s", writer.path, error)
        self.rrd_writers.clear()
        self.writers.clear()

    def write_or_drop(self, message: dict) -> None:
        """``write``, and if anything the checks did not foresee still fails, drop and count
        the episode (the first failure of a kind is logged with its traceback) and go on."""
        try:
            self.write(message)
        except Exception as error:  # a logging service must not end the run over one episode
            if self.bus.drop("write_failed", warn=False):  # logged here, with its traceback
                log.exception("could not write an episode of %r: %s", message.get("source"), error)

    def stats(self) -> dict:
        return {"episodes": self.episodes, "steps": self.steps, "open_files": len(self.writers),
                "repeats_skipped": self.repeats, "history_asks": self.gaps.asks, "episodes_lost": self.gaps.lost}

    def check_gaps(self, now: float) -> None:
        """Ask a source's cache for the episodes missing from its numbers when the gap stays
        open; log the episodes given up as lost. Not while this process is cut off from the
        bus: nobody could answer, and a gap is not given up for that."""
        if not self.bus.connected():
            return
        asks = self.gaps.check(now)
        if asks:
            log.warning("episodes missing for %.0f s or more; asking their sources (its cache and spool, or for a "
                        "process that is gone its successor's spool) for them: %s",
                        GAP_WAIT_S, "; ".join(map(str, asks[:5])) + (f"; and {len(asks) - 5} more" if len(asks) > 5 else ""))
        for ask in asks:
            # A gap of the source's newest process is asked of its publisher's cache and of its
            # spool (which reaches further back: what both send is written once); one of an
            # earlier process (gone, its cache with it) of the spool its successor keeps. The key
            # names the role, not a wildcard: the secure profile's rules let a query through
            # only on a key its source may answer on.
            key = self.bus.keys.episode_logs_of(ask.role, ask.source)
            newest = ask.start is None or ask.start >= self._newest_start.get(ask.source, ask.start)
            if newest:
                self.inbox.ask_cached(key, ask.first, ask.last)
            if ask.start is not None:
                self.inbox.ask_spool(key, ask.start, ask.first, ask.last)
        if self.gaps.lost > self._lost_logged:
            ranges = ", ".join(f"{source} {first}-{last}" for source, _, first, last in self.gaps.lost_ranges[-5:])
            log.warning("%d episode(s) lost: no source held them any more after %d asks (latest: %s)",
                        self.gaps.lost - self._lost_logged, MAX_ASKS, ranges)
            self._lost_logged = self.gaps.lost

    def run(self, stop, check_control=lambda: False) -> None:
        try:
            run_turns(stop, check_control, self._turn, lambda: self.heartbeat.beat(self.stats), IdleWait(0.005, 0.005))
            for _, message in self.inbox.poll(EPISODE_INBOX):  # what had arrived is written, not lost
                self.write_or_drop(message)
        finally:
            self.close()

    def _turn(self) -> bool:
        """The episodes that arrived written; the Rerun file flushed and the gaps asked for
        when due; True when an episode came in."""
        busy = False
        for _, message in self.inbox.poll(16):
            self.write_or_drop(message)
            busy = True
        now = time.monotonic()
        if now - self._last_rrd_flush >= RRD_FLUSH_SECONDS:
            self.flush_rrd()
        if now >= self._next_gap_check:
            self.check_gaps(now)
            self._next_gap_check = now + 1.0
        return busy

@functools.lru_cache(maxsize=4 * MAX_OPEN_FILES)
def _relative(path: str, root: str) -> str:
    """``os.path.relpath``, once per file: it took a twentieth of an episode's write."""
    return os.path.relpath(path, root)


def _episode_id(entry: dict) -> tuple:
    return entry.get("source"), entry.get("source_start"), entry.get("episode")
