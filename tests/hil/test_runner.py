"""RUN-1..2: the in-process lockstep runner."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.model.metrics import tracking_error, tracking_metrics
from hil.lockstep.runner import run_scenario
from hil.model.scenario import PoseNoise, builtin_scenarios


@pytest.fixture(scope="module")
def short(cfg):
    return run_scenario(cfg, builtin_scenarios()["perturbation"], "sac", duration_s=8.0,
                        pose_noise=PoseNoise(position_m=(1e-4, 1e-4), attitude_rad=1e-3, seed=3))


def test_deterministic(cfg, short):
    again = run_scenario(cfg, builtin_scenarios()["perturbation"], "sac", duration_s=8.0,
                         pose_noise=PoseNoise(position_m=(1e-4, 1e-4), attitude_rad=1e-3, seed=3))
    assert np.array_equal(short.record, again.record)
    assert np.array_equal(short.true, again.true)
    other = run_scenario(cfg, builtin_scenarios()["perturbation"], "sac", duration_s=8.0,
                         pose_noise=PoseNoise(position_m=(1e-4, 1e-4), attitude_rad=1e-3, seed=4))
    assert not np.array_equal(short.record, other.record)


def test_flight_code_gets_only_the_pose(cfg, short):
    """The pose fields are the true x, y, theta (+ noise, theta wrapped); the rates the
    flight code uses are its own estimates."""
    r = short
    n = len(r.t)
    assert r.column("pose_seq")[-1] == n
    np.testing.assert_allclose(r.column("pose_time"), r.t)
    dx = r.column("pose_x") - r.column("true_x")
    assert 0.5e-4 < dx.std() < 1.5e-4
    th = r.column("pose_theta")
    assert np.all(th > -math.pi) and np.all(th <= math.pi)
    dth = np.remainder(th - r.column("true_theta") + math.pi, 2 * math.pi) - math.pi
    assert 0.5e-3 < dth.std() < 1.5e-3
    # estimated velocity tracks the true one but is not a copy of it
    ev, tv = r.column("est_vx")[1000:], r.column("true_vx")[1000:]
    # (0.1 mm of pose noise through a 5 Hz low-pass: a few mm/s of velocity noise)
    assert np.sqrt(np.mean((ev - tv) ** 2)) < 0.006 and not np.array_equal(ev, tv)


def test_metrics_windows():
    t = np.arange(90000) * 0.002
    err = np.where(t < 15, 0.1, 0.0) + np.where(t >= 30, 0.004, 0.0)
    m = tracking_metrics(t, err)
    assert m.transient.max_mm == pytest.approx(100.0) and m.transient.samples == 7500
    assert m.steady.samples == 75000
    assert (m.steady.max_mm, m.steady.rms_mm, m.steady.mean_mm) == pytest.approx((4, 4, 4))
    e = tracking_error(np.array([1.752 + 0.8, 1.752]), np.array([1.206, 1.206 + 0.79]),
                       (1.752, 1.206), 0.8)
    np.testing.assert_allclose(e, [0.0, 0.01], atol=1e-12)


def test_result_columns(short):
    assert short.record.shape == (4000, len(short.names))
    assert short.true.shape == (4000, 6) and short.force.shape == (4000, 3)
    # the plant's force includes the perturbation: P(0) = 0.125 N at 135 deg
    assert short.force[0, 0] != 0.0
    assert short.column("true_x")[0] == pytest.approx(1.752)
    assert short.metrics.transient.max_mm == pytest.approx(350.0, abs=0.1)


def test_unknown_valve_model(cfg):
    with pytest.raises(ValueError, match=r"^run_scenario: valves: expected 'ideal', got 'pwm'$"):
        run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=1.0, valves="pwm")
