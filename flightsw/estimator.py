"""Velocity and angular-rate estimation from successive poses.

The motion capture gives x, y, theta only. The estimator differentiates successive
accepted poses over their capture-time difference and passes the result through a
first-order low-pass (cutoff ``velocity_cutoff_hz``, discretised exactly for the
actual time step, ``a = 1 - exp(-2 pi fc dt)``). Attitude is unwrapped: the step
between two poses is taken in (-pi, pi], so a pose crossing +-pi does not look like a
full turn.

A pose is used only if it is new and sane. Otherwise it is counted and the estimate is
extrapolated from the last accepted pose with the held velocity, so the controllers
see neither a spike nor the bad value:

- missing: no new pose this tick (``pose_missing``);
- repeated or out of order: sequence number not above the last accepted
  (``pose_repeated``);
- invalid: a non-finite value, or a capture time not after the last accepted
  (``pose_invalid``).

Because the derivative uses capture times, the first pose after a gap gives the
mean velocity over the gap, not a spike.

Requirements (tests/test_estimator.py): EST-1 constant-velocity motion is estimated
exactly after the filter settles; EST-2 a repeated, missing or non-finite pose does
not move the velocity estimate and is counted; EST-3 theta crossing +-pi is unwrapped.
"""

from __future__ import annotations

import math

from .record import GROUPS

__all__ = ["Estimator"]

_TWO_PI = 2.0 * math.pi


class Estimator:
    """Pose in, state estimate out.

    ``pose_in``: the record's "pose" group (7 values: fresh, seq, capture time s,
    x m, y m, theta rad, quality).
    ``est_out``: the "est" group (11 values: valid, x m, y m, theta rad, vx m/s,
    vy m/s, omega rad/s, then the accepted/repeated/missing/invalid counts).
    """

    def __init__(self, cfg, pose_in, est_out):
        for name, buf, group in (("pose_in", pose_in, "pose"), ("est_out", est_out, "est")):
            if len(buf) != len(GROUPS[group]):
                raise ValueError(f"Estimator: {name}: expected {len(GROUPS[group])} values, "
                                 f"got {len(buf)}")
        self._pose = pose_in
        self._out = est_out
        self._wc = _TWO_PI * cfg.velocity_cutoff_hz  # rad/s
        self._isfinite = math.isfinite
        self._exp = math.exp
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new run)."""
        o = self._out
        i = 0
        while i < 11:
            o[i] = 0.0
            i += 1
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
        if p[0] == 0.0:
            o[9] = o[9] + 1.0
            self._extrapolate(t)
            return
        isfinite = self._isfinite
        seq = p[1]
        tc = p[2]
        x = p[3]
        y = p[4]
        th = p[5]
        if not (isfinite(x) and isfinite(y) and isfinite(th) and isfinite(tc)
                and isfinite(seq)):
            o[10] = o[10] + 1.0
            self._extrapolate(t)
            return
        if not self.ready:
            self.ready = True
            self._seq = seq
            self._tc = tc
            self._t_acc = t
            self._x = x
            self._y = y
            self._th_raw = th
            self._th = th
            o[0] = 1.0
            o[7] = o[7] + 1.0
            self._write(x, y, th)
            return
        if seq <= self._seq:
            o[8] = o[8] + 1.0
            self._extrapolate(t)
            return
        dt = tc - self._tc
        if not dt > 0.0:
            o[10] = o[10] + 1.0
            self._extrapolate(t)
            return
        dth = th - self._th_raw
        while dth > math.pi:
            dth = dth - _TWO_PI
        while dth <= -math.pi:
            dth = dth + _TWO_PI
        a = 1.0 - self._exp(-self._wc * dt)
        inv = 1.0 / dt
        self._vx = self._vx + a * ((x - self._x) * inv - self._vx)
        self._vy = self._vy + a * ((y - self._y) * inv - self._vy)
        self._w = self._w + a * (dth * inv - self._w)
        self._th = self._th + dth
        self._th_raw = th
        self._x = x
        self._y = y
        self._seq = seq
        self._tc = tc
        self._t_acc = t
        o[7] = o[7] + 1.0
        self._write(x, y, self._th)

    def _write(self, x: float, y: float, th: float) -> None:
        o = self._out
        o[1] = x
        o[2] = y
        o[3] = th
        o[4] = self._vx
        o[5] = self._vy
        o[6] = self._w

    def _extrapolate(self, t: float) -> None:
        if not self.ready:
            return
        h = t - self._t_acc
        self._write(self._x + self._vx * h, self._y + self._vy * h, self._th + self._w * h)
