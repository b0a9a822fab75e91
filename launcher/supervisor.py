"""Supervision: the launcher's services are restarted when they die or hang.

A lost actor is lost throughput, not a lost run (as in Ape-X, Acme or RLlib's restart of
failed workers); a lost stateful service comes back from what it saved: the learner from its
newest checkpoint, replay from its snapshot, the evaluator from ``evaluations.jsonl``.

Semantics, per supervised child:

* **Dead**: the process exited while the run still needs it. Any non-zero exit is a failure;
  exit 0 is a failure too unless the child's role is in ``finished`` (actors end by
  themselves at the step budget; everyone ends once the run is over) within
  ``finish_grace`` seconds of the exit: an actor learns that the budget is spent from
  replay's ``flow``, the launcher from replay's stats, which may come a moment later.
* **Hung**: the process runs but its heartbeat (``stats``, at least once a second from every
  service) or its liveliness token has been missing for ``hang_timeout`` seconds, counted
  from its start at the earliest; before its first stats since it started, for
  ``max(hang_timeout, start_grace)``: starting (importing torch and pybullet, opening a
  session) took over 15 s on a loaded 2-core machine, and a short ``--hang-timeout`` then
  killed every service as it started. It is SIGKILLed (after it is asked to write its threads'
  stacks to its log: ``common.service.kill_showing_stacks``) and counts as a failure. Children without
  a heartbeat (the hub) are only watched for dying. Silence while the launcher's own session
  is cut off (its hub restarting) is the bus's, not the services': nobody is judged hung
  then, and the count starts again once the launcher is back on the bus (else a launcher cut
  off for longer than the hang timeout would kill every service as it came back).
* **Deaf**: it beats, but says it has heard nothing from the run for long while this launcher
  hears the run (``deaf``, from ``Monitor.deaf_actors``): its session lost its routes (seen
  after a router's restart). It is killed and restarted like a hung one.
* **Restart** after a backoff of ``backoff_start * 2^(k-1)`` seconds (capped at
  ``backoff_max``) for the k-th failure of that role within ``failure_window``; same command
  line, same log file (appended).
* **Give up** when a role fails ``max_failures`` times within ``failure_window`` seconds:
  ``check`` then returns a message that names the role and its log, and the launcher stops
  the run; for a child the run can do without (``essential=False``: the live view), the
  message is only reported and that child stays down.

Every restart is recorded (time, role, name, reason, and once its heartbeat is back, how many
seconds the role was away) in ``restarts``.
"""
from __future__ import annotations

import dataclasses
import subprocess
import time
from typing import Callable

from common.service import CONFIG_ERROR_EXIT_CODE, kill_showing_stacks


@dataclasses.dataclass
class Child:
    role: str
    name: str
    argv: list[str]
    heartbeat: str | None  # the role/id of its stats and liveliness token; None: not watched
    proc: object = None
    started: float = 0.0
    restart_at: float | None = None  # waiting to be restarted
    missing_since: float | None = None  # liveliness token not seen since
    exited_at: float | None = None  # when it was first seen to have exited with code 0
    essential: bool = True  # False: when it fails too often, it is given up alone, not the run
    done: bool = False  # ended as expected; not restarted


