"""python -m learner: the GDQN learner service (see learner/service.py)."""
import torch

from common.service import base_parser, exit_when_done, refuse_configuration, serve, setup
from learner.service import LearnerService, pick_device


def main(argv=None) -> None:
    args = base_parser(__doc__).parse_args(argv)
    config, run, run_dir = setup(args, "learner")
    try:
        device = pick_device(config.device)
    except ValueError as error:
        refuse_configuration(str(error))
    if device.type == "cpu":
        torch.set_num_threads(1)  # small networks; several processes share the cores

    def build(bus, c):
        try:
            return LearnerService(c, bus, run_dir, device)
        except ValueError as error:  # init_weights it cannot start from: restarting will not help
            refuse_configuration(str(error))

    serve(args, run, "learner", "0", build, config)


if __name__ == "__main__":
    exit_when_done(main)
