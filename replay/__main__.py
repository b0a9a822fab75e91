"""python -m replay: the replay server (see replay/server.py)."""
from common.service import base_parser, open_bus, setup, stop_on_signals, watch_control
from replay.server import ReplayServer


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--id", default="0", help="this replay server's id")
    args = parser.parse_args(argv)
    config, run, _ = setup(args, "replay")
    stop = stop_on_signals()
    bus = open_bus(args, run)
    try:
        server = ReplayServer(config, bus, args.id)
        bus.declare_alive("replay", args.id)  # alive = ready
        server.run(stop, watch_control(bus, stop))
    finally:
        bus.close()


if __name__ == "__main__":
    main()
