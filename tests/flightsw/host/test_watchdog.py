"""WD-1..3: the tick watchdog (flightsw.host.watchdog), in-process, with the real Flight.

A stub pose source gets stuck in one poll (a Python loop that never ends, as the old
estimator's unwrap loop did at theta = 1e17, or a blocking call); a stub actuator
notes when it is closed and from which thread. No figure here is a wall-clock
assertion: the order of events and the fault are (``flightsw bench --watchdog``
measures the times).
"""

from __future__ import annotations

import math
import os
import threading
import time
from types import SimpleNamespace

import pytest

from flightsw.config import with_overrides
from flightsw.host.flight import Flight, format_summary
from flightsw.host.watchdog import TickWatchdog
from flightsw.tick.ports import ActuatorBase, PoseSourceBase


class Valves(ActuatorBase):
    def __init__(self):
        self.writes = 0
        self.closed = []            # (monotonic time, thread name) of each close
        self.counters = [0.0, 0.0, 0.0]
        self.writes_after_close = 0

    def write(self, command):
        self.writes += 1
        if self.closed:
            self.writes_after_close += 1

    def close(self):
        self.closed.append((time.monotonic(), threading.current_thread().name))


class Poses(PoseSourceBase):
    """Hovers at the circle's start point; stuck in the ``stuck_at``-th poll."""

    def __init__(self, stuck_at=None, how="loop", stuck_s=None):
        self.k = 0
        self.stuck_at = stuck_at
        self.how = how
        self.stuck_s = stuck_s
        self.stuck_since = None
        self.unstuck = False

    def poll(self, out):
        self.k += 1
        if self.k == self.stuck_at:
            self.stuck_since = time.monotonic()
            if self.how == "loop":
                x = 1e17
                while x > math.pi:          # the review's hang: 1e17 - 2 pi == 1e17
                    x = x - 2.0 * math.pi
            elif self.how == "sleep":
                time.sleep(self.stuck_s)    # a blocking call, cut short by SIGALRM
            else:                           # slow but finishing in time
                end = time.monotonic() + self.stuck_s
                while time.monotonic() < end:
                    pass
            self.unstuck = True
        out[0] = 1.0
        out[1] = float(self.k)
        out[2] = self.k * 0.002
        out[3] = 1.752
        out[4] = 0.406
        out[5] = math.pi / 2
        out[6] = 1.0


def fly(cfg, poses, duration_s=2.0, **kw):
    # Real time without the real-time set-up, on a machine that may be loaded: a slip
    # fault (5 late ticks in a row) must not end a run these tests mean to end otherwise.
    if cfg.safety.max_consecutive_slips == 5:
        cfg = with_overrides(cfg, **{"safety.max_consecutive_slips": 10**6})
    valves = Valves()
    f = Flight(cfg, duration_s=duration_s, actuator=valves, poses=poses, log_dir=False,
               live=False, realtime=False, **kw)
    return f, valves, f.run()


@pytest.mark.parametrize("how", ["loop", "sleep"])
def test_a_stuck_tick_closes_the_valves_from_the_watchdog_thread_and_ends_safe(cfg, how):
    poses = Poses(stuck_at=40, how=how, stuck_s=3600.0)
    f, valves, s = fly(cfg, poses)
    assert s["state"] == "safe" and s["faults"] == ["watchdog"] and not s["ended"]
    assert s["error"] is None and s["cleanup_errors"] == []
    wd = s["watchdog"]
    assert wd["tripped"] is True and wd["timeout_s"] == cfg.loop.watchdog_s
    # it waited the timeout, not less, and it was the watchdog's thread that closed
    assert wd["stuck_s"] > cfg.loop.watchdog_s
    assert valves.closed[0][1] == "flightsw-watchdog"
    assert valves.closed[0][0] - poses.stuck_since > cfg.loop.watchdog_s
    assert valves.writes_after_close == 0
    # the stuck tick was unwound, not finished
    assert not poses.unstuck
    assert s["ticks"] == 39
    assert "test_watchdog.py" in wd["where"] and "in poll" in wd["where"]
    # the record says SAFE with the fault
    v, i = f.pipeline.values, f.pipeline.layout.index
    assert v[i["state"]] == 3.0 and int(v[i["faults"]]) == 256
    text = format_summary(s)
    assert "faults: watchdog" in text and "watchdog: a tick stuck for" in text


