"""python -m evaluator: test epochs and the best agent (see evaluator/service.py)."""
import torch

from common.service import base_parser, open_bus, setup, stop_on_signals, watch_control
from evaluator.service import Evaluator


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--no-episode-logs", action="store_true", help="do not publish test episodes for the MCAP/Rerun logs")
    args = parser.parse_args(argv)
    config, run, run_dir = setup(args, "evaluator")
    torch.set_num_threads(1)
    stop = stop_on_signals()
    bus = open_bus(args, run)
    try:
        evaluator = Evaluator(config, bus, run_dir, not args.no_episode_logs)
        bus.declare_alive("evaluator", "0")  # alive = ready: the launcher starts actors after this
        evaluator.run(stop, watch_control(bus, stop))
    finally:
        bus.close()


if __name__ == "__main__":
    main()
