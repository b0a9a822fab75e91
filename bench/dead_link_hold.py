"""How long one host's dead link holds another host's traffic, with Zenoh alone (root).

    python -m bench.dead_link_hold [--rounds 2] [--wait-before-close-ms MS]

The mesh test's three network namespaces (tests/mesh/run.py: A joined to B and to C by veth
pairs in 198.18.0.0/15), each with the project's hub as its router, B's and C's linked to A's.
A publisher at A (as replay and the learner do: BLOCK puts, a 60-byte "flow" message 50 times a
second and a 330 KB "weights" message 5 times) and a subscriber of both behind each of B's and
C's routers, as actors are. After 12 s C's link is taken down for 40 s; the figure is the longest gap between two
flow messages at B, which never lost its link. ``--wait-before-close-ms``: the routers' Zenoh
``transport/link/tx/queue/congestion_control/block/wait_before_close`` (how long a router lets a
BLOCK message wait for room in a link's full queue before it closes that link; Zenoh's
default 5,000 ms).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from bench.common import machine
from tests.mesh.run import Hosts

PEER = r"""
import json, sys, time, zenoh
role, router = sys.argv[1], sys.argv[2]
config = zenoh.Config()
config.insert_json5("mode", '"client"')
config.insert_json5("connect/endpoints", json.dumps([router]))
config.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(config)
if role == "pub":
    flow, weights = (session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                     for k in ("t/flow", "t/weights"))
    for i in range(10**9):
        flow.put(b"f" * 60)
        if i % 10 == 0:
            weights.put(b"w" * 330_000)
        time.sleep(0.02)
else:
    out = open(sys.argv[3], "w", buffering=1)
    def note(sample):  # weights too, as an actor takes them: what fills a dead link's queue
        if str(sample.key_expr) == "t/flow":
            out.write(f"{time.time():.3f}\n")
    subscriber = session.declare_subscriber("t/**", note)
    while True:
        time.sleep(1)
"""


def one_round(wait_ms: int | None, work: str) -> tuple[float, float]:
    """(the longest gap in B's flow, seconds after the cut it began)."""
    hosts = Hosts(f"h{os.getpid() % 10000}")
    procs: list[subprocess.Popen] = []
    config = []
    if wait_ms is not None:
        path = os.path.join(work, "router.json5")
        with open(path, "w") as f:
            json.dump({"transport": {"link": {"tx": {"queue": {"congestion_control": {"block": {
                "wait_before_close": wait_ms * 1000}}}}}}}, f)
        config = ["--zenoh-config", path]
    log = os.path.join(work, "processes.log")
    at_b = os.path.join(work, "b.txt")
    try:
        hosts.make()
        procs.append(hosts.start("a", ["launcher.hub", "--listen", "tcp/0.0.0.0:7447", *config], log))
        time.sleep(1.5)
        for host, k in (("b", 1), ("c", 2)):
            procs.append(hosts.start(host, ["launcher.hub", "--listen", "tcp/127.0.0.1:7448", "--connect",
                                            f"tcp/198.18.{k}.1:7447", *config], log))
        time.sleep(2.5)
        for host, out in (("b", at_b), ("c", os.path.join(work, "c.txt"))):
            procs.append(subprocess.Popen(["ip", "netns", "exec", hosts.names[host], sys.executable, "-c", PEER, "sub",
                                           "tcp/127.0.0.1:7448", out]))
        time.sleep(2)
        procs.append(subprocess.Popen(["ip", "netns", "exec", hosts.names["a"], sys.executable, "-c", PEER, "pub",
                                       "tcp/127.0.0.1:7447"]))
        time.sleep(12)
        cut = time.time()
        hosts.link("c", up=False)
        time.sleep(40)
        hosts.link("c", up=True)
        time.sleep(5)
    finally:
        for proc in reversed(procs):
            proc.kill()
            proc.wait()
        hosts.close()
    times = [float(line) for line in open(at_b)]
    gap, start = max((b - a, a - cut) for a, b in zip(times, times[1:]))
    return gap, start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--wait-before-close-ms", type=int, default=None,
                        help="the routers' block wait_before_close (default: Zenoh's, 5,000 ms)")
    args = parser.parse_args(argv)
    if os.geteuid() != 0:
        print("needs root (network namespaces)", file=sys.stderr)
        return 2
    print(machine())
    setting = f"{args.wait_before_close_ms:,} ms" if args.wait_before_close_ms is not None else "Zenoh's default (5,000 ms)"
    for _ in range(args.rounds):
        with tempfile.TemporaryDirectory(prefix="tgs-hold-") as work:
            gap, start = one_round(args.wait_before_close_ms, work)
        print(f"wait_before_close {setting}: B's longest gap {gap:.2f} s, from {start:.1f} s after C's link went down",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
