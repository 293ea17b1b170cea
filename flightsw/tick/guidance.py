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

``update`` is on the hot path: see :mod:`flightsw.tick`, the hot-path rules.
"""

from __future__ import annotations

import math

from flightsw.tick.kernels import fill
from flightsw.tick.record import GROUPS, offsets

__all__ = ["CircleGuidance"]

# Offsets in the slices guidance gets, bound from the record (a field missing from its
# group fails at import): ``des_out`` is the "des" group; ``est`` the pipeline's state
# slice of the "est" group, from est_x on (so EST_STATE_X is 0, not est_x's 1).
DES_X, DES_Y, DES_THETA, DES_VX, DES_VY, DES_OMEGA, DES_TRACK_ERR = offsets(
    "des", "des_x", "des_y", "des_theta", "des_vx", "des_vy", "des_omega", "track_err")
EST_STATE_X, EST_STATE_Y = offsets("est", "est_x", "est_y", start="est_x")
_N_DES = len(GROUPS["des"])


class CircleGuidance:
    """``des_out``: the record's "des" group, 7 values (x m, y m, theta rad, vx m/s,
    vy m/s, omega rad/s, then the tracking error of ``est``, m). ``est``: the estimate
    (6 values, x and y first), or None (the tracking error stays 0)."""

    def __init__(self, cfg, des_out, est=None):
        if len(des_out) != _N_DES:
            raise ValueError(f"CircleGuidance: des_out: expected {_N_DES} values, "
                             f"got {len(des_out)}")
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
        o[DES_X] = self._cx + r * c
        o[DES_Y] = self._cy + r * s
        o[DES_THETA] = phi + math.pi
        o[DES_VX] = -r * w * s
        o[DES_VY] = r * w * c
        o[DES_OMEGA] = w
        e = self._est
        if e is not None:
            o[DES_TRACK_ERR] = abs(r - self._hypot(e[EST_STATE_X] - self._cx,
                                                   e[EST_STATE_Y] - self._cy))

    def reset(self) -> None:
        fill(self._out, _N_DES, 0.0)
