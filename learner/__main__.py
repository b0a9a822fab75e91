"""python -m learner: the GDQN learner service (see learner/service.py)."""
import torch

from common.service import base_parser, open_bus, setup, stop_on_signals, watch_control
from learner.service import LearnerService, pick_device


def main(argv=None) -> None:
    args = base_parser(__doc__).parse_args(argv)
    config, run, run_dir = setup(args, "learner")
    device = pick_device(config.device)
    if device.type == "cpu":
        torch.set_num_threads(1)  # small networks; several processes share the cores
    stop = stop_on_signals()
    bus = open_bus(args, run)
    try:
        learner = LearnerService(config, bus, run_dir, device)
        bus.declare_alive("learner", "0")  # alive = ready
        learner.run(stop, watch_control(bus, stop))
    finally:
        bus.close()


if __name__ == "__main__":
    main()
