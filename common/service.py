"""What every service process shares: flags for the bus, signals, logging, liveliness.

A service is a class with ``run(stop, check_control)`` (``common.interfaces.Service``) where
``stop`` is a ``threading.Event`` set by SIGINT/SIGTERM or by a ``control`` stop message.
``main()`` of each service parses the shared flags, opens the bus, declares the liveliness
token, runs, and always closes the bus. A service that polls (replay, recorder, evaluator, an
actor waiting for credit) runs its loop through ``run_turns``; the actor's acting loop and the
learner's request pipeline block on their own work instead.
"""
from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import re
import socket
import signal
import subprocess
import sys
import threading
import time
from typing import Callable

import threadpoolctl

from common import bus as bus_module
from common.bus import Bus, ZenohConfigError, endpoints
from common.cli import program_name
from common.config import TrainConfig, add_config_arguments, config_from_args
from common.interfaces import Service


def base_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=program_name(), description=description)
    net = parser.add_argument_group("bus")
    net.add_argument("--connect", default=None,
                     help="Zenoh endpoint(s) of the hub, comma-separated (default $TGS_CONNECT or tcp/127.0.0.1:7447)")
    net.add_argument("--listen", default=None, help="also listen on these endpoints (comma-separated)")
    add_zenoh_config_argument(net)
    net.add_argument("--run", default=None, help="run name: the bus namespace (default: the run directory's name)")
    net.add_argument("--run-dir", default=None, help="directory for this service's files (checkpoints, logs)")
    net.add_argument("--hang-timeout", type=float, default=120.0,
                     help="exit (code 70) when this service's own loop has not reported for this many seconds, so "
                          "that a supervisor (the launcher, Docker's restart policy) restarts it; 0 = never")
    add_config_arguments(parser)
    return parser


def setup(args, role: str):
    """Config, run name and run dir from the flags; logging to stderr; one BLAS thread."""
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {role} %(levelname)s %(message)s")
    # numpy's OpenBLAS starts a thread per core and, for the learner's batch-128 products, spends
    # ~10x the time of one thread keeping them in step; every service is one of several
    # processes sharing the cores, as torch's single thread is (bench.learner_update).
    threadpoolctl.threadpool_limits(1, user_api="blas")
    config = config_from_args(args)
    run_dir = args.run_dir or os.path.join("runs", args.run or "default")
    run = args.run or os.path.basename(os.path.abspath(run_dir))
    make_run_dir(run_dir)
    return config, run, run_dir


def make_run_dir(path: str) -> None:
    """Create a run directory (and parents), or exit with a message saying why it cannot be."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as error:
        raise SystemExit(f"error: cannot create the run directory {path}: {error.strerror} (user id {os.getuid()}; "
                         "in Docker the bind-mounted runs/ must be writable by the image's user, uid 1000)") from None


def add_zenoh_config_argument(parser) -> None:
    parser.add_argument("--zenoh-config", default=os.environ.get(ZENOH_CONFIG_ENV), metavar="FILE",
                        help="a Zenoh configuration (json5, as zenohd takes) merged over this project's settings: "
                             "TLS, credentials, routers; --connect/--listen still win "
                             f"(default ${ZENOH_CONFIG_ENV}; the secure profile writes one per role)")


ZENOH_CONFIG_ENV = "TGS_ZENOH_CONFIG"


def bus_arguments(args) -> dict:
    """Connect/listen endpoints and the Zenoh config file from the shared flags."""
    try:
        zenoh_config = getattr(args, "zenoh_config", None)
        if zenoh_config:
            bus_module.load_zenoh_config(zenoh_config)  # a bad file is an error at start, naming it
        # With a config file, its own connect endpoints count when --connect is not given.
        connect = endpoints(args.connect, default=not zenoh_config)
        listen = [e for e in (getattr(args, "listen", None) or "").split(",") if e]
    except (ValueError, ZenohConfigError) as error:
        raise SystemExit(f"error: {error}") from None
    return {"connect": connect, "listen": listen, "zenoh_config": zenoh_config}


def open_bus(args, run: str, stop) -> Bus | None:
    try:
        return bus_module.open_bus(run, stop, **bus_arguments(args))
    except ZenohConfigError as error:
        raise SystemExit(f"error: {error}") from None


def container_id() -> str:
    """The first 12 hex digits of this Docker container's id (from the bind mount of its
    /etc/hostname, which is there with any network mode), else HOSTNAME-PID."""
    try:
        with open("/proc/self/mountinfo") as f:
            found = re.search(r"/containers/([0-9a-f]{64})/", f.read())
    except OSError:
        found = None
    return found.group(1)[:12] if found else f"{socket.gethostname()}-{os.getpid()}"


PARENT_ENV = "TGS_PARENT_PID"


# On this signal a service writes the stacks of all its threads to stderr (its log) and runs on:
# a supervisor sends it before it kills one that hung or would not stop, so that the log says
# where it was stuck (kill_showing_stacks).
STACKS_SIGNAL = signal.SIGUSR1


def kill_showing_stacks(proc, grace: float = 0.5) -> None:
    """SIGKILL ``proc`` (a ``subprocess.Popen``) and reap it, first asking it for its threads'
    stacks (``STACKS_SIGNAL``); ``grace`` seconds for them to be written."""
    if proc.poll() is None:
        proc.send_signal(STACKS_SIGNAL)
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:  # still running, as expected
            pass
    proc.kill()
    proc.wait()


def set_on_signals(event: threading.Event, on_signal: Callable[[], None] | None = None) -> None:
    """Set ``event`` on SIGINT/SIGTERM (``on_signal()`` first, if given: it must take no lock).

    Not from the handler itself: Python runs a handler in the main thread between two of its
    bytecodes, which may be inside ``event.set()`` (the loop honouring a ``stop`` command), and
    that method's lock is not reentrant: the handler waited on its own thread for ever (seen:
    an actor that a Ctrl-C arriving with the run's ``stop`` left hung). The handler only writes
    a byte to a pipe, which takes no lock; a thread of ours reads it and sets the event."""
    wake_read, wake_write = os.pipe()

    def handler(signum, frame):
        if on_signal is not None:
            on_signal()
        os.write(wake_write, b"\0")

    def set_when_woken():
        while os.read(wake_read, 1):
            event.set()

    threading.Thread(target=set_when_woken, name="signals", daemon=True).start()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT/SIGTERM, or when the launcher that started us is gone. Also
    makes ``STACKS_SIGNAL`` write every thread's stack to stderr."""
    stop = threading.Event()
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
    set_on_signals(stop)
    parent = os.environ.get(PARENT_ENV)
    if parent:
        def watch_parent():
            while not stop.wait(1.0):
                if os.getppid() != int(parent):  # orphaned: the launcher died without stopping us
                    stop.set()

        threading.Thread(target=watch_parent, daemon=True).start()
    return stop


