"""python -m evaluator: test epochs and the best agent (see evaluator/service.py)."""
import torch

from common.service import base_parser, exit_when_done, serve, setup
from evaluator.service import Evaluator


def main(argv=None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--no-episode-logs", action="store_true", help="do not publish test episodes for the MCAP/Rerun logs")
    args = parser.parse_args(argv)
    config, run, run_dir = setup(args, "evaluator")
    torch.set_num_threads(1)
    serve(args, run, "evaluator", "0", lambda bus, c: Evaluator(c, bus, run_dir, not args.no_episode_logs), config)


if __name__ == "__main__":
    exit_when_done(main)
