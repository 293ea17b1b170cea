"""Velocity and angular-rate estimation from successive poses: the pose checks every
estimator shares, and the first release's differentiator (``estimator.kind =
"difference"``; the default Kalman filter, :mod:`flightsw.tick.kalman`, is built on
the checks here through the hooks ``_anchored``, ``_take``, ``_taken`` and
``_extrapolate``).

The motion capture gives x, y, theta only. The estimator differentiates successive
accepted poses over their capture-time difference and passes the result through a
first-order low-pass (cutoff ``velocity_cutoff_hz``, discretised exactly for the
actual time step, ``a = 1 - exp(-2 pi fc dt)``). Attitude is unwrapped: the step
between two poses is taken in (-pi, pi] by arithmetic (``math.remainder``, never a
loop: a loop that subtracts 2 pi from 1e17 never ends), so a pose crossing +-pi does
not look like a full turn.

A pose is used only if it is new and plausible. Otherwise it is counted and the
estimate is extrapolated from the last accepted pose with the held velocity, so the
controllers see neither a spike nor the bad value:

- missing: no new pose this tick (``pose_missing``);
- repeated or out of order: sequence number not above the last accepted
  (``pose_repeated``);
- invalid (``pose_invalid``): a non-finite value; a position outside the table and
  its margin or an attitude beyond the bound (:class:`flightsw.config.PoseLimits`);
  a sequence number more than the gap bound past the last accepted (so that one
  absurd sequence number cannot lock every later pose out); a capture time less than
  the minimum step or more than the maximum after the last accepted; a position or
  attitude further from the last accepted than the speed and rate bounds allow over
  that step (a glitch, not the platform moving: it would put metres per second into
  the derivative gain).

The UDP pose source checks the same at the door and counts each reason apart; these
checks hold for every source (the simulator's too), so that nothing a source
delivers can drive the estimate to infinity.

A pose flagged as the start of a new stream (``pose_fresh`` = 2: the source followed
a sender that restarted, or a clock that stepped) is taken as a new anchor: position
and attitude from it, the velocity held, nothing differentiated across the break.

Because the derivative uses capture times, the first pose after a gap gives the
mean velocity over the gap, not a spike.

Requirements (tests/flightsw/tick/test_estimator.py): EST-1 constant-velocity motion is estimated
exactly after the filter settles; EST-2 a repeated, missing, non-finite or
implausible pose does not move the velocity estimate and is counted; EST-3 theta
crossing +-pi is unwrapped, and any finite theta costs one step (no loop); EST-4 a
new stream re-anchors without a velocity spike.

``update`` is on the hot path: see :mod:`flightsw.tick`, the hot-path rules.
"""

from __future__ import annotations

import math

from flightsw.config import JUMP_SLACK_M, JUMP_SLACK_RAD, PoseLimits
from flightsw.tick.kernels import fill
from flightsw.tick.record import GROUPS, offsets

__all__ = ["Estimator"]

_TWO_PI = 2.0 * math.pi

# Offsets in the slices the estimator gets, bound from the record (a field missing from
# its group fails at import): ``pose_in`` is the "pose" group, ``est_out`` the "est" group.
POSE_FRESH, POSE_SEQ, POSE_TIME, POSE_X, POSE_Y, POSE_THETA = offsets(
    "pose", "pose_fresh", "pose_seq", "pose_time", "pose_x", "pose_y", "pose_theta")
(EST_VALID, EST_X, EST_Y, EST_THETA, EST_VX, EST_VY, EST_OMEGA, EST_POSE_ACCEPTED,
 EST_POSE_REPEATED, EST_POSE_MISSING, EST_POSE_INVALID) = offsets(
    "est", "est_valid", "est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega",
    "pose_accepted", "pose_repeated", "pose_missing", "pose_invalid")
_N_EST = len(GROUPS["est"])