def serve(args, run: str, role: str, source: str, build: Callable[[Bus, TrainConfig], Service],
          config: TrainConfig | None = None) -> None:
    """Open the bus, build the service (``build(bus, config)``), declare it alive once it is
    ready, run it until stopped, and always close the bus. ``config`` None: take the run's
    configuration from the bus (``config_from_bus``)."""
    stop = stop_on_signals()
    bus = open_bus(args, run, stop)
    if bus is None:
        return
    try:
        if config is None and (config := config_from_bus(bus, stop)) is None:
            return
        service = build(bus, config)
        bus.declare_alive(role, source)  # alive = ready: the launcher starts actors after the others
        if args.hang_timeout > 0:
            start_watchdog(args.hang_timeout, stop)
        service.run(stop, watch_control(bus, stop))
        heartbeat, stats = getattr(service, "heartbeat", None), getattr(service, "stats", None)
        if heartbeat is not None and stats is not None:  # the last stats, due or not: the run's final ones
            heartbeat.beat(stats, force=True)
    finally:
        bus.close()


def exit_when_done(main: Callable[[], None]) -> None:
    """Run a service's ``main``, then end the process at once with its exit code, skipping
    the interpreter's teardown. By then the service has closed its files and its bus; what
    is left is the native libraries' teardown (Zenoh's runtime, torch, pybullet), which took
    1-3 s per service on a 2-core machine, was the slowest part of every stop, and is where
    Zenoh has known wedges at exit. An exception other than ``SystemExit`` ends the process
    the usual way, its traceback printed."""
    try:
        main()
        code = 0
    except SystemExit as exit:
        code = exit.code
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)  # what SystemExit("message") prints
        code = 1
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code or 0)


def watch_control(bus: Bus, stop: threading.Event):
    """An inbox of control messages; call ``check()`` in the loop to honour ``stop``. It drops
    its oldest when full: the evaluator itself sends ``stop`` from the loop that drains it."""
    inbox = bus.subscribe(bus.keys.control, "control", drop_oldest=True)

    def check() -> bool:
        for _, message in inbox.poll():
            if message["command"] == "stop":
                stop.set()
        return stop.is_set()

    return check


