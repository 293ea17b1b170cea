"""The per-axis Kalman filter (flightsw.tick.kalman), alone: against numpy's matrix
equations of the same model tick for tick, its covariance against the discrete
Riccati equation's solution (scipy), latency compensated exactly for constant
velocity, the attitude's innovation on the circle, a gated pose changing nothing,
and no allocation per step (the zero-slack probe)."""

from __future__ import annotations

import array
import math
import random

import numpy as np
import pytest

from flightsw.host.allocprobe import AllocProbe
from flightsw.host.rt import gc_paused
from flightsw.tick.kalman import AxisKalman, riccati_steady_state

Q, R = 0.04, (2e-4) ** 2          # 0.2 m/s^2 over 1 s; 0.2 mm of mocap noise
DT = 0.002


class Twin:
    """The same model in numpy's matrix form: x (2,), P (2, 2)."""

    def __init__(self, q, r, p0_vel=1.0):
        self.q, self.r, self.p0_vel = q, r, p0_vel
        self.x = self.P = self.t = None

    def update(self, t, z):
        if self.x is None:
            self.x = np.array([z, 0.0])
            self.P = np.diag([self.r, self.p0_vel])
            self.t = t
            return
        dt = t - self.t
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Qd = self.q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        H = np.array([[1.0, 0.0]])
        x = F @ self.x
        P = F @ self.P @ F.T + Qd
        S = (H @ P @ H.T)[0, 0] + self.r
        K = (P @ H.T / S)[:, 0]
        self.x = x + K * (z - x[0])
        self.P = (np.eye(2) - np.outer(K, H[0])) @ P
        self.t = t


def test_tick_for_tick_against_the_matrix_equations():
    rng = random.Random(7)
    kf, twin = AxisKalman(Q, R), Twin(Q, R)
    t, truth = 0.0, 1.0
    for k in range(5000):
        t += DT * rng.uniform(0.5, 3.0)          # irregular steps, as real poses come
        truth += 0.1 * DT
        z = truth + rng.gauss(0.0, 2e-4)
        assert kf.update(t, z)
        twin.update(t, z)
        s = kf.s
        assert abs(s[0] - twin.x[0]) <= 1e-12 and abs(s[1] - twin.x[1]) <= 1e-12, k
        assert abs(s[2] - twin.P[0, 0]) <= 1e-12 * twin.P[0, 0] + 1e-300
        assert abs(s[3] - twin.P[0, 1]) <= 1e-12 * abs(twin.P[0, 1]) + 1e-300
        assert abs(s[4] - twin.P[1, 1]) <= 1e-12 * twin.P[1, 1] + 1e-300


def test_the_covariance_converges_to_the_riccati_solution():
    linalg = pytest.importorskip("scipy.linalg")
    F = np.array([[1.0, DT], [0.0, 1.0]])
    Qd = Q * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
    H = np.array([[1.0, 0.0]])
    prior = linalg.solve_discrete_are(F.T, H.T, Qd, np.array([[R]]))   # P before an update
    K = prior @ H.T / (prior[0, 0] + R)
    post = (np.eye(2) - K @ H) @ prior
    kf = AxisKalman(Q, R)
    for k in range(20000):
        kf.update(k * DT, 0.0)
    got = np.array([[kf.s[2], kf.s[3]], [kf.s[3], kf.s[4]]])
    assert np.allclose(got, post, rtol=1e-9, atol=0), (got, post)
    assert np.allclose(riccati_steady_state(Q, R, DT), (post[0, 0], post[0, 1], post[1, 1]),
                       rtol=1e-9, atol=0)


@pytest.mark.parametrize("latency_s", [0.0, 0.005, 0.02])
def test_latency_is_compensated_for_constant_velocity(latency_s):
    """Poses captured at t - latency, applied at the tick t: the estimate at t is the
    truth at t (constant velocity, no noise), whatever the latency."""
    kf = AxisKalman(Q, R, p0_vel=1.0)
    v, out = 0.3, array.array("d", bytes(24))
    for k in range(3000):
        t = k * DT
        tc = t - latency_s
        kf.update(tc, 1.0 + v * tc)
        kf.estimate(t, out, 0)
    assert out[0] == pytest.approx(1.0 + v * t, abs=1e-9)
    assert out[1] == pytest.approx(v, abs=1e-7)
    # without the prediction to the tick, the latency would cost v * latency
    assert abs(kf.s[0] - (1.0 + v * t)) == pytest.approx(v * latency_s, abs=1e-9)


def test_the_attitude_innovation_is_on_the_circle():
    """Turning at 1 rad/s through +-pi, the poses wrapped into (-pi, pi] as a mocap
    sends them: every innovation is small, the state continuous (unwrapped)."""
    kf = AxisKalman(Q, R, wrap=True)
    th0 = math.pi - 0.5
    for k in range(2000):
        t = k * DT
        th = th0 + 1.0 * t
        assert kf.update(t, math.remainder(th, 2 * math.pi))
        if k > 200:
            assert abs(kf.nu) < 1e-3, (k, kf.nu)
    assert kf.s[0] == pytest.approx(th0 + 1.0 * t, abs=1e-6)   # past pi, not wrapped
    assert kf.s[1] == pytest.approx(1.0, abs=1e-4)


