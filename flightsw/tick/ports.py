"""The pipeline's ports: where poses come from, where duties and telemetry go, what
tells the time.

The tick never knows which host it runs on. In-process lockstep (hil), over the wire
and on the platform differ only in the objects plugged in here. Each port is a
:class:`typing.Protocol` listing every member a host or the pipeline uses on it, and
has a base class with documented no-op defaults for the members a port may have
nothing to do for; every port in the code subclasses its base, so every member exists
on every port and nobody probes (no ``getattr``/``hasattr``). The pipeline checks a
port it is given at construction (:func:`require`): a port without a member is a
``TypeError`` there, not an ``AttributeError`` on the way out of a run.

- :class:`PoseSource` (base :class:`PoseSourceBase`):

  - ``poll(out)``: write the newest pose into ``out`` (the record's "pose" group:
    fresh flag, sequence, capture time s, x m, y m, theta rad, quality) and set
    ``out[0]`` to 1.0 (2.0: the first of a new stream), or set ``out[0]`` to 0.0 when
    nothing new arrived. Never raises: a source rejects and counts bad input itself.
    Every port implements it (the base does not).
  - ``attach(counters)``: count into the record's "rx" group from now on (the
    pipeline calls it once, at construction). Base: counts nothing.
  - ``reset()``: a new run (the pipeline's reset). Base: nothing to forget.
  - ``close()``: release what the source holds (sockets). Base: nothing to release.
  - ``kernel_drops()``: what the kernel dropped before the source could count it, a
    dict for the run's summary (cold path), or None. Base: None (no kernel involved).
  - ``filtering``: how senders are filtered (``"kernel"``, ``"python"``, ``"none"``),
    or None. Base: None (not a network source).

- :class:`Actuator` (base :class:`ActuatorBase`):

  - ``write(command)``: command the valves: ``command`` holds one duty cycle per
    valve in percent, then the air bearing (>= 0.5: on). Never blocks, never raises.
    Every port implements it.
  - ``close()``: drive every valve shut (and the air bearing off); idempotent. Base:
    nothing to drive.
  - ``counters``: ``[sent, dropped, errors]`` (frames or changes), for the summary.
    Base: a read-only ``[0.0, 0.0, 0.0]`` (nothing sent, nothing lost).

- :class:`TelemetrySink` (base :class:`TelemetrySinkBase`):

  - ``write(record)``: take the tick record (an ``array('d')``); must not block or
    allocate. Every port implements it.
  - ``close()``: flush and close; raises nothing, puts what went wrong in ``errors``.
    Base: nothing to close.
  - ``errors``: what went wrong closing it (strings). Base: ``()``.

- :class:`Clock` (base :class:`ClockBase`): ``now()``, ``capture_time()``,
  ``sleep_until(deadline)`` (every clock implements them) and ``close()`` (base:
  nothing to release).

A port's per-tick method (``poll``, ``write``, the clock's) is on the hot path: no
allocation, no exceptions (flightsw.tick's hot-path rules). The no-op defaults
allocate nothing either.

Requirements (tests/flightsw/tick/test_ports.py): PORT-1 every port class of flightsw
and hil has every member of its Protocol and subclasses the port's base; PORT-2 the
bases' defaults do what they say; PORT-3 the pipeline refuses a port without a member
at construction, and calls the pose source's ``attach`` and ``reset`` without probing;
PORT-4 the per-tick methods of the no-op ports and the bases' defaults allocate nothing.
"""

from __future__ import annotations

import array
from typing import Protocol, runtime_checkable

from flightsw.tick.record import offsets

# What a PoseSource writes: the record's "pose" group, by name (a reordered group
# fails at import, not in flight). Every pose source in the package uses these.
POSE_FRESH, POSE_SEQ, POSE_TIME, POSE_X, POSE_Y, POSE_THETA, POSE_QUALITY = offsets(
    "pose", "pose_fresh", "pose_seq", "pose_time", "pose_x", "pose_y", "pose_theta",
    "pose_quality")

