"""STATUS-3, STATUS-4 (flightsw.host.status), in-process on a real pseudo-terminal.

STATUS-3: a terminal that has stopped reading (a pty whose master nobody reads, its
buffer filled first: what Ctrl-S or a scrolled-back screen does) never holds the line
up: every write is non-blocking, a line that does not fit is dropped and counted, the
erase likewise, and ``stop()`` returns with the thread ended. (Before, the thread's
``os.write`` blocked, and ``stop()`` blocked for good on the erase, written from the
caller's thread: the run's log was never closed.) The writes go to a file description
of their own: the terminal's (shared with the shell and stdout) stays blocking.
STATUS-4: the line says the tracking error in mm (the record holds metres).
"""

from __future__ import annotations

import errno
import fcntl
import os
import threading
from types import SimpleNamespace

import pytest

from flightsw.host.status import StatusLine
from flightsw.tick.safety import State


def full(slave: int) -> bool:
    """Whether the pty ``slave`` takes no more (a byte offered through a non-blocking
    description of its own is refused)."""
    fd = os.open(os.ttyname(slave), os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY)
    try:
        os.write(fd, b"x")
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def flying_monitor():
    return SimpleNamespace(state=State.RUNNING, t_running=1.0, t_armed=0.5)


def wait_for(cond, polls=20000):
    """Poll ``cond`` every millisecond, at most ``polls`` times (a bound on a state,
    not a measured time)."""
    for _ in range(polls):
        if cond():
            return True
        threading.Event().wait(0.001)
    return False


def test_a_terminal_that_stopped_reading_never_holds_the_line_up():
    """STATUS-3: lines go out until the pty nobody reads is full, then are dropped;
    stop() returns, the thread ended, the erase dropped too. The pty's own
    description stays blocking."""
    master, slave = os.openpty()
    try:
        line = StatusLine(flying_monitor(), [3.5, 0.0305], 0, 1, "127.0.0.1:25000", 180.0,
                          10.0, fd=slave, every_s=0.0005)
        line.start()
        assert wait_for(lambda: full(slave)), "the status line never filled the pty"
        wait_for(lambda: getattr(line, "dropped", 0) >= 5, polls=3000)
        seen = threading.Event()

        def stop():
            line.stop()
            seen.set()

        stopper = threading.Thread(target=stop, daemon=True)
        stopper.start()
        stopper.join(30.0)                     # a hang guard, not a measured time
        assert seen.is_set(), "stop() blocked on a terminal that does not read"
        assert line._thread is None
        assert line.lines > 100 and line.dropped >= 5    # written until full, then dropped
        assert line.erase_dropped                           # and the erase too
        # the terminal's own description was not made non-blocking (the shell's, stdout's)
        assert not fcntl.fcntl(slave, fcntl.F_GETFL) & os.O_NONBLOCK
    finally:
        os.close(slave)
        os.close(master)


def test_on_a_terminal_that_reads_every_line_goes_out_and_is_erased():
    """STATUS-3's other side: lines written whole, and the erase last."""
    master, slave = os.openpty()
    try:
        values = [3.5, 0.0305]
        line = StatusLine(flying_monitor(), values, 0, 1, "127.0.0.1:25000", 180.0, 10.0,
                          fd=slave, every_s=0.001)
        line.start()
        got = bytearray()
        while got.count(b"\r\x1b[K") < 3:
            got += os.read(master, 4096)
        line.stop()
        assert line.dropped == 0 and not line.erase_dropped
        os.set_blocking(master, False)
        try:
            while True:
                got += os.read(master, 4096)
        except (BlockingIOError, OSError) as exc:
            assert getattr(exc, "errno", errno.EAGAIN) in (errno.EAGAIN, errno.EIO)
        assert got.startswith(b"\r\x1b[Kflying 2.5 / 180 s, error 30.5 mm")
        assert got.endswith(b"\r\x1b[K")
        assert got.count(b"flying") == line.lines
    finally:
        os.close(slave)
        os.close(master)


@pytest.mark.parametrize("err_m, shown", [(0.0305, "error 30.5 mm"), (0.35, "error 350.0 mm"),
                                          (0.0, "error 0.0 mm")])
def test_the_line_says_the_error_in_mm(err_m, shown):
    """STATUS-4: the record's tracking error (m) shown in mm, with the run's time."""
    line = StatusLine(flying_monitor(), [13.4, err_m], 0, 1, "0.0.0.0:25000", 180.0, 10.0)
    assert line.text() == f"flying 12.4 / 180 s, {shown}"


def test_while_armed_the_line_names_the_address_and_the_wait():
    m = SimpleNamespace(state=State.ARMED, t_running=None, t_armed=0.5)
    line = StatusLine(m, [3.6, 0.0], 0, 1, "0.0.0.0:25000", 180.0, 10.0)
    assert line.text() == "waiting for poses on 0.0.0.0:25000 (ARMED, 3 s of 10 s)"
    m.state = State.SAFE
    assert line.text() is None
