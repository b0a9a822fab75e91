"""python -m actors: one actor process (see actors/service.py).

Run several with distinct --index values; on another machine, point --connect at the hub:
    python -m actors --connect tcp/HUB:7447 --run RUN --index 3
With no run flags the actor takes the run's whole configuration from the bus (its replay
server serves it), so it cannot drift from the run's task, gamma, n-step or schedule. Run
flags (or --config FILE, --config-json TEXT) are used as given instead; transitions that
break the run's data contract are then refused by replay, counted and logged there.

With an identity of its own in a secure run (--zenoh-config <ID>.json5 made by
`python -m launcher.security --actor ID`) the actor's id is that identity's: the hub lets it
publish under its own id only, so a different --id is refused at start.
"""
import argparse
import os
import zlib

import torch

from actors.service import ActorService
from common.bus import ZenohConfigError, check_sender, config_user
from common.config import config_given
from common.service import base_parser, container_id, exit_when_done, refuse_configuration, serve, setup
from common.wire import WireError


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--index", type=int, default=None,
                        help="actor index: its seed and Ape-X epsilon follow it (default 0, or derived from --id)")
    parser.add_argument("--id", default=None,
                        help="actor id on the bus (default actor-INDEX); 'container': actor-<this container's id>, "
                             "distinct for every replica of one compose service, host networking included")
    parser.add_argument("--no-episode-logs", action="store_true", help="do not publish episodes for the MCAP/Rerun logs")
    parser.add_argument("--stay", action="store_true",
                        help="once the step budget is spent, wait for the run's stop instead of exiting (compose: a "
                             "container that exits ends the stack)")
    args = parser.parse_args(argv)
    if args.id == "container":
        args.id = f"actor-{container_id()}"
    try:
        user = config_user(args.zenoh_config)
    except ZenohConfigError as error:
        raise SystemExit(f"error: {error}") from None
    own = user if user not in (None, "actor") else None  # an identity of its own, not the shared actor's
    if own is not None and args.id is None and args.index is None:
        args.id = own
    if args.id is not None:
        try:
            check_sender("actor", args.id)  # what receivers would refuse, refused here
        except WireError as error:
            raise SystemExit(f"error: --id {args.id!r}: {error}") from None
    config, run, run_dir = setup(args, "actor")
    if not config_given(args):
        config = None  # take the run's own from the bus
    if args.index is None:
        # Replicas started from one command (docker compose) differ only by --id.
        args.index = zlib.crc32(args.id.encode()) % 100_000 if args.id else 0
    if args.index < 0:
        raise SystemExit(f"error: --index must be >= 0, got {args.index}")
    torch.set_num_threads(1)
    source = args.id or f"actor-{args.index}"
    if own is not None and source != own:
        # The hub would drop everything it publishes: say so, and exit as a configuration error (no restart).
        refuse_configuration(f"this actor's id is {source!r} but its credentials ({args.zenoh_config}) are {own!r}'s, "
                             f"which may publish under {own!r} only: start it with --id {own} (or neither --id nor --index)")
    serve(args, run, "actor", source, lambda bus, c: ActorService(c, bus, args.index, source, not args.no_episode_logs,
                                                                  stay=args.stay, spool_dir=os.path.join(run_dir, "spool")),
          config)


if __name__ == "__main__":
    exit_when_done(main)
