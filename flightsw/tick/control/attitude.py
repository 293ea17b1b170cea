"""Attitude PD, eq. (4.2) of the thesis.

    tau = K_P,theta wrap(theta_des - theta) + K_D,theta (omega_des - omega)     N m

The angle error is wrapped into (-pi, pi] so that the shorter way round is taken
whatever the unwrapped values of the estimate and the guidance are.

Requirement ATT-1 (tests/flightsw/tick/test_control.py): equals the numpy twin, errors wrapped.
"""

from __future__ import annotations

import math

__all__ = ["AttitudePD"]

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
        self._out[0] = 0.0

    def update(self, t: float) -> None:
        e = self._est
        d = self._des
        err = d[2] - e[2]
        # Wrap into (-pi, pi]. Rarely taken: the unwrapped estimate and guidance
        # turn together, so their difference stays within a turn. Arithmetic, one
        # step for any finite error (remainder raises on inf: a non-finite error
        # goes through, and the safety monitor ends the run on the command).
        if (err > math.pi or err <= -math.pi) and self._isfinite(err):
            err = self._remainder(err, _TWO_PI)
            if err <= -math.pi:
                err = err + _TWO_PI
        self._out[0] = self._kp * err + self._kd * (d[5] - e[5])
