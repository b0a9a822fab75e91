"""python -m replay: the replay server (see replay/server.py)."""
from common.service import base_parser, exit_when_done, serve, setup
from replay.server import ReplayServer


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--id", default="0", help="this replay server's id")
    args = parser.parse_args(argv)
    config, run, run_dir = setup(args, "replay")
    serve(args, run, "replay", args.id, lambda bus, c: ReplayServer(c, bus, args.id, run_dir), config)


if __name__ == "__main__":
    exit_when_done(main)
