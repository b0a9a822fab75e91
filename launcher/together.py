"""python -m launcher.together ROLE [ROLE ...]: several services in one process.

Runs any of replay, learner, evaluator as threads over one Zenoh session; with --listen that
session is also the hub (router mode) others connect to. The two-process smoke test runs
``replay learner`` here and an actor in a second process; it also suits a small box.
"""
from __future__ import annotations

import logging
import threading

import torch

from common.bus import Bus, ZenohConfigError
from common.interfaces import Service
from common.service import base_parser, bus_arguments, setup, stop_on_signals, watch_control

ROLES = ("replay", "learner", "evaluator")
log = logging.getLogger("together")


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("roles", nargs="+", choices=ROLES, help="services to run in this process")
    args = parser.parse_args(argv)
    config, run, run_dir = setup(args, "+".join(args.roles))  # (one BLAS thread, as every service)
    torch.set_num_threads(1)
    stop = stop_on_signals()
    where = bus_arguments(args)
    if where["listen"] and not args.connect:  # this process is the hub
        where["connect"] = []
    try:
        bus = Bus(run, **where, mode="router" if where["listen"] else None)
    except ZenohConfigError as error:
        raise SystemExit(f"error: {error}") from None
    services: list[tuple[str, Service]] = []
    if "replay" in args.roles:
        from replay.server import ReplayServer

        services.append(("replay", ReplayServer(config, bus, run_dir=run_dir)))
    if "learner" in args.roles:
        from learner.service import learner_for

        services.append(("learner", learner_for(config, bus, run_dir)))  # refuses as python -m learner does
    if "evaluator" in args.roles:
        from evaluator.service import Evaluator

        services.append(("evaluator", Evaluator(config, bus, run_dir)))
    check = watch_control(bus, stop)
    lock = threading.Lock()

    def checked() -> bool:
        with lock:  # one inbox, polled from several threads
            return check()

    def run(name, service):
        try:
            service.run(stop, checked)
        except Exception:
            log.exception("%s failed", name)
        finally:
            stop.set()

    threads = [threading.Thread(target=run, args=s, name=s[0]) for s in services]
    try:
        for role, _ in services:
            bus.declare_alive(role, "0")
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            for t in threads:
                t.join(timeout=0.2)
    finally:
        stop.set()
        for t in threads:
            t.join()
        bus.close()


if __name__ == "__main__":
    main()
