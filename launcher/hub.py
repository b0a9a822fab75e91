"""python -m launcher.hub: the embedded Zenoh hub (a Python session in router mode).

Every other process connects to it. It stands in for the official ``eclipse/zenoh`` router
where that cannot be installed; it takes the same configuration file (``--zenoh-config``,
e.g. the secure profile's ``router.json5``), so it can enforce the same TLS, passwords and
access control.

With ``--connect`` it is also one router of a mesh: it links to the routers named there (the
run's main one), and the sessions attached to it reach every session attached to those, and
back (Zenoh routes between routers); this host's services attach to it alone, so their
traffic among themselves stays on the host. A lost link is retried by Zenoh until the other
router answers again.
"""
from __future__ import annotations

import argparse
import json
import os

import zenoh

from common.bus import ZenohConfigError, endpoints_of, make_config
from common.service import add_zenoh_config_argument, exit_when_done, stop_on_signals


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--listen", default=None,
                        help="endpoint(s) to listen on, comma-separated (default: the config file's, else tcp/127.0.0.1:7447)")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT[,ENDPOINT...]",
                        help="other routers to link to (a router mesh; default: none)")
    add_zenoh_config_argument(parser)
    args = parser.parse_args(argv)
    stop = stop_on_signals()  # also set when the launcher that started it is gone
    listen = [e for e in (args.listen or "").split(",") if e]
    links = [e for e in (args.connect or "").split(",") if e]
    if not listen and not args.zenoh_config:
        listen = ["tcp/127.0.0.1:7447"]
    # Denied messages are logged by Zenoh's access control at debug level; RUST_LOG shows them.
    zenoh.init_log_from_env_or("error")
    try:
        config, _ = make_config("router", listen=listen, connect=links, zenoh_config=args.zenoh_config)
        links = endpoints_of(json.loads(config.get_json("connect/endpoints")))  # the file's, if none is given here
        session = zenoh.open(config)
    except ZenohConfigError as error:
        raise SystemExit(f"error: {error}") from None
    except zenoh.ZError as error:
        raise SystemExit(f"error: the hub cannot listen on {listen or 'the endpoints of ' + args.zenoh_config}: {error}") from None
    print(f"hub listening on {', '.join(listen) or 'the endpoints of ' + os.path.basename(args.zenoh_config)}"
          + (f", linked to {', '.join(links)}" if links else ""), flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        session.close()


if __name__ == "__main__":
    exit_when_done(main)
