"""EST-1..3: velocity from successive poses, bad poses counted and held off."""

from __future__ import annotations

import math

import pytest

from conftest import buf
from flightsw.config import EstimatorConfig
from flightsw.estimator import Estimator

DT = 0.002
# offsets in the "est" group
VALID, X, Y, TH, VX, VY, W, ACC, REP, MISS, INV = range(11)


class Harness:
    def __init__(self, cutoff_hz=5.0):
        self.pose = buf(7)
        self.est = buf(11)
        self.e = Estimator(EstimatorConfig(velocity_cutoff_hz=cutoff_hz), self.pose, self.est)

    def feed(self, t, seq, tc, x, y, th, fresh=True):
        p = self.pose
        p[0] = 1.0 if fresh else 0.0
        p[1], p[2], p[3], p[4], p[5], p[6] = seq, tc, x, y, th, 1.0
        self.e.update(t)

    def nothing(self, t):
        self.pose[0] = 0.0
        self.e.update(t)


def test_constant_velocity_is_estimated_after_settling():
    h = Harness()
    vx, vy, w = 0.03, -0.02, 0.1
    for k in range(2000):  # 4 s, 20 time constants of a 5 Hz filter
        t = k * DT
        h.feed(t, k + 1, t, 1.0 + vx * t, 2.0 + vy * t, 0.5 + w * t)
    assert h.est[VALID] == 1.0
    assert h.est[VX] == pytest.approx(vx, abs=1e-9)
    assert h.est[VY] == pytest.approx(vy, abs=1e-9)
    assert h.est[W] == pytest.approx(w, abs=1e-9)
    assert h.est[X] == pytest.approx(1.0 + vx * 1999 * DT, abs=1e-12)
    assert h.est[ACC] == 2000
    assert h.est[REP] == h.est[MISS] == h.est[INV] == 0


def test_first_order_step_response_matches_the_exact_discretisation():
    h = Harness(cutoff_hz=5.0)
    h.feed(0.0, 1, 0.0, 0.0, 0.0, 0.0)
    # the platform starts moving at 0.1 m/s: the first difference is 0.1, filtered by a
    a = 1.0 - math.exp(-2 * math.pi * 5.0 * DT)
    h.feed(DT, 2, DT, 0.1 * DT, 0.0, 0.0)
    assert h.est[VX] == pytest.approx(a * 0.1, rel=1e-12)
    h.feed(2 * DT, 3, 2 * DT, 0.2 * DT, 0.0, 0.0)
    assert h.est[VX] == pytest.approx(a * 0.1 + a * (0.1 - a * 0.1), rel=1e-12)


def settled(h, n=1000, v=0.05):
    for k in range(n):
        t = k * DT
        h.feed(t, k + 1, t, v * t, 0.0, 0.0)
    return n


@pytest.mark.parametrize("bad", ["repeated", "older", "nan", "inf", "missing", "time"])
def test_bad_pose_neither_spikes_nor_reaches_the_estimate(bad):
    h = Harness()
    n = settled(h)
    v_before = h.est[VX]
    t = n * DT
    last_seq = n
    if bad == "repeated":
        h.feed(t, last_seq, t, 99.0, 99.0, 3.0)
    elif bad == "older":
        h.feed(t, last_seq - 5, t, 99.0, 99.0, 3.0)
    elif bad == "nan":
        h.feed(t, last_seq + 1, t, float("nan"), 0.0, 0.0)
    elif bad == "inf":
        h.feed(t, last_seq + 1, t, 0.0, float("inf"), 0.0)
    elif bad == "missing":
        h.nothing(t)
    elif bad == "time":  # new sequence but a capture time that does not advance
        h.feed(t, last_seq + 1, (n - 1) * DT, 99.0, 0.0, 0.0)
    # velocity held, position extrapolated along it: no trace of 99 m or NaN
    assert h.est[VX] == v_before
    assert h.est[X] == pytest.approx(0.05 * t, abs=1e-6)
    assert all(math.isfinite(h.est[i]) for i in range(11))
    counter = {"repeated": REP, "older": REP, "nan": INV, "inf": INV, "missing": MISS,
               "time": INV}[bad]
    assert h.est[counter] == 1
    assert h.est[ACC] == n
    # the next good pose is used normally, its derivative over the real gap
    h.feed(t + DT, last_seq + 2, t + DT, 0.05 * (t + DT), 0.0, 0.0)
    assert h.est[VX] == pytest.approx(0.05, abs=1e-9)
    assert h.est[ACC] == n + 1


def test_gap_of_missing_poses_gives_mean_velocity_not_a_spike():
    h = Harness()
    n = settled(h)
    for k in range(n, n + 50):   # 100 ms without poses
        h.nothing(k * DT)
    assert h.est[MISS] == 50
    assert h.est[X] == pytest.approx(0.05 * (n + 49) * DT, abs=1e-9)
    t = (n + 50) * DT
    h.feed(t, n + 1, t, 0.05 * t, 0.0, 0.0)
    assert h.est[VX] == pytest.approx(0.05, abs=1e-9)


def test_attitude_is_unwrapped_across_pi():
    h = Harness()
    w = 2.0  # rad/s: crosses +pi and keeps going
    for k in range(3000):
        t = k * DT
        th = math.remainder(3.0 + w * t, 2 * math.pi)   # as a mocap sends it
        h.feed(t, k + 1, t, 0.0, 0.0, th)
    assert h.est[W] == pytest.approx(w, abs=1e-9)
    assert h.est[TH] == pytest.approx(3.0 + w * 2999 * DT, abs=1e-9)  # continuous


def test_nothing_before_the_first_pose():
    h = Harness()
    h.nothing(0.0)
    h.feed(DT, 1, 0.0, float("nan"), 0.0, 0.0)
    assert h.est[VALID] == 0.0
    assert not h.e.ready
    assert h.est[MISS] == 1 and h.est[INV] == 1
    h.feed(2 * DT, 2, DT, 1.0, 2.0, 0.3)
    assert h.est[VALID] == 1.0 and (h.est[X], h.est[Y], h.est[TH]) == (1.0, 2.0, 0.3)
    assert h.est[VX] == h.est[VY] == h.est[W] == 0.0


def test_reset_forgets_everything():
    h = Harness()
    settled(h, 10)
    h.e.reset()
    assert not h.e.ready and all(h.est[i] == 0.0 for i in range(11))
    # sequence numbers may start again from 1 after a reset
    h.feed(0.0, 1, 0.0, 5.0, 5.0, 0.0)
    assert h.est[ACC] == 1 and h.est[X] == 5.0


def test_wrong_buffer_sizes_are_named():
    with pytest.raises(ValueError, match=r"^Estimator: est_out: expected 11 values, got 6$"):
        Estimator(EstimatorConfig(velocity_cutoff_hz=5.0), buf(7), buf(6))
