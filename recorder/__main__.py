"""python -m recorder: writes every published episode to MCAP and Rerun (see recorder/service.py)."""
from common.service import base_parser, open_bus, setup, stop_on_signals, watch_control
from recorder.service import Recorder


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--rrd-every", type=int, default=1, help="write a Rerun .rrd for every K-th episode of a source (MCAP gets all)")
    args = parser.parse_args(argv)
    config, run, run_dir = setup(args, "recorder")
    stop = stop_on_signals()
    bus = open_bus(args, run)
    try:
        recorder = Recorder(config, bus, run, run_dir, args.rrd_every)
        bus.declare_alive("recorder", "0")  # alive = ready
        recorder.run(stop, watch_control(bus, stop))
    finally:
        bus.close()


if __name__ == "__main__":
    main()
