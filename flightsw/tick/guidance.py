"""Guidance: the circular inspection trajectory and the attitude that looks at the target;
and the hold, a straight move to a pose and station-keeping there (the return to the
start between the trials of a campaign).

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

**The hold** (``kind = "hold"``, :class:`HoldGuidance`): from the pose at the run's
start (p0, theta0) to the target (``hold_position_m``, ``hold_attitude_deg``, taken as
the turn of theta nearest theta0, so it never spins a whole turn back) along the
straight line, with a smooth profile ``s(tau) = (1 - cos(pi tau)) / 2``, tau = (t -
t0) / T, whose largest speed is ``hold_speed_mps`` and largest rate
``hold_rate_degps``:

    T = max(pi/2 |p1 - p0| / v_max, pi/2 |theta1 - theta0| / w_max)   s
    r_des = p0 + s (p1 - p0),   v_des = ds/dt (p1 - p0)                m, m/s

then r_des = p1, v_des = 0. Its tracking error is the distance from the moving
set-point. :meth:`HoldGuidance.arrived` says whether the estimate is within the
tolerances of the target (the safety monitor ends the run when it has been for
``hold_settle_s``).

Requirements (tests/flightsw/tick/test_guidance.py): GUI-4 the hold's set-point moves
from the start pose to the target on the straight line, never faster than its speed
and rate limits, and stays there; GUI-5 the target attitude is the turn nearest the
start's; GUI-6 ``arrived`` is true exactly within both tolerances.

``update`` and ``arrived`` are on the hot path: see :mod:`flightsw.tick`, the hot-path
rules.
"""

from __future__ import annotations

import math

from flightsw.tick.kernels import fill
from flightsw.tick.record import GROUPS, offsets

__all__ = ["CircleGuidance", "HoldGuidance", "make_guidance"]

# Offsets in the slices guidance gets, bound from the record (a field missing from its
# group fails at import): ``des_out`` is the "des" group; ``est`` the pipeline's state
# slice of the "est" group, from est_x on (so EST_STATE_X is 0, not est_x's 1).
DES_X, DES_Y, DES_THETA, DES_VX, DES_VY, DES_OMEGA, DES_TRACK_ERR = offsets(
    "des", "des_x", "des_y", "des_theta", "des_vx", "des_vy", "des_omega", "track_err")
EST_STATE_X, EST_STATE_Y, EST_STATE_THETA = offsets("est", "est_x", "est_y", "est_theta",
                                                    start="est_x")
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


class HoldGuidance:
    """The hold (module docstring): ``des_out`` and ``est`` as :class:`CircleGuidance`'s
    (``est`` is required: the move starts at the estimated attitude)."""

    def __init__(self, cfg, des_out, est):
        if len(des_out) != _N_DES:
            raise ValueError(f"HoldGuidance: des_out: expected {_N_DES} values, "
                             f"got {len(des_out)}")
        self._out = des_out
        self._est = est
        self._hypot = math.hypot
        self._cos = math.cos
        self._sin = math.sin
        self._x1, self._y1 = (float(v) for v in cfg.hold_position_m)
        self._th1_deg = float(cfg.hold_attitude_deg)
        self._vmax = float(cfg.hold_speed_mps)
        self._wmax = math.radians(cfg.hold_rate_degps)
        self._tol_m = float(cfg.hold_tolerance_m)
        self._tol_rad = math.radians(cfg.hold_tolerance_deg)
        self.t0 = 0.0
        self.duration = 0.0       # T, s
        self.x0 = self.y0 = self.th0 = 0.0
        self.th1 = 0.0            # the target attitude, the turn nearest th0 (rad)
        self._dx = self._dy = self._dth = 0.0

    def start(self, t0: float, x0: float, y0: float) -> None:
        """Begin the move at tick time ``t0`` (s) from (x0, y0) (m) and the estimated
        attitude."""
        th0 = float(self._est[EST_STATE_THETA])
        target = math.radians(self._th1_deg)
        # the turn of the target nearest th0: |th1 - th0| <= pi
        th1 = target + 2.0 * math.pi * round((th0 - target) / (2.0 * math.pi))
        self.t0, self.x0, self.y0, self.th0, self.th1 = t0, x0, y0, th0, th1
        self._dx, self._dy, self._dth = self._x1 - x0, self._y1 - y0, th1 - th0
        half_pi = 0.5 * math.pi
        self.duration = max(half_pi * math.hypot(self._dx, self._dy) / self._vmax,
                            half_pi * abs(self._dth) / self._wmax)

    def update(self, t: float) -> None:
        o = self._out
        T = self.duration
        tau = (t - self.t0) / T if T > 0.0 else 1.0
        if tau >= 1.0:
            s = 1.0
            ds = 0.0
        elif tau <= 0.0:
            s = 0.0
            ds = 0.0
        else:
            a = math.pi * tau
            s = 0.5 - 0.5 * self._cos(a)
            ds = 0.5 * math.pi / T * self._sin(a)      # 1/s
        o[DES_X] = self.x0 + s * self._dx
        o[DES_Y] = self.y0 + s * self._dy
        o[DES_THETA] = self.th0 + s * self._dth
        o[DES_VX] = ds * self._dx
        o[DES_VY] = ds * self._dy
        o[DES_OMEGA] = ds * self._dth
        e = self._est
        o[DES_TRACK_ERR] = self._hypot(e[EST_STATE_X] - o[DES_X], e[EST_STATE_Y] - o[DES_Y])

    def arrived(self) -> bool:
        """The estimate within ``hold_tolerance_m`` of the target position and
        ``hold_tolerance_deg`` of its attitude (both inclusive)."""
        e = self._est
        return (self._hypot(e[EST_STATE_X] - self._x1, e[EST_STATE_Y] - self._y1)
                <= self._tol_m and abs(e[EST_STATE_THETA] - self.th1) <= self._tol_rad)

    def reset(self) -> None:
        fill(self._out, _N_DES, 0.0)


def make_guidance(cfg, des_out, est):
    """The guidance of ``cfg.kind``: "circle" or "hold"."""
    if cfg.kind == "hold":
        return HoldGuidance(cfg, des_out, est)
    return CircleGuidance(cfg, des_out, est)
