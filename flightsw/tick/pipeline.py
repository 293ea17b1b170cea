"""The tick, and the one place where its stages are wired together.

One tick, at tick time ``t`` (s since the run started):

    clock     the tick time into the record
    pose      newest pose from the PoseSource into the record
    estimate  the state from successive poses (flightsw.tick.kalman, or .estimator)
    guidance  desired pose and rate: on the circle, or the hold (flightsw.tick.guidance)
    position  PD or SAC force, table frame (flightsw.tick.control)
    attitude  attitude PD torque (flightsw.tick.control.attitude)
    frame     table-frame force into the body frame, with the estimated attitude
    allocate  body force and torque to thrusts and duty cycles (flightsw.tick.allocation)
    monitor   the safety monitor, if one is set (flightsw.tick.safety): opens or closes
              the valves for this very tick
    valves    duty cycles held per PWM period, minimum on-time (flightsw.tick.valves)
    actuate   valve commands and the air bearing to the Actuator
    telemetry the record to the TelemetrySink

Until the first valid pose of a run, only clock, pose, estimate, monitor, valves,
actuate and telemetry run, and the duties stay zero. The safety monitor opens and
closes the valves (:attr:`Pipeline.valve_command` ``.enabled``); without one
(benchmark, selftest) they stay open. The first valid pose starts the run: the guidance takes
its bearing, SAC starts its ideal model there.

Every stage reads and writes memoryview slices of one tick record
(:mod:`flightsw.tick.record`), made here once. After construction a tick allocates
nothing (tests/flightsw/tick/test_hot_path.py) and raises nothing for any input a port can deliver.

Requirements: PIPE-1 duties are zero until the first valid pose; PIPE-2 calling the
stages of :attr:`Pipeline.stages` in order is the same as :meth:`Pipeline.tick`
(the benchmark times exactly the tick); PIPE-3 no allocation per tick.

:meth:`Pipeline.tick` and every stage are on the hot path: see :mod:`flightsw.tick`,
the hot-path rules. Outside the tick, the record is reached through
:meth:`Pipeline.group` (a slice taken once) or :attr:`Pipeline.values`, never through
the pipeline's own memoryview.
"""

from __future__ import annotations

import math

from flightsw.tick.allocation import ThrusterAllocator, ThrusterLayout
from flightsw.config import FlightConfig
from flightsw.tick.control.attitude import AttitudePD
from flightsw.tick.control.pd import PositionPD
from flightsw.tick.control.sac import SAC
from flightsw.tick.kalman import make_estimator
from flightsw.tick.guidance import make_guidance
from flightsw.tick.ports import (Actuator, NullActuator, NullTelemetry, PoseSource, TelemetrySink,
                                 require)
from flightsw.tick.record import RecordLayout, offsets
from flightsw.tick.valves import ValveCommand

__all__ = ["Pipeline", "TableToBody"]

# Offsets, bound from the record (a field missing from its group fails at import). The
# pipeline cuts the slices: the "time" group; the controllers' state slices, "est" from
# est_x to est_omega and "des" from des_x to des_omega; the "cmd" group split into the
# force (cmd_fx, cmd_fy) and the torque (cmd_tau).
(TIME_T,) = offsets("time", "t")
EST_X, EST_OMEGA = offsets("est", "est_x", "est_omega")
DES_X, DES_OMEGA = offsets("des", "des_x", "des_omega")
CMD_FX, CMD_FY, CMD_TAU = offsets("cmd", "cmd_fx", "cmd_fy", "cmd_tau")
# TableToBody reads the est state slice (from est_x on, so EST_STATE_THETA is 2, not
# est_theta's 3) and the "cmd" group, writes the "body" group.
(EST_STATE_THETA,) = offsets("est", "est_theta", start="est_x")
BODY_FX, BODY_FY, BODY_TAU = offsets("body", "body_fx", "body_fy", "body_tau")


