"""The run summary's figures and words (flightsw.host.flight, flightsw.host.steady), from
in-process flights on a virtual clock (the real Flight, its pipeline and monitor).

- The page faults while flying are the ones the flight made: a pose source that
  writes a fresh page every tick makes at least one fault a tick, and the text line
  says the summary's count (a line that always said 0 passed before: 0 is what a
  real run measures).
- The memory figures (/proc/self/status: a file read and allocations) are read once
  the loop has ended, never from inside a tick (they were read in the tick that went
  SAFE), and they are what memory_status() gave.
- Under 30 s of flying the text says the steady state's n/a as every hil command does
  (it said "max 350.02 mm (the run was shorter than 30 s)", a figure that reads as a
  steady-state maximum); from 30 s on, the steady figures. The words have one home,
  flightsw.host.steady, which hil's metrics take; the monitor's window starts there.
"""

from __future__ import annotations

import math
import mmap
import sys

import pytest

import flightsw.host.flight as flight_mod
from flightsw.host import STEADY_NA, STEADY_START_S, mm_text
from flightsw.host.flight import Flight, format_summary
from flightsw.io.clock import VirtualClock
from flightsw.tick.ports import ActuatorBase, PoseSourceBase


class Valves(ActuatorBase):
    def write(self, command):
        pass


class Poses(PoseSourceBase):
    """Hovers 30 mm outside the circle's start point, one pose a tick; with ``touch``,
    writes one byte into a page never touched before, every tick (a page fault)."""

    def __init__(self, clock, touch: mmap.mmap | None = None):
        self.clock = clock
        self.k = 0
        self.touch = touch
        self.page = mmap.PAGESIZE
        self.touched = 0

    def poll(self, out):
        self.k += 1
        if self.touch is not None and (self.touched + 1) * self.page <= len(self.touch):
            self.touch[self.touched * self.page] = 1
            self.touched += 1
        out[0] = 1.0
        out[1] = float(self.k)
        out[2] = self.clock.now()
        out[3] = 1.752
        out[4] = 0.376
        out[5] = math.pi / 2
        out[6] = 1.0


def fly(cfg, duration_s: float, touch=None):
    clk = VirtualClock()
    poses = Poses(clk, touch)
    f = Flight(cfg, duration_s=duration_s, clock=clk, actuator=Valves(), poses=poses,
               log_dir=False, live=False, realtime=False)
    return f, poses, f.run()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="getrusage per thread")
def test_the_text_says_the_page_faults_the_flight_made(cfg):
    pages = 4096
    m = mmap.mmap(-1, pages * mmap.PAGESIZE)
    m.madvise(mmap.MADV_NOHUGEPAGE)        # one write, one page (not a 2 MiB huge one)
    try:
        f, poses, s = fly(cfg, 1.0, touch=m)
    finally:
        m.close()
    mem = s["memory"]
    ticks_running = int(round(s["running_s"] * cfg.loop.rate_hz))
    assert s["ended"] and ticks_running >= 400
    # every tick while flying wrote a new page: at least one fault each, in the loop's
    # thread (this one), and the process counts at least as many
    assert mem["minor_faults_loop_thread"] >= ticks_running - 2
    assert mem["minor_faults"] >= mem["minor_faults_loop_thread"]
    line = [x for x in format_summary(s).splitlines() if x.startswith("  memory: ")]
    assert len(line) == 1
    assert f"; page faults while flying: {mem['minor_faults']}" in line[0], line


def test_memory_is_read_after_the_loop_not_in_a_tick(cfg, monkeypatch):
    calls = []
    figures = {"locked_bytes": 4096 * 7, "resident_bytes": 4096 * 1000,
               "peak_resident_bytes": 4096 * 1200, "stack_bytes": 4096 * 33}

    def memory_status():
        f = sys._getframe(1)
        where = []
        while f is not None:
            where.append(f.f_code.co_name)
            f = f.f_back
        calls.append(where)
        return dict(figures)

    monkeypatch.setattr(flight_mod, "memory_status", memory_status)
    f, _, s = fly(cfg, 0.3)
    assert s["ended"] and s["state"] == "safe"
    assert len(calls) == 1, calls                    # once, at the end
    assert "_tick" not in calls[0] and "run" in calls[0], calls[0]
    # the figures are memory_status()'s, with the page faults beside them
    mem = s["memory"]
    assert {k: mem[k] for k in figures} == figures
    assert isinstance(mem["minor_faults"], int) and isinstance(
        mem["minor_faults_loop_thread"], int)


def test_under_30_s_the_steady_state_is_na_as_hil_says(cfg):
    f, _, s = fly(cfg, 2.0)
    assert s["steady_max_mm"] is None and s["tracking_error_max_mm"] > 0
    text = format_summary(s)
    assert ("  tracking error: max n/a (steady state starts at 30 s; run >= 30 s)"
            in text.splitlines()), text
    assert "shorter than" not in text
    # hil's words are these (one home: hil's metrics take them from flightsw.host)
    from hil.model import metrics

    assert metrics.STEADY_NA is STEADY_NA and metrics.mm_text is mm_text
    assert metrics.STEADY_START_S == STEADY_START_S == 30.0


def test_from_30_s_on_the_steady_figures_are_shown(cfg):
    """And the monitor's steady window starts at STEADY_START_S: none in a run of a
    tick less, some in one a few ticks more."""
    _, _, short = fly(cfg, STEADY_START_S - 0.01)
    assert short["steady_max_mm"] is None
    _, _, s = fly(cfg, STEADY_START_S + 0.05)
    assert s["steady_max_mm"] is not None and s["steady_rms_mm"] is not None
    lines = format_summary(s).splitlines()
    assert (f"  tracking error (from 30 s): max {s['steady_max_mm']:.2f} mm, "
            f"RMS {s['steady_rms_mm']:.2f} mm") in lines
    assert not any("n/a" in x for x in lines)


def test_the_estimators_counts_and_a_gate_that_refuses_too_much(cfg):
    """The summary's estimator counts (a real short flight: every pose taken), and the
    warning when the gate refuses more than 1 % of the poses (a mocap noisier than
    configured)."""
    _, _, s = fly(cfg, 0.5)
    e = s["estimator"]
    assert e["kind"] == "kalman" and e["accepted"] > 200 and e["gated"] == e["invalid"] == 0
    line = [x for x in format_summary(s).splitlines() if x.startswith("  estimator (")]
    assert line == [f"  estimator (kalman): {e['accepted']} taken, 0 implausible, 0 repeated, "
                    f"0 refused by the gate"]
    assert "warning: the gate" not in format_summary(s)
    noisy = {**s, "estimator": {**e, "accepted": 990, "gated": 11}, "log": "/x/run.fswlog"}
    assert ("  warning: the gate refused 1.1 % of the poses: the motion capture looks noisier "
            "than estimator.position_noise_m / attitude_noise_rad; measure it with flightsw log "
            "noise /x/run.fswlog") in format_summary(noisy).splitlines()
    fine = {**s, "estimator": {**e, "accepted": 990, "gated": 9}}
    assert "warning: the gate" not in format_summary(fine)