def config_from_bus(bus: Bus, stop: threading.Event) -> TrainConfig | None:
    """The run's configuration as its replay server serves it (``config`` queries); waits,
    saying so every 10 s, until one answers. None if ``stop`` is set first."""
    log = logging.getLogger("config")
    started, next_note = time.monotonic(), 5.0
    while not stop.is_set():
        message = bus.ask(bus.keys.config, "config", timeout=2.0)
        if message is not None:
            try:
                config = TrainConfig.from_json(message["json"]).resolve()
            except (ValueError, TypeError) as error:
                bus.drop("bad_config", str(error))
            else:
                log.info("took the run's configuration from the bus: %s, %s, reward %s, %s steps", config.task,
                         config.agent, config.reward, f"{config.total_steps:,}")
                return config
        if time.monotonic() - started > next_note:
            log.warning("waiting for the run's configuration on %s (is its replay server up?)", bus.keys.config)
            next_note += 10.0
        stop.wait(0.5)
    return None


HUNG_EXIT_CODE = 70
# A service that cannot run with the configuration it was given (e.g. --device cuda on a
# machine without CUDA) exits with sysexits' EX_CONFIG: a restart would fail the same way,
# so the supervisor stops the run with the service's message instead of retrying.
CONFIG_ERROR_EXIT_CODE = 78


def refuse_configuration(message: str) -> None:
    """Exit with ``message`` on stderr and ``CONFIG_ERROR_EXIT_CODE``."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.exit(CONFIG_ERROR_EXIT_CODE)


# When this process last called ``StatsPublisher.beat`` (time.monotonic()), for the watchdog. One
# for the process, not one per StatsPublisher: the watchdog watches the process (it starts before
# the service has made its StatsPublisher) and a beat from any of its loops is progress.
_last_beat = 0.0


def start_watchdog(timeout: float, stop: threading.Event) -> None:
    """Exit the process when its service loop stops beating for ``timeout`` seconds.

    A hung loop (a deadlock, a wait that never returns) cannot stop itself, and Docker's
    restart policy only acts on an exit: so a thread checks ``_last_beat`` and ends the
    process with ``HUNG_EXIT_CODE`` for the supervisor to restart it.
    """
    global _last_beat
    _last_beat = time.monotonic()

    def watch():
        while not stop.wait(1.0):
            silent = time.monotonic() - _last_beat
            if silent > timeout:
                logging.getLogger("watchdog").error("no progress for %.0f s: exiting for a restart; where each "
                                                    "thread was:", silent)
                logging.shutdown()
                faulthandler.dump_traceback(all_threads=True)
                os._exit(HUNG_EXIT_CODE)

    threading.Thread(target=watch, name="watchdog", daemon=True).start()


class IdleWait:
    """The sleep of a polling loop with nothing to do: ``shortest`` after work, doubling
    while idle up to ``longest``. Each wakeup of an idle loop costs a context switch and a
    round of polls; at a fixed 0.5 ms an idle replay server used 7% of a core. ``busy()``
    after any work keeps the next message's wait short (at most ``longest`` after a lull)."""

    def __init__(self, shortest: float = 0.0005, longest: float = 0.002):
        if not 0 < shortest <= longest:
            raise ValueError(f"need 0 < shortest <= longest, got {shortest} and {longest}")
        self.shortest, self.longest = shortest, longest
        self._next = shortest

    def busy(self) -> None:
        self._next = self.shortest

    def idle(self) -> None:
        time.sleep(self._next)
        self._next = min(self.longest, 2 * self._next)



def run_turns(stop: threading.Event, check_control: Callable[[], bool], turn: Callable[[], bool],
              beat: Callable[[], object], idle: IdleWait, finished: Callable[[], bool] = lambda: False) -> bool:
    """The loop of a service that polls: ``turn()`` (True when it found work), ``beat()`` (the
    heartbeat: a service whose beats stop is restarted as hung), then ``idle``'s sleep after a
    turn that found nothing. Until a stop signal (``stop``), the run's stop message
    (``check_control``) or the service's own end (``finished()``, asked after each turn):
    True when it was ``finished``."""
    while not stop.is_set() and not check_control():
        worked = turn()
        beat()
        if finished():
            return True
        if worked:
            idle.busy()
        else:
            idle.idle()
    return False

class StatsPublisher:
    """A service's ``stats``, published at most every ``every`` seconds.

    Stats are also the service's heartbeat: the launcher restarts a service whose stats stop
    for longer than its hang timeout, so call ``beat`` from every loop that can last,
    waiting loops included. ``fields`` is called only when a message is due.
    """

    def __init__(self, bus: Bus, role: str, source: str, every: float = 1.0):
        self.bus, self.role, self.source, self.every = bus, role, source, every
        self.key = bus.keys.stats_of(role, source)
        self._last = float("-inf")

    def beat(self, fields, force: bool = False) -> bool:
        global _last_beat
        now = time.monotonic()
        _last_beat = now
        if now - self._last < self.every and not force:
            return False
        self._last = now
        self.bus.send(self.key, "stats", role=self.role, source=self.source, fields=dict(fields(), dropped=dict(self.bus.dropped)))
        return True
