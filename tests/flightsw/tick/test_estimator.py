"""EST-1..4: velocity from successive poses, bad poses counted and held off, a new
stream re-anchored."""

from __future__ import annotations

import math

import pytest

from conftest import buf
from flightsw.config import EstimatorConfig
from flightsw.tick.estimator import Estimator
from flightsw.tick.record import GROUPS, offsets

DT = 0.002
# offsets in the "est" group
VALID, X, Y, TH, VX, VY, W, ACC, REP, MISS, INV = range(11)
N_EST = len(GROUPS["est"])       # then the Kalman filter's fields (0.0 here)


class Harness:
    def __init__(self, cutoff_hz=5.0, limits=None):
        self.pose = buf(7)
        self.est = buf(N_EST)
        self.e = Estimator(EstimatorConfig(velocity_cutoff_hz=cutoff_hz), self.pose, self.est,
                           limits)

    def feed(self, t, seq, tc, x, y, th, fresh=True):
        """``fresh``: True (1.0), False (0.0) or the flag's value (2.0: a new stream)."""
        p = self.pose
        p[0] = float(fresh)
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
    assert all(math.isfinite(h.est[i]) for i in range(N_EST))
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


def test_a_new_stream_re_anchors_without_a_velocity_spike():
    """EST-4: the sender restarted (sequence and capture time from 1 and 0 again), the
    body over 1.5 m away and theta across +-pi (pose_fresh = 2): the pose is taken as
    it is (theta kept continuous), the velocity held as it was, nothing differentiated
    across the break; the next pose is differentiated against it. As an ordinary pose
    the same would be refused."""
    h = Harness()
    n = 1000
    for k in range(n):
        t = k * DT
        h.feed(t, k + 1, t, 0.05 * t, 0.0, 3.1)
    v = (h.est[VX], h.est[VY], h.est[W])
    assert v[0] == pytest.approx(0.05, abs=1e-9) and v[1:] == (0.0, 0.0)
    th = h.est[TH]
    t = n * DT
    h.feed(t, 1, 0.0, 1.5, 0.7, -3.1, fresh=2.0)
    assert (h.est[VALID], h.est[X], h.est[Y]) == (1.0, 1.5, 0.7)
    assert h.est[TH] == th + math.remainder(-3.1 - 3.1, 2 * math.pi)   # still unwrapped
    assert (h.est[VX], h.est[VY], h.est[W]) == v
    assert (h.est[ACC], h.est[REP], h.est[MISS], h.est[INV]) == (n + 1, 0, 0, 0)
    h.feed(t + DT, 2, DT, 1.5 + 0.05 * DT, 0.7, -3.1)
    a = 1.0 - math.exp(-2 * math.pi * 5.0 * DT)
    assert h.est[VX] == pytest.approx(v[0] + a * (0.05 - v[0]), rel=1e-12)
    assert (h.est[VY], h.est[W]) == (0.0, 0.0)
    assert h.est[X] == 1.5 + 0.05 * DT and h.est[ACC] == n + 2
    # the same restart unflagged: an old sequence number, refused and counted
    g = Harness()
    for k in range(n):
        g.feed(k * DT, k + 1, k * DT, 0.05 * (k * DT), 0.0, 3.1)
    g.feed(t, 1, 0.0, 1.5, 0.7, -3.1)
    assert g.est[REP] == 1 and g.est[X] != 1.5 and g.est[VX] == v[0]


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
    assert not h.e.ready and all(h.est[i] == 0.0 for i in range(N_EST))
    # sequence numbers may start again from 1 after a reset
    h.feed(0.0, 1, 0.0, 5.0, 5.0, 0.0)
    assert h.est[ACC] == 1 and h.est[X] == 5.0


def test_wrong_buffer_sizes_are_named():
    with pytest.raises(ValueError, match=rf"^Estimator: est_out: expected {N_EST} values, got 6$"):
        Estimator(EstimatorConfig(velocity_cutoff_hz=5.0), buf(7), buf(6))


# ----------------------------------------------------------------------------------
# EST-2: each plausibility bound on its own (flightsw.config.PoseLimits), the value on
# the bound used, the next float past it refused and counted as invalid.

# The counters, by the record's names.
C_ACC, C_REP, C_MISS, C_INV = offsets(
    "est", "pose_accepted", "pose_repeated", "pose_missing", "pose_invalid")


def counts(h):
    """(accepted, repeated, missing, invalid)."""
    return (h.est[C_ACC], h.est[C_REP], h.est[C_MISS], h.est[C_INV])


def past(x, away):
    """The float next to ``x`` on the side of ``away``: just outside the bound ``x``."""
    return math.nextafter(x, away)


# (name, field, bound, side outside): what a pose is held to on its own, first pose or
# not. The shipped table (3.7 x 2.4 m) and pose.table_margin_m (0.5 m), the theta bound
# (pose.max_abs_theta_rad, 100 rad) and capture times in [0, CAPTURE_TIME_MAX_S = 1e10] s.
ABSOLUTE_CASES = [
    ("x-min", "x", -0.5, -math.inf),
    ("x-max", "x", 3.7 + 0.5, math.inf),
    ("y-min", "y", -0.5, -math.inf),
    ("y-max", "y", 2.4 + 0.5, math.inf),
    ("theta-min", "th", -100.0, -math.inf),
    ("theta-max", "th", 100.0, math.inf),
    ("time-min", "tc", 0.0, -math.inf),
    ("time-max", "tc", 1e10, math.inf),
]


@pytest.mark.parametrize("name,which,bound,away", ABSOLUTE_CASES,
                         ids=[c[0] for c in ABSOLUTE_CASES])
