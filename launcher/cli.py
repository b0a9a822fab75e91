"""tgs: the project's commands in one program (what installing the package puts on the PATH).

``tgs COMMAND ARGS`` is ``python -m MODULE ARGS`` for the modules in ``COMMANDS`` (the
Makefile's run, evaluate, view, status and reproduce): each command is its module's ``main``
with the rest of the command line, so ``tgs run --help`` lists what ``python -m launcher
--help`` does. Only the command's own module is imported: ``tgs --help`` loads no torch, no
Zenoh.
"""
from __future__ import annotations

import importlib
import sys

# command: (module with main(argv), what it does)
COMMANDS = {
    "run": ("launcher.__main__", "train: a whole run on this machine (python -m launcher, make run)"),
    "evaluate": ("evaluator.evaluate", "test saved agents on target sets (python -m evaluator.evaluate)"),
    "view": ("tools.view", "list a run's episodes, open one in the Rerun viewer (python -m tools.view)"),
    "status": ("launcher.status", "who is alive in a run and how it is doing (python -m launcher.status)"),
    "reproduce": ("reproduce.__main__", "the paper's result tables as a sweep of runs (python -m reproduce)"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    return "\n".join(["usage: tgs COMMAND [ARGS ...]", "", "commands:", *lines, "",
                      "tgs COMMAND --help lists the command's own flags."])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"{usage()}\n\ntgs: error: unknown command {name!r}; allowed: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    # argparse names the program after argv[0]: `usage: tgs run ...`, not `__main__.py`
    sys.argv[0] = f"tgs {name}"
    return module.main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
