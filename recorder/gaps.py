"""Which episodes of each source the recorder has not seen, and when to ask for them again.

Every source process numbers its finished episodes 0, 1, 2, ... (``source_start`` tells a
restarted process from its predecessor), so a number that arrives before its predecessors
shows a gap. Most gaps close by themselves within a second (history replies, Zenoh's own
recovery after a missed message). One that stays open longer than ``wait`` seconds is
*overdue*: the recorder then asks that source's cache for exactly the missing numbers
(``Inbox.ask_cached``), at most once every ``ask_every`` seconds per source. Why Zenoh's
recovery is not enough: a restarted recorder asks each source for its history once, when it
starts; if the router restarts while those replies are under way, the rest never comes, and
the first episode that arrives afterwards is taken as where that source begins.

An answer that fills part of the gap starts its count of asks again (a long gap comes in
as fast as the recorder takes it, over several asks). A gap still open after ``max_asks``
asks that brought nothing (plus ``ask_every`` for the last answer) is given up: its episodes are counted as lost (they are older than the source's cache, or the source
is gone) and never asked for again.

Memory is bounded: per source process, the lowest number not yet seen and the numbers seen
above it (a gap given up moves the lowest number past it).
"""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class _Source:
    next: int  # the lowest episode number not seen yet
    above: set  # numbers seen above ``next``
    open_since: float | None = None  # when the current gap was first seen
    asks: int = 0  # asks made since it opened or last moved
    last_ask: float | None = None
    asked_at_next: int = -1  # ``next`` when it was last asked for: moved since, the answer brought some
    role: str | None = None  # the role whose key it sends on (an ask names it: access rules match keys)


def _advance(state: _Source, to: int) -> None:
    """Numbers below ``to`` are done with: ``next`` moves there and on past those seen above."""
    state.next = to
    while state.next in state.above:
        state.above.discard(state.next)
        state.next += 1


@dataclasses.dataclass(frozen=True)
class Ask:
    """Episodes ``first``..``last`` (inclusive) of one source process to ask its cache for;
    some of them may have arrived already (the span covers every hole below the newest)."""
    source: str
    start: object  # source_start: which process of that source
    first: int
    last: int
    role: str | None = None

    def __str__(self) -> str:
        return f"{self.source} (process started {self.start}): episodes {self.first}-{self.last}"


class EpisodeGaps:
    def __init__(self, wait: float = 2.0, ask_every: float = 10.0, max_asks: int = 3):
        if wait < 0 or ask_every <= 0 or max_asks < 1:
            raise ValueError(f"need wait >= 0, ask_every > 0, max_asks >= 1; got {wait}, {ask_every}, {max_asks}")
        self.wait, self.ask_every, self.max_asks = wait, ask_every, max_asks
        self.sources: dict[tuple, _Source] = {}
        self.asks = 0  # asks made, over all sources
        self.lost = 0  # episodes given up
        self.lost_ranges: list[tuple] = []  # (source, source_start, first, last) of each gap given up, newest last

    def known(self, source: str, start, episode: int) -> None:
        """An episode written before this process started (from the index): where its source's
        numbering stands, without claiming the numbers before it (the index keeps only the
        last entries, so its oldest number of a source is not where that source began)."""
        state = self.sources.get((source, start))
        if state is None:
            self.sources[(source, start)] = _Source(episode + 1, set())
        else:
            self.seen(source, start, episode, now=None)

    def seen(self, source: str, start, episode: int, now: float | None, role: str | None = None) -> None:
        """An episode arrived (or was already written); ``role``: the role in its key."""
        state = self.sources.setdefault((source, start), _Source(0, set()))
        state.role = role or state.role
        if episode < state.next or episode in state.above:
            return
        if episode == state.next:
            _advance(state, episode + 1)
        else:
            state.above.add(episode)
        if not state.above:
            state.open_since, state.asks, state.last_ask = None, 0, None
        elif state.open_since is None:
            state.open_since = now

    def expect(self, source: str, start, first: int, last: int, now: float | None, role: str | None = None) -> None:
        """A source's successor says that its earlier process ``start`` sent episodes
        ``first``..``last`` (its spool holds them, common/episode_spool.py): those not seen are a
        gap like any other, even where none of that process's episodes ever arrived (numbering
        then starts at ``first``). A mark at ``last + 1`` closes the span; no episode of a
        process that has ended can carry that number."""
        if (source, start) not in self.sources:
            self.sources[(source, start)] = _Source(first, set())
        self.seen(source, start, last + 1, now, role)

    def gaps(self) -> dict[tuple, tuple[int, int]]:
        """Each source process with a gap: (first missing, last missing) of its lowest gap."""
        return {key: (s.next, min(s.above) - 1) for key, s in self.sources.items() if s.above}

    def check(self, now: float) -> list[Ask]:
        """What to ask for now: one ``Ask`` per source whose gap is overdue and not asked for
        within ``ask_every``. Gives up the gaps that got their last answer."""
        self._give_up(now)
        due = []
        for (source, start), s in self.sources.items():
            if s.above and s.next != s.asked_at_next:
                s.asks = 0  # the last answer filled part of it
            if (not s.above or s.open_since is None or now - s.open_since < self.wait or s.asks >= self.max_asks
                    or (s.last_ask is not None and now - s.last_ask < self.ask_every)):
                continue
            s.asks, s.last_ask, s.asked_at_next = s.asks + 1, now, s.next
            due.append(Ask(source, start, s.next, max(s.above) - 1, s.role))
        self.asks += len(due)
        return due

    def _give_up(self, now: float) -> None:
        """Each source's lowest gap, once asked for ``max_asks`` times and answered: lost."""
        for (source, start), s in self.sources.items():
            if not s.above or s.asks < self.max_asks or now - s.last_ask < self.ask_every or s.next != s.asked_at_next:
                continue
            first, last = s.next, min(s.above) - 1
            self.lost += last - first + 1
            self.lost_ranges = (self.lost_ranges + [(source, start, first, last)])[-20:]
            _advance(s, last + 1)
            # a gap above it gets its own asks
            s.open_since, s.asks, s.last_ask = (now, 0, None) if s.above else (None, 0, None)
