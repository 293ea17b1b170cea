"""Safety: the states of a run, and the monitor that moves between them every tick.

    IDLE -> ARMED (air bearing on, valves closed, waiting for the first pose)
         -> RUNNING (valves follow the controllers)
         -> SAFE (every valve closed; the air bearing as safety.air_bearing_in_safe)

Every way out of RUNNING goes through SAFE, and SAFE closes the valves in the same
tick it is entered: the monitor runs in the tick after allocation and before the
valves stage, so the command of that very tick is already zero. Ways out:

- normal end (``run.duration_s`` reached, or with the hold guidance the estimate
  within its tolerances of the target for ``guidance.hold_settle_s``: ``settled``): no
  fault;
- pose timeout: no accepted pose for ``pose.timeout_s`` (``Fault.POSE_TIMEOUT``);
- the estimate lost: the Kalman filter's standard deviation past
  ``estimator.max_position_sd_m`` / ``max_attitude_sd_rad``, in a dropout or a run of
  refused poses (``est_lost``; ``Fault.ESTIMATOR``);
- no pose within ``pose.start_timeout_s`` of arming (``Fault.NO_POSE``);
- geofence: the estimate closer than ``safety.geofence_margin_m`` to a table edge;
- ``safety.max_consecutive_slips`` missed deadlines in a row (``Fault.SLIPS``);
- a commanded force or torque, or the estimate, NaN or infinite
  (``Fault.NON_FINITE``: an adaptive gain that diverged, a value no check caught);
- a tick stuck for longer than ``loop.watchdog_s`` (``Fault.WATCHDOG``, requested by
  the watchdog thread of flightsw.host.watchdog, which has closed the valves itself);
- a stop requested from outside the tick: SIGTERM/SIGINT (``Fault.SIGNAL``), an abort
  (``Fault.ABORT``), an exception in the tick (``Fault.EXCEPTION``, set by the loop
  before it closes the valves itself).

SAFE is left only by a new run (a new monitor) or an explicit :meth:`rearm`.
Faults are latched for the run and written to the record (``state``, ``faults``).

Requirements (tests/flightsw/tick/test_safety.py, tests/flightsw/host/test_flight.py): SAFE-1 each fault leads to
SAFE with its bit set and zero valve commands in the same tick; SAFE-2 a normal end
has no fault; SAFE-3 nothing leaves SAFE but rearm.

:meth:`SafetyMonitor.update` is on the hot path: see :mod:`flightsw.tick`, the
hot-path rules.
"""

from __future__ import annotations

import array
import enum
import math

from flightsw.tick.record import offsets

__all__ = ["State", "Fault", "SafetyMonitor"]

# Offsets in the groups the monitor takes from the pipeline (Pipeline.group), bound from
# the record (a field missing from its group fails at import): it reads the "est",
# "des" and "cmd" groups and writes the "loop" group's state and faults.
EST_VALID, EST_X, EST_Y, EST_POSE_ACCEPTED, EST_LOST = offsets(
    "est", "est_valid", "est_x", "est_y", "pose_accepted", "est_lost")
(DES_TRACK_ERR,) = offsets("des", "track_err")
CMD_FX, CMD_FY, CMD_TAU = offsets("cmd", "cmd_fx", "cmd_fy", "cmd_tau")
LOOP_STATE, LOOP_FAULTS = offsets("loop", "state", "faults")


class State(enum.IntEnum):
    IDLE = 0
    ARMED = 1
    RUNNING = 2
    SAFE = 3


class Fault(enum.IntFlag):
    NONE = 0
    POSE_TIMEOUT = 1
    NO_POSE = 2
    GEOFENCE = 4
    SLIPS = 8
    EXCEPTION = 16
    SIGNAL = 32
    ABORT = 64
    LINK_LOST = 128
    WATCHDOG = 256          # a tick ran past loop.watchdog_s (flightsw.host.watchdog)
    NON_FINITE = 512        # a command or the estimate was NaN or infinite
    ESTIMATOR = 1024        # the estimate's uncertainty past its bound (est_lost)

    @classmethod
    def names(cls, bits: int) -> list[str]:
        return [f.name.lower() for f in cls if f and bits & f]


# The states as plain ints for the per-tick comparisons: reading a member off an enum
# class (``State.SAFE``) makes a 1-tuple in CPython 3.11's enum machinery, every time
# (the zero-slack probe found it); a module global int makes nothing.
_ARMED_I, _SAFE_I = 1, 3

# The monitor's own numbers that change per tick, in one buffer made once: a float
# attribute set from a computed value would be a new float object every tick (the
# zero-slack probe sees it, tests/flightsw/tick/test_hot_path.py).
(_ACCEPTED, _ERR_MAX, _ERR_STEADY_MAX, _ERR_STEADY_SQ, _ERR_STEADY_N, _T_ARRIVED,
 _ARRIVED) = range(7)


