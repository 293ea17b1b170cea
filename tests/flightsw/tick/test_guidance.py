"""GUI-1..3: the circular inspection trajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import buf
from flightsw.config import with_overrides
from flightsw.tick.guidance import CircleGuidance

X, Y, TH, VX, VY, W, ERR = range(7)


def sample(g, out, times):
    rows = []
    for t in times:
        g.update(t)
        rows.append(list(out))
    return np.array(rows)


def test_set_point_stays_on_the_circle_at_the_right_speed(cfg):
    out = buf(7)
    g = CircleGuidance(cfg.guidance, out)
    g.start(0.0, 1.752, 0.756)   # Table 4.1 initial position
    d = sample(g, out, np.linspace(0, 180, 1801))
    cx, cy = 1.752, 1.206
    np.testing.assert_allclose(np.hypot(d[:, X] - cx, d[:, Y] - cy), 0.8, atol=1e-12)
    speed = np.hypot(d[:, VX], d[:, VY])
    np.testing.assert_allclose(speed, 0.8 * 2 * math.pi / 180, rtol=1e-12)
    # the velocity is the derivative of the position
    num = np.gradient(d[:, X], 0.1)
    np.testing.assert_allclose(num[1:-1], d[1:-1, VX], atol=1e-6)


def test_starts_at_the_initial_bearing_and_turns_counter_clockwise(cfg):
    out = buf(7)
    g = CircleGuidance(cfg.guidance, out)
    g.start(10.0, 1.752, 0.756)     # chaser at -y of the target (0.45 m away)
    g.update(10.0)
    assert (out[X], out[Y]) == pytest.approx((1.752, 1.206 - 0.8), abs=1e-12)
    g.update(10.0 + 45.0)            # a quarter of the 180 s period later
    # directly below (+x of) the target in the table frame
    assert (out[X], out[Y]) == pytest.approx((1.752 + 0.8, 1.206), abs=1e-12)
    assert out[W] == pytest.approx(2 * math.pi / 180)


def test_clockwise_and_fixed_start(cfg):
    gcfg = with_overrides(cfg, **{"guidance.direction": "cw", "guidance.start": "fixed",
                                  "guidance.start_phase_deg": 90.0}).guidance
    out = buf(7)
    g = CircleGuidance(gcfg, out)
    g.start(0.0, 0.0, 0.0)           # position ignored with a fixed start
    g.update(0.0)
    assert (out[X], out[Y]) == pytest.approx((1.752, 1.206 + 0.8), abs=1e-12)
    g.update(45.0)
    assert (out[X], out[Y]) == pytest.approx((1.752 + 0.8, 1.206), abs=1e-12)
    assert out[W] == pytest.approx(-2 * math.pi / 180)


def test_desired_attitude_points_the_camera_at_the_target(cfg):
    out = buf(7)
    g = CircleGuidance(cfg.guidance, out)
    g.start(0.0, 1.752, 0.756)
    g.update(0.0)
    assert math.remainder(out[TH], 2 * math.pi) == pytest.approx(math.pi / 2)  # Table 4.1: 90 deg
    for t in np.linspace(0, 180, 37):
        g.update(t)
        look = np.array([math.cos(out[TH]), math.sin(out[TH])])
        to_target = np.array([1.752 - out[X], 1.206 - out[Y]]) / 0.8
        np.testing.assert_allclose(look, to_target, atol=1e-12)


# -- the hold (GUI-4..6) ------------------------------------------------------------------

def _hold(cfg, **over):
    from flightsw.tick.guidance import HoldGuidance

    c = with_overrides(cfg, **{"guidance.kind": "hold", **over})
    out, est = buf(7), buf(6)
    return HoldGuidance(c.guidance, out, est), out, est


def test_hold_moves_on_the_straight_line_within_its_limits_and_stays(cfg):
    """GUI-4: from (2.5, 1.2, 40 deg) to (1.75, 0.8, 10 deg): the set-point leaves the
    start at rest, stays on the segment, never exceeds 5 cm/s or 5 deg/s (the profile's
    peak is the limit of the longer of the two moves), arrives at T and stays, at rest."""
    g, out, est = _hold(cfg, **{"guidance.hold_position_m": [1.75, 0.8],
                                "guidance.hold_attitude_deg": 10.0})
    est[TH] = math.radians(40.0)
    g.start(2.0, 2.5, 1.2)
    dist = math.hypot(0.75, 0.4)
    T = max(math.pi / 2 * dist / 0.05, math.pi / 2 * math.radians(30) / math.radians(5))
    assert g.duration == pytest.approx(T, rel=1e-12)
    d = sample(g, out, 2.0 + np.linspace(0.0, T + 5.0, 4001))
    # on the segment: the cross product with its direction is zero
    ux, uy = -0.75 / dist, -0.4 / dist
    assert np.max(np.abs((d[:, X] - 2.5) * uy - (d[:, Y] - 1.2) * ux)) < 1e-12
    speed = np.hypot(d[:, VX], d[:, VY])
    assert speed.max() <= 0.05 + 1e-12 and speed.max() > 0.0499
    assert np.max(np.abs(d[:, W])) <= math.radians(5) + 1e-12
    assert speed[0] == 0.0 and d[0, X] == 2.5 and d[0, Y] == 1.2
    assert d[0, TH] == pytest.approx(math.radians(40.0))
    # the velocity is the derivative of the set-point (central differences)
    h = (T + 5.0) / 4000
    vx_num = (d[2:, X] - d[:-2, X]) / (2 * h)
    assert np.max(np.abs(vx_num - d[1:-1, VX])) < 1e-5
    after = d[-100:]
    assert np.all(after[:, X] == 1.75) and np.all(after[:, Y] == 0.8)
    assert np.all(after[:, VX] == 0.0) and np.all(after[:, W] == 0.0)
    assert after[0, TH] == pytest.approx(math.radians(10.0), abs=1e-12)


@pytest.mark.parametrize("theta0_deg, expected_deg", [
    (40.0, 10.0), (40.0 + 720.0, 730.0), (-200.0, -350.0), (170.0 + 360.0, 370.0),
    # more than half a turn's fraction away: the next turn up, not the one below
    (-20.0, 10.0), (355.0, 370.0), (-300.0, -350.0)])
def test_hold_target_attitude_is_the_turn_nearest_the_start(cfg, theta0_deg, expected_deg):
    """GUI-5: after turns of the circle the estimate's attitude is many turns up; the
    hold turns at most half a turn back to the target, never the turns."""
    g, out, est = _hold(cfg, **{"guidance.hold_position_m": [1.75, 0.8],
                                "guidance.hold_attitude_deg": 10.0})
    est[TH] = math.radians(theta0_deg)
    g.start(0.0, 1.75, 0.8)
    assert math.degrees(g.th1) == pytest.approx(expected_deg, abs=1e-9)
    assert abs(g.th1 - g.th0) <= math.pi + 1e-12


def test_hold_arrived_exactly_within_both_tolerances(cfg):
    """GUI-6: 1 cm and 1 deg (the defaults), both inclusive."""
    g, out, est = _hold(cfg, **{"guidance.hold_position_m": [1.75, 0.8],
                                "guidance.hold_attitude_deg": 10.0})
    est[TH] = math.radians(12.0)
    g.start(0.0, 1.8, 0.8)
    est[X], est[Y] = 1.75 + 0.0099, 0.8
    est[TH] = math.radians(10.99)
    assert g.arrived()
    est[X] = 1.75 + 0.0101
    assert not g.arrived()
    est[X], est[Y] = 1.75, 0.8 - 0.0101
    assert not g.arrived()
    est[Y] = 0.8
    est[TH] = math.radians(11.01)
    assert not g.arrived()
    est[TH] = math.radians(9.01)
    assert g.arrived()


def test_hold_a_turn_backwards_on_the_spot_keeps_the_rate_limit(cfg):
    """From 40 deg to -50 deg without moving: the turn is negative, its time still
    pi/2 * 90 deg / 5 deg/s, the rate never above 5 deg/s, and it ends there."""
    g, out, est = _hold(cfg, **{"guidance.hold_position_m": [1.75, 0.8],
                                "guidance.hold_attitude_deg": -50.0})
    est[TH] = math.radians(40.0)
    g.start(0.0, 1.75, 0.8)
    assert g.duration == pytest.approx(math.pi / 2 * 90.0 / 5.0, rel=1e-12)
    d = sample(g, out, np.linspace(0.0, g.duration + 1.0, 2001))
    assert np.max(np.abs(d[:, W])) <= math.radians(5.0) + 1e-12
    assert d[:, W].min() < -math.radians(4.99)
    assert d[-1, TH] == pytest.approx(math.radians(-50.0), abs=1e-12)


def test_hold_arrived_after_turns_and_exactly_on_the_tolerance(cfg):
    """After two turns of the circle the estimate is at 730 deg: that is the target's
    attitude (10 deg), arrived. Binary-exact numbers: a tolerance of 1/128 m is within
    (inclusive)."""
    g, out, est = _hold(cfg, **{"guidance.hold_position_m": [1.75, 0.75],
                                "guidance.hold_attitude_deg": 10.0,
                                "guidance.hold_tolerance_m": 0.0078125})
    est[TH] = math.radians(700.0)
    g.start(0.0, 1.8, 0.8)
    est[X], est[Y], est[TH] = 1.75, 0.75 + 0.0078125, math.radians(730.0)
    assert g.arrived()
    est[Y] = 0.75 + 0.0078125 * 1.01
    assert not g.arrived()


def test_hold_tracking_error_is_to_the_set_point_on_the_way(cfg):
    """Mid-move the tracking error is the distance to the moving set-point (0 on it),
    not to the target."""
    g, out, est = _hold(cfg, **{"guidance.hold_position_m": [1.75, 0.8],
                                "guidance.hold_attitude_deg": 10.0})
    est[TH] = math.radians(10.0)
    g.start(0.0, 2.5, 0.8)
    g.update(g.duration / 2)
    est[X], est[Y] = out[X], out[Y]
    g.update(g.duration / 2)
    assert out[ERR] == 0.0 and out[X] == pytest.approx((2.5 + 1.75) / 2, abs=1e-12)
    est[Y] = out[Y] + 0.003
    g.update(g.duration / 2)
    assert out[ERR] == pytest.approx(0.003, abs=1e-12)
