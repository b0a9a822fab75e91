"""Watching a run from the bus: progress bar, latest stats, training curves.

``Monitor`` subscribes to every service's ``stats``, to ``evaluation`` and to the actors'
``episodes``; the launcher polls it to draw its progress bar and to write the run-level
training curves (``launcher.curves``). ``python -m launcher.monitor`` runs it on its own, which
is how a Docker deployment gets the same progress view and curves.

Stats are keyed by the key they came on, ``stats/<role>/<id>``, never by the payload's own
``role``/``source`` (``common.bus.Inbox`` drops a payload that disagrees with its key): in a
secure run the hub lets each role publish under its own role only, so an actor cannot pass
for ``learner/0`` and hide a hung learner. It also keeps when each service's stats last arrived (``seen_at``): stats are the services'
heartbeat, and the launcher's supervisor restarts a service whose heartbeat stops. Stats of
the project's roles are typed at decode (``wire.STATS_FIELDS``); anything else that still
fails here is dropped and counted, like any malformed message, and the monitor goes on.
"""
from __future__ import annotations

import collections
import json
import time

from common import roles
from common.bus import Bus
from common.results import paper_sr, rank, trained

MAX_SOURCES = 512  # stats keys kept; beyond that, made-up senders are dropped
RUN_UNREACHABLE_S = 5.0  # the run's home unheard this long (its stats come every second): unreachable
# An actor whose heartbeat says it has heard no flow (replay sends one at least every 0.25 s)
# for this long, while this launcher has heard replay all along, is deaf (``Monitor.deaf_actors``).
DEAF_S = 20.0
FRESH_S = 2.0  # stats this recent count as heard now (every service beats at least once a second)


