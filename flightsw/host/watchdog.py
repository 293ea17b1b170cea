"""The tick watchdog: a stuck tick closes the valves, whatever it is stuck in.

The loop's thread marks the start and the end of every tick (:meth:`TickWatchdog.begin`
and :meth:`TickWatchdog.end`: two attribute stores, nothing allocated). A thread of
its own wakes every ``poll_s`` (a quarter of the timeout, 5 ms for the default 20 ms)
and, when a tick has been running for longer than ``loop.watchdog_s`` and is *stuck*,
trips once. Stuck means the loop's thread is computing (it used the CPU for more than
half the time it has been watched in this tick: a loop that never ends) or waiting in
the kernel (its state is sleeping: a call that blocks). A thread that is runnable but
not running was preempted: on a loaded machine without the real-time set-up (a
laptop, a CI machine, a lockstep HIL bench) another process took the CPU, which is
not the flight code's fault and which the slips fault judges once the tick is over;
the watchdog gives such a tick up to ``PREEMPTED_MAX_S`` before it trips anyway.
Where the thread's CPU clock or state cannot be read, wall time alone decides. When
it trips:

1. it closes the actuator from its own thread (every valve shut; the actuators'
   ``close`` is thread-safe: a write in flight finishes first, none starts after);
2. it asks the safety monitor for SAFE with ``Fault.WATCHDOG`` (``on_trip``);
3. it notes where the loop's thread is stuck (file, line and function of its
   innermost frame) for the run's summary;
4. it interrupts the loop's thread with ``SIGALRM`` (``signal.pthread_kill``), whose
   handler (installed by the host) raises :class:`TickOverrun` inside the stuck tick
   if that tick is still running, so the loop unwinds into its way out and the run
   ends in SAFE. A blocking system call is cut short too (EINTR).

Why a thread and not an interval timer alone: a timer's handler runs in the loop's
thread only between bytecodes, so it could not close a valve while that thread waits
in a system call, and it would have to unwind the stuck code before anything closed.
The thread closes first and unwinds second. What neither can do is act while the
loop's thread holds the interpreter in C code that never returns (no Python thread
runs then): for that the watchdog thread is the source of the heartbeat the platform
daemon supervises (``heartbeat``, F' health pings): no beat for the daemon's
``heartbeat_timeout_s`` and the daemon kills the run and closes the valves itself.
On the PWM board, its own 2 s watchdog closes them as well.

Measured by ``flightsw bench --watchdog`` (stuck ticks injected, the actuator closed
from the watchdog thread): see README, "Safety".

Requirements (tests/flightsw/host/test_watchdog.py, tests/e2e/test_watchdog_gpio.py): WD-1 a tick stuck
past the timeout closes every valve and ends the run in SAFE with the watchdog fault,
on the GPIO path too, with the process still answering SIGTERM; WD-2 a tick that ends
in time never trips it; WD-3 it trips once per run and says where the loop was stuck.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

__all__ = ["TickWatchdog", "TickOverrun", "PREEMPTED_MAX_S"]

PREEMPTED_MAX_S = 1.0       # a tick runnable but not run this long trips all the same


class TickOverrun(Exception):
    """Raised inside a tick the watchdog gave up on (by the host's SIGALRM handler)."""


class TickWatchdog:
    """Watches one loop's ticks; see the module docstring.

    Args:
        timeout_s: how long a tick may run (``loop.watchdog_s``).
        close: what closes the valves (the actuator's ``close``).
        on_trip: called once, from the watchdog thread, when it trips (the monitor's
            request for SAFE).
        heartbeat_fd: a file descriptor to write one byte ``b"h"`` to every
            ``heartbeat_s`` while no tick is stuck (the daemon's status pipe), or -1.
        poll_s: how often it looks (default: a quarter of the timeout, 1..50 ms).
    """

    def __init__(self, timeout_s: float, close, on_trip=None, *, heartbeat_fd: int = -1,
                 heartbeat_s: float = 0.1, poll_s: float | None = None,
                 priority: int = 0):
        self.timeout = float(timeout_s)
        self.poll = poll_s if poll_s is not None else min(0.05, max(0.001, timeout_s / 4))
        self._close = close
        self._on_trip = on_trip
        self._hb_fd = heartbeat_fd
        self._hb_every = heartbeat_s
        # SCHED_FIFO priority of the watchdog's thread (0: as it comes). Above the
        # loop's: on a single CPU a loop stuck at SCHED_FIFO would otherwise never let
        # it run (the kernel's real-time throttling gave it 5 %: a 20 ms watchdog
        # tripped after 950 ms).
        self.priority = priority
        self.priority_set: str | None = None
        self._now = time.monotonic
        self._began = 0.0        # monotonic start of the tick in progress; 0: none
        self._stop = False
        self._thread: threading.Thread | None = None
        self._loop_ident: int | None = None
        self.ticks = 0.0         # ticks that ended (floats: no int allocated)
        self.tripped = False
        self.stuck_s = None      # how long the tick had run when it tripped
        self.where = None        # "file:line in function" of the stuck thread
        self.close_s = None      # how long closing the valves took, from the trip
        self.close_error = None
        self.heartbeats = 0
        self.interrupt = True    # SIGALRM the loop's thread on a trip (the host's handler)

    # -- the loop's side: two stores per tick --------------------------------------

    def begin(self) -> None:
        """A tick starts (called from the loop's thread)."""
        self._began = self._now()

    def end(self) -> None:
        """The tick ended."""
        self._began = 0.0
        self.ticks += 1.0

    @property
    def in_tick(self) -> bool:
        return self._began != 0.0

    # -- life ------------------------------------------------------------------------

    def start(self) -> None:
        """Start watching; the calling thread is the loop's."""
        self._loop_ident = threading.get_ident()
        try:
            self._cpu_clock = time.pthread_getcpuclockid(self._loop_ident)
            self._stat_path = f"/proc/self/task/{threading.get_native_id()}/stat"
            time.clock_gettime(self._cpu_clock)
        except (AttributeError, OSError):
            self._cpu_clock = None            # wall time alone, then
            self._stat_path = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="flightsw-watchdog",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop watching (after the loop: nothing is interrupted any more)."""
        self._stop = True
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._thread = None

    def _run(self) -> None:
        if self.priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self.priority_set = f"SCHED_FIFO {self.priority}"
            except (OSError, AttributeError) as exc:
                self.priority_set = f"not set ({exc})"
        sleep = time.sleep
        now = self._now
        poll = self.poll
        timeout = self.timeout
        beat_every = self._hb_every
        next_beat = 0.0
        seen = 0.0                  # the tick first seen in progress ...
        seen_t = seen_cpu = 0.0     # ... when, and the loop thread's CPU time then
        while not self._stop:
            sleep(poll)
            began = self._began
            t = now()
            if began != 0.0 and began != seen:
                seen, seen_t, seen_cpu = began, t, self._loop_cpu()
            if began != 0.0 and t - began > timeout:
                if not self.tripped and self._stuck(t - began, t - seen_t, seen_cpu):
                    self._trip(t - began)
                continue            # overrunning: no heartbeat, whatever else happens
            # A beat says "no tick has been running for long": a tick in progress for
            # longer than a beat's interval withholds it, whatever the timeout.
            if self._hb_fd >= 0 and t >= next_beat and (
                    began == 0.0 or t - began <= beat_every):
                next_beat = t + beat_every
                self._beat()

    def _loop_cpu(self) -> float:
        if self._cpu_clock is None:
            return 0.0
        try:
            return time.clock_gettime(self._cpu_clock)
        except OSError:
            return 0.0

    def _stuck(self, running: float, watched: float, cpu0: float) -> bool:
        """Whether a tick ``running`` s long is stuck, not preempted (see the module
        docstring); ``watched`` s of it seen from here, from the CPU time ``cpu0``."""
        if self._cpu_clock is None or running > PREEMPTED_MAX_S:
            return True
        if watched > 0.0 and self._loop_cpu() - cpu0 > 0.5 * watched:
            return True             # computing: a loop that does not end
        try:
            with open(self._stat_path, "rb") as f:
                stat_ = f.read()
        except OSError:
            return True
        state = stat_[stat_.rfind(b")") + 2:stat_.rfind(b")") + 3]
        return state != b"R"        # sleeping in the kernel: a call that blocks

    def _beat(self) -> None:
        try:
            os.write(self._hb_fd, b"h")
            self.heartbeats += 1
        except BlockingIOError:
            pass                    # the reader is behind: a beat is as good as many
        except OSError:
            self._hb_fd = -1        # the reader is gone (the daemon): stop beating

    def _trip(self, stuck: float) -> None:
        self.tripped = True
        self.stuck_s = stuck
        t0 = self._now()
        try:
            self._close()
        except Exception as exc:    # reported; the interrupt below still ends the run
            self.close_error = f"{type(exc).__name__}: {exc}"
        self.close_s = self._now() - t0
        if self._on_trip is not None:
            self._on_trip()
        frame = sys._current_frames().get(self._loop_ident)
        if frame is not None:
            code = frame.f_code
            self.where = (f"{os.path.basename(code.co_filename)}:{frame.f_lineno} in "
                          f"{code.co_name}")
        del frame
        if self.interrupt and self._loop_ident is not None and self.in_tick:
            try:
                signal.pthread_kill(self._loop_ident, signal.SIGALRM)
            except (OSError, ValueError):
                pass

    def summary(self) -> dict:
        return {"timeout_s": self.timeout, "tripped": self.tripped,
                "stuck_s": None if self.stuck_s is None else round(self.stuck_s, 6),
                "where": self.where,
                "close_s": None if self.close_s is None else round(self.close_s, 6),
                "close_error": self.close_error, "heartbeats": self.heartbeats,
                "priority": self.priority_set}
