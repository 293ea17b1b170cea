"""SCHED-1..3: the fixed-rate loop (flightsw.host.scheduler) on virtual and real clocks."""

from __future__ import annotations

import tracemalloc

import pytest

from flightsw.io.clock import ClockError, MonotonicClock, VirtualClock
from flightsw.host.scheduler import RateLoop

T = 0.002


def run(loop, n, work=None):
    """Run ``n`` ticks; ``work(k)`` seconds of virtual work in tick k. Returns the
    (clock time, tick time, lateness) of every tick."""
    seen = []

    def tick(t, late):
        k = len(seen)
        seen.append((loop.clock.now(), t, late))
        if work is not None:
            loop.clock.advance(work(k))
        return len(seen) < n

    loop.run(tick)
    return seen


def test_deadlines_are_absolute():
    clock = VirtualClock(100.0)
    loop = RateLoop(clock, 500.0)
    seen = run(loop, 1000, work=lambda k: 0.0013)   # 1.3 ms of work every tick
    start = 100.0 + T
    for k, (now, t, late) in enumerate(seen):
        assert now == start + k * T              # no drift, whatever the work
        assert t == k * T
        assert late == 0.0
    assert loop.slips == 0 and loop.ticks == 1000
    assert loop.longest == pytest.approx(0.0013)


def test_overrun_skips_to_the_next_future_deadline_and_counts():
    clock = VirtualClock(0.0)
    loop = RateLoop(clock, 500.0)
    # tick 3 takes 2.5 periods: deadlines 4 and 5 have passed when it ends
    seen = run(loop, 10, work=lambda k: 2.5 * T if k == 3 else 0.0001)
    times = [t for _, t, _ in seen]
    assert times[:4] == [0.0, T, 2 * T, 3 * T]
    assert times[4] == pytest.approx(6 * T)      # 4 and 5 skipped, never run late
    assert [b - a for a, b in zip(times[4:], times[5:])] == pytest.approx([T] * 5)
    assert loop.slips == 2
    assert loop.consecutive_slips == 0           # reset by the next tick on time


def test_consecutive_slips_accumulate():
    clock = VirtualClock(0.0)
    loop = RateLoop(clock, 500.0)
    counts = []

    def tick(t, late):
        counts.append(loop.consecutive_slips)
        clock.advance(1.5 * T)       # every tick overruns by half a period
        return len(counts) < 5

    loop.run(tick)
    assert counts == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert loop.slips == 4


def test_busy_wait_spins_to_the_deadline():
    class Counting(VirtualClock):
        """Time moves 10 us per now() call: spinning costs calls."""

        def __init__(self):
            super().__init__(0.0)
            self.calls = 0

        def now(self):
            self.calls += 1
            self._t += 1e-5
            return self._t

    clock = Counting()
    loop = RateLoop(clock, 500.0, busy_wait_s=2e-4)
    late = []
    loop.run(lambda t, lt: late.append(lt) or len(late) < 50)
    # woke within two 10-us steps of each deadline (the spin's last step and the
    # wake-up reading), having spun ~20 calls per tick
    assert all(0.0 < x <= 2.01e-5 for x in late)
    assert clock.calls > 50 * 15


def test_stats_and_ring():
    clock = VirtualClock(0.0)
    loop = RateLoop(clock, 500.0, capacity=64)
    run(loop, 200, work=lambda k: 1e-4 * (k % 10))
    s = loop.stats()
    assert s["ticks"] == 200 and s["slips"] == 0
    assert s["compute_max_us"] == pytest.approx(900.0)
    assert s["lateness_p99_us"] == 0.0
    assert s["longest_tick_us"] == pytest.approx(900.0)


def test_virtual_clock_refuses_to_go_backwards():
    c = VirtualClock(5.0)
    with pytest.raises(ClockError, match=r"^VirtualClock.set: t: expected a time >= now \(5.0\), got 4.0$"):
        c.set(4.0)
    with pytest.raises(ClockError):
        c.advance(-1e-9)
    c.sleep_until(3.0)        # sleeping into the past is a no-op
    assert c.now() == 5.0


def test_no_allocation_per_tick():
    """The loop's peak of traced memory does not grow with the number of ticks."""

    def peak(n):
        clock = VirtualClock(0.0)
        loop = RateLoop(clock, 500.0, capacity=20_000)
        left = [float(n)]                  # floats: the harness makes no int objects

        def tick(t, late):
            left[0] -= 1.0
            return left[0] > 0.0

        loop.run(tick)                     # warm up
        left[0] = float(n)
        tracemalloc.start()
        try:
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            loop.run(tick)
            return tracemalloc.get_traced_memory()[1] - before
        finally:
            tracemalloc.stop()

    assert peak(10_000) == peak(100)


def test_real_clock_runs_the_ticks():
    """On the real clock: the count of ticks, never their timing, is asserted."""
    loop = RateLoop(MonotonicClock(), 500.0)
    n = [0]

    def tick(t, late):
        n[0] += 1
        assert late >= 0.0
        return n[0] < 100

    loop.run(tick)
    assert loop.ticks == 100
    assert loop.stats()["ticks"] == 100
