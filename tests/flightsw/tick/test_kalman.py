"""KF-1..5: the Kalman estimator stage (flightsw.tick.kalman) on its own: against
numpy's matrix equations of the same model tick for tick, its covariance against the
discrete Riccati equation's solution (scipy), latency compensated exactly for
constant velocity, the attitude's innovation on the circle, the gate (an outlier
refused and counted, a real step followed, a lost estimate flagged), and no
allocation per tick (the zero-slack probe)."""

from __future__ import annotations

import array
import dataclasses
import math
import random

import numpy as np
import pytest

from flightsw.config import default_config
from flightsw.host.allocprobe import AllocProbe
from flightsw.host.rt import gc_paused
from flightsw.tick.estimator import (EST_OMEGA, EST_POSE_ACCEPTED, EST_POSE_INVALID,
                                     EST_THETA, EST_VX, EST_VY, EST_X, EST_Y)
from flightsw.tick.kalman import (EST_LOST, EST_NU_THETA, EST_NU_X, EST_POSE_GATED,
                                  EST_VAR_OMEGA, EST_VAR_THETA, EST_VAR_VX, EST_VAR_X,
                                  EST_VAR_Y, INFLATE, P0_VEL, KalmanEstimator,
                                  make_estimator, riccati_steady_state)
from flightsw.tick.record import GROUPS

QP, RP = 1e-3, (2e-4) ** 2        # m^2/s^3, m^2 (the position's)
QA, RA = 2e-3, (5e-4) ** 2        # rad^2/s^3, rad^2 (the attitude's)
DT = 0.002


def _stage(**kw):
    """The stage on the shipped [estimator] section, ``kw`` its keys changed; its
    "pose" and "est" buffers."""
    cfg = default_config()
    pose = array.array("d", bytes(8 * len(GROUPS["pose"])))
    est = array.array("d", bytes(8 * len(GROUPS["est"])))
    ecfg = dataclasses.replace(cfg.estimator, **kw)
    return KalmanEstimator(ecfg, pose, est, cfg.pose_limits), pose, est


def _model(**kw):
    base = dict(position_process_noise=QP, position_noise_m=math.sqrt(RP),
                attitude_process_noise=QA, attitude_noise_rad=math.sqrt(RA))
    base.update(kw)
    return _stage(**base)


def _put(pose, seq, t, x, y, th, fresh=1.0):
    pose[0], pose[1], pose[2], pose[3], pose[4], pose[5], pose[6] = fresh, seq, t, x, y, th, 1.0


class Twin:
    """One axis of the same model in numpy's matrix form: x (2,), P (2, 2)."""

    def __init__(self, q, r, p0_vel=P0_VEL):
        self.q, self.r, self.p0_vel = q, r, p0_vel
        self.x = self.P = self.t = None

    def update(self, t, z, wrap=False):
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
        nu = z - x[0]
        if wrap:
            nu = math.remainder(nu, 2 * math.pi)
        self.x = x + K * nu
        self.P = (np.eye(2) - np.outer(K, H[0])) @ P
        self.t = t


def _close(a, b, tol=1e-12):
    return abs(a - b) <= tol * max(abs(b), 1e-300)


def test_tick_for_tick_against_the_matrix_equations():
    """KF-1: irregular steps as real poses come, three axes, theta through +-pi."""
    rng = random.Random(7)
    st, pose, est = _model(gate_sigma=0.0)
    twins = {"x": Twin(QP, RP), "y": Twin(QP, RP), "theta": Twin(QA, RA)}
    t = 0.0
    for k in range(5000):
        t += DT * rng.uniform(0.5, 3.0)
        truth = (1.0 + 0.1 * t, 1.2 - 0.05 * t, 3.0 + 0.4 * t)
        z = (truth[0] + rng.gauss(0.0, 2e-4), truth[1] + rng.gauss(0.0, 2e-4),
             math.remainder(truth[2] + rng.gauss(0.0, 5e-4), 2 * math.pi))
        _put(pose, k + 1, t, *z)
        st.update(t)
        assert est[EST_POSE_ACCEPTED] == k + 1
        # the twins get what the stage's filters see: theta unwrapped by the base
        twins["x"].update(t, z[0])
        twins["y"].update(t, z[1])
        twins["theta"].update(t, st._th, wrap=True)
        for axis, tw in twins.items():
            p, v, p00, p01, p11 = st.state(axis)
            assert abs(p - tw.x[0]) <= 1e-12 * max(1.0, abs(tw.x[0])), (k, axis)
            assert abs(v - tw.x[1]) <= 1e-12, (k, axis)
            assert _close(p00, tw.P[0, 0]) and _close(p11, tw.P[1, 1]), (k, axis)
            assert abs(p01 - tw.P[0, 1]) <= 1e-12 * abs(tw.P[0, 1]) + 1e-300, (k, axis)
    # the record: the state predicted to the tick's stamp (here the pose's own)
    assert est[EST_X] == st.state("x")[0] and est[EST_VAR_X] == st.state("x")[2]
    assert est[EST_THETA] > math.pi                     # unwrapped, continuous


