"""Where a run's bus is: the private default endpoint, and the file that tells others.

A run started without ``--listen`` gets a hub on a Unix socket in a fresh directory that only
its user may enter (``mkdtemp``: mode 0700), so no other user of the machine can connect:
not to read the model, not to send ``stop``. The directory is not the run directory because a
socket's path must stay under ~100 bytes. While the run lives, ``<run-dir>/endpoint`` (0600)
holds the endpoint, which ``launcher.status --run`` reads.
"""
from __future__ import annotations

import contextlib
import os
import tempfile

from common.bus import ENDPOINT_ENV, UNIX_SOCKET

ENDPOINT_FILE = "endpoint"


def private_endpoint() -> tuple[str, str]:
    """A Unix-socket endpoint in a new owner-only directory, and that directory."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    directory = tempfile.mkdtemp(prefix="tgs-", dir=runtime if runtime and os.path.isdir(runtime) else None)
    return f"{UNIX_SOCKET}{directory}/bus.sock", directory


def write_endpoint(run_dir: str, endpoint: str) -> None:
    path = os.path.join(run_dir, ENDPOINT_FILE)
    with open(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w") as f:
        f.write(endpoint + "\n")


def remove_endpoint(run_dir: str) -> None:
    with contextlib.suppress(OSError):
        os.remove(os.path.join(run_dir, ENDPOINT_FILE))


def read_endpoint(run_dir: str) -> str | None:
    """The endpoint of the run living in ``run_dir``; None when it has none (not running, or
    started by hand) or when ``$TGS_CONNECT`` says where to go."""
    if os.environ.get(ENDPOINT_ENV):
        return None
    try:
        with open(os.path.join(run_dir, ENDPOINT_FILE)) as f:
            return f.read().strip() or None
    except OSError:
        return None
