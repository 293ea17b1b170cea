"""RUN-1, RUN-2, RUN-4: the in-process lockstep runner. (RUN-3, no GC during a run, is in
tests/flightsw/tick/test_hot_path.py, with the tick's own GC tests.)"""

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
    """RUN-1: the same inputs give identical arrays; another noise seed does not."""
    again = run_scenario(cfg, builtin_scenarios()["perturbation"], "sac", duration_s=8.0,
                         pose_noise=PoseNoise(position_m=(1e-4, 1e-4), attitude_rad=1e-3, seed=3))
    assert np.array_equal(short.record, again.record)
    assert np.array_equal(short.true, again.true)
    other = run_scenario(cfg, builtin_scenarios()["perturbation"], "sac", duration_s=8.0,
                         pose_noise=PoseNoise(position_m=(1e-4, 1e-4), attitude_rad=1e-3, seed=4))
    assert not np.array_equal(short.record, other.record)


def test_flight_code_gets_only_the_pose(cfg, short):
    """RUN-2: the pose fields are the true x, y, theta (+ noise, theta wrapped); the
    rates the flight code uses are its own estimates."""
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


# RUN-4: the in-process host flies what the valves stage commands, with the safety
# monitor in place (as flightsw run and hil serve do). Shown on the Python models (the
# valve model's commands are recorded); the compiled world gives the same runs to the
# bit, these included (tests/hil/test_compiled.py).

def _recorded_commands(monkeypatch):
    """What the plant's valve model is commanded, tick by tick: (t, n duties)."""
    import hil.lockstep.runner as runner

    got = []

    class Recording(runner.IdealValves):
        def command(self, t, duties):
            got.append([t, *duties[:self.n]])
            super().command(t, duties)

    monkeypatch.setattr(runner, "IdealValves", Recording)
    return got


def _cols(r, first, n):
    i = r.names.index(first)
    return r.record[:, i:i + n]


def test_the_plant_gets_exactly_the_valves_stage_command(cfg, monkeypatch):
    got = _recorded_commands(monkeypatch)
    r = run_scenario(cfg, builtin_scenarios()["perturbation"], "sac", duration_s=6.0,
                     engine="python")
    n = len(cfg.thrusters.nozzle)
    cmd = np.array(got)
    assert cmd.shape == (len(r.t), n + 1)                 # one command a tick
    np.testing.assert_array_equal(cmd[:, 0], r.t)
    valves = _cols(r, "valve_0", n)
    np.testing.assert_array_equal(cmd[:, 1:], valves)     # the record's valve_<i>, exactly
    assert np.all(r.column("air_bearing") == 1.0)
    assert r.info["state"] == "running" and r.info["faults"] == [] and r.info["t_safe"] is None
    # ideal valves: the valves stage runs at the loop rate without a minimum on-time,
    # so it passes allocation's duties on (to the last bits of a float)
    duties = _cols(r, "duty_0", n)
    assert valves.max() > 50.0
    np.testing.assert_allclose(valves, duties, rtol=0.0, atol=1e-12)
    first = r.names.index("valve_0")
    max_thrust = np.array([nz.max_thrust_n for nz in cfg.thrusters.nozzle])
    assert r.info["impulse_ns"] == pytest.approx(
        float((r.record[:, first:first + n] @ max_thrust).sum() * r.dt / 100.0))


def _closed_from(r, got, k_safe, n):
    """From tick ``k_safe`` on: SAFE in the record, every valve commanded shut (the
    plant's model and the record agree), though allocation still asks for thrust; the
    air bearing off (safety.air_bearing_in_safe is false): the platform has landed."""
    cmd = np.array(got)[:, 1:]
    assert np.all(r.column("state")[:k_safe] != 3.0) and np.all(r.column("state")[k_safe:] == 3.0)
    assert np.all(cmd[k_safe:] == 0.0) and np.all(_cols(r, "valve_0", n)[k_safe:] == 0.0)
    assert np.any(cmd[:k_safe] > 0.0)
    assert np.all(r.column("air_bearing")[k_safe:] == 0.0)
    assert np.all(r.true[k_safe + 1:, 3:] == 0.0)