def test_the_covariance_converges_to_the_riccati_solution():
    linalg = pytest.importorskip("scipy.linalg")
    F = np.array([[1.0, DT], [0.0, 1.0]])
    Qd = QP * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
    H = np.array([[1.0, 0.0]])
    prior = linalg.solve_discrete_are(F.T, H.T, Qd, np.array([[RP]]))   # P before an update
    K = prior @ H.T / (prior[0, 0] + RP)
    post = (np.eye(2) - K @ H) @ prior
    st, pose, est = _model()
    for k in range(20000):
        _put(pose, k + 1, k * DT, 1.0, 1.0, 0.0)
        st.update(k * DT)
    _, _, p00, p01, p11 = st.state("x")
    got = np.array([[p00, p01], [p01, p11]])
    assert np.allclose(got, post, rtol=1e-9, atol=0), (got, post)
    assert np.allclose(riccati_steady_state(QP, RP, DT), (post[0, 0], post[0, 1], post[1, 1]),
                       rtol=1e-9, atol=0)
    assert est[EST_VAR_X] == pytest.approx(post[0, 0], rel=1e-9)
    assert est[EST_VAR_VX] == pytest.approx(post[1, 1], rel=1e-9)


@pytest.mark.parametrize("latency_s", [0.0, 0.005, 0.01, 0.02])
def test_latency_is_compensated_for_constant_velocity(latency_s):
    """KF-2: poses stamped at the tick t, captured latency_s before: the estimate at t
    is the truth at t (constant velocity, no noise), whatever the latency."""
    st, pose, est = _model(latency_s=latency_s)
    for k in range(3000):
        t = k * DT
        c = t - latency_s
        _put(pose, k + 1, 100.0 + t, 1.0 + 0.1 * c, 1.0 - 0.2 * c,
             math.remainder(3.0 + 0.5 * c, 2 * math.pi))
        st.update(t)
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * t, abs=1e-9)
    assert est[EST_Y] == pytest.approx(1.0 - 0.2 * t, abs=1e-9)
    assert est[EST_VX] == pytest.approx(0.1, abs=1e-7)
    assert est[EST_THETA] == pytest.approx(3.0 + 0.5 * t, abs=1e-7)     # unwrapped
    assert est[EST_OMEGA] == pytest.approx(0.5, abs=1e-6)
    # the filter's own state is at the capture time: latency_s behind the tick
    assert st.state("x")[0] == pytest.approx(1.0 + 0.1 * (t - latency_s), abs=1e-9)
    # between poses the estimate is predicted on by the tick's time
    pose[0] = 0.0
    st.update(t + 0.001)
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * (t + 0.001), abs=1e-9)


def test_the_attitude_innovation_is_on_the_circle():
    """KF-3: turning at 1 rad/s through +-pi, wrapped as a mocap sends it: every
    innovation small, the state continuous (no gate: the platform turns from the
    first pose, faster than the prior at rest allows)."""
    st, pose, est = _model(gate_sigma=0.0)
    th0 = math.pi - 0.5
    for k in range(2000):
        t = k * DT
        _put(pose, k + 1, t, 1.0, 1.0, math.remainder(th0 + 1.0 * t, 2 * math.pi))
        st.update(t)
        if k > 200:
            assert abs(est[EST_NU_THETA]) < 1e-3, (k, est[EST_NU_THETA])
    assert est[EST_THETA] == pytest.approx(th0 + 1.0 * t, abs=1e-6)   # past pi
    assert est[EST_OMEGA] == pytest.approx(1.0, abs=1e-4)
    assert est[EST_POSE_GATED] == 0


