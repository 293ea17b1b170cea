"""Attitude PD, eq. (4.2) of the thesis.

    tau = K_P,theta wrap(theta_des - theta) + K_D,theta (omega_des - omega)     N m

The angle error is wrapped into (-pi, pi] so that the shorter way round is taken
whatever the unwrapped values of the estimate and the guidance are.

Requirement ATT-1 (tests/flightsw/tick/test_control.py): equals the numpy twin, errors wrapped.

``update`` is on the hot path: see :mod:`flightsw.tick`, the hot-path rules.
"""

from __future__ import annotations

import math

from flightsw.tick.record import offsets

__all__ = ["AttitudePD"]

# Offsets in the slices the attitude PD gets, bound from the record (a field missing
# from its group fails at import): ``est`` is the pipeline's state slice of the "est"
# group, from est_x on (so EST_STATE_THETA is 2, not est_theta's 3); ``des`` the "des"
# group from des_x (its start); ``torque_out`` the torque slice of the "cmd" group, from
# cmd_tau on (one value).
EST_STATE_THETA, EST_STATE_OMEGA = offsets("est", "est_theta", "est_omega", start="est_x")
DES_THETA, DES_OMEGA = offsets("des", "des_theta", "des_omega", start="des_x")
(CMD_TORQUE_TAU,) = offsets("cmd", "cmd_tau", start="cmd_tau")

_TWO_PI = 2.0 * math.pi


class AttitudePD:
    """Reads ``est`` and ``des`` (6 values each, see :class:`~flightsw.tick.control.pd.PositionPD`),
    writes ``torque_out`` (1 value, N m)."""

    def __init__(self, cfg, est, des, torque_out):
        if len(torque_out) != 1:
            raise ValueError(f"AttitudePD: torque_out: expected 1 value, got {len(torque_out)}")
        self._kp = cfg.kp
        self._kd = cfg.kd
        self._est = est
        self._des = des
        self._out = torque_out
        self._isfinite = math.isfinite
        self._remainder = math.remainder

    def reset(self) -> None:
        self._out[CMD_TORQUE_TAU] = 0.0

    def update(self, t: float) -> None:
        e = self._est
        d = self._des
        err = d[DES_THETA] - e[EST_STATE_THETA]
        # Wrap into (-pi, pi]. Rarely taken: the unwrapped estimate and guidance
        # turn together, so their difference stays within a turn. Arithmetic, one
        # step for any finite error (remainder raises on inf: a non-finite error
        # goes through, and the safety monitor ends the run on the command).
        if (err > math.pi or err <= -math.pi) and self._isfinite(err):
            err = self._remainder(err, _TWO_PI)
            if err <= -math.pi:
                err = err + _TWO_PI
        self._out[CMD_TORQUE_TAU] = (self._kp * err
                                     + self._kd * (d[DES_OMEGA] - e[EST_STATE_OMEGA]))
