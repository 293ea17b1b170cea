"""The status line of ``flightsw run`` on a terminal: what the run is doing now, for the
person beside the platform.

    waiting for poses on 0.0.0.0:25000 (ARMED, 3 s of 10 s)
    flying 12.4 / 180 s, error 4.2 mm

One line on stderr, rewritten in place (a carriage return and an erase) every
``every_s`` (0.25 s: four times a second), and erased when the run ends so that the
summary starts on a clean line. ``flightsw run`` shows it only when stderr is a terminal:
into a pipe, a file or the daemon's log nothing is written.

It never slows the loop: the tick knows nothing of it (no call, no allocation, no
system call added). A thread of its own ("flightsw-status", also its name in ``ps -L``)
reads the monitor's state and the latest tick record, the way the summary does, and
formats and writes the line. The flight starts it before the real-time set-up, so it
keeps ordinary scheduling (SCHED_OTHER, any CPU) while the loop runs at SCHED_FIFO on
its own. What it reads may straddle a tick (the time of one, the error of the next): a
display, 1 ms apart at most.

It never holds the run up either. A terminal that has stopped reading (Ctrl-S, a
paused screen, a pty nobody reads: its 16-19 KB buffer is a minute of lines) would
block a write for good, and the run's end with it. So every write, the erase too, is
non-blocking, on a file description of its own: the terminal opened again
(``O_NONBLOCK | O_NOCTTY``), since making the inherited one non-blocking would make it
so for the shell and for stdout, which share it. A line that does not fit is dropped
(counted in ``dropped``); a part of one that went out is wiped by the next line's
erase. Where the terminal cannot be opened again, no line is shown.

Requirements (tests/e2e/test_run_status_tty.py): STATUS-1 on a terminal the run
shows "waiting for poses on ADDRESS:PORT" while ARMED, then "flying t / duration s,
error e mm", then the summary; STATUS-2 into a pipe, no status line and no carriage
return; STATUS-3 a terminal that does not read never holds the run's end up (the log
is closed, the summary printed); STATUS-5 the status thread runs SCHED_OTHER while the
loop runs SCHED_FIFO. (tests/flightsw/host/test_status_line.py: STATUS-3 in-process,
STATUS-4 the error in mm.)
"""

from __future__ import annotations

import os
import sys
import threading

from flightsw.tick.safety import State

__all__ = ["StatusLine"]

_ERASE = b"\r\x1b[K"        # back to the start of the line, erase to its end
_NAME = "flightsw-status"    # the thread's name, in Python and (15 bytes) for the kernel
_PR_SET_NAME = 15


class StatusLine:
    """The status line of one run.

    Args:
        monitor: the run's SafetyMonitor (state, t_armed, t_running: tick times, s).
        values: the tick record (a sequence of float, the pipeline's values).
        t_index, err_index: where the tick time (s) and the tracking error (m, eq. 4.4)
            are in ``values``.
        address: "HOST:PORT" the poses are awaited on.
        duration_s: the run's length once RUNNING, or None (until stopped).
        start_timeout_s: how long ARMED waits for the first pose.
        fd: the terminal's descriptor (2: stderr).
        every_s: seconds between two updates.
    """

    def __init__(self, monitor, values, t_index: int, err_index: int, address: str,
                 duration_s: float | None, start_timeout_s: float, fd: int = 2,
                 every_s: float = 0.25):
        self.monitor = monitor
        self.values = values
        self.t_index = t_index
        self.err_index = err_index
        self.address = address
        self.duration = duration_s
        self.start_timeout = start_timeout_s
        self.fd = fd
        self.every = every_s
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._out = -1                        # the non-blocking description written to
        self.lines = 0                        # lines written whole
        self.dropped = 0                      # lines the terminal did not take whole
        self.erase_dropped = False            # the final erase did not fit

    def text(self) -> str | None:
        """The line for the run's state now; None once it is SAFE (nothing to show)."""
        m = self.monitor
        state = m.state
        t = float(self.values[self.t_index])
        if state == State.RUNNING and m.t_running is not None:
            run_t = max(0.0, t - m.t_running)
            of = f" / {self.duration:g} s" if self.duration is not None else " s"
            err = float(self.values[self.err_index]) * 1000.0
            return f"flying {run_t:.1f}{of}, error {err:.1f} mm"
        if state == State.ARMED:
            waited = t - m.t_armed if m.t_armed is not None else 0.0
            return (f"waiting for poses on {self.address} (ARMED, {max(0.0, waited):.0f} s "
                    f"of {self.start_timeout:g} s)")
        return None

    def _write(self, data: bytes) -> bool:
        """Write ``data`` without waiting: True if it all went out."""
        try:
            return os.write(self._out, data) == len(data)
        except BlockingIOError:               # the terminal is not reading: drop it
            return False
        except OSError:                       # the terminal went away: say nothing more
            self._done.set()
            return False

    def _run(self) -> None:
        _name_thread()
        while True:
            line = self.text()
            if line is not None:
                if self._write(_ERASE + line.encode("ascii", "replace")):
                    self.lines += 1
                else:
                    self.dropped += 1
            if self._done.wait(self.every):
                return

    def start(self) -> None:
        """Start the thread (before the real-time set-up: see the module docstring).
        Nothing is shown where the terminal cannot be opened again, non-blocking."""
        if self._thread is not None or self._out >= 0:
            return
        self._out = _reopen_nonblocking(self.fd)
        if self._out < 0:
            return
        self._thread = threading.Thread(target=self._run, name=_NAME, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop updating and erase the line (idempotent); never waits on the terminal
        (the thread's last write returns at once; the erase is dropped if it does not
        fit)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._done.set()
        thread.join(timeout=1.0)
        if self.lines or self.dropped:
            self.erase_dropped = not self._write(_ERASE)
        if not thread.is_alive():             # (a thread still in a write keeps its fd)
            os.close(self._out)
            self._out = -1


def _reopen_nonblocking(fd: int) -> int:
    """A new, non-blocking, write-only file description of the terminal ``fd`` is on
    (by its name, else /proc/self/fd/N on Linux); -1 where it cannot be opened."""
    paths = []
    try:
        paths.append(os.ttyname(fd))
    except OSError:
        pass
    if sys.platform.startswith("linux"):
        paths.append(f"/proc/self/fd/{fd}")   # (a device: opened anew, not shared)
    for path in paths:
        try:
            out = os.open(path, os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
        except OSError:
            continue
        if os.isatty(out):
            return out
        os.close(out)
    return -1


def _name_thread() -> None:
    """The calling thread's name for the kernel (``ps -L``, /proc/PID/task/TID/comm),
    on Linux; nothing elsewhere or where it is refused."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None).prctl(_PR_SET_NAME, _NAME.encode("ascii"), 0, 0, 0)
    except (OSError, AttributeError):
        pass