class RunReach:
    """Whether this host still hears the run's home, for a launcher that joined a run.

    Its own session may be up (its local router answers) while the link to the run is cut: the
    replay server's stats (``replay/0``, one a second) stop arriving. ``update`` says whether
    they are overdue by ``after`` seconds, and keeps each outage once it ends, as seconds from
    the last message before it to the first one after (``outages``: ``from_s`` counts from when
    this launcher began to watch the run); ``close`` keeps one still open at the end, with
    ``ongoing`` unless word of the run's end came through it after it began (``end_heard_at``:
    the link was back), ``ended_by: "stop"``. That word is the home's stop or its launcher's
    last heartbeat (``run_complete``), sent together: whichever comes first ends the run here."""

    def __init__(self, say, home: str = roles.REPLAY, after: float = RUN_UNREACHABLE_S):
        self.say, self.home, self.after = say, home, after
        self.started = time.monotonic()
        self.outages: list[dict] = []
        self._since: float | None = None  # the last message before the current outage

    def update(self, seen_at: dict[str, float], now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        last = seen_at.get(self.home)
        if last is None:
            return False  # not heard yet: the run is still coming up, which start() waits for
        if now - last > self.after:
            if self._since is None:
                self._since = last
                self.say(f"the run's {self.home} has not been heard for {now - last:.0f} s: the run is unreachable "
                         "from this host (its link cut?); this host's services keep going and catch up when it is back")
            return True
        if self._since is not None:
            self.say(f"the run is reachable again, after {last - self._since:.0f} s")
            self._end(last)
        return False

    def _end(self, until: float, **extra) -> None:
        self.outages.append({"from_s": round(self._since - self.started, 1), "seconds": round(until - self._since, 1),
                             **extra})
        self._since = None

    def unheard_for(self, now: float | None = None) -> float:
        """Seconds the current outage has lasted (0 while the run is heard)."""
        now = time.monotonic() if now is None else now
        return 0.0 if self._since is None else now - self._since

    def close(self, end_heard_at: float | None = None, now: float | None = None) -> None:
        if self._since is None:
            return
        if end_heard_at is not None and end_heard_at > self._since:
            self._end(end_heard_at, ended_by="stop")
        else:
            self._end(time.monotonic() if now is None else now, ongoing=True)


class Monitor:
    def __init__(self, bus: Bus, total_steps: int):
        self.bus, self.total_steps = bus, total_steps
        self.curves = None  # the run's TrainingCurves, set once they are open (they take seconds)
        # Monitoring: a flood must not hold the senders, nor the launcher's own heartbeat (a
        # put on stats/** from the thread that drains this inbox: Bus.subscribe). A heartbeat
        # lost to a flood is one of many before a service counts as hung; a lost evaluation is
        # read back from evaluations.jsonl (Launcher.final_epoch_in).
        # (A ring's slots are allocated at once and become resident as its head first passes
        # them: 2,048 of ~384 bytes, 0.75 MiB, is minutes of heartbeats; 8,192 took half an hour.)
        self.stats_inbox = bus.subscribe(bus.keys.stats + "/**", "stats", capacity=2048, drop_oldest=True)
        self.eval_inbox = bus.subscribe(bus.keys.evaluation, "evaluation", drop_oldest=True)
        self.episode_inbox = bus.subscribe(bus.keys.episodes + "/actor/**", "episode", capacity=4096, drop_oldest=True)
        self.test_episode_inbox = None  # watch_test_episodes
        self.stats: dict[str, dict] = {}
        self.seen_at: dict[str, float] = {}
        self.heard_since: dict[str, float] = {}  # the start of each source's unbroken stretch of stats
        # Test epochs: every one's number, but only the summaries the launcher uses (the newest
        # three and the best trained one): a long run tests thousands of epochs.
        self.epochs_heard: list[int] = []
        self.evaluation_heard_at: float | None = None  # when the newest test epoch's summary came
        self.newest_evaluations: collections.deque = collections.deque(maxlen=3)
        self.best_evaluation: dict | None = None
        self.recent = collections.deque(maxlen=100)  # recent training episodes
        self.training_episodes = 0

    def watch_test_episodes(self) -> None:
        """Also take the evaluator's episode logs, for the curves' live view. The newest few
        are kept (frames: up to ~160 KB each); older ones are dropped, never waited for."""
        self.test_episode_inbox = self.bus.subscribe(self.bus.keys.episode_logs + "/evaluator/*", "episode_log",
                                                     capacity=4, drop_oldest=True)

    def poll(self) -> None:
        if self.test_episode_inbox is not None:
            for _, m in self.test_episode_inbox.poll():
                if self.curves is not None:
                    self._guarded("bad_episode_log", self.curves.test_episode, m)
        for key, m in self.stats_inbox.poll():
            self._guarded("bad_stats", self._stats, key, m)
        for _, m in self.eval_inbox.poll():
            self._guarded("bad_evaluation", self._evaluation, m["fields"])
        for _, m in self.episode_inbox.poll():
            self._guarded("bad_episode", self._episode, m["fields"])

    def _guarded(self, reason: str, handle, *values) -> None:
        try:
            handle(*values)
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as error:
            self.bus.drop(reason, f"{type(error).__name__}: {error}")

    def _stats(self, bus_key: str, m: dict) -> None:
        # By the key the message came on (stats/<role>/<id>: the hub's access control checked
        # it), never by what the payload says (Inbox drops a payload that disagrees).
        role, source = bus_key[len(self.bus.keys.stats) + 1:].split("/")
        key = f"{role}/{source}"
        if key not in self.stats and len(self.stats) >= MAX_SOURCES:
            raise ValueError(f"more than {MAX_SOURCES} stats sources")
        fields = m["fields"]  # typed by role at decode (wire.STATS_FIELDS; the payload's role is the key's)
        self.stats[key] = fields
        now = time.monotonic()
        if now - self.seen_at.get(key, float("-inf")) > RUN_UNREACHABLE_S:
            self.heard_since[key] = now
        self.seen_at[key] = now
        if self.curves is not None:
            self.curves.stats(role, source, fields, self.env_steps)

    def deaf_actors(self, now: float | None = None) -> dict[str, float]:
        """Actors (``actor/<id>``: seconds since their newest flow) that have heard no flow for
        ``DEAF_S`` seconds while this launcher heard replay all that time, and that beat lately.

        Seen in the mesh test: after its router's restart one actor in two tries never heard
        replay's flow again, nor did its episodes reach the run, while its heartbeat and token
        reached its own launcher and its sibling actor on the same router was fine; it waited for
        credit for the rest of the run. A new session (a restart) is served again."""
        now = time.monotonic() if now is None else now
        if (now - self.seen_at.get(roles.REPLAY, float("-inf")) > FRESH_S
                or now - self.heard_since.get(roles.REPLAY, now) < DEAF_S + FRESH_S):
            return {}
        return {key: fields["flow_age_s"] for key, fields in self.stats.items()
                if key.startswith("actor/") and now - self.seen_at[key] < FRESH_S
                and isinstance(fields.get("flow_age_s"), (int, float)) and fields["flow_age_s"] > DEAF_S}

    def _evaluation(self, fields: dict) -> None:
        self.epochs_heard.append(int(fields["epoch"]))
        self.evaluation_heard_at = time.monotonic()
        self.newest_evaluations.append(fields)
        if trained(fields) and (self.best_evaluation is None or rank(fields) > rank(self.best_evaluation)):
            self.best_evaluation = fields
        if self.curves is not None:
            self.curves.evaluation(fields)

    def _episode(self, fields: dict) -> None:
        self.recent.append(fields)
        self.training_episodes += 1
        if self.curves is not None:
            self.curves.episode(fields)

    @property
    def last_evaluation(self) -> dict | None:
        return self.newest_evaluations[-1] if self.newest_evaluations else None

    @property
    def newest_epoch(self) -> int:
        return max(self.epochs_heard, default=0)

    def kept_evaluations(self) -> list[dict]:
        """The best trained test epoch heard and the newest three, in the order heard: all that
        the end of a run says of the epochs (``common.results.best_evaluation`` of it is the best)."""
        newest = list(self.newest_evaluations)
        best = self.best_evaluation
        return ([best] if best is not None and all(e is not best for e in newest) else []) + newest

    @property
    def env_steps(self) -> int:
        last = self.last_evaluation
        evaluated = last["env_steps"] if last else 0
        return max(int(self.stats.get(roles.REPLAY, {}).get("env_steps", 0)), evaluated)

    def postfix(self) -> dict:
        learner = self.stats.get(roles.LEARNER, {})
        replay = self.stats.get(roles.REPLAY, {})
        last = self.last_evaluation
        recent = list(self.recent)
        eps = [a["epsilon"] for k, a in self.stats.items() if k.startswith("actor/") and "epsilon" in a]
        out = {
            "upd": learner.get("updates", 0),
            "w": learner.get("version", 0),
            "buf": replay.get("size", 0),
            "eps": round(min(eps), 2) if eps else None,
            "train_SR": round(sum(e["success"] for e in recent) / len(recent), 2) if recent else None,
        }
        if last:
            out["SR"] = round(last["SR"], 2)
            out["SR_paper"] = round(paper_sr(last), 2)
            if last.get("OR") is not None:
                out["OR"] = round(last["OR"], 2)
            held = last.get("heldout")
            if isinstance(held, dict) and isinstance(held.get("SR"), (int, float)):
                out["heldout_SR"] = round(held["SR"], 2)
        return out


def main(argv=None) -> int:
    """Exit 0 once the run's final test epoch is in (also when it was before we started),
    1 when the run stopped before it, 130 on Ctrl-C/SIGTERM."""
    import argparse
    import os
    import sys
    import threading

    from tqdm import tqdm

    from common.bus import open_bus
    from common.results import read_evaluations
    from common.service import add_zenoh_config_argument, bus_arguments, config_from_bus, set_on_signals

    parser = argparse.ArgumentParser(description=__doc__ + "\n" + main.__doc__)
    parser.add_argument("--connect", default=None, help="hub endpoint(s)")
    parser.add_argument("--run", required=True)
    parser.add_argument("--run-dir", default=None, help="the run's directory: its evaluations.jsonl counts, curves go here")
    parser.add_argument("--rerun-connect", default=None, help="also stream curves to a Rerun viewer at this URL")
    add_zenoh_config_argument(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()
    set_on_signals(stop)
    bus = open_bus(args.run, stop, **bus_arguments(args), timeout=120)
    if bus is None:
        return 130
    curves = bar = monitor = None
    stopped_at = None
    try:
        config = config_from_bus(bus, stop)  # the run's own: its budget and final epoch
        if config is None:
            return 130
        final = config.final_epoch
        results = os.path.join(args.run_dir, "evaluations.jsonl") if args.run_dir else None

        def over() -> bool:
            if monitor.newest_epoch >= final:
                return True
            return bool(results) and any(e["epoch"] >= final for e in read_evaluations(results))

        monitor = Monitor(bus, config.total_steps)  # subscribed first: the curves take seconds to open
        # Said before the curves open (tensorboardX imports torch): the services of a run that is
        # over exit at once, and `up --abort-on-container-exit` stops this one with them.
        if over():
            print(f"run {args.run} is already over: its final test epoch ({final}) is in {results}; "
                  "start a new run under another name (see the README)", flush=True)
            return 0
        if args.run_dir:
            from launcher.curves import TrainingCurves

            curves = monitor.curves = TrainingCurves(args.run_dir, args.run, args.rerun_connect)
        control = bus.subscribe(bus.keys.control, "control", drop_oldest=True)
        bar = tqdm(total=config.total_steps, unit="step", dynamic_ncols=True,
                   mininterval=0.5 if sys.stderr.isatty() else 15.0)
        last_check = 0.0
        while not stop.is_set():
            monitor.poll()
            bar.n = min(monitor.env_steps, config.total_steps)
            bar.set_postfix(monitor.postfix(), refresh=False)
            bar.update(0)
            if any(True for _ in control.poll()) and stopped_at is None:
                stopped_at = time.monotonic()  # the final evaluation may still be on its way
            if time.monotonic() - last_check > 5.0 or stopped_at is not None:
                last_check = time.monotonic()
                if over():
                    return 0
            if stopped_at is not None and time.monotonic() - stopped_at > 10.0:
                print(f"the run was stopped before its final test epoch ({final})", file=sys.stderr)
                return 1
            time.sleep(0.5)
        return 0 if over() else 130  # stopped with the stack: did the run get to its end first?
    finally:
        if bar is not None:
            bar.close()
        if curves is not None:
            curves.close()
        bus.close()
        if monitor is not None and monitor.last_evaluation:
            print(json.dumps(monitor.last_evaluation, indent=1))


if __name__ == "__main__":
    raise SystemExit(main())
