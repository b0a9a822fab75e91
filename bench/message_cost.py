"""What one message costs the machine: CPU of publisher, hub and subscriber per message.

    python -m bench.message_cost [--rates 1 50 200 1000] [--seconds 6]

Three processes as a run has them: the project's hub (``python -m launcher.hub``), a
publisher that puts replay's ``flow`` message (~100 bytes) through ``common.bus.Bus`` at a
paced rate (a sleep between puts, as the services' own messages come), and a
subscriber draining a pull inbox in a polling loop that backs off while idle
(``common.service.IdleWait``), as services do. For each rate, the three processes' CPU
(user + system, from /proc) over the window, and all of it divided by the messages sent.
The lowest rate is the baseline: what the three cost doing (almost) nothing.

At a few hundred messages a second most of a message's cost is waking threads (the
sender's Zenoh transmit task, the hub's receive and transmit tasks, the receiver's), not
bytes: that is why the service sends fewer, larger messages where it can.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import psutil

from bench.common import ROOT, end_process, free_port, machine

SUBSCRIBER = """
import sys, time
from common.bus import Bus
from common.service import IdleWait
bus = Bus("bench", connect=[sys.argv[1]])
inbox = bus.subscribe(bus.keys.flow, "flow", capacity=256)
idle, deadline = IdleWait(), time.monotonic() + float(sys.argv[2])
while time.monotonic() < deadline:
    got = sum(1 for _ in inbox.poll(64))
    idle.busy() if got else idle.idle()
bus.close()
"""

PUBLISHER = """
import sys, time
from common import wire
from common.bus import Bus
bus = Bus("bench", connect=[sys.argv[1]])
rate, seconds = float(sys.argv[2]), float(sys.argv[3])
payload = wire.encode("flow", inserts=0, env_steps=0, credit=1, actors=1)
time.sleep(1.0)
start, sent = time.monotonic(), 0
while time.monotonic() - start < seconds:
    bus.put(bus.keys.flow, payload)
    sent += 1
    time.sleep(max(0.0, start + sent / rate - time.monotonic()))
bus.close()
"""


def cpu_seconds(processes: dict[str, psutil.Process]) -> dict[str, float]:
    return {name: sum(p.cpu_times()[:2]) for name, p in processes.items()}


def measure(rate: float, seconds: float) -> dict[str, float]:
    """Cores each process used over the middle of a ``seconds``-long paced stream."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=ROOT)
    hub = subprocess.Popen([sys.executable, "-m", "launcher.hub", "--listen", endpoint], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children = [hub]
    try:
        time.sleep(1.5)
        children.append(subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(seconds + 5)], cwd=ROOT, env=env))
        time.sleep(1.0)
        children.append(subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, str(rate), str(seconds + 2)],
                                         cwd=ROOT, env=env))
        time.sleep(2.5)  # the publisher's session is up and its stream under way
        processes = {"hub": psutil.Process(hub.pid), "subscriber": psutil.Process(children[1].pid),
                     "publisher": psutil.Process(children[2].pid)}
        before = cpu_seconds(processes)
        time.sleep(seconds - 1.0)
        after = cpu_seconds(processes)
        return {name: (after[name] - before[name]) / (seconds - 1.0) for name in processes}
    finally:
        for child in reversed(children):
            end_process(child, timeout=10)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rates", type=float, nargs="+", default=[1, 50, 200, 1000], help="messages per second")
    parser.add_argument("--seconds", type=float, default=6.0, help="per rate")
    args = parser.parse_args(argv)
    if any(r <= 0 for r in args.rates) or args.seconds < 2:
        parser.error(f"need rates > 0 and --seconds >= 2, got {args.rates} and {args.seconds}")
    print(machine())
    print(f"| flow messages/s | publisher, cores | hub, cores | subscriber, cores | all three, µs of CPU per message |")
    print("|---|---|---|---|---|")
    for rate in args.rates:
        cores = measure(rate, args.seconds)
        total = sum(cores.values())
        print(f"| {rate:,.0f} | {cores['publisher']:.3f} | {cores['hub']:.3f} | {cores['subscriber']:.3f} | "
              f"{total / rate * 1e6:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