__all__ = ["PoseSource", "Actuator", "TelemetrySink", "Clock", "PoseSourceBase",
           "ActuatorBase", "TelemetrySinkBase", "ClockBase", "LockstepPoses", "NullActuator",
           "NullTelemetry", "members", "missing", "require"]


@runtime_checkable
class PoseSource(Protocol):
    filtering: str | None

    def poll(self, out) -> None: ...

    def attach(self, counters) -> None: ...

    def reset(self) -> None: ...

    def close(self) -> None: ...

    def kernel_drops(self) -> dict | None: ...


@runtime_checkable
class Actuator(Protocol):
    counters: object        # indexable: sent, dropped, errors

    def write(self, command) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class TelemetrySink(Protocol):
    errors: object          # a sequence of strings

    def write(self, record) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Clock(Protocol):
    """What tells a flight the time (s): :class:`flightsw.io.clock.MonotonicClock` on
    the platform, a virtual or lockstep clock in the simulator. The tick itself never
    reads it; the host does, once a tick, and hands the tick its time."""

    def now(self) -> float: ...

    def capture_time(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...

    def close(self) -> None: ...


def members(protocol) -> tuple[str, ...]:
    """The names a port of ``protocol`` must have: its methods and declared
    attributes, sorted."""
    names = set(vars(protocol).get("__annotations__", {}))
    names.update(n for n, v in vars(protocol).items() if callable(v))
    return tuple(sorted(n for n in names if not n.startswith("_")))


def missing(port, protocol) -> tuple[str, ...]:
    """The members of ``protocol`` that ``port`` (an object or a class) lacks."""
    return tuple(n for n in members(protocol) if not hasattr(port, n))


def require(port, protocol, what: str):
    """``port``, if it has every member of ``protocol``; else a TypeError naming what
    it lacks. Cold path (construction)."""
    gaps = missing(port, protocol)
    if gaps:
        raise TypeError(f"{what}: expected a {protocol.__name__} ({', '.join(members(protocol))}), "
                        f"got a {type(port).__name__} without {', '.join(gaps)}")
    return port


_NO_COUNTS = memoryview(array.array("d", bytes(24))).toreadonly()


class PoseSourceBase:
    """The no-op defaults of a :class:`PoseSource`; a source implements ``poll``."""

    filtering: str | None = None      # not a network source: nothing filtered

    def attach(self, counters) -> None:
        """Counts nothing: the record's "rx" group stays as it is."""

    def reset(self) -> None:
        """Nothing to forget."""

    def close(self) -> None:
        """Nothing to release."""

    def kernel_drops(self) -> dict | None:
        """None: no kernel stands between the source and its poses."""
        return None


class ActuatorBase:
    """The no-op defaults of an :class:`Actuator`; an actuator implements ``write``."""

    counters = _NO_COUNTS               # sent, dropped, errors: 0, 0, 0 (read-only)

    def close(self) -> None:
        """Nothing to drive shut."""


class TelemetrySinkBase:
    """The no-op defaults of a :class:`TelemetrySink`; a sink implements ``write``."""

    errors: tuple = ()                  # nothing went wrong

    def close(self) -> None:
        """Nothing to flush or close."""


class ClockBase:
    """The no-op default of a :class:`Clock`; a clock implements ``now``,
    ``capture_time`` and ``sleep_until``."""

    def close(self) -> None:
        """Nothing to release."""


class LockstepPoses(PoseSourceBase):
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
            out[POSE_FRESH] = 0.0
            return
        s = self._slot
        out[POSE_FRESH] = 1.0
        out[POSE_SEQ] = s[0]
        out[POSE_TIME] = s[1]
        out[POSE_X] = s[2]
        out[POSE_Y] = s[3]
        out[POSE_THETA] = s[4]
        out[POSE_QUALITY] = s[5]
        self._pending = False


class NullActuator(ActuatorBase):
    """Valves that are read by someone else (a bench that reads the duties from the
    tick record): every command is dropped."""

    def write(self, command) -> None:
        pass


class NullTelemetry(TelemetrySinkBase):
    """Telemetry that goes nowhere."""

    def write(self, record) -> None:
        pass