class SafetyMonitor:
    """Reads the record (estimate, pose counts, loop statistics), writes its "loop"
    group's state and faults, and opens or closes the pipeline's valves.

    Built by the pipeline's owner with the pipeline it watches; ``duration_s`` None
    runs until stopped.
    """

    def __init__(self, cfg, pipeline, duration_s: float | None = None):
        self.cfg = cfg
        self.pipeline = pipeline
        self._est = pipeline.group("est")
        self._des = pipeline.group("des")
        self._cmd = pipeline.group("cmd")
        self._loop = pipeline.group("loop")
        self._isfinite = math.isfinite
        self._valves = pipeline.valve_command
        self._air_in_safe = cfg.safety.air_bearing_in_safe
        sx, sy = cfg.table.size_m
        m = cfg.safety.geofence_margin_m
        self._xmin, self._xmax, self._ymin, self._ymax = m, sx - m, m, sy - m
        self._timeout = cfg.pose.timeout_s
        self._start_timeout = cfg.pose.start_timeout_s
        self._max_slips = float(cfg.safety.max_consecutive_slips)
        self.duration = duration_s
        # the hold's end: arrived (flightsw.tick.guidance.HoldGuidance) for settle_s
        self._arrived = (pipeline.guidance.arrived if cfg.guidance.kind == "hold"
                         else None)
        self._settle = cfg.guidance.hold_settle_s
        self.consecutive_slips = 0.0      # set by the loop every tick
        self.requested = 0                # fault bits asked for from outside the tick
        self._reset()

    def _reset(self) -> None:
        self.state = State.ARMED
        self.faults = 0
        self.t_armed = None
        self.t_running = None
        self.t_safe = None
        self.t_last_pose = 0.0
        self.ended = False            # reached the end of the run normally
        self.settled = False          # (the hold) ended on arrival, not on duration
        # the pose count last seen; the tracking error of the estimate while running
        # (max), and from 30 s in (steady: max, sum of squares, count); (the hold)
        # within the tolerances since t_arrived
        self._n = array.array("d", bytes(8 * 7))
        self._valves.enabled = False
        self._valves.air_bearing = True
        self._loop[LOOP_STATE] = float(State.ARMED)
        self._loop[LOOP_FAULTS] = 0.0

    @property
    def err_max(self) -> float:
        """The largest tracking error while running (m)."""
        return self._n[_ERR_MAX]

    @property
    def err_steady_max(self) -> float:
        """The largest tracking error from 30 s into the run (m)."""
        return self._n[_ERR_STEADY_MAX]

    @property
    def err_steady_sq(self) -> float:
        """The sum of the squared tracking errors from 30 s in (m^2)."""
        return self._n[_ERR_STEADY_SQ]

    @property
    def err_steady_n(self) -> float:
        """How many ticks the steady-state statistics have."""
        return self._n[_ERR_STEADY_N]

    @property
    def t_arrived(self) -> float | None:
        """(The hold) the tick time since which the estimate has been within the
        tolerances, or None."""
        return self._n[_T_ARRIVED] if self._n[_ARRIVED] else None

    def rearm(self) -> None:
        """Leave SAFE explicitly: ARMED again, faults cleared, waiting for a pose."""
        self._reset()

    def request(self, fault: int) -> None:
        """Ask for SAFE from outside the tick (signal handler, abort command); acted on
        at the next tick. Safe to call from a signal handler."""
        self.requested |= int(fault)

    @property
    def done(self) -> bool:
        return self.state == _SAFE_I

    def _safe(self, t: float, fault: int) -> None:
        self._valves.enabled = False
        self._valves.air_bearing = self._air_in_safe
        self.state = State.SAFE
        self.faults |= fault
        self.t_safe = t
        loop = self._loop
        loop[LOOP_STATE] = 3.0
        loop[LOOP_FAULTS] = float(self.faults)

    def update(self, t: float) -> None:
        """One tick at tick time ``t``: after allocation, before the valves stage."""
        if self.state == _SAFE_I:
            return
        est = self._est
        n = self._n
        if self.t_armed is None:
            self.t_armed = t
        acc = est[EST_POSE_ACCEPTED]
        if acc != n[_ACCEPTED]:
            n[_ACCEPTED] = acc
            self.t_last_pose = t
        if self.requested:
            self._safe(t, self.requested)
            return
        if self.state == _ARMED_I:
            if est[EST_VALID] != 0.0:
                self.state = State.RUNNING
                self.t_running = t
                self.t_last_pose = t
                self._valves.enabled = True
                self._loop[LOOP_STATE] = 2.0
            elif t - self.t_armed >= self._start_timeout - 1e-9:
                self._safe(t, Fault.NO_POSE)
            return
        # RUNNING
        if t - self.t_last_pose > self._timeout + 1e-9:   # (not on rounding at the edge)
            self._safe(t, Fault.POSE_TIMEOUT)
            return
        if est[EST_LOST] != 0.0:
            self._safe(t, Fault.ESTIMATOR)
            return
        x = est[EST_X]
        y = est[EST_Y]
        isfinite = self._isfinite
        cmd = self._cmd
        if not (isfinite(x) and isfinite(y) and isfinite(cmd[CMD_FX])
                and isfinite(cmd[CMD_FY]) and isfinite(cmd[CMD_TAU])):
            self._safe(t, Fault.NON_FINITE)
            return
        if not (self._xmin <= x <= self._xmax and self._ymin <= y <= self._ymax):
            self._safe(t, Fault.GEOFENCE)
            return
        if self.consecutive_slips >= self._max_slips:
            self._safe(t, Fault.SLIPS)
            return
        run_t = t - self.t_running
        e = self._des[DES_TRACK_ERR]
        if e > n[_ERR_MAX]:
            n[_ERR_MAX] = e
        if run_t >= 30.0:
            if e > n[_ERR_STEADY_MAX]:
                n[_ERR_STEADY_MAX] = e
            n[_ERR_STEADY_SQ] += e * e
            n[_ERR_STEADY_N] += 1.0
        arrived = self._arrived
        if arrived is not None:
            if arrived():
                if n[_ARRIVED] == 0.0:
                    n[_ARRIVED] = 1.0
                    n[_T_ARRIVED] = t
                if t - n[_T_ARRIVED] >= self._settle - 1e-9:
                    self.ended = True
                    self.settled = True
                    self._safe(t, 0)
                    return
            else:
                n[_ARRIVED] = 0.0
        if self.duration is not None and run_t >= self.duration:
            self.ended = True
            self._safe(t, 0)