def _settle(st, pose, n=1000, x=1.0, v=0.0):
    for k in range(n):
        _put(pose, k + 1, k * DT, x + v * k * DT, 1.0, 0.5)
        st.update(k * DT)
    return n


def test_an_outlier_is_refused_counted_and_moves_no_state():
    """KF-4: 3 cm off (inside the jump bound, 5.4 cm at a 2 ms step: only the gate
    sees it): refused, counted pose_gated (not invalid), the state unmoved, its
    covariance doubled (INFLATE); refused again at once, the covariance grown by the
    factor that lets that innovation pass with room (INFLATE nu^2 / (g^2 a00), a00
    the prediction's variance); the next good pose taken."""
    st, pose, est = _model(gate_sigma=6.0)
    k = _settle(st, pose)
    before = st.state("x")
    y_before = st.state("y")
    _put(pose, k + 1, k * DT, 1.03, 1.0, 0.5)
    st.update(k * DT)
    assert est[EST_POSE_GATED] == 1 and est[EST_POSE_INVALID] == 0
    assert est[EST_POSE_ACCEPTED] == k
    nu = est[EST_NU_X]
    assert nu == pytest.approx(0.03, abs=1e-6)
    after = st.state("x")
    assert after[:2] == before[:2]
    assert INFLATE == 2.0
    assert after[2:] == tuple(2.0 * c for c in before[2:])
    assert st.state("y") == y_before                # the axis that passed: untouched
    # a second in a row (at the same step from the state's time: 2 ms later)
    before = after
    _put(pose, k + 2, (k + 1) * DT, 1.03, 1.0, 0.5)
    st.update((k + 1) * DT)
    assert est[EST_POSE_GATED] == 2
    nu = est[EST_NU_X]
    after = st.state("x")
    _, v, p00, p01, p11 = before
    h = 2 * DT
    a00 = p00 + 2 * h * p01 + h * h * p11 + QP * h ** 3 / 3
    f = INFLATE * nu * nu / (36.0 * a00)
    assert f > 100 and after[:2] == before[:2]
    assert after[2:] == pytest.approx(tuple(f * c for c in before[2:]), rel=1e-12)
    k += 1
    assert est[EST_X] == pytest.approx(1.0, abs=1e-9)
    _put(pose, k + 2, (k + 1) * DT, 1.0 + 1e-4, 1.0, 0.5)   # half a sigma: taken
    st.update((k + 1) * DT)
    assert est[EST_POSE_ACCEPTED] == k - 1 + 1 and est[EST_POSE_GATED] == 2
    assert est[EST_LOST] == 0


def test_a_real_step_is_followed_after_a_few_refusals():
    """KF-4: at rest, then bumped to 10 cm/s: the first poses off the model are
    refused, each widening the gate, then the new motion is taken and followed (the
    shipped defaults)."""
    st, pose, est = _stage()
    k0 = _settle(st, pose)
    for j in range(1, 500):
        k = k0 + j
        _put(pose, k + 1, k * DT, 1.0 + 0.1 * j * DT, 1.0, 0.5)
        st.update(k * DT)
    assert 1 <= est[EST_POSE_GATED] <= 20
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * j * DT, abs=1e-4)
    assert est[EST_VX] == pytest.approx(0.1, abs=1e-3)
    assert est[EST_LOST] == 0


@pytest.mark.parametrize("axis", ["y", "theta"])
def test_an_axis_refused_for_ever_loses_the_estimate(axis):
    """KF-4 on y and theta: their own gates refuse, their own bounds lose it."""
    st, pose, est = _model(gate_sigma=6.0, max_position_sd_m=0.001,
                           max_attitude_sd_rad=0.002)
    k0 = _settle(st, pose)
    for j in range(1, 60):
        k = k0 + j
        off = 0.04 if j % 2 else -0.04
        _put(pose, k + 1, k * DT, 1.0, 1.0 + (off if axis == "y" else 0.0),
             0.5 + (off if axis == "theta" else 0.0))
        st.update(k * DT)
        if est[EST_LOST]:
            break
    assert est[EST_LOST] == 1.0 and est[EST_POSE_GATED] == j
    var = est[EST_VAR_Y] if axis == "y" else est[EST_VAR_THETA]
    assert var > (0.001 if axis == "y" else 0.002) ** 2
    assert est[EST_VAR_X] < 1e-6                       # x: still known
    assert st.state(axis)[2] <= INFLATE * (0.001 if axis == "y" else 0.002) ** 2


