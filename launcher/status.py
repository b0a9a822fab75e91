"""python -m launcher.status: who is alive in a run, and how it is doing.

    python -m launcher.status --run RUN [--connect tcp/HOST:7447] [--seconds 2]

RUN is a run's name (its directory under runs/) or its directory. A run of this machine
started by the launcher is found through <run-dir>/endpoint (its private Unix socket);
--connect (or $TGS_CONNECT) names another hub.

Lists the liveliness tokens (every service declares one; those seen while it listens),
then the services' stats of those seconds: replay size and rates, learner updates and weight version,
the weight version each actor holds, dropped-message counters, and the last test epoch.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

from common import roles
from common.bus import Bus, ZenohConfigError, open_bus
from common.results import describe_best, describe_test_epoch
from common.service import add_zenoh_config_argument, bus_arguments, container_id
from launcher.endpoint import read_endpoint


def collect(bus: Bus, seconds: float) -> dict[str, dict]:
    inbox = bus.subscribe(bus.keys.stats + "/**", "stats", drop_oldest=True)
    seen: dict[str, dict] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for key, m in inbox.poll():
            seen[key[len(bus.keys.stats) + 1:]] = m["fields"]  # role/id from the key, never the payload
        time.sleep(0.05)
    return seen


def report(alive: list[str], stats: dict[str, dict]) -> str:
    lines = [f"alive ({len(alive)}): {', '.join(alive) if alive else 'nobody'}"]
    for section in (_launcher, _replay, _learner, _actors, _evaluator):
        try:
            lines.extend(section(stats))
        except (KeyError, TypeError, ValueError, AttributeError) as error:  # stats are free-form maps
            lines.append(f"({section.__name__.strip('_')}: unreadable stats, {type(error).__name__}: {error})")
    drops = {k: v["dropped"] for k, v in stats.items() if isinstance(v, dict) and v.get("dropped")}
    lines.append(f"dropped messages: {json.dumps(drops) if drops else 'none'}")
    return "\n".join(lines)


def _launcher(stats: dict) -> list[str]:
    """A line per launcher: the run's home is launcher/0; one on another host (--roles) has its host's id."""
    lines = []
    for key in sorted(k for k in stats if k.startswith("launcher/")):
        launcher = stats[key]
        recent = "; ".join(f"{r['name']} {r['reason']}" + (f", back after {r['back_after_s']} s" if r.get("back_after_s") else "")
                           for r in launcher["recent_restarts"])
        lines.append(f"{'launcher' if key == 'launcher/0' else key}: {launcher['children']} services running, "
                     f"{launcher['restarts']} restarts" + (f" (recent: {recent})" if recent else ""))
    return lines


def _replay(stats: dict) -> list[str]:
    lines = []
    replay = stats.get(roles.REPLAY)
    if replay:
        lines.append(f"replay: {replay['size']:,}/{replay['capacity']:,} transitions, {replay['env_steps']:,} env steps, {replay['inserts']:,} inserted "
                     f"({replay['insert_rate']:.0f}/s), {replay['samples']:,} sampled ({replay['sample_rate']:.0f}/s), "
                     f"credit {replay['credit']}, {replay['memory_mb']} MB, refused {replay['refused']}")
        snap = replay.get("snapshot") or {}
        if snap.get("bytes"):
            lines.append(f"replay snapshot: {snap['bytes'] / 2**20:.1f} MB at {snap['at_env_steps']:,} env steps, "
                         f"written in {snap['seconds']} s" + (" (restored at start)" if snap.get("restored") else ""))
    return lines


def _learner(stats: dict) -> list[str]:
    lines = []
    learner = stats.get(roles.LEARNER)
    if learner:
        lines.append(f"learner: {learner['updates']:,} updates ({learner['updates_per_s']}/s) on {learner['device']}, "
                     f"weights v{learner['version']}, loss {learner['loss']}, waited {learner['wait_s']} s for data")
    return lines


def _actors(stats: dict) -> list[str]:
    lines = []
    for key in sorted(k for k in stats if k.startswith("actor/")):
        a = stats[key]
        lines.append(f"{key}: {a['steps']:,} steps, {a['episodes']:,} episodes, weights v{a['weight_version']} "
                     f"(load latency {a['weight_load_latency_ms']} ms), epsilon {a['epsilon']}, throttled {a['throttled_s']} s, "
                     f"newest flow {a['flow_age_s']} s ago")
    return lines


def _evaluator(stats: dict) -> list[str]:
    lines = []
    evaluator = stats.get(roles.EVALUATOR)
    if evaluator and evaluator.get("last"):
        last = evaluator["last"]
        lines.append(f"{describe_test_epoch(last, 'last test epoch')}; {describe_best(evaluator.get('best'))}")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="run name (its directory under runs/) or run directory")
    parser.add_argument("--connect", default=None,
                        help="hub endpoint(s) (default $TGS_CONNECT, else the run directory's endpoint file, "
                             "else tcp/127.0.0.1:7447)")
    parser.add_argument("--seconds", type=float, default=2.0, help="how long to listen for stats")
    parser.add_argument("--json", action="store_true", help="print the raw stats as JSON")
    parser.add_argument("--alive", metavar="ROLE/ID", default=None,
                        help="only check that this service holds its liveliness token (exit 0) or not (exit 2): "
                             "a container healthcheck ('actor/container': the actor of this container)")
    add_zenoh_config_argument(parser)
    args = parser.parse_args(argv)
    run_dir = args.run if os.sep in args.run.rstrip(os.sep) or args.run.startswith(".") else os.path.join("runs", args.run)
    args.run = os.path.basename(os.path.normpath(args.run))
    secure = os.path.join(run_dir, "secrets", "launcher.json5")
    if not args.zenoh_config and not args.connect and os.path.exists(secure):
        args.zenoh_config = secure  # a secure run of this machine: ask as its operator
    if not args.connect and not args.zenoh_config:
        args.connect = read_endpoint(run_dir)
    try:
        bus = open_bus(args.run, threading.Event(), **bus_arguments(args), timeout=args.seconds + 3)
    except (SystemExit, ZenohConfigError) as error:
        print(error if isinstance(error, SystemExit) else f"error: {error}", file=sys.stderr)
        return 1
    if args.alive == "actor/container":
        args.alive = f"actor/actor-{container_id()}"
    if args.alive:
        try:
            deadline = time.monotonic() + args.seconds
            watcher = bus.watch_alive(args.alive)  # (a role may watch and ask for its own only)
            while time.monotonic() < deadline:
                if args.alive in watcher.poll() or args.alive in bus.alive(timeout=0.5, which=args.alive):
                    return 0
        finally:
            bus.close()
        print(f"{args.alive} holds no liveliness token in run {args.run}", file=sys.stderr)
        return 2
    try:
        # Who is alive: the tokens seen over the whole listening window (a liveliness
        # subscriber with history) and one query at its end. One query alone has missed a
        # token whose holder ran throughout, under load (the suite's hostile-messages test).
        watcher = bus.watch_alive()
        stats = collect(bus, args.seconds)  # also gives the session time to reach the hub
        alive = sorted(set(bus.alive()) | watcher.poll())
    finally:
        bus.close()
    print(json.dumps({"alive": alive, "stats": stats}, indent=1) if args.json else report(alive, stats))
    return 0 if alive else 2


if __name__ == "__main__":
    sys.exit(main())