class Estimator:
    """Pose in, state estimate out.

    ``pose_in``: the record's "pose" group (7 values: fresh, seq, capture time s,
    x m, y m, theta rad, quality).
    ``est_out``: the "est" group (valid, x m, y m, theta rad, vx m/s, vy m/s,
    omega rad/s, the accepted/repeated/missing/invalid counts, then the Kalman
    filter's fields, left 0.0 here).
    ``limits``: what a plausible pose is (default: no position bound, the theta and
    time bounds of the shipped [pose] section).
    """

    def __init__(self, cfg, pose_in, est_out, limits: PoseLimits | None = None):
        for name, buf, group in (("pose_in", pose_in, "pose"), ("est_out", est_out, "est")):
            if len(buf) != len(GROUPS[group]):
                raise ValueError(f"Estimator: {name}: expected {len(GROUPS[group])} values, "
                                 f"got {len(buf)}")
        if limits is None:
            from flightsw.config import default_config

            limits = PoseLimits.of(default_config().pose)
        self._pose = pose_in
        self._out = est_out
        self._wc = _TWO_PI * cfg.velocity_cutoff_hz  # rad/s
        self._isfinite = math.isfinite
        self._exp = math.exp
        self._remainder = math.remainder
        self._x_min = limits.x_min
        self._x_max = limits.x_max
        self._y_min = limits.y_min
        self._y_max = limits.y_max
        self._th_max = limits.theta_max
        self._t_max = limits.time_max
        self._step_min = limits.time_step_min
        self._step_max = limits.time_step_max
        self._gap_max = limits.sequence_gap_max
        self._speed = limits.speed_max
        self._rate = limits.rate_max
        self._hypot = math.hypot
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new run)."""
        fill(self._out, _N_EST, 0.0)
        self.ready = False
        self._seq = 0.0
        self._tc = 0.0      # capture time of the last accepted pose
        self._t_acc = 0.0   # tick time at which it was accepted
        self._x = 0.0
        self._y = 0.0
        self._th_raw = 0.0  # as received (wrapped)
        self._th = 0.0      # unwrapped
        self._vx = 0.0
        self._vy = 0.0
        self._w = 0.0

    def update(self, t: float) -> None:
        """One tick at time ``t`` (s): take the pose in ``pose_in`` if it is usable."""
        p = self._pose
        o = self._out
        fresh = p[POSE_FRESH]
        if fresh == 0.0:
            o[EST_POSE_MISSING] = o[EST_POSE_MISSING] + 1.0
            self._extrapolate(t)
            return
        isfinite = self._isfinite
        seq = p[POSE_SEQ]
        tc = p[POSE_TIME]
        x = p[POSE_X]
        y = p[POSE_Y]
        th = p[POSE_THETA]
        # Plausible, or not used (comparisons written so that NaN fails them too).
        if not (isfinite(seq) and isfinite(x) and isfinite(y)
                and self._x_min <= x <= self._x_max
                and self._y_min <= y <= self._y_max
                and -self._th_max <= th <= self._th_max and 0.0 <= tc <= self._t_max):
            o[EST_POSE_INVALID] = o[EST_POSE_INVALID] + 1.0
            self._extrapolate(t)
            return
        if not self.ready or fresh == 2.0:
            # The first pose of a run, or of a new stream: an anchor.
            if self.ready:
                dth = self._remainder(th - self._th_raw, _TWO_PI)
                self._th = self._th + dth
            else:
                self._th = th
                self.ready = True
            self._seq = seq
            self._tc = tc
            self._t_acc = t
            self._x = x
            self._y = y
            self._th_raw = th
            o[EST_VALID] = 1.0
            o[EST_POSE_ACCEPTED] = o[EST_POSE_ACCEPTED] + 1.0
            self._anchored(t, tc, x, y, self._th)
            return
        if seq <= self._seq:
            o[EST_POSE_REPEATED] = o[EST_POSE_REPEATED] + 1.0
            self._extrapolate(t)
            return
        dt = tc - self._tc
        # The step in (-pi, pi]: remainder gives [-pi, pi], and -pi is +pi.
        dth = self._remainder(th - self._th_raw, _TWO_PI)
        if dth == -math.pi:
            dth = math.pi
        if (seq - self._seq > self._gap_max or not self._step_min <= dt <= self._step_max
                or self._hypot(x - self._x, y - self._y) > self._speed * dt + JUMP_SLACK_M
                or abs(dth) > self._rate * dt + JUMP_SLACK_RAD):
            o[EST_POSE_INVALID] = o[EST_POSE_INVALID] + 1.0
            self._extrapolate(t)
            return
        if not self._take(t, tc, dt, x, y, dth):
            self._extrapolate(t)        # refused after all: counted by _take
            return
        self._th = self._th + dth
        self._th_raw = th
        self._x = x
        self._y = y
        self._seq = seq
        self._tc = tc
        self._t_acc = t
        o[EST_POSE_ACCEPTED] = o[EST_POSE_ACCEPTED] + 1.0
        self._taken(t, x, y, self._th)

    # -- what a pose that passed the checks does (a subclass's other estimate) ------

    def _anchored(self, t: float, tc: float, x: float, y: float, th: float) -> None:
        """A first pose, or the first of a new stream: position and attitude from it
        (th unwrapped), the velocity held."""
        self._write(x, y, th)

    def _take(self, t: float, tc: float, dt: float, x: float, y: float,
              dth: float) -> bool:
        """A pose that passed every check, ``dt`` (s) after the last accepted, its
        attitude step ``dth`` in (-pi, pi]: the filtered difference. False: refused
        after all, counted by the override under its own reason (the Kalman filter's
        gate); here always True."""
        a = 1.0 - self._exp(-self._wc * dt)
        inv = 1.0 / dt
        self._vx = self._vx + a * ((x - self._x) * inv - self._vx)
        self._vy = self._vy + a * ((y - self._y) * inv - self._vy)
        self._w = self._w + a * (dth * inv - self._w)
        return True

    def _taken(self, t: float, x: float, y: float, th: float) -> None:
        """After a pose was taken: the estimate out (th unwrapped)."""
        self._write(x, y, th)

    def _write(self, x: float, y: float, th: float) -> None:
        o = self._out
        o[EST_X] = x
        o[EST_Y] = y
        o[EST_THETA] = th
        o[EST_VX] = self._vx
        o[EST_VY] = self._vy
        o[EST_OMEGA] = self._w

    def _extrapolate(self, t: float) -> None:
        if not self.ready:
            return
        h = t - self._t_acc
        self._write(self._x + self._vx * h, self._y + self._vy * h, self._th + self._w * h)
