"""Reading what a back-end wrote to a pseudo-terminal (or any descriptor), shared by the
serial tests (tests/flightsw/io/test_serial.py, test_actuator_close.py) and the tests of
what a command shows on a terminal (tests/e2e/test_run_status_tty.py,
tests/hil/test_progress_tty.py)."""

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


NEVER = b"\0never"     # read_until's ``want`` for "to the end of the run"


def read_until(master: int, proc, want: bytes, term: bytearray) -> bool:
    """Read the terminal ``master`` into ``term`` until ``want`` is in it (True), or
    until the process ``proc`` has ended and nothing more comes (False)."""
    while want not in term:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                chunk = os.read(master, 65536)
            except OSError:          # EIO: every writer of the slave has closed it
                return False
            if not chunk:
                return False
            term += chunk
        elif proc.poll() is not None:
            return False
    return True
