"""The fixed-rate loop: absolute deadlines, an overrun policy, per-tick statistics.

Deadlines are ``start + k T`` on the clock's monotonic base, never "sleep one period
after the work" (which drifts by the work's duration every tick). Each wait sleeps
until the deadline, optionally minus ``busy_wait_s``, then spins the rest
(``loop.busy_wait_us``; off by default: a Pi has few cores and spinning starves them).

Overrun policy: when a tick ends after the next deadline, the deadlines already past
are skipped (counted as slips) and the loop waits for the first one in the future;
ticks are never run back to back to catch up. The tick time handed to the tick is
the nominal ``k T`` of its deadline, so a skipped deadline shows as a 2T step.

Statistics go into preallocated arrays (a ring of ``capacity`` ticks): wake-up
lateness (woken - deadline) and compute time; with the slip count, the consecutive
slip count and the longest tick. Nothing is allocated per tick: the ring index comes
from a list of prepared integers walked by one iterator.

Requirements (tests/flightsw/host/test_scheduler.py): SCHED-1 on a virtual clock, deadlines are
exactly start + kT; SCHED-2 an overrun skips to the next future deadline and counts
the skipped ones; SCHED-3 no allocation per tick.
"""

from __future__ import annotations

import array
import itertools

import numpy as np

__all__ = ["RateLoop", "LoopStats"]


class LoopStats(dict):
    """Lateness and compute-time figures of a run (a dict, for JSON)."""


class RateLoop:
    """Calls ``tick(t, late)`` at ``rate_hz`` on ``clock`` until it returns False.

    ``t`` is the tick's nominal time since the loop started (s), ``late`` how late the
    loop woke for it (s).
    """

    def __init__(self, clock, rate_hz: float, busy_wait_s: float = 0.0,
                 capacity: int = 1 << 18):
        self.clock = clock
        self.period = 1.0 / rate_hz
        self.busy_wait = busy_wait_s
        self.capacity = capacity
        self.lateness = array.array("d", bytes(8 * capacity))
        self.compute = array.array("d", bytes(8 * capacity))
        self._idx = list(range(capacity))
        self.reset()

    def reset(self) -> None:
        self.ticks = 0.0
        self.slips = 0.0
        self.consecutive_slips = 0.0
        self.longest = 0.0
        self.last_compute = 0.0
        self.last_late = 0.0

    def run(self, tick) -> None:
        clock = self.clock
        now = clock.now
        sleep_until = clock.sleep_until
        period = self.period
        busy = self.busy_wait
        lat = self.lateness
        comp = self.compute
        # The same list of prepared ints, again and again (cycle would copy it).
        ring = itertools.chain.from_iterable(itertools.repeat(self._idx))
        start = now() + period
        k = 0.0
        deadline = start
        while True:
            if busy > 0.0:
                sleep_until(deadline - busy)
                while now() < deadline:
                    pass
            else:
                sleep_until(deadline)
            woke = now()
            late = woke - deadline
            self.last_late = late
            go_on = tick(k * period, late)
            end = now()
            c = end - woke
            i = next(ring)
            lat[i] = late
            comp[i] = c
            self.ticks += 1.0
            self.last_compute = c
            if c > self.longest:
                self.longest = c
            if not go_on:
                return
            k += 1.0
            deadline = start + k * period
            if end > deadline:
                # Skip every deadline that has passed; never run ticks back to back.
                missed = (end - deadline) // period + 1.0
                k += missed
                deadline = start + k * period
                self.slips += missed
                self.consecutive_slips += missed
            else:
                self.consecutive_slips = 0.0

    def stats(self) -> LoopStats:
        """Percentiles of lateness and compute time over the recorded ticks, in us."""
        n = int(min(self.ticks, self.capacity))
        lat = np.frombuffer(self.lateness, dtype=np.float64)[:n] * 1e6
        comp = np.frombuffer(self.compute, dtype=np.float64)[:n] * 1e6
        out = LoopStats(ticks=int(self.ticks), slips=int(self.slips),
                        longest_tick_us=round(self.longest * 1e6, 3))
        if n:
            for name, a in (("lateness", lat), ("compute", comp)):
                p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
                out[f"{name}_p50_us"] = round(float(p50), 3)
                out[f"{name}_p99_us"] = round(float(p99), 3)
                out[f"{name}_p999_us"] = round(float(p999), 3)
                out[f"{name}_max_us"] = round(float(a.max()), 3)
        return out
