"""Valve commands: from the duty cycles allocation asks for to what each valve is told.

A solenoid valve driven by PWM at ``pwm_hz`` opens once per period ``T = 1 / pwm_hz``
for ``duty x T``. Two things happen between allocation and the valve:

- the duty is taken at the start of each PWM period and held for the period (a PWM
  output cannot do better; at 5 Hz that is 200 ms);
- a valve does not open for pulses shorter than its minimum on-time. An on-time below
  ``min_on_time_s`` is not fired; it is carried into the next period and added to
  what that period asks, so the impulse over time is kept (the carry never exceeds
  the minimum on-time, so it cannot build up).

Outputs are clamped to [0, duty_max] percent. When the valves are disabled (any state
but RUNNING), every valve is commanded to 0 and the carry is dropped. The air bearing
is commanded separately (:attr:`ValveCommand.air_bearing`: on while armed and
running; in SAFE as ``safety.air_bearing_in_safe``).

Requirements (tests/flightsw/tick/test_valves.py): VALVE-1 duties are held for whole PWM periods;
VALVE-2 sub-minimum pulses are carried and the total on-time is kept; VALVE-3
disabled outputs are zero.

``update`` is on the hot path: see :mod:`flightsw.tick`, the hot-path rules.
"""

from __future__ import annotations

from flightsw.tick.kernels import fill

__all__ = ["ValveCommand"]


class ValveCommand:
    """Reads ``duties_in`` (n, %), writes ``valves_out`` (n valve duties in %, then the
    air bearing, 0 or 1: n + 1 values)."""

    def __init__(self, n: int, pwm_hz: float, min_on_time_s: float, duty_max_percent: float,
                 duties_in, valves_out):
        if len(duties_in) != n:
            raise ValueError(f"ValveCommand: duties_in: expected {n} values, got {len(duties_in)}")
        if len(valves_out) != n + 1:
            raise ValueError(f"ValveCommand: valves_out: expected {n + 1} values, "
                             f"got {len(valves_out)}")
        self._n = n
        self._period = 1.0 / pwm_hz
        self._min_on = min_on_time_s
        self._max_on = self._period * duty_max_percent / 100.0
        self._duty_max = duty_max_percent
        self._in = duties_in
        self._out = valves_out
        self._carry = [0.0] * n       # s of on-time owed
        self._next = 0.0              # start of the next PWM period, tick time
        self.enabled = True           # valves follow the duties
        self.air_bearing = True
        self._fresh = True
        self._fill = fill

    def reset(self) -> None:
        fill(self._out, self._n + 1, 0.0)     # the valves and the air bearing
        fill(self._carry, self._n, 0.0)
        self._fresh = True

    def update(self, t: float) -> None:
        out = self._out
        n = self._n
        out[n] = 1.0 if self.air_bearing else 0.0       # after the n valves
        if not self.enabled:
            self._fill(out, n, 0.0)
            self._fill(self._carry, n, 0.0)
            self._fresh = True
            return
        period = self._period
        if self._fresh:
            self._next = t
            self._fresh = False
        if t < self._next - 1e-9:
            return                      # inside a period: hold
        # The start of the next period after t: one step; a jump in time (periods
        # skipped) by arithmetic, never by a loop.
        nxt = self._next
        late = t + 1e-9 - nxt           # >= 0 here
        if late >= period:
            nxt = nxt + (late // period) * period
        nxt = nxt + period
        if nxt <= t + 1e-9:             # rounding of the jump
            nxt = nxt + period
        self._next = nxt
        d_in = self._in
        carry = self._carry
        min_on = self._min_on
        max_on = self._max_on
        scale = period / 100.0
        i = 0
        while i < n:
            d = d_in[i]
            if not d > 0.0:             # negative, or NaN: nothing
                d = 0.0
            on = d * scale + carry[i]
            if on < min_on:
                carry[i] = on
                out[i] = 0.0
            else:
                carry[i] = 0.0
                # clamp the duty itself: on / scale may round to 100.00000000000001
                d = on / scale if on < max_on else self._duty_max
                out[i] = d if d < self._duty_max else self._duty_max
            i += 1
