"""Clocks: the loop's sense of time, injected so that the same loop runs on the real
clock, on a virtual clock in tests, and in lockstep with a simulator.

A clock has

- ``now()``: seconds on a monotonic time base (the loop's deadlines);
- ``sleep_until(deadline)``: return at or after ``deadline`` (on ``now()``'s base);
- ``capture_time()``: seconds on the time base the pose packets are stamped in, so
  that the age of a pose can be judged (CLOCK_REALTIME for a motion-capture relay
  synchronised by NTP/PTP; the simulated time in lockstep).

None of them allocates.

**The capture clock's injected offset.** ``FLIGHTSW_CAPTURE_CLOCK_OFFSET_S`` (float
seconds, default 0) is added to the platform's capture clock wherever the platform
reads it: :class:`MonotonicClock` as ``flightsw run`` makes it, and the platform
daemon's ``clock`` answers (flightsw.service.daemon), which the ground measures its
offset against (ground.clocksync). It stands in for a platform clock that is not the
ground's (no NTP), so that the ground's measurement and ``pose.max_age_s`` can be
tested against a known truth; :func:`capture_offset_from_env` reads and checks it.
"""

from __future__ import annotations

import math
import os
import time

from flightsw.schema import ConfigError
from flightsw.tick.ports import ClockBase

__all__ = ["MonotonicClock", "VirtualClock", "ClockError", "LockstepClock",
           "CAPTURE_OFFSET_ENV", "capture_offset_from_env"]

CAPTURE_OFFSET_ENV = "FLIGHTSW_CAPTURE_CLOCK_OFFSET_S"
_CAPTURE_OFFSET_MAX_S = 1e9     # about 32 years either way: any real clock's error


def capture_offset_from_env(environ=None) -> float:
    """The capture clock's injected offset, s: ``FLIGHTSW_CAPTURE_CLOCK_OFFSET_S`` of
    ``environ`` (default ``os.environ``); 0.0 when unset or empty. ConfigError (one line
    naming the variable, what it takes and what it holds) for anything but a finite
    number of seconds within +-1e9."""
    env = os.environ if environ is None else environ
    raw = env.get(CAPTURE_OFFSET_ENV, "")
    if not raw.strip():
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and abs(value) <= _CAPTURE_OFFSET_MAX_S):
        shown = raw if len(raw) <= 40 else raw[:37] + "..."
        raise ConfigError(f"{CAPTURE_OFFSET_ENV}: expected seconds, a finite number within "
                          f"+-{_CAPTURE_OFFSET_MAX_S:g}, got {shown!r}")
    return value


_MAX_DROPS = 1024      # repeated (earlier) poses a lockstep wait takes off at most


class ClockError(ValueError):
    """A virtual clock was asked to go backwards."""


class MonotonicClock(ClockBase):
    """CLOCK_MONOTONIC for deadlines, CLOCK_REALTIME for capture times.

    ``sleep_until`` sleeps for ``deadline - now()``: Python (3.11+) sleeps with
    clock_nanosleep on CLOCK_MONOTONIC against an absolute deadline it computes at
    the call, so wake-ups do not drift, and the loop recomputes every wait from its
    own absolute deadlines.

    ``capture_offset_s``: added to every ``capture_time()`` (s; the injected offset of
    the module's docstring, :func:`capture_offset_from_env` for ``flightsw run``).
    """

    def __init__(self, capture_offset_s: float = 0.0):
        # The clock functions themselves, bound per instance (one call less a tick);
        # the methods below are what the class says it has (the Clock port).
        self.now = time.monotonic
        self.capture_offset_s = float(capture_offset_s)
        if self.capture_offset_s == 0.0:
            self.capture_time = time.time
        else:
            # a closure of locals: one addition more, and only the floats time.time()
            # makes anyway (freed at once: nothing kept per call)
            def capture_time(_time=time.time, _offset=self.capture_offset_s) -> float:
                return _time() + _offset
            self.capture_time = capture_time
        self._sleep = time.sleep

    def now(self) -> float:
        return time.monotonic()

    def capture_time(self) -> float:
        return time.time() + self.capture_offset_s

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - self.now()
        if remaining > 0.0:
            self._sleep(remaining)


class VirtualClock(ClockBase):
    """A clock that moves only when slept on or advanced, and never backwards (as
    trio's MockClock). Sleeping jumps straight to the deadline."""

    def __init__(self, start: float = 0.0):
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def capture_time(self) -> float:
        return self._t

    def sleep_until(self, deadline: float) -> None:
        if deadline > self._t:
            self._t = deadline

    def advance(self, dt: float) -> None:
        if dt < 0.0:
            raise ClockError(f"VirtualClock.advance: dt: expected a time >= 0, got {dt!r}")
        self._t += dt

    def set(self, t: float) -> None:
        if t < self._t:
            raise ClockError(f"VirtualClock.set: t: expected a time >= now ({self._t!r}), "
                             f"got {t!r}")
        self._t = float(t)


