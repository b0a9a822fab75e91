"""python -m recorder: writes every published episode to MCAP and Rerun (see recorder/service.py)."""
from common.service import base_parser, exit_when_done, serve, setup
from recorder.service import Recorder


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--rrd-every", type=int, default=1, help="write a Rerun .rrd for every K-th episode of a source (MCAP gets all)")
    args = parser.parse_args(argv)
    config, run, run_dir = setup(args, "recorder")
    serve(args, run, "recorder", "0", lambda bus, c: Recorder(c, bus, run, run_dir, args.rrd_every), config)


if __name__ == "__main__":
    exit_when_done(main)