def test_a_stream_refused_for_ever_loses_the_estimate():
    """KF-4: a pose refused again and again grows the covariance past its bound:
    est_lost (the monitor's SAFE, tests/flightsw/tick/test_safety.py)."""
    st, pose, est = _model(gate_sigma=6.0, max_position_sd_m=0.001)
    k0 = _settle(st, pose)
    refused = 0
    for j in range(1, 40):
        k = k0 + j
        _put(pose, k + 1, k * DT, 1.0 + (0.04 if j % 2 else -0.04), 1.0, 0.5)
        st.update(k * DT)
        refused = est[EST_POSE_GATED]
        if est[EST_LOST]:
            break
    assert est[EST_LOST] == 1.0 and refused == j
    assert est[EST_VAR_X] > 0.001 ** 2
    # on and on (the monitor has ended the run; the tick goes on): the covariance
    # never grows past twice its bound, the estimate stays finite; the stream's
    # +4 cm half, once taken, is followed, its -4 cm half refused by the speed bound
    for j in range(j + 1, 5000):
        k = k0 + j
        _put(pose, k + 1, k * DT, 1.0 + (0.04 if j % 2 else -0.04), 1.0, 0.5)
        st.update(k * DT)
        assert st.state("x")[2] <= INFLATE * 0.001 ** 2
    assert all(math.isfinite(v) for v in est)
    assert est[EST_POSE_GATED] + est[EST_POSE_INVALID] + est[EST_POSE_ACCEPTED] == k   # every pose


def test_a_dropout_is_bridged_and_its_variance_grows_as_the_model_says():
    from flightsw.tick.kalman import EST_VAR_VY

    st, pose, est = _model(max_position_sd_m=0.001, latency_s=0.004)
    k = _settle(st, pose, v=0.05)
    t_last = (k - 1) * DT
    axes = {a: st.state(a) for a in ("x", "y", "theta")}
    pose[0] = 0.0
    for h in (0.01, 0.1, 0.3):
        st.update(t_last + h)
        hh = h + 0.004                    # from the state's time: the capture's
        # (the poses were taken as captured 4 ms before their stamps: the estimate is
        # 4 ms ahead of them)
        assert est[EST_X] == pytest.approx(1.0 + 0.05 * (t_last + h + 0.004), abs=1e-6)
        for name, q, var, var_v in (("x", QP, EST_VAR_X, EST_VAR_VX),
                                    ("y", QP, EST_VAR_Y, EST_VAR_VY),
                                    ("theta", QA, EST_VAR_THETA, EST_VAR_OMEGA)):
            _, _, p00, p01, p11 = axes[name]
            want = p00 + 2 * hh * p01 + hh * hh * p11 + q * hh ** 3 / 3
            assert est[var] == pytest.approx(want, rel=1e-12), name
            assert est[var_v] == pytest.approx(p11 + q * hh, rel=1e-12), name
        want = est[EST_VAR_X]
        assert est[EST_LOST] == (1.0 if want > 1e-6 else 0.0)
    assert est[EST_LOST] == 1.0                       # 0.3 s: past 1 mm


def test_an_anchor_restarts_the_position_and_holds_the_velocity():
    """The first pose of a new stream (pose_fresh = 2: the relay restarted, a clock
    stepped): the position from it, the velocity held (the platform has not stopped),
    as the differentiator holds it; the first pose of a run starts at rest."""
    st, pose, est = _model()
    assert st.state("x") == (0.0, 0.0, RP, 0.0, P0_VEL)        # reset
    k = _settle(st, pose, v=0.05)
    _, v, _, _, p11 = st.state("x")
    assert v == pytest.approx(0.05, abs=1e-6)
    _put(pose, k + 1, 500.0, 2.0, 1.5, -1.0, fresh=2.0)     # a new stream
    st.update(k * DT)
    assert st.state("x") == (2.0, v, RP, 0.0, p11)
    assert est[EST_X] == 2.0 and est[EST_VX] == v and est[EST_THETA] == pytest.approx(
        0.5 + math.remainder(-1.0 - 0.5, 2 * math.pi))
    assert est[EST_NU_X] == 0.0
    st.reset()
    _put(pose, 1, 0.0, 1.0, 1.0, 0.0)
    st.update(0.0)
    assert st.state("x") == (1.0, 0.0, RP, 0.0, P0_VEL)


