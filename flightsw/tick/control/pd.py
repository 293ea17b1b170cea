"""Position PD, eq. (4.1) of the thesis, table frame.

    f = K_P (r_des - r) + K_D (v_des - v)          f in N

with ``K_P = kp I``, ``K_D = kd I`` acting on lengths in ``gain_length_unit_m`` (the
thesis' kp = 0.023 N/mm is 23 N/m). The scale is folded into the gains once.

Requirement PD-1 (tests/flightsw/tick/test_control.py): equals the numpy twin.

``update`` is on the hot path: see :mod:`flightsw.tick`, the hot-path rules.
"""

from __future__ import annotations

from flightsw.tick.record import offsets

__all__ = ["PositionPD"]

# Offsets in the slices the PD gets, bound from the record (a field missing from its
# group fails at import): ``est`` is the pipeline's state slice of the "est" group, from
# est_x on (so EST_STATE_X is 0, not est_x's 1); ``des`` the "des" group from des_x (its
# start); ``force_out`` the "cmd" group from cmd_fx (its start).
EST_STATE_X, EST_STATE_Y, EST_STATE_VX, EST_STATE_VY = offsets(
    "est", "est_x", "est_y", "est_vx", "est_vy", start="est_x")
DES_X, DES_Y, DES_VX, DES_VY = offsets("des", "des_x", "des_y", "des_vx", "des_vy",
                                       start="des_x")
CMD_FX, CMD_FY = offsets("cmd", "cmd_fx", "cmd_fy", start="cmd_fx")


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
        self._out[CMD_FX] = 0.0
        self._out[CMD_FY] = 0.0

    def update(self, t: float) -> None:
        e = self._est
        d = self._des
        kp = self._kp
        kd = self._kd
        o = self._out
        o[CMD_FX] = (kp * (d[DES_X] - e[EST_STATE_X])
                     + kd * (d[DES_VX] - e[EST_STATE_VX]))
        o[CMD_FY] = (kp * (d[DES_Y] - e[EST_STATE_Y])
                     + kd * (d[DES_VY] - e[EST_STATE_VY]))