def test_a_slow_tick_that_ends_in_time_does_not_trip_it(cfg):
    c = with_overrides(cfg, **{"loop.watchdog_s": 0.1, "safety.max_consecutive_slips": 10**6})
    poses = Poses(stuck_at=20, how="spin", stuck_s=0.03)      # 30 ms of a 100 ms budget
    f, valves, s = fly(c, poses, duration_s=0.2)
    assert poses.unstuck
    assert s["ended"] and s["faults"] == []
    assert s["watchdog"]["tripped"] is False and s["watchdog"]["stuck_s"] is None
    assert s["longest_tick_us"] >= 30_000
    assert [name for _, name in valves.closed] == ["MainThread"]


def test_it_trips_once_per_run_and_the_next_run_is_watched_again(cfg):
    for _ in range(2):
        poses = Poses(stuck_at=10, how="sleep", stuck_s=3600.0)
        f, valves, s = fly(cfg, poses)
        assert s["faults"] == ["watchdog"]
        closers = [name for _, name in valves.closed]
        assert closers[0] == "flightsw-watchdog" and closers.count("flightsw-watchdog") == 1


def test_heartbeats_go_to_the_status_pipe_while_no_tick_is_stuck(cfg):
    r, w = os.pipe()
    try:
        poses = Poses(stuck_at=100, how="sleep", stuck_s=3600.0)   # 0.2 s, then stuck
        f, valves, s = fly(cfg, poses, status_fd=w)
        os.set_blocking(r, False)
        got = os.read(r, 1 << 16)
    finally:
        os.close(r)
        os.close(w)
    # ready first, then heartbeats (one per 0.1 s while ticks end in time), then the end
    assert got[:1] == b"R" and got[-1:] == b"E"
    beats = got[1:-1]
    assert set(beats) <= {ord("h")} and len(beats) == s["watchdog"]["heartbeats"] >= 1


def test_a_close_that_raises_is_reported_and_the_run_still_ends(cfg):
    class Failing(Valves):
        def close(self):
            super().close()
            raise OSError("the pins are gone")

    poses = Poses(stuck_at=10, how="sleep", stuck_s=3600.0)
    valves = Failing()
    f = Flight(cfg, duration_s=2.0, actuator=valves, poses=poses, log_dir=False,
               live=False, realtime=False)
    s = f.run()
    assert s["faults"] == ["watchdog"]
    assert s["watchdog"]["close_error"] == "OSError: the pins are gone"
    # the way out closed them again, and said it failed too
    assert [n for _, n in valves.closed] == ["flightsw-watchdog", "MainThread"]
    assert s["cleanup_errors"] == ["actuator: OSError: the pins are gone"]


def test_without_the_main_thread_it_closes_and_asks_for_safe_but_does_not_signal(cfg):
    """A Flight run in another thread cannot have a SIGALRM handler (Python runs them
    in the main thread): the watchdog then closes the valves and requests SAFE, and the
    run ends at the next tick, once the slow one returns."""
    poses = Poses(stuck_at=10, how="spin", stuck_s=0.2)
    box = {}
    t = threading.Thread(target=lambda: box.update(r=fly(cfg, poses)))
    t.start()
    t.join(timeout=30)
    f, valves, s = box["r"]
    assert poses.unstuck                      # it was not interrupted ...
    assert s["faults"] == ["watchdog"]        # ... but the run still ended on it
    assert s["ticks"] == 10
    assert valves.closed[0][1] == "flightsw-watchdog"


def test_the_watchdog_alone_trips_once_and_stops():
    closed = []
    wd = TickWatchdog(0.01, lambda: closed.append(time.monotonic()), poll_s=0.002)
    wd.interrupt = False
    wd.start()
    try:
        wd.begin()
        t0 = time.monotonic()
        while not wd.tripped and time.monotonic() - t0 < 5.0:
            time.sleep(0.001)
        time.sleep(0.05)
    finally:
        wd.end()
        wd.stop()
    assert wd.tripped and len(closed) == 1 and closed[0] - t0 > 0.01
    assert wd.ticks == 1.0


