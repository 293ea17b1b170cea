"""The pipeline's ports: where poses come from, where duties and telemetry go.

The tick never knows which host it runs on. In-process lockstep (hil), over the wire
and on the platform differ only in the objects plugged in here:

- PoseSource.poll(out): write the newest pose into ``out`` (the record's "pose"
  group: fresh flag, sequence, capture time s, x m, y m, theta rad, quality) and set
  ``out[0]`` to 1.0, or set ``out[0]`` to 0.0 when nothing new arrived. Never raises:
  a source rejects and counts bad input itself.
- Actuator.write(command): command the valves: ``command`` holds one duty cycle per
  valve in percent, then the air bearing (>= 0.5: on). Never blocks, never raises.
  ``close()`` drives every valve shut (and the air bearing off).
- TelemetrySink.write(record): take the tick record (an ``array('d')``); must not
  block or allocate.

A port's per-tick method is on the hot path: no allocation, no exceptions.
"""

from __future__ import annotations

import array
from typing import Protocol

__all__ = ["PoseSource", "Actuator", "TelemetrySink", "Clock", "LockstepPoses", "NullActuator",
           "NullTelemetry"]


class PoseSource(Protocol):
    def poll(self, out) -> None: ...


class Actuator(Protocol):
    def write(self, command) -> None: ...

    def close(self) -> None: ...


class TelemetrySink(Protocol):
    def write(self, record) -> None: ...


class Clock(Protocol):
    """What tells a flight the time (s): :class:`flightsw.io.clock.MonotonicClock` on
    the platform, a virtual or lockstep clock in the simulator. The tick itself never
    reads it; the host does, once a tick, and hands the tick its time."""

    def now(self) -> float: ...

    def capture_time(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...


class LockstepPoses:
    """A pose source that the simulator fills directly (in-process lockstep).

    ``put()`` stands in for the arrival of one pose packet; the next ``poll()``
    delivers it, later polls report nothing new until the next ``put()``.
    """

    def __init__(self):
        self._slot = array.array("d", bytes(8 * 6))
        self._pending = False

    def put(self, seq: float, t_capture: float, x: float, y: float, theta: float,
            quality: float = 1.0) -> None:
        s = self._slot
        s[0] = seq
        s[1] = t_capture
        s[2] = x
        s[3] = y
        s[4] = theta
        s[5] = quality
        self._pending = True

    def poll(self, out) -> None:
        if not self._pending:
            out[0] = 0.0
            return
        s = self._slot
        out[0] = 1.0
        out[1] = s[0]
        out[2] = s[1]
        out[3] = s[2]
        out[4] = s[3]
        out[5] = s[4]
        out[6] = s[5]
        self._pending = False


class NullActuator:
    """Valves that are read by someone else (the in-process simulator reads the duties
    from the tick record)."""

    def write(self, command) -> None:
        pass

    def close(self) -> None:
        pass


class NullTelemetry:
    def write(self, record) -> None:
        pass
