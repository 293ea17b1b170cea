"""Clocks: the loop's sense of time, injected so that the same loop runs on the real
clock, on a virtual clock in tests, and in lockstep with a simulator.

A clock has

- ``now()``: seconds on a monotonic time base (the loop's deadlines);
- ``sleep_until(deadline)``: return at or after ``deadline`` (on ``now()``'s base);
- ``capture_time()``: seconds on the time base the pose packets are stamped in, so
  that the age of a pose can be judged (CLOCK_REALTIME for a motion-capture relay
  synchronised by NTP/PTP; the simulated time in lockstep).

None of them allocates.
"""

from __future__ import annotations

import time

__all__ = ["MonotonicClock", "VirtualClock", "ClockError"]


class ClockError(ValueError):
    """A virtual clock was asked to go backwards."""


class MonotonicClock:
    """CLOCK_MONOTONIC for deadlines, CLOCK_REALTIME for capture times.

    ``sleep_until`` sleeps for ``deadline - now()``: Python (3.11+) sleeps with
    clock_nanosleep on CLOCK_MONOTONIC against an absolute deadline it computes at
    the call, so wake-ups do not drift, and the loop recomputes every wait from its
    own absolute deadlines.
    """

    def __init__(self):
        self.now = time.monotonic
        self.capture_time = time.time
        self._sleep = time.sleep

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - self.now()
        if remaining > 0.0:
            self._sleep(remaining)


class VirtualClock:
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
