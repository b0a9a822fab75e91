"""Command lines: how a program names itself (nothing heavy imported: --help stays fast)."""
from __future__ import annotations

import sys


def program_name() -> str | None:
    """This program as it was started, for its usage line: ``python -m MODULE`` when run as a
    module (argparse alone would say ``__main__.py``); None (argparse's own, from argv[0])
    when a console script such as ``tgs`` started it."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return None if spec is None else "python -m " + spec.name.removesuffix(".__main__")