def test_the_first_pose_is_applied_at_its_capture_time():
    """With a latency the first pose's state is at stamp - latency_s, and the first
    estimate already predicted to the stamp: its variance r + P0_VEL L^2 + q L^3/3."""
    L = 0.02
    st, pose, est = _model(latency_s=L)
    _put(pose, 1, 50.0, 1.0, 1.0, 0.0)
    st.update(0.0)
    assert st._tm == pytest.approx(50.0 - L, abs=1e-12)
    assert est[EST_VAR_X] == pytest.approx(RP + P0_VEL * L * L + QP * L ** 3 / 3, rel=1e-12)
    assert est[EST_VAR_THETA] == pytest.approx(RA + P0_VEL * L * L + QA * L ** 3 / 3,
                                               rel=1e-12)


def test_the_kind_picks_the_stage_and_bad_kinds_are_named():
    from flightsw.tick.estimator import Estimator

    cfg = default_config()
    pose = array.array("d", bytes(8 * len(GROUPS["pose"])))
    est = array.array("d", bytes(8 * len(GROUPS["est"])))
    assert type(make_estimator(cfg.estimator, pose, est)) is KalmanEstimator
    diff = dataclasses.replace(cfg.estimator, kind="difference")
    assert type(make_estimator(diff, pose, est)) is Estimator
    with pytest.raises(ValueError, match="estimator.kind: expected 'kalman' or "
                                         "'difference', got 'magic'"):
        make_estimator(dataclasses.replace(cfg.estimator, kind="magic"), pose, est)


def test_a_tick_allocates_nothing():
    """KF-5: poses taken, refused by the gate, missing; the zero-slack probe."""
    st, pose, est = _model(gate_sigma=6.0)
    n = 4000
    rows = []
    for k in range(n):
        t = k * DT
        x = 1.0 + 0.03 * t + 2e-4 * math.sin(977.0 * t) + (0.03 if k % 97 == 0 else 0.0)
        rows.append((float(k % 13 != 0), float(k + 1), t, x, 1.0,
                     math.remainder(3.0 + 0.3 * t, 2 * math.pi)))
    update = st.update

    def step(r):
        pose[0], pose[1], pose[2], pose[3], pose[4], pose[5] = r
        update(r[2])

    for r in rows[:1000]:
        step(r)
    probe = AllocProbe()
    with gc_paused():
        base = probe.baseline(rows[1000:])
        seen = probe.run(step, rows[1000:])
    assert AllocProbe.within(seen, base), (sorted(seen)[-3:], sorted(base))
    assert est[EST_POSE_GATED] > 0 and est[EST_POSE_ACCEPTED] > 3000


