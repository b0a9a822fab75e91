"""A free loopback port, for the tests, the benchmarks and the tools that start servers."""
from __future__ import annotations

import socket


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now (the kernel's pick; the short
    race until the caller's server binds it is why tests still wait for the server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
