"""Valve models: from commanded duty cycles to the thrust each nozzle gives over time.

A model is told the duties once per tick (``command``) and asked for the thrusts at
any instant inside the tick (``thrust``), so that a pulse-width model can switch a
valve between sub-steps of the plant.

- :class:`IdealValves`: thrust = duty x F_max over the whole tick (the thesis'
  simulations). A PWM model, with the valve frequency and minimum on-time, comes with
  the over-the-wire simulator.
"""

from __future__ import annotations

__all__ = ["IdealValves"]


class IdealValves:
    """``thrust_i = duty_i / 100 * max_thrust_i`` (N), constant until the next command.

    ``max_thrust`` (n,) N is the plant's true full-duty thrust per nozzle.
    """

    name = "ideal"

    def __init__(self, max_thrust):
        self._fmax = [float(v) / 100.0 for v in max_thrust]
        self.n = len(self._fmax)
        self._f = [0.0] * self.n

    def command(self, t: float, duties) -> None:
        """Duties (n values, %) take effect at ``t``."""
        f = self._f
        fmax = self._fmax
        i = 0
        while i < self.n:
            f[i] = duties[i] * fmax[i]
            i += 1

    def thrust(self, t: float, out) -> None:
        f = self._f
        i = 0
        while i < self.n:
            out[i] = f[i]
            i += 1

    def close(self) -> None:
        i = 0
        while i < self.n:
            self._f[i] = 0.0
            i += 1
