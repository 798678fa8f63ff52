"""Shared by the tests that start servers: free loopback ports and condition polling."""

import socket
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(cond, timeout: float) -> bool:
    """Poll a condition (not a sleep-and-hope): False only if it never held within the timeout."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False