def test_a_geofence_breach_closes_the_valves_in_process(cfg, monkeypatch):
    """Flying out towards the x = 0 edge of the table: SAFE when the estimate is
    within safety.geofence_margin_m (0.2 m) of it, every valve shut in that tick."""
    from hil.model.scenario import Scenario

    got = _recorded_commands(monkeypatch)
    edge = Scenario(name="edge", initial_position_m=(0.35, 1.206), initial_attitude_deg=90.0,
                    initial_velocity_mps=(-0.3, 0.0))
    r = run_scenario(cfg, edge, "pd", duration_s=3.0, engine="python")
    assert r.info["state"] == "safe" and r.info["faults"] == ["geofence"]
    k = int(round(r.info["t_safe"] / r.dt))
    x = r.column("est_x")
    assert x[k - 1] >= cfg.safety.geofence_margin_m > x[k]
    n = len(cfg.thrusters.nozzle)
    assert np.any(_cols(r, "duty_0", n)[k:] > 0.0)         # allocation still asks
    _closed_from(r, got, k, n)


def test_a_nan_pose_storm_closes_the_valves_in_process(cfg, monkeypatch):
    """From 2 s on every pose is NaN: each is refused (pose_invalid), and pose.timeout_s
    (0.1 s) after the last accepted one the run is SAFE, every valve shut."""
    import hil.lockstep.runner as runner

    got = _recorded_commands(monkeypatch)
    real = runner._noise

    def storm(noise, n):
        nx, ny, nth = real(noise, n)
        nx = list(nx)
        nx[1000:] = [math.nan] * (n - 1000)
        return nx, ny, nth

    monkeypatch.setattr(runner, "_noise", storm)
    r = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=4.0,
                     engine="python")
    assert r.info["state"] == "safe" and r.info["faults"] == ["pose_timeout"]
    assert r.info["t_safe"] == pytest.approx(1.998 + cfg.pose.timeout_s + r.dt, abs=1e-9)
    assert r.last("pose_invalid") > 0 and r.column("pose_accepted")[999] == r.last("pose_accepted")
    k = int(round(r.info["t_safe"] / r.dt))
    _closed_from(r, got, k, len(cfg.thrusters.nozzle))


@pytest.mark.parametrize("latency_s, ticks", [(0.0, 0), (0.002, 1), (0.01, 5)])
def test_a_latency_delivers_the_plants_pose_of_that_long_ago(cfg, latency_s, ticks):
    """The pose of tick k is the plant's at tick k - latency/dt (before the run: its
    start), stamped at tick k."""
    r = run_scenario(cfg, builtin_scenarios()["off-nominal"], "sac", duration_s=2.0,
                     latency_s=latency_s)
    px, pt = r.column("pose_x"), r.column("pose_time")
    assert np.array_equal(pt, r.t)
    assert np.array_equal(px[ticks:], r.true[:len(r.t) - ticks, 0])
    assert np.all(px[:ticks] == r.true[0, 0])


def test_pose_offsets_and_impulses_land_where_asked(cfg):
    """An offset goes into the one pose delivered at its tick; an impulse into the
    plant's velocity after its tick, each axis its own, two on one tick adding up."""
    clean = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=1.0)
    r = run_scenario(cfg, builtin_scenarios()["nominal"], "pd", duration_s=1.0,
                     pose_offsets=((0.5, 0.01, -0.02, 0.03),),
                     impulses=((0.7, 0.1, 0.0, 0.0), (0.7, 0.0, -0.05, 0.2)))
    k = int(round(0.5 / r.dt))
    d = r.column("pose_x") - clean.column("pose_x")
    assert d[k] == pytest.approx(0.01, abs=1e-12) and np.all(d[:k] == 0.0)
    assert (r.column("pose_y") - clean.column("pose_y"))[k] == pytest.approx(-0.02, abs=1e-12)
    dth = math.remainder(r.column("pose_theta")[k] - clean.column("pose_theta")[k], 2 * math.pi)
    assert dth == pytest.approx(0.03, abs=1e-12)
    j = int(round(0.7 / r.dt))
    jump = r.true[j + 1, 3:6] - r.true[j, 3:6]      # vx, vy, omega across the kick
    assert jump == pytest.approx([0.1, -0.05, 0.2], abs=2e-3)
