"""python -m learner: the GDQN learner service (see learner/service.py)."""
from common.service import base_parser, exit_when_done, serve, setup
from learner.service import learner_for


def main(argv=None) -> None:
    args = base_parser(__doc__).parse_args(argv)
    config, run, run_dir = setup(args, "learner")
    serve(args, run, "learner", "0", lambda bus, c: learner_for(c, bus, run_dir), config)


if __name__ == "__main__":
    exit_when_done(main)