def test_a_preempted_tick_is_told_from_a_stuck_one(tmp_path, monkeypatch):
    """On a loaded machine another process can hold the CPU for longer than the
    timeout while a tick is in progress: runnable, not running, not stuck. The
    watchdog trips on a thread that computes (its CPU time grows with the wall time)
    or sleeps in the kernel (a blocking call), and on any tick past PREEMPTED_MAX_S;
    not on one that is only waiting for the CPU."""
    from flightsw.host import watchdog as wdm

    wd = TickWatchdog(0.02, lambda: None)
    stat = tmp_path / "stat"
    wd._stat_path = str(stat)
    wd._cpu_clock = 0
    cpu = {"now": 10.0}
    monkeypatch.setattr(wd, "_loop_cpu", lambda: cpu["now"])

    def state(letter):
        stat.write_bytes(b"1234 (python3 (x) y) " + letter + b" 1 2 3")

    state(b"R")
    cpu["now"] = 10.001                           # 1 ms of CPU in 30 ms watched
    assert wd._stuck(0.03, 0.03, 10.0) is False   # preempted
    cpu["now"] = 10.025                           # 25 ms of CPU in 30 ms: computing
    assert wd._stuck(0.03, 0.03, 10.0) is True
    cpu["now"] = 10.001
    for letter in (b"S", b"D"):                   # sleeping in the kernel: blocked
        state(letter)
        assert wd._stuck(0.03, 0.03, 10.0) is True
    state(b"R")
    assert wd._stuck(wdm.PREEMPTED_MAX_S + 0.01, 0.03, 10.0) is True   # long enough
    wd._cpu_clock = None                          # no CPU clock: wall time decides
    assert wd._stuck(0.03, 0.03, 10.0) is True


class ScriptedClock:
    """The watchdog thread's time, run in the test's own thread: each ``sleep`` moves
    the clock on by exactly the poll interval (binary fractions: every sum is exact),
    runs what the script does at that poll, and stops the watchdog after the last.
    No wall clock is read."""

    def __init__(self, wd, t0, polls, script):
        self.wd = wd
        self.now = t0
        self.n = 0
        self.polls = polls
        self.script = script

    def __call__(self):
        return self.now

    def sleep(self, s):
        assert s == self.wd.poll
        self.n += 1
        self.now += s
        action = self.script.get(self.n)
        if action is not None:
            action()
        if self.n == self.polls:
            self.wd._stop = True


def test_no_heartbeat_is_written_while_a_tripped_tick_is_stuck(monkeypatch):
    """Beats every 32 polls while no tick runs; a tick begins at poll 60 and is still
    running at the last poll (300). It trips at poll 65 (5 polls > the 4-poll timeout),
    and from then on nothing reaches the status fd, though a beat falls due at poll 65
    (33 + 32) and every 32 polls after: the fd holds exactly b"hh"."""
    from flightsw.host import watchdog as wdm

    p = 2.0 ** -8                        # poll: 3.90625 ms
    closed, tripped = [], []
    r, w = os.pipe()
    try:
        wd = TickWatchdog(4 * p, lambda: closed.append(clock.n),
                          lambda: tripped.append(clock.n),
                          heartbeat_fd=w, heartbeat_s=32 * p, poll_s=p)
        clock = ScriptedClock(wd, 1024.0, 300, {60: wd.begin})
        wd._now = clock
        wd._cpu_clock = None             # wall time (here: the script's) decides
        wd.interrupt = False
        monkeypatch.setattr(wdm, "time", SimpleNamespace(sleep=clock.sleep))
        wd._run()                        # the watchdog's loop, in this thread
        os.set_blocking(r, False)
        got = os.read(r, 1 << 16)
    finally:
        os.close(r)
        os.close(w)
    assert got == b"hh"                  # polls 1 and 33; none from 65 to 300
    assert wd.heartbeats == 2
    assert wd.tripped and closed == [65] and tripped == [65]
    assert wd.stuck_s == 5 * p
    assert wd.in_tick and wd.ticks == 0.0
