"""SAFE-1..3: the states of a run and the monitor's faults (flightsw.tick.safety)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightsw.config import with_overrides
from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import LockstepPoses
from flightsw.tick.safety import Fault, SafetyMonitor, State

DT = 0.002


class Rig:
    def __init__(self, cfg, duration=None, **over):
        cfg = with_overrides(cfg, **over) if over else cfg
        self.poses = LockstepPoses()
        self.p = Pipeline(cfg, self.poses, controller="pd")
        self.m = SafetyMonitor(cfg, self.p, duration)
        self.p.set_monitor(self.m)
        self.i = self.p.layout.index
        self.k = 0

    def tick(self, pose=True, x=1.752, y=0.406 - 0.03):
        t = self.k * DT
        if pose:
            self.poses.put(self.k + 1, t, x, y, math.pi / 2)
        self.p.tick(t)
        self.k += 1
        return t

    def valves(self):
        i = self.i["valve_0"]
        return self.p.values[i:i + 8]

    def air(self):
        return self.p.values[self.i["air_bearing"]]

    def state(self):
        return State(int(self.p.values[self.i["state"]]))


def test_armed_then_running_on_the_first_pose(cfg):
    r = Rig(cfg)
    r.tick(pose=False)
    assert r.m.state == State.ARMED and r.state() == State.ARMED
    assert np.all(r.valves() == 0.0) and r.air() == 1.0      # floating, valves closed
    r.tick()
    assert r.m.state == State.RUNNING and r.state() == State.RUNNING
    for _ in range(5):
        r.tick()
    assert np.any(r.valves() > 0.0)                          # 30 mm off: the PD pushes


def test_no_pose_after_arming(cfg):
    r = Rig(cfg, **{"pose.start_timeout_s": 0.1})
    for _ in range(50):
        r.tick(pose=False)
    assert r.m.state == State.ARMED
    r.tick(pose=False)
    assert r.m.state == State.SAFE and r.m.faults == Fault.NO_POSE
    assert r.p.values[r.i["faults"]] == float(Fault.NO_POSE)


def test_pose_timeout_closes_the_valves_in_the_same_tick(cfg):
    r = Rig(cfg)
    for _ in range(100):
        r.tick()
    assert np.any(r.valves() > 0.0)
    last_pose_t = (r.k - 1) * DT
    # poses stop: the estimate is extrapolated until the 0.1 s timeout
    while r.m.state == State.RUNNING:
        t = r.tick(pose=False)
    assert r.m.faults == Fault.POSE_TIMEOUT
    assert t - last_pose_t == pytest.approx(0.1 + DT)          # the first tick past it
    assert np.all(r.valves() == 0.0)                            # that very tick
    assert r.air() == 0.0                                       # safety.air_bearing_in_safe


def test_a_lost_estimate_ends_the_run_in_the_same_tick(cfg):
    """The Kalman filter's position variance grows in a dropout (q h^3 / 3 and the
    covariance's own terms); past estimator.max_position_sd_m the run ends with
    ESTIMATOR alone, before a (longer) pose timeout, the valves closed that tick."""
    r = Rig(cfg, **{"pose.timeout_s": 10.0, "estimator.max_position_sd_m": 0.001})
    for _ in range(100):
        r.tick()
    assert np.any(r.valves() > 0.0)
    est = r.p.estimator
    _, _, p00, p01, p11 = est.state("x")
    q = cfg.estimator.position_process_noise
    t_last = (r.k - 1) * DT
    while r.m.state == State.RUNNING:
        t = r.tick(pose=False)
    assert r.m.faults == Fault.ESTIMATOR and Fault.names(r.m.faults) == ["estimator"]
    assert int(Fault.ESTIMATOR) == 1024 == r.p.values[r.i["faults"]]   # docs/interfaces.md
    assert np.all(r.valves() == 0.0)
    h = t - t_last
    var = p00 + 2 * h * p01 + h * h * p11 + q * h ** 3 / 3
    assert var > 1e-6 and r.p.values[r.i["est_lost"]] == 1.0
    h -= DT                                   # the tick before: still within the bound
    assert p00 + 2 * h * p01 + h * h * p11 + q * h ** 3 / 3 <= 1e-6
    assert 0.1 < t - t_last < 10.0


def test_air_bearing_may_stay_on_in_safe(cfg):
    r = Rig(cfg, **{"safety.air_bearing_in_safe": True})
    r.tick()
    r.m.request(Fault.ABORT)
    r.tick()
    assert r.m.state == State.SAFE and r.air() == 1.0 and np.all(r.valves() == 0.0)


def test_geofence(cfg):
    # (at 5 m/s, past any platform: the differentiator follows, the Kalman filter's
    # gate would refuse it as a glitch, tests/flightsw/tick/test_kalman.py)
    r = Rig(cfg, **{"estimator.kind": "difference"})
    x = 1.752
    for _ in range(20):
        r.tick()
    # drift towards the bottom edge (x = 3.7 m); the fence is 0.2 m inside it
    while r.m.state == State.RUNNING:
        x += 0.01
        r.tick(x=x)
    assert r.m.faults == Fault.GEOFENCE
    assert x > 3.5 and x - 0.01 <= 3.5 + 1e-9
    assert np.all(r.valves() == 0.0)


def test_consecutive_slips(cfg):
    r = Rig(cfg, **{"safety.max_consecutive_slips": 3})
    r.tick()
    r.m.consecutive_slips = 2.0
    r.tick()
    assert r.m.state == State.RUNNING
    r.m.consecutive_slips = 3.0
    r.tick()
    assert r.m.faults == Fault.SLIPS and np.all(r.valves() == 0.0)


@pytest.mark.parametrize("fault", [Fault.SIGNAL, Fault.ABORT, Fault.EXCEPTION])
def test_requests_from_outside_the_tick(cfg, fault):
    r = Rig(cfg)
    for _ in range(10):
        r.tick()
    r.m.request(fault)
    r.tick()
    assert r.m.state == State.SAFE and r.m.faults == fault
    assert Fault.names(r.m.faults) == [fault.name.lower()]


def test_normal_end_has_no_fault_and_nothing_leaves_safe(cfg):
    r = Rig(cfg, duration=0.5)
    while r.m.state != State.SAFE:
        r.tick()
    assert r.m.ended and r.m.faults == 0
    assert r.m.t_safe - r.m.t_running == pytest.approx(0.5)
    for _ in range(50):                  # poses keep coming: still SAFE, still closed
        r.tick()
        assert r.m.state == State.SAFE and np.all(r.valves() == 0.0)
    r.m.rearm()
    assert r.m.state == State.ARMED and r.m.faults == 0
    r.tick()
    assert r.m.state == State.RUNNING


def test_tracking_error_statistics(cfg):
    """The monitor's steady-state figures are those of the record's track_err."""
    r = Rig(cfg, duration=40.0)
    errs = []
    while r.m.state != State.SAFE:
        r.tick(x=1.752, y=0.406 - 0.01)    # held 10 mm outside the circle
        if r.m.state == State.RUNNING and r.m.t_running is not None:
            errs.append((r.k * DT, r.p.values[r.i["track_err"]]))
    assert r.m.err_steady_max == pytest.approx(0.01, abs=1e-9)
    assert r.m.err_steady_n > 0


@pytest.mark.parametrize("field,value", [
    ("cmd_fx", float("nan")), ("cmd_fy", float("inf")), ("cmd_tau", -float("inf")),
    ("est_x", float("nan")), ("est_y", -float("inf")),
])
def test_a_non_finite_command_or_estimate_sets_only_the_non_finite_fault(cfg, field, value):
    """A value no check caught (a diverged gain): SAFE that very tick, the fault word
    exactly NON_FINITE (512), no other bit, the valves closed."""
    r = Rig(cfg)
    for _ in range(20):
        r.tick()
    assert r.m.state == State.RUNNING and np.any(r.valves() > 0.0)
    i = r.i[field]
    real = r.p._s_monitor

    def poisoned(t):              # that one value, just before the monitor reads it
        r.p.values[i] = value
        real(t)

    r.p._s_monitor = poisoned
    r.tick()
    assert r.m.state == State.SAFE and r.state() == State.SAFE
    assert r.m.faults == 512 and Fault(r.m.faults) is Fault.NON_FINITE
    assert r.p.values[r.i["faults"]] == 512.0
    assert Fault.names(r.m.faults) == ["non_finite"]
    assert np.all(r.valves() == 0.0) and r.air() == 0.0
    r.p._s_monitor = real
    for _ in range(5):                    # latched: nothing added, nothing cleared
        r.tick()
    assert r.m.faults == 512 and r.p.values[r.i["faults"]] == 512.0


def test_a_nan_torque_from_its_stage_ends_the_run_in_the_same_tick(cfg):
    """End to end: the attitude stage writes NaN; allocation fires nothing on it, and
    the monitor ends the run with NON_FINITE alone before the valves stage."""
    r = Rig(cfg)
    for _ in range(20):
        r.tick()
    real = r.p._s_attitude
    i = r.i["cmd_tau"]

    def diverged(t):
        real(t)
        r.p.values[i] = float("nan")

    r.p._s_attitude = diverged
    r.tick()
    assert r.m.state == State.SAFE and r.m.faults == 512
    assert r.p.values[r.i["faults"]] == 512.0
    assert np.all(r.valves() == 0.0)
    i0 = r.i["thrust_0"]
    assert r.p.values[i0:i0 + 8].tolist() == [0.0] * 8


def test_the_hold_ends_normally_once_arrived_for_its_settle_time(cfg):
    """The hold's end: within the tolerances for hold_settle_s ends the run with no
    fault and ``settled``; leaving the tolerance restarts the count."""
    r = Rig(cfg, 60.0, **{"guidance.kind": "hold", "guidance.hold_position_m": [1.752, 0.376],
                          "guidance.hold_attitude_deg": 90.0, "guidance.hold_settle_s": 0.2})
    x_est = r.i["est_x"]
    for _ in range(20):
        r.tick()                                      # at the target: arrived, counting
    assert r.m.state == State.RUNNING and r.m.t_arrived is not None and r.m.t_arrived <= DT
    x = 1.752
    while r.p.values[x_est] < 1.752 + 0.0101:         # out, 0.5 mm a tick (0.25 m/s)
        x += 0.0005
        r.tick(x=x)
    assert r.m.t_arrived is None and r.m.state == State.RUNNING
    t_out = r.k * DT
    while r.m.state == State.RUNNING and x > 1.752:   # back
        x -= 0.0005
        t = r.tick(x=x)
    while r.m.state == State.RUNNING and r.k < 1000:
        t = r.tick(x=x)
    assert r.m.state == State.SAFE and r.m.ended and r.m.settled and r.m.faults == 0
    assert r.m.t_arrived > t_out and t - r.m.t_arrived == pytest.approx(0.2, abs=DT / 2)
    assert np.all(r.valves() == 0.0)


def test_a_hold_not_arrived_ends_on_its_duration_unsettled(cfg):
    r = Rig(cfg, 0.2, **{"guidance.kind": "hold", "guidance.hold_position_m": [1.752, 0.376],
                         "guidance.hold_attitude_deg": 90.0})
    for _ in range(200):
        r.tick(x=1.9)
    assert r.m.state == State.SAFE and r.m.ended and not r.m.settled and r.m.faults == 0


def test_the_monitor_s_int_states_are_the_enum_s():
    from flightsw.tick import safety

    assert safety._ARMED_I == int(State.ARMED) and safety._SAFE_I == int(State.SAFE)
