"""Valve models: from commanded duty cycles to the thrust each nozzle gives over time.

A model is told the duties when a command arrives (``command``) and asked for the
mean thrust of each nozzle over an interval (``thrust(t, h, out)``: [t, t + h]), so
that a pulse-width model can open and close a valve inside a tick.

- :class:`IdealValves`: thrust = duty x F_max, constant (the thesis' simulations).
- :class:`PwmValves`: each valve opens at the start of every PWM period (multiples
  of ``period_s`` from t = 0) for duty x period, at full thrust, then closes. The
  duty of a period is the one commanded when the period starts. The flight code holds
  its duties per period and applies the minimum on-time, so this is what the
  nozzles do with its frames; the mean over an interval is exact (the overlap of the
  interval with the open part of each period it touches).
"""

from __future__ import annotations

import math

__all__ = ["IdealValves", "PwmValves", "make_valves"]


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

    def thrust(self, t: float, h: float, out) -> None:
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


class PwmValves:
    """PWM at ``1 / period_s``: full thrust for duty x period from the start of each
    period. ``max_thrust`` (n,) N."""

    name = "pwm"

    def __init__(self, max_thrust, period_s: float):
        self._fmax = [float(v) for v in max_thrust]
        self.n = len(self._fmax)
        self.period = period_s
        self._duty = [0.0] * self.n       # commanded, fraction 0..1
        self._latched = [0.0] * self.n    # of the current period
        self._period_index = -1

    def command(self, t: float, duties) -> None:
        i = 0
        while i < self.n:
            d = duties[i] / 100.0
            self._duty[i] = 0.0 if d < 0.0 else (1.0 if d > 1.0 else d)
            i += 1

    def _latch(self, p: int) -> None:
        if p != self._period_index:
            self._period_index = p
            self._latched[:] = self._duty

    def thrust(self, t: float, h: float, out) -> None:
        T = self.period
        p = math.floor(t / T + 1e-9)
        self._latch(p)
        end = t + h
        # the interval may run into the next period (h < T always here)
        split = (p + 1) * T
        i = 0
        while i < self.n:
            on_end = p * T + self._latched[i] * T
            open_s = max(0.0, min(end, on_end, split) - t)
            if end > split + 1e-12:
                # the part in the next period, with the duty commanded now
                nxt_on = split + self._duty[i] * T
                open_s += max(0.0, min(end, nxt_on) - split)
            out[i] = self._fmax[i] * open_s / h
            i += 1
        if end > split + 1e-12:
            self._latch(p + 1)

    def close(self) -> None:
        self._duty = [0.0] * self.n
        self._latched = [0.0] * self.n


def make_valves(kind: str, max_thrust, pwm_hz: float):
    """``"ideal"`` or ``"pwm"`` at ``pwm_hz``."""
    if kind == "ideal":
        return IdealValves(max_thrust)
    if kind == "pwm":
        return PwmValves(max_thrust, 1.0 / pwm_hz)
    raise ValueError(f"make_valves: kind: expected 'ideal' or 'pwm', got {kind!r}")
