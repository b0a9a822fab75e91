"""python -m launcher.keep [--max-failures N] [--failure-window S] -- MODULE [ARGS ...]

One service, kept running: what the launcher's supervision does for `make run`, for a
container that holds a single service (docker-compose.yml). The service ``python -m MODULE
ARGS`` is restarted with backoff when it fails (a non-zero exit, including the watchdog's
exit 70 when its loop hangs); the keeper gives up, exit 1, when it fails ``--max-failures``
times within ``--failure-window`` seconds. Exit 0 of the service means its part of the run
is over: the keeper exits 0 too.

Restarting inside the container, not with Docker's restart policy, is what lets
``docker compose up --abort-on-container-exit`` end the whole stack when the run is over:
a container now exits only when its service is done or has given up, never to be
restarted. SIGINT/SIGTERM go on to the service, which stops cleanly (the learner saves a
checkpoint, replay a snapshot); the keeper then exits with its code.
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time

from common.service import kill_showing_stacks
from launcher.supervisor import Supervisor


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-failures", type=int, default=5)
    parser.add_argument("--failure-window", type=float, default=300.0)
    parser.add_argument("--stop-timeout", type=float, default=25.0, help="seconds the service gets to stop on a signal")
    parser.add_argument("service", nargs=argparse.REMAINDER, help="MODULE [ARGS ...] (after --)")
    args = parser.parse_args(argv)
    service = args.service[1:] if args.service[:1] == ["--"] else args.service
    if not service:
        parser.error("name the service to keep: -- MODULE [ARGS ...]")
    stopping = []
    signal.signal(signal.SIGINT, lambda *_: stopping.append(True))
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))

    def spawn(name, argv):
        return subprocess.Popen([sys.executable, "-m", *argv])

    def say(line):
        print(f"keep: {line}", file=sys.stderr, flush=True)

    role = service[0]
    supervisor = Supervisor(spawn, max_failures=args.max_failures, failure_window=args.failure_window, report=say,
                            log_hint="its output is above")
    child = supervisor.add(role, role, service, None)
    while not stopping:
        failure = supervisor.check(set(), {}, finished={role})
        if failure:
            say(failure)
            return 1
        if child.done:
            return 0
        time.sleep(0.2)
    if child.proc.poll() is None:
        child.proc.send_signal(signal.SIGINT)
        try:
            return child.proc.wait(timeout=args.stop_timeout)
        except subprocess.TimeoutExpired:
            say(f"{role} did not stop within {args.stop_timeout:.0f} s: killed (where its threads were: above)")
            kill_showing_stacks(child.proc)
            return child.proc.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())
