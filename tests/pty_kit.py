"""Reading what a back-end wrote to a pseudo-terminal (or any descriptor), shared by the
serial tests (tests/flightsw/io/test_serial.py, test_actuator_close.py)."""

from __future__ import annotations

import os
import select
import time


def read_all(fd: int, quiet: float = 0.1, limit: float = 10.0) -> bytes:
    """Everything that arrives on ``fd`` until nothing has come for ``quiet`` s (at
    most ``limit`` s in all)."""
    data = bytearray()
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], quiet)
        if not ready:
            break
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            continue
        except OSError:
            break
        if not chunk:
            break
        data += chunk
    return bytes(data)
