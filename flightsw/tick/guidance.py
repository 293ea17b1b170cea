"""Guidance: the circular inspection trajectory and the attitude that looks at the target.

The chaser circles the target (the circle's centre ``c``, table frame) at radius ``R``
with period ``T``, counter-clockwise (``ccw``: from table +x towards +y) or clockwise.
With phase ``phi(t) = phi0 + s 2 pi (t - t0) / T`` (``s`` = +1 ccw, -1 cw):

    r_des = c + R (cos phi, sin phi)                    m
    v_des = s R (2 pi / T) (-sin phi, cos phi)          m/s
    theta_des = phi + pi       (camera towards c)       rad, continuous
    omega_des = s 2 pi / T                              rad/s

``phi0`` is the bearing of the first pose from the centre (``start =
"initial-bearing"``, as in the thesis: the chaser starts inside the circle and
heads out along that bearing) or ``start_phase_deg``. The desired attitude is
taken from the desired position, so it is smooth and its rate is known exactly.

Requirements (tests/flightsw/tick/test_guidance.py): GUI-1 the set-point stays on the circle and
moves at R 2 pi / T; GUI-2 counter-clockwise, a quarter turn after starting at -y of
the target the set-point is at +x of it (directly below it on the table); GUI-3
theta_des points the body x axis at the centre.
"""

from __future__ import annotations

import math

__all__ = ["CircleGuidance"]


class CircleGuidance:
    """``des_out``: the record's "des" group, 7 values (x m, y m, theta rad, vx m/s,
    vy m/s, omega rad/s, then the tracking error of ``est``, m). ``est``: the estimate
    (6 values, x and y first), or None (the tracking error stays 0)."""

    def __init__(self, cfg, des_out, est=None):
        if len(des_out) != 7:
            raise ValueError(f"CircleGuidance: des_out: expected 7 values, got {len(des_out)}")
        self._out = des_out
        self._est = est
        self._hypot = math.hypot
        self._cx, self._cy = cfg.center_m
        self._r = cfg.radius_m
        sign = 1.0 if cfg.direction == "ccw" else -1.0
        self._w = sign * 2.0 * math.pi / cfg.period_s   # rad/s
        self._bearing_start = cfg.start == "initial-bearing"
        self._phi_fixed = math.radians(cfg.start_phase_deg)
        self._cos = math.cos
        self._sin = math.sin
        self.phi0 = 0.0
        self.t0 = 0.0

    def start(self, t0: float, x0: float, y0: float) -> None:
        """Begin the trajectory at tick time ``t0`` (s), chaser at (x0, y0) (m)."""
        self.t0 = t0
        if self._bearing_start:
            self.phi0 = math.atan2(y0 - self._cy, x0 - self._cx)
        else:
            self.phi0 = self._phi_fixed

    def update(self, t: float) -> None:
        w = self._w
        phi = self.phi0 + w * (t - self.t0)
        c = self._cos(phi)
        s = self._sin(phi)
        r = self._r
        o = self._out
        o[0] = self._cx + r * c
        o[1] = self._cy + r * s
        o[2] = phi + math.pi
        o[3] = -r * w * s
        o[4] = r * w * c
        o[5] = w
        e = self._est
        if e is not None:
            o[6] = abs(r - self._hypot(e[0] - self._cx, e[1] - self._cy))

    def reset(self) -> None:
        o = self._out
        i = 0
        while i < 7:
            o[i] = 0.0
            i += 1
