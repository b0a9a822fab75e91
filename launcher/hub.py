"""python -m launcher.hub: the embedded Zenoh hub (a Python session in router mode).

Every other process connects to it. It stands in for the official ``eclipse/zenoh`` router,
which cannot be installed here; in Docker the router image plays this role.
"""
from __future__ import annotations

import argparse

import zenoh

from common.bus import make_config
from common.service import stop_on_signals


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoint(s) to listen on, comma-separated")
    args = parser.parse_args(argv)
    stop = stop_on_signals()  # also set when the launcher that started it is gone
    listen = [e for e in args.listen.split(",") if e]
    try:
        session = zenoh.open(make_config("router", listen=listen))
    except zenoh.ZError as error:
        raise SystemExit(f"error: the hub cannot listen on {listen}: {error}") from None
    print(f"hub listening on {', '.join(listen)}", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        session.close()


if __name__ == "__main__":
    main()
