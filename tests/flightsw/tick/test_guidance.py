"""GUI-1..3: the circular inspection trajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import buf
from flightsw.config import with_overrides
from flightsw.tick.guidance import CircleGuidance

X, Y, TH, VX, VY, W = range(6)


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
