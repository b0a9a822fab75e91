"""Recovery: SIGKILL each role of a live `make run` in turn; seconds until it is back at work.

    python -m bench.recovery [--total-steps 200000] [--roles learner,replay,...]

Starts the launcher (defaults plus the flags given), waits for the first test epoch, then
for each role: SIGKILL its process, and time until the restarted one holds its liveliness
token again (declared once it is built and about to serve: checkpoint, snapshot or
evaluations already loaded). For the hub: until its port accepts connections again. The run
must then still end by itself with exit 0. Prints one table row per role and the run's
restarts from summary.json. The test suite uses ``kill_and_wait`` on a small budget
(tests/test_service_faults.py).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

import psutil

from bench.common import end_process, free_port, machine
from common.bus import Bus, open_bus

# How to recognise each role's process among the launcher's children.
ROLES = {
    "learner": (["-m", "learner"],), "replay": (["-m", "replay"],), "evaluator": (["-m", "evaluator"],),
    "recorder": (["-m", "recorder"],), "actor-0": (["-m", "actors"], ["--index", "0"]), "hub": (["-m", "launcher.hub"],),
    "actor-1": (["-m", "actors"], ["--index", "1"]),
}
TOKENS = {"learner": "learner/0", "replay": "replay/0", "evaluator": "evaluator/0", "recorder": "recorder/0",
          "actor-0": "actor/actor-0", "hub": None, "actor-1": "actor/actor-1"}
# "recorder+actor-0": actor-0 dies a second after the recorder, while it is away: what the
# recorder had not fetched from its cache comes back from the successor's spool
# (common/episode_spool.py; docs/RELIABILITY.md). "recorder+hub": the hub dies a second after
# the recorder, so the recorder's successor starts while no router is there, and the recorder
# dies after the hub's first restart (the order that once lost 8-50 episodes).
KILLED_IN_TURN = ("learner", "replay", "evaluator", "recorder+actor-0", "hub", "recorder+hub")


def find_child(launcher_pid: int, role: str) -> psutil.Process | None:
    """The launcher's child process of ``role`` (None between a death and its restart)."""
    def has(cmdline, part):
        return any(cmdline[i:i + len(part)] == part for i in range(len(cmdline)))

    for child in psutil.Process(launcher_pid).children():
        try:
            cmdline = child.cmdline()
        except psutil.Error:
            continue
        if all(has(cmdline, part) for part in ROLES[role]):
            if child.status() != psutil.STATUS_ZOMBIE:
                return child
    return None


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def kill_and_wait(launcher: subprocess.Popen, role: str, bus: Bus, hub_port: int, timeout: float = 90.0,
                  how: int = signal.SIGKILL, gap: float = 1.0) -> float:
    """SIGKILL ``role``'s process (or freeze it: ``how=SIGSTOP``, for the supervisor to find it
    hung); seconds until its successor is back (see the module doc). ``"a+b"``: kill a, then b
    ``gap`` seconds later while a is still away; seconds until both are back."""
    kills = []
    for i, name in enumerate(role.split("+")):
        if i:
            time.sleep(gap)
        kills.append(_kill(launcher, name, bus, how, time.monotonic() + timeout))
    started = kills[0][3]  # the first kill (each: role, victim, watcher, when killed, deadline)
    for kill in kills:
        _wait_back(launcher, hub_port, *kill)
    return time.monotonic() - started


def _kill(launcher, role: str, bus: Bus, how: int, deadline: float):
    victim = find_child(launcher.pid, role)
    assert victim is not None, f"no {role} process to kill"
    watcher = bus.watch_alive()
    token = TOKENS[role]
    while token is not None and token not in watcher.poll():  # its token, before the kill
        assert time.monotonic() < deadline, f"{role} holds no liveliness token"
        time.sleep(0.05)
    started = time.monotonic()
    victim.send_signal(how)
    if how == signal.SIGKILL:
        victim.wait(timeout=10)
    return role, victim, watcher, started, deadline


def _wait_back(launcher, hub_port: int, role: str, victim, watcher, started: float, deadline: float) -> None:
    token = TOKENS[role]
    gone = token is None
    while time.monotonic() < deadline:
        assert launcher.poll() is None, f"the launcher ended (code {launcher.returncode}) after {role} was killed"
        successor = find_child(launcher.pid, role)
        if token is None:
            if successor is not None and successor.pid != victim.pid and _port_open(hub_port):
                return
        else:
            alive = watcher.poll()
            # (a SIGKILLed session's token goes within a few ms: one seen half a second after the
            # kill is its successor's, though this watcher was not polled in between)
            gone = gone or token not in alive or (not victim.is_running() and time.monotonic() - started > 0.5)
            if gone and token in alive and successor is not None and successor.pid != victim.pid:
                return
        time.sleep(0.02)
    raise AssertionError(f"{role} was not back within {deadline - started:.0f} s of its kill")


def start_launcher(run_dir: str, port: int, flags: list[str], log_path: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=os.environ.get("TGS_TEST_HOME", tempfile.gettempdir()))
    with open(log_path, "wb") as log:
        return subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{port}", "--run-dir", run_dir,
                                 *flags], stdout=log, stderr=subprocess.STDOUT, env=env)


def wait_for_first_epoch(launcher: subprocess.Popen, run_dir: str, timeout: float) -> None:
    path = os.path.join(run_dir, "evaluations.jsonl")
    deadline = time.monotonic() + timeout
    while not (os.path.exists(path) and os.path.getsize(path) > 0):
        assert launcher.poll() is None, f"the launcher ended early (code {launcher.returncode})"
        assert time.monotonic() < deadline, "no test epoch within the time allowed"
        time.sleep(0.2)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--roles", default=",".join(KILLED_IN_TURN),
                        help="roles to kill, in order; a+b: b a second after a, while a is away")
    parser.add_argument("--total-steps", type=int, default=200_000)
    args, flags = parser.parse_known_args(argv)
    roles = args.roles.split(",")
    for role in roles:
        for name in role.split("+"):
            if name not in ROLES:
                parser.error(f"unknown role {name!r}; allowed: {', '.join(ROLES)} (a+b: b killed a second after a)")
    run_dir = tempfile.mkdtemp(prefix="tgs-recovery-")
    port = free_port()
    launcher = start_launcher(run_dir, port, ["--total-steps", str(args.total_steps), *flags], os.path.join(run_dir, "launcher.out"))
    print(machine())
    print(f"run directory {run_dir}; flags: --total-steps {args.total_steps} {' '.join(flags)}")
    bus = open_bus(os.path.basename(run_dir), connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    try:
        wait_for_first_epoch(launcher, run_dir, 300)
        rows = []
        for role in roles:
            seconds = kill_and_wait(launcher, role, bus, port)
            rows.append((role, seconds))
            print(f"  {role}: back after {seconds:.1f} s", flush=True)
            time.sleep(2.0)
        code = launcher.wait(timeout=3600)
    finally:
        bus.close()
        if launcher.poll() is None:
            end_process(launcher, signal.SIGINT, 120)
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    print("| role | SIGKILL -> back at work |\n|---|---|")
    for role, seconds in rows:
        print(f"| {role} | {seconds:.1f} s |")
    print(f"launcher exit code {code}; epochs {summary['epochs']}, skipped {summary['skipped_epochs']}; "
          f"restarts: {json.dumps(summary['restarts'])}")


if __name__ == "__main__":
    main()
