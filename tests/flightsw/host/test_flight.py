"""FLIGHT-1..3 (flightsw.host.flight): the way out of a run, in-process on a virtual clock.

FLIGHT-1 every step of the way out runs whatever the one before it raised, the valves
first, and the summary says what went wrong (the review: ``telemetry.close()``
raising in the ``finally`` lost the run's summary); FLIGHT-2 a full disk under the log
ends no flight: the run flies to its end and its summary counts what the log
dropped; FLIGHT-3 SAFE-1 for the faults the safety monitor raises itself from the
record: a NaN command closes every valve in its tick.
"""

from __future__ import annotations

import errno
import math
import os

import pytest

import flightsw.io.telemetry as tel
from flightsw.io.clock import VirtualClock
from flightsw.host.flight import Flight
from flightsw.tick.ports import ActuatorBase, PoseSourceBase
from flightsw.tick.record import RecordLayout
from flightsw.io.telemetry import read_log


class Valves(ActuatorBase):
    def __init__(self, log, fail=False):
        self.log = log
        self.fail = fail
        self.counters = [0.0, 0.0, 0.0]
        self.last = None

    def write(self, command):
        self.last = list(command)

    def close(self):
        self.log.append("actuator")
        if self.fail:
            raise OSError(errno.EIO, "the board went away")


class Poses(PoseSourceBase):
    """Hovers 30 mm outside the circle's start point, one pose a tick."""

    def __init__(self, clock, log, fail=False, nan_after=None):
        self.clock = clock
        self.log = log
        self.fail = fail
        self.k = 0
        self.nan_after = nan_after

    def poll(self, out):
        self.k += 1
        t = self.clock.now()
        out[0] = 1.0
        out[1] = float(self.k)
        out[2] = t
        out[3] = 1.752
        out[4] = 0.376
        out[5] = math.pi / 2
        out[6] = 1.0

    def close(self):
        self.log.append("poses")
        if self.fail:
            raise OSError(errno.EBADF, "a socket closed twice")


class Telemetry:
    """The TelemetrySink's face (no live stream, no log) with a close that fails."""

    live = None
    log = None

    def __init__(self, order, fail=False):
        self.order = order
        self.fail = fail
        self.errors = []

    def write(self, record):
        pass

    def close(self):
        self.order.append("telemetry")
        if self.fail:
            raise OSError(errno.ENOSPC, "No space left on device")


def fly(cfg, duration=0.5, **fail):
    order = []
    clk = VirtualClock()
    f = Flight(cfg, duration_s=duration, clock=clk,
               actuator=Valves(order, fail.get("actuator", False)),
               poses=Poses(clk, order, fail.get("poses", False)), log_dir=False,
               live=False, realtime=False)
    if fail.get("telemetry"):
        f.telemetry = Telemetry(order, True)
    return f, order, f.run()


@pytest.mark.parametrize("failing", [(), ("telemetry",), ("poses",), ("actuator",),
                                     ("actuator", "telemetry", "poses")])
def test_every_step_of_the_way_out_runs_whatever_the_last_raised(cfg, failing):
    f, order, s = fly(cfg, **{k: True for k in failing})
    # the valves first, then everything else, every step taken
    assert order[0] == "actuator" and "poses" in order
    assert s["ended"] is True and s["state"] == "safe" and s["faults"] == []
    assert s["ticks"] > 0 and s["error"] is None
    want = {"actuator": "actuator: OSError: [Errno 5] the board went away",
            "telemetry": "telemetry: OSError: [Errno 28] No space left on device",
            "poses": "pose source: OSError: [Errno 9] a socket closed twice"}
    assert sorted(s["cleanup_errors"]) == sorted(want[k] for k in failing)


def test_a_full_disk_under_the_log_ends_no_flight(cfg, tmp_path, monkeypatch):
    """The disk takes the header and one block: the run flies its whole second; the
    log holds what fitted; the summary counts the rest and says why."""
    head = {}

    class FullAfter:
        def __getattr__(self, name):
            return getattr(os, name)

        def write(self, fd, data):
            size = os.fstat(fd).st_size
            limit = head.setdefault(fd, size + 250 * 8 * RecordLayout(8).size + 16 + 1000)
            room = limit - os.lseek(fd, 0, os.SEEK_CUR)
            if room <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return os.write(fd, memoryview(data)[:room])

    clk = VirtualClock()
    order = []
    f = Flight(cfg, duration_s=1.0, clock=clk, actuator=Valves(order),
               poses=Poses(clk, order), log_dir=tmp_path, live=False, realtime=False)
    monkeypatch.setattr(tel, "os", FullAfter())
    s = f.run()
    monkeypatch.undo()
    assert s["ended"] is True and s["faults"] == [] and s["running_s"] == pytest.approx(1.0)
    assert s["log_error"] == "OSError: [Errno 28] No space left on device"
    log = read_log(s["log"])
    assert log.records.shape[0] == 250                       # the one block that fitted
    assert s["log_dropped_records"] == s["ticks"] - 250
    assert any(e.startswith("telemetry: log: OSError: [Errno 28]")
               for e in s["cleanup_errors"])


def test_a_nan_command_closes_every_valve_in_its_tick(cfg, monkeypatch):
    """FLIGHT-3: the position controller's force turns NaN at some tick (a gain that
    diverged): that very tick commands every valve to 0 and the run ends in SAFE with
    the non_finite fault; allocation gave the NaN wrench no thrust at all."""
    clk = VirtualClock()
    order = []
    valves = Valves(order)
    f = Flight(cfg, duration_s=2.0, clock=clk, actuator=valves, poses=Poses(clk, order),
               log_dir=False, live=False, realtime=False, controller="pd")
    pipe = f.pipeline
    real = pipe._s_position
    calls = [0]
    fx = pipe.layout.index["cmd_fx"]

    def diverging(t):
        real(t)
        calls[0] += 1
        if calls[0] >= 200:
            pipe.record[fx] = float("nan")

    pipe._s_position = diverging
    s = f.run()
    assert s["faults"] == ["non_finite"] and s["state"] == "safe"
    assert s["ticks"] == 200
    v, i = pipe.values, pipe.layout.index
    assert all(v[i[f"thrust_{k}"]] == 0.0 for k in range(8))
    assert all(v[i[f"valve_{k}"]] == 0.0 for k in range(8))
    assert valves.last[:8] == [0.0] * 8