class Supervisor:
    def __init__(self, spawn: Callable[[str, list[str]], object], *, hang_timeout: float = 60.0,
                 max_failures: int = 5, failure_window: float = 300.0, backoff_start: float = 1.0,
                 backoff_max: float = 30.0, start_grace: float = 120.0, finish_grace: float = 5.0,
                 clock: Callable[[], float] = time.monotonic,
                 report: Callable[[str], None] = print, log_hint: str = "see logs/{name}.log"):
        if hang_timeout <= 0 or max_failures < 1 or failure_window <= 0 or backoff_start < 0:
            raise ValueError("hang_timeout and failure_window must be > 0, max_failures >= 1, backoff_start >= 0")
        self.spawn, self.clock, self.report, self.log_hint = spawn, clock, report, log_hint
        self.hang_timeout, self.max_failures, self.failure_window = hang_timeout, max_failures, failure_window
        self.backoff_start, self.backoff_max, self.start_grace = backoff_start, backoff_max, start_grace
        self.finish_grace = finish_grace
        self.children: list[Child] = []
        self.restarts: list[dict] = []
        self.token_losses: list[dict] = []  # every gap in a running child's liveliness token
        self._failures: dict[str, list[float]] = {}
        self._bus_back = float("-inf")  # when the launcher's session was last seen cut off

    def add(self, role: str, name: str, argv: list[str], heartbeat: str | None, essential: bool = True) -> Child:
        child = Child(role, name, argv, heartbeat, essential=essential)
        self._start(child)
        self.children.append(child)
        return child

    def _start(self, child: Child) -> None:
        child.proc = self.spawn(child.name, child.argv)
        child.started, child.restart_at, child.missing_since, child.exited_at = self.clock(), None, None, None

    def _may_have_finished(self, child: Child, now: float) -> bool:
        if child.exited_at is None:
            child.exited_at = now
        return now - child.exited_at < self.finish_grace

    def running(self) -> list[Child]:
        return [c for c in self.children if c.proc is not None and c.proc.poll() is None]

    def check(self, alive: set[str], seen_at: dict[str, float], finished: set[str] = frozenset(),
              bus_up: bool = True, deaf: dict[str, float] | None = None) -> str | None:
        """One round: notice dead, hung and deaf children, restart those whose backoff is over.
        ``bus_up``: whether the launcher's own session reaches the bus now; ``deaf``: the
        heartbeats (role/id) of services deaf to the run, with how long they have been.
        Returns a message when a role has failed too often (the run should stop)."""
        now = self.clock()
        if not bus_up:
            self._bus_back = now
        for child in self.children:
            if child.done or child.restart_at is not None:
                continue
            code = child.proc.poll()
            if code is None:
                reason = self._hung(child, alive, seen_at, now)
                if reason is None and child.heartbeat in (deaf or {}):
                    reason = f"deaf: heard nothing from replay for {deaf[child.heartbeat]:.0f} s while this launcher did"
                if reason is None:
                    continue
                kill_showing_stacks(child.proc)
            elif code == 0 and (child.role in finished or "*" in finished):
                child.done = True
                continue
            elif code == 0 and self._may_have_finished(child, now):
                continue  # the news that its work is over may still be on its way
            elif code == CONFIG_ERROR_EXIT_CODE:
                return (f"{child.name} refused its configuration (exit code {code}); not restarting it; "
                        f"{self.log_hint.format(name=child.name)}")
            else:
                reason = f"exited with code {code}" if code >= 0 else f"killed by signal {-code}"
            gave_up = self._failed(child, reason, now)
            if gave_up:
                return gave_up
        self._note_recoveries(seen_at)
        for child in self.children:
            if child.restart_at is not None and now >= child.restart_at and "*" not in finished:
                self._start(child)
        return None

    def _hung(self, child: Child, alive: set[str], seen_at: dict[str, float], now: float) -> str | None:
        if child.heartbeat is None:
            return None
        seen = seen_at.get(child.heartbeat, float("-inf"))
        if seen < child.started:  # not heard from since it started: still starting, or hung at start
            if now - max(child.started, self._bus_back) > max(self.hang_timeout, self.start_grace):
                return f"hung: no stats for {now - child.started:.0f} s since it started"
            return None
        if now - max(seen, self._bus_back) > self.hang_timeout:
            return f"hung: no stats for {now - seen:.0f} s"
        if child.heartbeat in alive:
            if child.missing_since is not None:
                self._token_lost(child, now)
            child.missing_since = None
        elif child.missing_since is None:
            child.missing_since = now
        elif now - max(child.started, child.missing_since, self._bus_back) > self.hang_timeout:
            self._token_lost(child, now)
            return f"hung: no liveliness token for {now - max(child.started, child.missing_since):.0f} s"
        return None

    def _token_lost(self, child: Child, now: float) -> None:
        """A running child's token was missing from ``missing_since`` to ``now`` (back, or
        given up on): every such gap is kept for the run's summary, however short."""
        missing = now - max(child.started, child.missing_since)
        self.token_losses.append({"time": round(time.time() - missing, 3), "role": child.role, "name": child.name,
                                  "missing_s": round(missing, 2)})

    def restart(self, name: str, reason: str) -> bool:
        """Restart the running child ``name`` at once, on purpose: recorded in ``restarts``
        with ``reason`` but not a failure (it counts toward no give-up). False if it is not
        running (dead and due for its own restart, or done)."""
        child = next((c for c in self.children if c.name == name), None)
        if child is None or child.done or child.restart_at is not None or child.proc.poll() is not None:
            return False
        child.proc.terminate()  # (a router that closes says so to the routers it links to)
        try:
            child.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            child.proc.kill()
            child.proc.wait(timeout=10)
        now = self.clock()
        self.restarts.append({"time": time.time(), "role": child.role, "name": child.name, "reason": reason,
                              "restart_in_s": 0.0, "back_after_s": None, "_at": now})
        self.report(f"{child.name} restarted: {reason}")
        self._start(child)
        return True

    def _failed(self, child: Child, reason: str, now: float) -> str | None:
        recent = [t for t in self._failures.get(child.role, []) if now - t <= self.failure_window] + [now]
        self._failures[child.role] = recent
        if len(recent) >= self.max_failures:
            message = (f"{child.name} failed {len(recent)} times within {self.failure_window:.0f} s (last: {reason}); "
                       f"giving up; {self.log_hint.format(name=child.name)}")
            if child.essential:
                return message
            child.done = True
            self.report(f"{message}; the run goes on without it")
            return None
        delay = min(self.backoff_max, self.backoff_start * 2 ** (len(recent) - 1))
        child.restart_at = now + delay
        self.restarts.append({"time": time.time(), "role": child.role, "name": child.name, "reason": reason,
                              "restart_in_s": round(delay, 1), "back_after_s": None, "_at": now})
        self.report(f"{child.name} {reason}; restarting it in {delay:.0f} s (failure {len(recent)} of "
                    f"{self.max_failures} allowed within {self.failure_window:.0f} s)")
        return None

    def _note_recoveries(self, seen_at: dict[str, float]) -> None:
        """Fill in how long each restarted role was away, once its heartbeat is back."""
        by_name = {c.name: c for c in self.children}
        for entry in self.restarts:
            child = by_name[entry["name"]]
            if entry["back_after_s"] is None and child.heartbeat and child.restart_at is None:
                back = seen_at.get(child.heartbeat, float("-inf"))
                if back > child.started:
                    entry["back_after_s"] = round(back - entry["_at"], 2)

    def summary(self) -> list[dict]:
        return [{k: v for k, v in entry.items() if not k.startswith("_")} for entry in self.restarts]
