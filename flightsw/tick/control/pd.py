"""Position PD, eq. (4.1) of the thesis, table frame.

    f = K_P (r_des - r) + K_D (v_des - v)          f in N

with ``K_P = kp I``, ``K_D = kd I`` acting on lengths in ``gain_length_unit_m`` (the
thesis' kp = 0.023 N/mm is 23 N/m). The scale is folded into the gains once.

Requirement PD-1 (tests/flightsw/tick/test_control.py): equals the numpy twin.
"""

from __future__ import annotations

__all__ = ["PositionPD"]


class PositionPD:
    """Reads ``est`` (est_x, est_y, est_theta, est_vx, est_vy, est_omega; m, rad, m/s,
    rad/s) and ``des`` (same layout), writes ``force_out`` (fx, fy) in N, table frame."""

    name = "pd"

    def __init__(self, pd_cfg, gain_length_unit_m: float, est, des, force_out):
        for name, buf, n in (("est", est, 6), ("des", des, 6), ("force_out", force_out, 2)):
            if len(buf) < n:
                raise ValueError(f"PositionPD: {name}: expected {n} values, got {len(buf)}")
        self._kp = pd_cfg.kp / gain_length_unit_m   # N/m
        self._kd = pd_cfg.kd / gain_length_unit_m   # N s/m
        self._est = est
        self._des = des
        self._out = force_out

    def start(self, t0: float, x0: float, y0: float) -> None:
        """Nothing to initialise: the PD has no state."""

    def reset(self) -> None:
        self._out[0] = 0.0
        self._out[1] = 0.0

    def update(self, t: float) -> None:
        e = self._est
        d = self._des
        kp = self._kp
        kd = self._kd
        o = self._out
        o[0] = kp * (d[0] - e[0]) + kd * (d[3] - e[3])
        o[1] = kp * (d[1] - e[1]) + kd * (d[4] - e[4])