def test_a_gated_pose_changes_nothing_and_the_next_is_taken():
    kf = AxisKalman(Q, R, gate_sigma=5.0)
    for k in range(1000):
        assert kf.update(k * DT, 1.0)
    before = bytes(kf.s)
    assert not kf.update(1000 * DT, 1.5)          # 0.5 m off: thousands of sigmas
    assert bytes(kf.s) == before and kf.nu == pytest.approx(0.5)
    assert kf.nu * kf.nu > 25.0 * kf.S
    assert kf.update(1001 * DT, 1.0 + 1e-4)       # half a sigma of noise: taken
    # not after the last measurement: refused
    assert not kf.update(1001 * DT, 1.0)
    assert not kf.update(1000 * DT, 1.0)


def test_bad_parameters_name_what_was_expected():
    for kw in ({"q": 0.0, "r": R}, {"q": Q, "r": -1.0}, {"q": Q, "r": R, "gate_sigma": -1.0}):
        with pytest.raises(ValueError, match="expected q > 0"):
            AxisKalman(**kw)


def test_a_step_allocates_nothing():
    kf = AxisKalman(Q, R, gate_sigma=5.0, wrap=True)
    out = array.array("d", bytes(24))
    ts = [k * DT for k in range(4000)]
    zs = [math.remainder(0.3 * t + 2e-4 * math.sin(977.0 * t), 2 * math.pi) for t in ts]
    pairs = [(ts[k], zs[k] if k % 97 else zs[k] + 1.0) for k in range(len(ts))]  # gated too
    for t, z in pairs[:1000]:
        kf.update(t, z)

    def step(a):
        kf.update(a[0], a[1])
        kf.estimate(a[0] + 0.001, out, 0)

    probe = AllocProbe()
    with gc_paused():
        base = probe.baseline(pairs[1000:])
        seen = probe.run(step, pairs[1000:])
    assert AllocProbe.within(seen, base), (sorted(seen)[-3:], sorted(base))
    assert kf.initialised and out[2] > 0.0


# -- the estimator stage built on it (not yet selectable by configuration) -------------

def _stage(**kw):
    from flightsw.config import default_config
    from flightsw.tick.kalman import KalmanEstimator
    from flightsw.tick.record import GROUPS

    cfg = default_config()
    pose = array.array("d", bytes(8 * len(GROUPS["pose"])))
    est = array.array("d", bytes(8 * len(GROUPS["est"])))
    return KalmanEstimator(cfg.estimator, pose, est, cfg.pose_limits, **kw), pose, est


def _put(pose, seq, t, x, y, th, fresh=1.0):
    pose[0], pose[1], pose[2], pose[3], pose[4], pose[5], pose[6] = fresh, seq, t, x, y, th, 1.0


def test_the_stage_tracks_constant_velocity_and_gates_an_outlier():
    from flightsw.tick.estimator import (EST_OMEGA, EST_POSE_ACCEPTED, EST_POSE_INVALID,
                                         EST_THETA, EST_VX, EST_X)

    st, pose, est = _stage(q_m=5e-5, r_m=4e-8, q_rad=5e-5, r_rad=2.5e-7, gate_sigma=6.0,
                           latency_s=0.01)
    for k in range(3000):
        t = k * DT
        c = t - 0.01                    # stamped now, captured 10 ms before
        _put(pose, k + 1, 100.0 + t, 1.0 + 0.1 * c, 1.0, math.remainder(3.0 + 0.5 * c, 2 * math.pi))
        st.update(t)
    # the pose stamped at 100 + t was captured 10 ms before: the estimate is the truth now
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * t, abs=1e-9)
    assert est[EST_VX] == pytest.approx(0.1, abs=1e-7)
    assert est[EST_THETA] == pytest.approx(3.0 + 0.5 * t, abs=1e-7)     # unwrapped
    assert est[EST_OMEGA] == pytest.approx(0.5, abs=1e-6)
    accepted = est[EST_POSE_ACCEPTED]
    k += 1
    c = k * DT - 0.01
    _put(pose, k + 1, 100.0 + k * DT, 1.5 + 0.1 * c, 1.0, math.remainder(3.0 + 0.5 * c, 2 * math.pi))
    st.update(k * DT)
    assert est[EST_POSE_INVALID] == 1 and est[EST_POSE_ACCEPTED] == accepted
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * k * DT, abs=1e-9)    # predicted on


def test_kalman_off_nominal_sac_with_mocap_noise(monkeypatch):
    """A first measurement of issue 12's claim, in process (the stage swapped in for
    the differentiator): off-nominal SAC, 180 s, 0.2 mm / 0.5 mrad of pose noise: the
    differentiator's steady-state maximum is 10.0 mm against 6.75 mm without noise;
    the filter's within 5 % of the noise-free figure."""
    import functools

    import flightsw.tick.pipeline as pipeline
    from flightsw.config import default_config
    from flightsw.tick.kalman import KalmanEstimator
    from hil.lockstep.runner import run_scenario
    from hil.model.scenario import PoseNoise, builtin_scenarios

    off = builtin_scenarios()["off-nominal"]
    cfg = default_config()
    clean = run_scenario(cfg, off, "sac").metrics.steady.max_mm
    noise = PoseNoise(position_m=(2e-4, 2e-4), attitude_rad=5e-4, seed=1)
    monkeypatch.setattr(pipeline, "Estimator", functools.partial(
        KalmanEstimator, q_m=5e-5, r_m=(2e-4) ** 2, q_rad=5e-5, r_rad=(5e-4) ** 2))
    filtered = run_scenario(cfg, off, "sac", pose_noise=noise).metrics.steady.max_mm
    assert abs(filtered - clean) <= 0.05 * clean, (filtered, clean)