# busy_poll: non-blocking asks before sleeping in the kernel (about 0.3 us each: a few
# milliseconds, far longer than a lockstep round trip's usual wait)
SPIN_ASKS = 20000


class LockstepClock(ClockBase):
    """Simulated time from the simulator's pose packets (PX4-style lockstep).

    The simulator sends one pose per tick, stamped with its simulated time, and steps
    its plant only when the flight code has answered with a valve frame. Here,
    ``sleep_until(deadline)`` waits for the first pose packet stamped at or after
    ``deadline`` and makes its time "now"; packets stamped earlier (a repeated
    first pose) are taken off the socket. The tick then reads that pose as usual.

    When no packet comes for ``wall_timeout_s`` of real time (the simulator is gone),
    time jumps ``jump_s`` past the deadline, which the safety monitor sees as a pose
    timeout: the run ends in SAFE instead of waiting forever.

    ``sock``: the pose socket (a dup of its descriptor is used, with a timeout, so the
    pose source's own non-blocking reads are untouched). Time starts one period
    before 0, so that the loop's first deadline is 0, the simulator's first pose.

    ``busy_poll``: wait by asking the socket again and again (non-blocking) instead of
    sleeping in the kernel until a packet comes. Lockstep's pace is its round trip,
    and a sleeping process's wake-up is most of it; spinning keeps a core busy for
    it. For a simulator's bench only (lockstep is never a real flight); the wall
    time-out holds the same.
    """

    def __init__(self, sock, period_s: float, wall_timeout_s: float = 5.0,
                 jump_s: float = 1.0, source=None, busy_poll: bool = False):
        import os
        import socket as _socket
        import time as _time

        self._sock = _socket.socket(fileno=os.dup(sock.fileno()))
        self._sock.settimeout(wall_timeout_s)
        self._busy = None
        if busy_poll:
            self._busy = _socket.socket(fileno=os.dup(sock.fileno()))
            self._busy.setblocking(False)
            self._wall_timeout = wall_timeout_s
            self._monotonic = _time.monotonic
        self._peek_flags = _socket.MSG_PEEK
        self._timeout = _socket.timeout
        self._buf = bytearray(80)      # a pose packet, signed (72 bytes) or not (56)
        self._time = memoryview(self._buf)[16:24].cast("d")
        self._t = -period_s
        self._jump = jump_s
        self.stalls = 0
        self.dropped = 0
        # The pose source, told when a datagram is known to be waiting (it can skip
        # asking the kernel once: lockstep's pace is a count of system calls).
        self._source = source

    def now(self) -> float:
        return self._t

    def capture_time(self) -> float:
        return self._t

    def _spin_peek(self) -> int:
        """Busy-poll: the next datagram's size (peeked), or -1 after the wall time-out:
        SPIN_ASKS non-blocking asks, then the blocking wait with its time-out."""
        busy = self._busy
        buf, flags = self._buf, self._peek_flags
        for _ in range(SPIN_ASKS):
            try:
                return busy.recv_into(buf, 80, flags)
            except BlockingIOError:
                pass
        try:                              # then sleep for it, as without busy_poll
            return self._sock.recv_into(buf, 80, flags)
        except self._timeout:
            return -1

    def sleep_until(self, deadline: float) -> None:
        sock = self._sock
        drops = 0
        while True:
            if self._busy is not None:
                n = self._spin_peek()
                if n < 0:
                    self.stalls += 1
                    self._t = deadline + self._jump
                    return
            else:
                try:
                    n = sock.recv_into(self._buf, 80, self._peek_flags)
                except self._timeout:
                    self.stalls += 1
                    self._t = deadline + self._jump
                    return
            if n == 56 or n == 72:              # (its tag is the pose source's to check)
                t = self._time[0]
                if not t - t == 0.0:           # NaN or infinite: no time at all (the
                    t = deadline               # pose source refuses the packet itself)
                if t < deadline - 1e-9 and drops < _MAX_DROPS:   # an earlier time: a
                    sock.recv_into(self._buf, 80)                 # repeat, drop it
                    self.dropped += 1
                    drops += 1
                    continue
                if t < deadline - 1e-9:
                    # a flood of old packets: time moves on to the deadline, and the
                    # pose source judges what waits (bounded, like everything here)
                    if deadline > self._t:
                        self._t = deadline
                    return
                if t > self._t:
                    self._t = t
                if self._source is not None:
                    self._source.seen_waiting = True
                return
            # not a pose packet: leave it to the pose source, which rejects it
            if deadline > self._t:
                self._t = deadline
            return

    def close(self) -> None:
        self._sock.close()
        if self._busy is not None:
            self._busy.close()
