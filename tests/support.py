"""Helpers shared by the tests that start processes and Zenoh sessions."""

from __future__ import annotations

import socket
import sys
import time


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float = 10.0, poll_s: float = 0.02) -> bool:
    """Poll ``cond()`` until it is true or ``timeout`` seconds have passed; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return bool(cond())


def triax_cmd(*args: str) -> list[str]:
    """The command line of ``triax ARGS`` with this interpreter."""
    return [sys.executable, "-m", "triax.cli", *args]
