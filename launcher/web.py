"""python -m launcher.web: the live view, Rerun's web viewer served on this machine's loopback.

    python -m launcher.web --web-port 9090 --grpc-port 9877 [--state-dir DIR]

The launcher with ``--web`` starts it beside the services: the run's curves and its newest
test episodes stream to its gRPC proxy (``grpc_url``), and a browser on this machine opens
``page_url``. Both listen on 127.0.0.1 only (Rerun's own default is every interface); from
another machine, forward the two ports (``ssh -L 9090:127.0.0.1:9090 -L PORT:127.0.0.1:PORT``).
It holds what was streamed in memory (up to ``--memory-limit``, oldest dropped first), so a
browser that opens the page late still sees the run from its start.

The viewer runs as a child (the ``rerun`` executable of the rerun-sdk wheel, started directly) with its
configuration and analytics files under ``--state-dir``, not the user's home; it is ended
with this process, which ends when the launcher that started it is gone.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import urllib.parse

from common.service import stop_on_signals


def grpc_url(grpc_port: int) -> str:
    return f"rerun+http://127.0.0.1:{grpc_port}/proxy"


def page_url(web_port: int, grpc_port: int) -> str:
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url(grpc_port), safe='')}"


def rerun_executable() -> str:
    """The ``rerun`` binary of the rerun-sdk wheel, run directly: ``python -m rerun_cli`` is a
    wrapper that starts it as its own child, which then outlives a terminated wrapper."""
    import rerun_cli

    path = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    if not os.access(path, os.X_OK):
        raise SystemExit(f"error: the Rerun viewer binary is missing at {path} (is rerun-sdk installed?)")
    return path


def viewer_argv(web_port: int, grpc_port: int, memory_limit: str) -> list[str]:
    return [rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
            "--port", str(grpc_port), "--server-memory-limit", memory_limit, "--hide-welcome-screen"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--web-port", type=int, required=True, help="the page's HTTP port")
    parser.add_argument("--grpc-port", type=int, required=True, help="the gRPC proxy's port (where the run streams)")
    parser.add_argument("--memory-limit", default="1GiB", help="what the proxy keeps for late browsers (default 1GiB)")
    parser.add_argument("--state-dir", default=None, help="the viewer's configuration files (default: a directory here)")
    args = parser.parse_args(argv)
    for name in ("web_port", "grpc_port"):
        if not 1 <= getattr(args, name) <= 65535:
            parser.error(f"--{name.replace('_', '-')} must be a port number (1-65535), got {getattr(args, name)}")
    stop = stop_on_signals()
    state = os.path.abspath(args.state_dir or "rerun-state")
    os.makedirs(state, mode=0o700, exist_ok=True)
    env = dict(os.environ, HOME=state, XDG_CONFIG_HOME=state, XDG_DATA_HOME=state, XDG_CACHE_HOME=state)
    subprocess.run([rerun_executable(), "analytics", "disable"], env=env, capture_output=True, timeout=60)
    viewer = subprocess.Popen(viewer_argv(args.web_port, args.grpc_port, args.memory_limit), env=env)
    print(f"live view: {page_url(args.web_port, args.grpc_port)}", flush=True)
    try:
        while not stop.wait(0.5):
            if viewer.poll() is not None:
                print(f"error: the Rerun viewer exited with code {viewer.returncode} (is port {args.web_port} or "
                      f"{args.grpc_port} taken?)", file=sys.stderr, flush=True)
                return 1
        return 0
    finally:
        if viewer.poll() is None:
            viewer.terminate()
            try:
                viewer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                viewer.kill()
                viewer.wait()


if __name__ == "__main__":
    sys.exit(main())
