"""The status line of ``flightsw run`` on a terminal: what the run is doing now, for the
person beside the platform.

    waiting for poses on 0.0.0.0:25000 (ARMED, 3 s of 10 s)
    flying 12.4 / 180 s, error 4.2 mm

One line on stderr, rewritten in place (a carriage return and an erase) every
``every_s`` (0.25 s: four times a second), and erased when the run ends so that the
summary starts on a clean line. ``flightsw run`` shows it only when stderr is a terminal:
into a pipe, a file or the daemon's log nothing is written.

It never slows the loop: the tick knows nothing of it (no call, no allocation, no
system call added). A thread of its own reads the monitor's state and the latest tick
record, the way the summary does, and formats and writes the line. The flight starts it
before the real-time set-up, so it keeps ordinary scheduling (SCHED_OTHER, any CPU)
while the loop runs at SCHED_FIFO on its own; a terminal that blocks the write (flow
control, a paused screen) blocks this thread only (the write releases the GIL). What it
reads may straddle a tick (the time of one, the error of the next): a display, 1 ms
apart at most.

Requirements (tests/e2e/test_run_status_tty.py): STATUS-1 on a terminal the run
shows "waiting for poses on ADDRESS:PORT" while ARMED, then "flying t / duration s,
error e mm", then the summary; STATUS-2 into a pipe, no status line and no carriage
return.
"""

from __future__ import annotations

import os
import threading

from flightsw.tick.safety import State

__all__ = ["StatusLine"]

_ERASE = b"\r\x1b[K"        # back to the start of the line, erase to its end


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
        self.lines = 0                        # lines written (for the tests' asserts)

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

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.fd, data)
        except OSError:                       # the terminal went away: say nothing more
            self._done.set()

    def _run(self) -> None:
        while True:
            line = self.text()
            if line is not None:
                self._write(_ERASE + line.encode("ascii", "replace"))
                self.lines += 1
            if self._done.wait(self.every):
                return

    def start(self) -> None:
        """Start the thread (before the real-time set-up: see the module docstring)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="status", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop updating and erase the line (idempotent). A write blocked on the
        terminal is not waited for beyond 1 s."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._done.set()
        thread.join(timeout=1.0)
        if self.lines:
            self._write(_ERASE)
