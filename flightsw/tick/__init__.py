"""The tick: one 500 Hz iteration of the flight, as pure computation.

No sockets, no files, no clocks, no threads: a stage reads the record slices it is
given and writes its own. What the tick is plugged into (where poses come from, where
duties and telemetry go, what tells the time) are its ports (:mod:`.ports`), which
:mod:`flightsw.io` implements. The contract is checked by import-linter (pyproject.toml,
``[tool.importlinter]``): nothing here imports :mod:`flightsw.io`, :mod:`flightsw.host`
or :mod:`flightsw.service`.

Modules, in the order a tick runs them (wired in one place, :mod:`.pipeline`):

- :mod:`.record`: the tick record, one flat float64 buffer in named groups; every
  offset a stage uses is a name bound from it at import (:func:`.record.offsets`).
- :mod:`.kernels`: the allocation-free loops the stages share (``fill``: every reset's zeroing).
- :mod:`.estimator`: the pose checked and bounded, velocity by a filtered difference.
- :mod:`.kalman`: a Kalman filter per axis behind the same checks, with latency
  compensation and innovation gating (``estimator.kind``: "kalman", the default, or
  "difference"); ``make_estimator`` picks one.
- :mod:`.guidance`: the desired pose and rate on the thesis' circle.
- :mod:`.control`: the position controllers (PD, SAC) and the attitude PD.
- :mod:`.allocation`: force and torque to nozzle thrusts (geometry apart from method).
- :mod:`.valves`: thrusts to PWM duties, with the minimum on-time and its remainder.
- :mod:`.safety`: the state machine and faults; it closes every valve on a fault.
- :mod:`.ports`: the ports' protocols, their no-op bases and the lockstep pose source.

The hot-path rules
------------------

Every method a tick calls (``update``, ``tick``, a port's per-tick method) follows
these, so that a tick allocates nothing and cannot raise:

1. **Made once.** Every array, memoryview slice, list, bound method and constant a tick
   touches is made in ``__init__`` and kept; the record's slices are taken once.
2. **No new containers per tick:** no tuple (not even ``a, b = b, a`` or a multiple
   return), list, dict, set, f-string, closure or ``struct.unpack`` (it returns a tuple).
3. **No ``for`` over ``range``** or over a container that makes an iterator: loops are
   ``while i < n`` on ints, and bounded by a length fixed at construction.
4. **No int above 256** is made per tick (CPython caches only the small ints): counters
   are floats (exact to 2**53) in the record; indices stay small.
5. **No exceptions for control flow** and none raised: a bad value is bounded, counted
   and flagged (a NaN closes the valves through the safety monitor), never thrown.
6. **No numpy scalars** (each allocates) and no numpy call on arrays this small unless
   it is ``out=`` on same-shape arrays: Python floats in preallocated lists or
   ``array('d')`` instead (measured: about 5 µs a SAC step against 22 µs in numpy).
7. **No logging, no I/O, no time** in the tick itself: faults become counters and flags
   that telemetry carries; the host logs after the run.

They are enforced by tests/flightsw/tick/test_hot_path.py (tracemalloc with the free
lists drained, :mod:`flightsw.host.allocprobe`: whatever a tick makes is seen, to the
byte) and by the numpy twins of each kernel in the stage tests.
"""

from flightsw.tick.allocation import LayoutError, ThrusterAllocator, ThrusterLayout
from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import (Actuator, ActuatorBase, Clock, ClockBase, LockstepPoses,
                                 NullActuator, NullTelemetry, PoseSource, PoseSourceBase,
                                 TelemetrySink, TelemetrySinkBase)
from flightsw.tick.record import FIELDS, GROUPS, UNITS, Field, RecordLayout, offsets, si_unit
from flightsw.tick.safety import Fault, SafetyMonitor, State

__all__ = ["Pipeline", "RecordLayout", "Field", "FIELDS", "GROUPS", "UNITS", "si_unit",
           "offsets", "Fault",
           "State", "SafetyMonitor", "ThrusterLayout", "ThrusterAllocator", "LayoutError",
           "PoseSource", "Actuator", "TelemetrySink", "Clock", "PoseSourceBase", "ActuatorBase",
           "TelemetrySinkBase", "ClockBase", "LockstepPoses", "NullActuator", "NullTelemetry"]