class TableToBody:
    """Rotate the commanded force from the table frame into the body frame.

    Reads ``est`` (the state slice of the "est" group, from est_x: theta, rad, at
    EST_STATE_THETA) and ``cmd`` (the "cmd" group: fx N, fy N, tau N m, table frame),
    writes ``body`` (the "body" group: fx, fy, tau, body frame):
    ``f_body = R(theta)^T f_table``.
    """

    def __init__(self, est, cmd, body):
        self._est = est
        self._cmd = cmd
        self._body = body
        self._cos = math.cos
        self._sin = math.sin
        self._isfinite = math.isfinite

    def update(self, t: float) -> None:
        th = self._est[EST_STATE_THETA]
        if not self._isfinite(th):      # cos raises on inf; the monitor ends the run
            th = 0.0
        c = self._cos(th)
        s = self._sin(th)
        cmd = self._cmd
        b = self._body
        fx = cmd[CMD_FX]
        fy = cmd[CMD_FY]
        b[BODY_FX] = c * fx + s * fy
        b[BODY_FY] = c * fy - s * fx
        b[BODY_TAU] = cmd[CMD_TAU]


class Pipeline:
    """The flight tick for one configuration and one set of ports.

    Attributes:
        cfg: the :class:`~flightsw.config.FlightConfig`
        layout: the :class:`~flightsw.tick.record.RecordLayout` of :attr:`record`
        record: the tick record, ``array('d')`` of ``layout.size`` doubles
        values: the record as a numpy float64 view, shape (layout.size,)
        thruster_layout: the nozzle geometry
        position: the position controller (PositionPD or SAC)
        stages: ((name, callable(t)), ...) in tick order, for the benchmark
    """

    def __init__(self, cfg: FlightConfig, poses, actuator=None, telemetry=None,
                 controller: str | None = None):
        self.cfg = cfg
        self.thruster_layout = ThrusterLayout.from_config(cfg.thrusters)
        self.layout = RecordLayout(self.thruster_layout.n)
        self.record = self.layout.new_buffer()
        self.values = self.layout.as_numpy(self.record)
        mv = memoryview(self.record)
        self._mv = mv           # the pipeline's own: others take a group (Pipeline.group)
        g = self.layout.group
        self._time = g(mv, "time")
        self._pose = g(mv, "pose")
        est_group = g(mv, "est")
        est = est_group[EST_X:EST_OMEGA + 1]   # x, y, theta, vx, vy, omega
        des_group = g(mv, "des")
        des = des_group[DES_X:DES_OMEGA + 1]   # the same (then the tracking error)
        cmd = g(mv, "cmd")
        self.duties = g(mv, "duty")
        self.thrusts = g(mv, "thrust")
        n = self.thruster_layout.n
        first_valve = self.layout.index["valve_0"]
        self.valves = mv[first_valve:first_valve + n + 1]   # n valves, then the air bearing

        # Ports checked against their protocols here (flightsw.tick.ports), once.
        self._poses = require(poses, PoseSource, "Pipeline: poses")
        poses.attach(g(mv, "rx"))       # a source that counts its rejections counts here
        self._actuator = (require(actuator, Actuator, "Pipeline: actuator")
                          if actuator is not None else NullActuator())
        self._telemetry = (require(telemetry, TelemetrySink, "Pipeline: telemetry")
                           if telemetry is not None else NullTelemetry())

        unit = cfg.control.gain_length_unit_m
        which = controller or cfg.control.position
        self.estimator = make_estimator(cfg.estimator, self._pose, est_group, cfg.pose_limits)
        self.guidance = make_guidance(cfg.guidance, des_group, est)
        if which == "pd":
            self.position = PositionPD(cfg.control.pd, unit, est, des, cmd[CMD_FX:CMD_FY + 1])
        elif which == "sac":
            self.position = SAC(cfg.control.sac, unit, est, des, cmd[CMD_FX:CMD_FY + 1],
                                g(mv, "sac"))
        else:
            raise ValueError(f"Pipeline: controller: expected 'pd' or 'sac', got {which!r}")
        self.attitude = AttitudePD(cfg.control.attitude, est, des, cmd[CMD_TAU:CMD_TAU + 1])
        self.frame = TableToBody(est, cmd, g(mv, "body"))
        self.allocator = ThrusterAllocator(self.thruster_layout, g(mv, "body"),
                                           g(mv, "alloc"), self.thrusts, self.duties)
        act = cfg.actuator
        self.valve_command = ValveCommand(n, act.pwm_hz, act.min_on_time_s,
                                          cfg.thrusters.duty_max_percent, self.duties,
                                          self.valves)

        # Bound methods, looked up once.
        self._s_estimate = self.estimator.update
        self._s_guidance = self.guidance.update
        self._s_position = self.position.update
        self._s_attitude = self.attitude.update
        self._s_frame = self.frame.update
        self._s_allocate = self.allocator.update
        self._s_valves = self.valve_command.update
        self.monitor = None
        self._s_monitor = self._no_monitor
        self._poll = self._poses.poll
        self._write_valves = self._actuator.write
        self._write_telemetry = self._telemetry.write
        self.stages = (
            ("clock", self._s_clock),
            ("pose", self._s_pose),
            ("estimate", self._s_estimate),
            ("guidance", self._s_guidance),
            ("position", self._s_position),
            ("attitude", self._s_attitude),
            ("frame", self._s_frame),
            ("allocate", self._s_allocate),
            ("monitor", self._call_monitor),
            ("valves", self._s_valves),
            ("actuate", self._s_actuate),
            ("telemetry", self._s_telemetry),
        )
        self.reset()

    @property
    def controller(self) -> str:
        return self.position.name

    def group(self, name: str) -> memoryview:
        """The memoryview of group ``name`` of this pipeline's record (see
        :data:`flightsw.tick.record.GROUPS`; also "thrust", "duty", "valve"), indexed
        with the offsets :func:`flightsw.tick.record.offsets` gives. A new view each
        call: take it once, at construction, never per tick."""
        return self.layout.group(self._mv, name)

    def reset(self) -> None:
        """Prepare a new run: zero the record, forget the last pose."""
        v = self.values
        v[:] = 0.0
        self._poses.reset()
        self.estimator.reset()
        self.guidance.reset()
        self.position.reset()
        self.attitude.reset()
        self.allocator.reset()
        self.valve_command.reset()
        self.started = False

    def _start(self, t: float) -> None:
        est = self.values
        i = self.layout.index
        x0 = float(est[i["est_x"]])
        y0 = float(est[i["est_y"]])
        self.guidance.start(t, x0, y0)
        self.position.start(t, x0, y0)
        self.started = True

    def set_monitor(self, monitor) -> None:
        """Watch the run with ``monitor`` (``update(t)`` every tick, before valves)."""
        self.monitor = monitor
        self._s_monitor = monitor.update if monitor is not None else self._no_monitor

    def _no_monitor(self, t: float) -> None:
        pass

    def _call_monitor(self, t: float) -> None:
        self._s_monitor(t)

    # Stages of the pipeline itself, and those that talk to ports.
    def _s_clock(self, t: float) -> None:
        self._time[TIME_T] = t

    def _s_pose(self, t: float) -> None:
        self._poll(self._pose)

    def _s_actuate(self, t: float) -> None:
        self._write_valves(self.valves)

    def _s_telemetry(self, t: float) -> None:
        self._write_telemetry(self.record)

    def tick(self, t: float) -> None:
        """Run one tick at tick time ``t`` (s since the run started)."""
        self._s_clock(t)
        self._s_pose(t)
        self._s_estimate(t)
        if not self.started:
            if not self.estimator.ready:
                self._s_monitor(t)
                self._s_valves(t)
                self._s_actuate(t)
                self._s_telemetry(t)
                return
            self._start(t)
        self._s_guidance(t)
        self._s_position(t)
        self._s_attitude(t)
        self._s_frame(t)
        self._s_allocate(t)
        self._s_monitor(t)
        self._s_valves(t)
        self._s_actuate(t)
        self._s_telemetry(t)