def test_the_stage_tracks_constant_velocity_with_the_shipped_defaults():
    st, pose, est = _stage(latency_s=0.01)
    for k in range(3000):
        t = k * DT
        c = t - 0.01                    # stamped now, captured 10 ms before
        _put(pose, k + 1, 100.0 + t, 1.0 + 0.1 * c, 1.0, math.remainder(3.0 + 0.5 * c, 2 * math.pi))
        st.update(t)
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * t, abs=1e-9)
    assert est[EST_VY] == pytest.approx(0.0, abs=1e-9)
    assert est[EST_VAR_Y] > 0 and est[EST_VAR_THETA] > 0 and est[EST_VAR_OMEGA] > 0
    # a 0.5 m jump: the base's speed bound refuses it first (invalid, not gated)
    accepted = est[EST_POSE_ACCEPTED]
    gated = est[EST_POSE_GATED]      # (the first poses: moving faster than the prior)
    k += 1
    c = k * DT - 0.01
    _put(pose, k + 1, 100.0 + k * DT, 1.5 + 0.1 * c, 1.0, math.remainder(3.0 + 0.5 * c, 2 * math.pi))
    st.update(k * DT)
    assert est[EST_POSE_INVALID] == 1 and est[EST_POSE_ACCEPTED] == accepted
    assert est[EST_POSE_GATED] == gated
    assert est[EST_X] == pytest.approx(1.0 + 0.1 * k * DT, abs=1e-9)    # predicted on


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("rate_hz, speed", [(500.0, 0.1), (100.0, 0.5), (100.0, 1.0)])
def test_a_bump_is_taken_again_within_two_poses(rate_hz, speed, axis):
    """KF-4, the shipped defaults: bumped from rest to ``speed`` (m/s; rad/s) along
    x, y or theta, with a ``rate_hz`` mocap. The gate opens to each refused
    innovation, so no more than two poses in a row are refused (a 100 Hz mocap
    refusing ten in a row had ended the run on a pose timeout), and the motion is
    followed; the other axes' filters are not disturbed."""
    st, pose, est = _stage()
    h = 1.0 / rate_hz
    rest = (1.0, 1.0, 0.5)
    n = 0
    for k in range(int(2.0 * rate_hz)):                   # 2 s at rest
        n += 1
        _put(pose, n, k * h, *rest)
        st.update(k * h)
    others = [st.state(a) for a in ("x", "y", "theta")]
    k0, run, longest = k, 0, 0
    for j in range(1, int(1.0 * rate_hz)):                # then 1 s at speed
        k = k0 + j
        n += 1
        before = est[EST_POSE_GATED]
        z = list(rest)
        z[axis] = rest[axis] + speed * j * h
        _put(pose, n, k * h, *z)
        st.update(k * h)
        run = run + 1 if est[EST_POSE_GATED] > before else 0
        longest = max(longest, run)
    # (0.1 rad/s is inside theta's gate at 500 Hz: followed without a refusal)
    assert longest <= 2 and (est[EST_POSE_GATED] >= 1 or (axis == 2 and speed <= 0.1))
    pos, vel = ((EST_X, EST_VX), (EST_Y, EST_VY), (EST_THETA, EST_OMEGA))[axis]
    assert est[pos] == pytest.approx(rest[axis] + speed * j * h, abs=2e-4)
    assert est[vel] == pytest.approx(speed, rel=0.01)
    assert est[EST_LOST] == 0
    for a, name in enumerate(("x", "y", "theta")):
        if a != axis:                                      # at rest, as before
            assert st.state(name)[0] == pytest.approx(others[a][0], abs=1e-5)
            assert abs(st.state(name)[1]) < 1e-4


@pytest.mark.parametrize("offset_m", [0.01, 0.04])
def test_a_bad_first_pose_gives_no_velocity_kick(offset_m):
    """The platform at rest, its first pose off by ``offset_m``: the prior at rest
    (P0_VEL) keeps the velocity's kick under half the differentiator's on the same
    poses (0.14 against 0.30 m/s for 1 cm; a prior of 1 (m/s)^2 had made 4.9 m/s), and
    the estimate is back on the truth within 0.2 s."""
    from flightsw.tick.estimator import Estimator

    def peak_of(stage, pose, est, check=False):
        peak = 0.0
        for k in range(500):
            _put(pose, k + 1, k * DT, 1.0 + (offset_m if k == 0 else 0.0), 1.0, 0.5)
            stage.update(k * DT)
            peak = max(peak, abs(est[EST_VX]))
            if check and k * DT >= 0.2:
                assert est[EST_X] == pytest.approx(1.0, abs=1e-4), k
        return peak

    st, pose, est = _stage()
    peak = peak_of(st, pose, est, check=True)
    assert abs(est[EST_VX]) < 1e-3 and est[EST_LOST] == 0
    cfg = default_config()
    dpose = array.array("d", bytes(8 * len(GROUPS["pose"])))
    dest = array.array("d", bytes(8 * len(GROUPS["est"])))
    diff = peak_of(Estimator(cfg.estimator, dpose, dest, cfg.pose_limits), dpose, dest)
    assert peak < 0.5 * diff, (peak, diff)



@pytest.mark.parametrize("axis, offset", [("y", 0.03), ("theta", 0.02)])
def test_a_y_or_theta_outlier_is_refused_by_its_own_gate(axis, offset):
    st, pose, est = _model(gate_sigma=6.0)
    k = _settle(st, pose)
    before = {a: st.state(a) for a in ("x", "y", "theta")}
    _put(pose, k + 1, k * DT, 1.0, 1.0 + (offset if axis == "y" else 0.0),
         0.5 + (offset if axis == "theta" else 0.0))
    st.update(k * DT)
    assert est[EST_POSE_GATED] == 1 and est[EST_POSE_ACCEPTED] == k
    for a in ("x", "y", "theta"):
        got = st.state(a)
        if a == axis:
            assert got[:2] == before[a][:2] and got[2:] == tuple(2.0 * c for c in before[a][2:])
        else:
            assert got == before[a]