def test_each_absolute_bound_takes_its_edge_and_refuses_the_next_float(
        cfg, name, which, bound, away):
    assert (cfg.table.size_m, cfg.pose.table_margin_m, cfg.pose.max_abs_theta_rad) == (
        (3.7, 2.4), 0.5, 100.0)
    h = Harness(limits=cfg.pose_limits)
    pose = {"x": 1.0, "y": 1.0, "th": 0.25, "tc": 5.0}
    pose[which] = past(bound, away)
    h.feed(0.0, 1, pose["tc"], pose["x"], pose["y"], pose["th"])
    assert counts(h) == (0.0, 0.0, 0.0, 1.0), name
    assert not h.e.ready and h.est[VALID] == 0.0
    pose[which] = bound
    h.feed(DT, 2, pose["tc"], pose["x"], pose["y"], pose["th"])
    assert counts(h) == (1.0, 0.0, 0.0, 1.0), name
    assert (h.est[VALID], h.est[X], h.est[Y], h.est[TH]) == (
        1.0, pose["x"], pose["y"], pose["th"])


def test_the_bounds_hold_after_the_first_pose_too(cfg):
    """Past the anchor the same checks apply: a pose just off the table (within the
    speed gate of the last one) is refused and the estimate stays where it was."""
    h = Harness(limits=cfg.pose_limits)
    h.feed(0.0, 1, 0.0, 4.2 - 0.01, 2.9 - 0.01, 99.95)
    assert counts(h) == (1.0, 0.0, 0.0, 0.0)
    for k, (x, y, th) in enumerate([(past(3.7 + 0.5, 5.0), 2.89, 99.95),
                                    (4.19, past(2.4 + 0.5, 3.0), 99.95),
                                    (4.19, 2.89, past(100.0, 101.0))]):
        h.feed((k + 1) * DT, k + 2, (k + 1) * 0.01, x, y, th)
        assert counts(h) == (1.0, 0.0, 0.0, k + 1.0)
        assert (h.est[X], h.est[Y], h.est[TH]) == (4.2 - 0.01, 2.9 - 0.01, 99.95)
    h.feed(4 * DT, 5, 0.04, 3.7 + 0.5, 2.4 + 0.5, 100.0)           # on every edge
    assert counts(h) == (2.0, 0.0, 0.0, 3.0)
    assert (h.est[X], h.est[Y], h.est[TH]) == (3.7 + 0.5, 2.4 + 0.5, 100.0)


def anchored():
    """A harness (shipped pose bounds, no table) whose last pose is seq 1 at capture
    time 0, at the origin, theta 0: the next pose's step is its own capture time."""
    h = Harness()
    h.feed(0.0, 1, 0.0, 0.0, 0.0, 0.0)
    assert counts(h) == (1.0, 0.0, 0.0, 0.0)
    return h


# (name, outside pose, inside pose), each (seq, capture time, x, y, theta), after
# anchored(). Shipped bounds: steps of 1e-4 s to 1 s, sequence gap 1000, 2 m/s plus
# 5 cm (JUMP_SLACK_M), 10 rad/s plus 0.1 rad (JUMP_SLACK_RAD).
STEP_CASES = [
    ("step-min", (2, past(1e-4, 0.0), 0.0, 0.0, 0.0), (2, 1e-4, 0.0, 0.0, 0.0)),
    ("step-max", (2, past(1.0, 2.0), 0.0, 0.0, 0.0), (2, 1.0, 0.0, 0.0, 0.0)),
    ("sequence-gap", (1002, 0.01, 0.0, 0.0, 0.0), (1001, 0.01, 0.0, 0.0, 0.0)),
    # 0.5 s at 2 m/s, plus 5 cm: 1.05 m (exact: 2.0 * 0.5 + 0.05 == 1.05)
    ("speed-x", (2, 0.5, past(1.05, 2.0), 0.0, 0.0), (2, 0.5, 1.05, 0.0, 0.0)),
    ("speed-y", (2, 0.5, 0.0, past(-1.05, -2.0), 0.0), (2, 0.5, 0.0, -1.05, 0.0)),
    # 0.25 s at 10 rad/s, plus 0.1 rad: 2.6 rad (exact: 10.0 * 0.25 + 0.1 == 2.6)
    ("rate-ccw", (2, 0.25, 0.0, 0.0, past(2.6, 3.0)), (2, 0.25, 0.0, 0.0, 2.6)),
    ("rate-cw", (2, 0.25, 0.0, 0.0, past(-2.6, -3.0)), (2, 0.25, 0.0, 0.0, -2.6)),
]


@pytest.mark.parametrize("name,outside,inside", STEP_CASES,
                         ids=[c[0] for c in STEP_CASES])
def test_each_bound_against_the_last_pose_takes_its_edge_and_refuses_the_next_float(
        name, outside, inside):
    assert 2.0 * 0.5 + 0.05 == 1.05 and 10.0 * 0.25 + 0.1 == 2.6
    h = anchored()
    seq, tc, x, y, th = outside
    h.feed(DT, seq, tc, x, y, th)
    assert counts(h) == (1.0, 0.0, 0.0, 1.0), name
    # refused: nothing moved, the estimate still the anchor's
    assert (h.est[X], h.est[Y], h.est[TH], h.est[VX], h.est[VY], h.est[W]) == (0.0,) * 6
    seq, tc, x, y, th = inside
    h.feed(2 * DT, seq, tc, x, y, th)
    assert counts(h) == (2.0, 0.0, 0.0, 1.0), name
    assert (h.est[X], h.est[Y], h.est[TH]) == (x, y, th)
    # used: the derivative over the capture-time step, filtered once
    a = 1.0 - math.exp(-2 * math.pi * 5.0 * tc)
    inv = 1.0 / tc
    assert (h.est[VX], h.est[VY], h.est[W]) == (a * (x * inv), a * (y * inv), a * (th * inv))
