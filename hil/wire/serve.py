"""``hil serve``: the simulated plant as a separate process, on the far side of the
flight code's sockets and serial port.

It stands in for the motion-capture relay (pose packets over UDP, :mod:`hil.wire.mocap`)
and for the PWM board (valve frames over a serial port or UDP, :mod:`hil.wire.board`),
models the valves (ideal, or PWM with the flight configuration's frequency,
:mod:`hil.model.valves`), flies the scenario's plant (:mod:`hil.model.plant`) and records the true
state for scoring, in a log of the onboard-log format.

Two timings:

- **real time**: a 500 Hz loop on the wall clock (flightsw's own scheduler); the plant
  steps by the time that passed, the board applies frames as they come;
- **lockstep** (PX4's): each tick the shim sends a pose stamped with the simulated
  time, waits for the flight code's valve frame answering it (the flight process runs
  ``flightsw run --clock lockstep``: one tick per pose), and only then steps the plant.
  The first pose is repeated until answered (the flight process may still be
  starting). Nothing here depends on the wall clock, so the same seed gives the same
  bytes in both logs. A flight process that stops answering is reported after
  ``answer_timeout_s`` of real time, not waited on forever; and without an answer
  there is no step. For lockstep the valve frames must go out every tick
  (``actuator.*.rate_hz`` = ``loop.rate_hz``).

**Flights back to back** (lockstep, ``flights`` > 1: ``hil serve --flights N``): the
world stays between them, the plant where the last flight left it, frozen (no flight,
no tick), as a campaign on a real table needs (the return to the start, then the
next trial): a flight has ended with its frame of SAFE (the air bearing off), or when
it stops answering (``answer_timeout_s``); the next starts when a frame with the air bearing on answers
its first pose, repeated until then for up to ``start_timeout_s`` (frames with it off
are a flight going or one starting; ``safety.air_bearing_in_safe`` true is refused in
this mode). ``duration_s`` caps each flight. Each flight's clock starts at
0 (a lockstep flight ticks on its poses' stamps, from its first), and so does the
scenario's: a scheduled perturbation (eq. 4.3's, the fan) starts again in every
flight, the returns too, where a lab's operator would stop the fan. A campaign's
statistics come from ``hil campaign``; this is for the ground's machinery, best with
the scenarios without a schedule (nominal, unknown mass).

In lockstep a pose dropout is sent as packets flagged untracked (the flight code's
time moves on, its pose does not); in real time it may also be silence.

**By hand** (``hil serve`` in one terminal, ``flightsw run`` in another: the
simulator first with any wait between them, or the flight first with the simulator
started within the flight's ``pose.start_timeout_s``): the flight process's run lasts
``run.duration_s`` from its first pose, after it waited ARMED up to
``pose.start_timeout_s``; the simulator cannot know that duration (its configuration
may not be the flight's) nor when the other terminal starts. So in real time, with
``start_on_frame`` and ``until_flight_ends`` (what ``hil serve`` uses):

- the shim's clock, and with it the scenario (its time origin, its perturbation), starts
  at the flight code's first valve frame with the air bearing on: its loop sends one
  every ``actuator.*.rate_hz`` period from ARMED on (air bearing on, valves closed), so
  a flight that is already waiting is seen at once and one still starting is waited
  for (as long as it takes, or ``start_timeout_s``); the closed frames of a
  ``flightsw valves-off`` or of an actuator being made (air bearing off) start nothing;
- it then serves until the flight has ended: no frame for the board's watchdog
  (2 s) plus 0.5 s, whatever either configuration says the duration is (a frame a
  period is the flight loop's own sign of life, ARMED, RUNNING or in a pose dropout);
  or until :meth:`Shim.stop` (SIGINT, SIGTERM); a ``duration_s`` given is a cap
  counted from the first frame, plus ``FLIGHT_START_MARGIN_S`` for the time between
  that frame and the flight's first pose.

A poses-first design (counting from the shim's own start) ended the recipe in
``pose_timeout``: the simulator stopped sending before the flight's duration was up.
"""

from __future__ import annotations

import array
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from flightsw.config import FlightConfig
from flightsw.tick import Field
from flightsw.io import LogWriter

from hil.wire.board import Board
from hil.model.metrics import TrackingMetrics, tracking_error, tracking_metrics
from hil.wire.mocap import Relay
from hil.lockstep.runner import make_plant
from hil.model.scenario import PoseNoise, Scenario
from hil.model.valves import make_valves

__all__ = ["Shim", "ShimResult", "ShimLayout", "FLIGHT_START_MARGIN_S"]

# Real time, started on the flight's first frame with the air bearing on: the flight's
# run counts its duration from its first pose, which comes after that frame by the
# shim's own start (milliseconds, more in a stall) and by any silence of the motion
# capture at the start (a dropout from 0 s). A capped shim flies this much longer than
# the duration it was given, so that a flight capped at the same duration still gets
# poses to its end (0 ended such a flight in pose_timeout: tests/e2e/test_two_terminals.py).
FLIGHT_START_MARGIN_S = 2.0


class ShimLayout:
    """The fields of the shim's log: one record per tick (RecordLayout's interface)."""

    def __init__(self, n: int):
        f = [Field("t", "s", "simulated time"),
             Field("true_x", "m", "true position"), Field("true_y", "m", "true position"),
             Field("true_theta", "rad", "true attitude"),
             Field("true_vx", "m/s", "true velocity"), Field("true_vy", "m/s", "true velocity"),
             Field("true_omega", "rad/s", "true rate"),
             Field("force_x", "N", "table-frame force on the plant in the tick"),
             Field("force_y", "N", "table-frame force on the plant in the tick"),
             Field("force_tau", "N m", "torque on the plant in the tick"),
             Field("error_m", "m", "tracking error of the true position, eq. (4.4)"),
             Field("pose_sent", "1", "1 if a pose packet went out this tick"),
             Field("pose_tracked", "1", "1 if it was flagged tracked"),
             Field("frames", "count", "valve frames decoded so far"),
             Field("bad_frames", "count", "candidate frames rejected so far"),
             Field("watchdog_trips", "count", "times the 2 s board watchdog closed the valves")]
        f += [Field(f"valve_{i}", "%", f"duty in force for valve {i}") for i in range(n)]
        f.append(Field("air_bearing", "1", "1 when the air bearing is on"))
        self.fields = tuple(f)
        self.names = tuple(x.name for x in f)
        self.index = {name: i for i, name in enumerate(self.names)}
        self.size = len(f)
        self.n_nozzles = n

    def new_buffer(self) -> array.array:
        return array.array("d", bytes(8 * self.size))


@dataclass
class ShimResult:
    t: np.ndarray                  # (N,) s
    true: np.ndarray               # (N, 6)
    error_m: np.ndarray            # (N,)
    metrics: TrackingMetrics
    ticks: int
    wall_s: float
    ended: str                     # "duration", "no answer at tick k", "flight ended", "stopped"
    frames: int
    bad_frames: int
    skipped_bytes: int
    watchdog_trips: int
    poses_sent: int
    untracked_sent: int
    log: Path | None
    valves: np.ndarray = field(default=None)   # (N, n+1) command in force per tick
    # flights back to back: how each ended and its ticks ([] for one flight)
    flights: list = field(default_factory=list)


class Shim:
    """One simulated platform on the wire.

    Args:
        cfg: the flight configuration the platform runs (nozzles, loop rate, PWM).
        scenario: the plant.
        board: the valves' end of the transport (made by the caller, so that its pty
            path or port can go into the flight configuration first).
        platform: (host, port) the pose packets go to.
        timing: "lockstep" or "realtime"; valves: "ideal" or "pwm".
        duration_s: simulated seconds (default: the scenario's).
        latency_s, noise, drop, dropouts, dropout_silent: the relay's imperfections.
        log: path of the shim's log (the true state every tick), or None.
        answer_timeout_s: lockstep: real seconds to wait for an answer.
        alive: a callable that says whether the flight process still runs.
        start_timeout_s: real seconds to wait for the flight code's first frame (None:
            until :meth:`stop`).
        start_on_frame: real time: start the clock at the flight's first frame (see
            the module docstring), not at once.
        until_flight_ends: real time: serve until the flight's frames stop (board
            watchdog + 0.5 s); ``duration_s`` (None: no cap) then caps the run at
            ``duration_s + FLIGHT_START_MARGIN_S``.
        mocap: makes the motion capture's end from the imperfections' keywords
            (latency_s, noise, drop, dropouts, dropout_silent, seed, period_s): a
            vendor's protocol (:mod:`hil.wire.vendor`), or a pose relay of the caller's
            (signing); None: :class:`hil.wire.mocap.Relay` to ``platform``. In lockstep
            the shim waits (``start_timeout_s``) for its client if it has
            ``wait_client`` (a NatNet client's NAT_CONNECT, SPOT's first request).

    ``ticks`` counts the ticks done so far and ``ticks_total`` the planned ones (None
    without a cap), for a progress display in another thread.
    """

    def __init__(self, cfg: FlightConfig, scenario: Scenario, board: Board,
                 platform: tuple[str, int], *, timing: str = "lockstep",
                 valves: str = "ideal", duration_s: float | None = None,
                 latency_s: float = 0.0, noise: PoseNoise | None = None, drop: float = 0.0,
                 dropouts=(), dropout_silent: bool = False, seed: int = 0,
                 log: str | Path | None = None, answer_timeout_s: float = 10.0,
                 alive: Callable[[], bool] | None = None, substeps: int | None = None,
                 start_timeout_s: float | None = 60.0, start_on_frame: bool = False,
                 until_flight_ends: bool = False, mocap: Callable | None = None,
                 flights: int = 1):
        if timing not in ("lockstep", "realtime"):
            raise ValueError(f"Shim: timing: expected 'lockstep' or 'realtime', got {timing!r}")
        if flights < 1 or (flights > 1 and timing != "lockstep"):
            raise ValueError(f"Shim: flights: expected 1, or more in lockstep, got {flights!r} "
                             f"({timing})")
        if flights > 1 and cfg.safety.air_bearing_in_safe:
            # a flight's end is its frame with the air bearing off: with it kept on in
            # SAFE, one would end only on the answer time-out, and a next flight's
            # frames could be taken for the last one's answers
            raise ValueError("Shim: flights: expected 1 with safety.air_bearing_in_safe "
                             f"true (a flight's end is its frame with the air bearing "
                             f"off), got {flights!r}")
        self.flights = int(flights)
        self.flight_ends: list = []
        self.cfg = cfg
        self.scenario = scenario
        self.board = board
        self.timing = timing
        self.dt = cfg.period_s
        self.until_flight_ends = until_flight_ends and timing == "realtime"
        self.start_on_frame = start_on_frame and timing == "realtime"
        if self.flights > 1:
            self.duration = math.inf if duration_s is None else duration_s
        elif self.until_flight_ends:
            self.duration = (None if duration_s is None
                             else duration_s + FLIGHT_START_MARGIN_S)
        else:
            self.duration = duration_s if duration_s is not None else scenario.duration(cfg)
        max_thrust = [nz.max_thrust_n * scenario.thrust_scale for nz in cfg.thrusters.nozzle]
        self.valve_model = make_valves(valves, max_thrust, cfg.actuator.pwm_hz)
        if substeps is None:
            substeps = 1
        self.plant = make_plant(cfg, scenario, self.valve_model, substeps)
        self.plant.floating = False          # until the board says the air bearing is on
        n = noise if noise is not None else scenario.pose_noise
        sigma = (n.position_m[0], n.position_m[1], n.attitude_rad) if n else (0.0, 0.0, 0.0)
        imperfect = dict(latency_s=latency_s, noise=sigma,
                         drop=drop if timing == "realtime" else 0.0, dropouts=dropouts,
                         dropout_silent=dropout_silent and timing == "realtime",
                         seed=(n.seed if n else 0) + seed, period_s=self.dt)
        self.relay = (Relay(platform, cfg.pose.body_id, **imperfect) if mocap is None
                      else mocap(**imperfect))
        self.layout = ShimLayout(board.n)
        self.log_path = Path(log) if log is not None else None
        self.answer_timeout = answer_timeout_s
        self.start_timeout = math.inf if start_timeout_s is None else start_timeout_s
        self.alive = alive or (lambda: True)
        self._stop = False
        self.ticks = 0
        self.ticks_total: int | None = None

    def stop(self) -> None:
        self._stop = True

    # -- shared per-tick work --------------------------------------------------------

    def _apply_board(self) -> None:
        cmd = self.board.latest
        n = self.board.n
        self.valve_model.command(0.0, cmd)
        self.plant.floating = cmd[n] >= 0.5

    def _record(self, rec, values, k: int, t: float, sent: bool, tracked: bool) -> None:
        s = self.plant.state
        rec[0] = t
        rec[1:7] = s
        f = self.plant.force
        rec[7] = f[0]
        rec[8] = f[1]
        rec[9] = f[2]
        c, r = self.cfg.guidance.center_m, self.cfg.guidance.radius_m
        rec[10] = abs(r - math.hypot(s[0] - c[0], s[1] - c[1]))
        rec[11] = 1.0 if sent else 0.0
        rec[12] = 1.0 if tracked else 0.0
        rec[13] = self.board.frames
        rec[14] = self.board.bad_frames
        rec[15] = self.board.watchdog_trips
        cmd = self.board.latest
        for i, v in enumerate(cmd):
            rec[16 + i] = v
        values[k] = rec

    # -- the two timings ---------------------------------------------------------------

    def run(self) -> ShimResult:
        # n_ticks None: no cap (until the flight ends); the rows then grow as needed
        n_ticks = (None if self.duration is None or self.flights > 1
                   else int(round(self.duration / self.dt)) + 1)
        self.ticks_total = n_ticks
        values = np.zeros((n_ticks or 90_000, self.layout.size))
        rec = self.layout.new_buffer()
        log = None
        if self.log_path is not None:
            header = {"run": self.log_path.stem, "role": "hil shim",
                      "scenario": self.scenario.name, "timing": self.timing,
                      "valves": self.valve_model.name, "rate_hz": self.cfg.loop.rate_hz}
            if self.timing == "lockstep":
                header["started_utc"] = None
            log = LogWriter(self.log_path, self.layout, header, block_records=250)
        t0 = time.perf_counter()
        try:
            if self.timing == "lockstep" and self.flights > 1:
                k, values, ended = self._lockstep_flights(values, rec, log)
            elif self.timing == "lockstep":
                k, ended = self._lockstep(n_ticks, values, rec, log)
            elif self.start_on_frame and not self._wait_flight():
                k, ended = 0, "stopped" if self._stop else "no frame from the flight code"
            else:
                t0 = time.perf_counter()        # (the wait for the flight is not the run's)
                k, values, ended = self._realtime(n_ticks, values, rec, log)
        finally:
            if log is not None:
                log.close()
            self.relay.close()
        wall = time.perf_counter() - t0
        values = values[:k]
        t = values[:, 0]
        true = values[:, 1:7]
        c, r = self.cfg.guidance.center_m, self.cfg.guidance.radius_m
        err = tracking_error(true[:, 0], true[:, 1], c, r)
        b = self.board
        return ShimResult(t=t, true=true, error_m=err, metrics=tracking_metrics(t, err),
                          ticks=k, wall_s=wall, ended=ended, frames=b.frames,
                          bad_frames=b.bad_frames, skipped_bytes=b.skipped_bytes,
                          watchdog_trips=b.watchdog_trips, poses_sent=self.relay.sent,
                          untracked_sent=self.relay.untracked, log=self.log_path,
                          valves=values[:, 16:], flights=list(self.flight_ends))

    def _wait_flight(self) -> bool:
        """Real time, by hand: wait for a frame with the air bearing on (a flight loop
        running: ARMED or later); True once one came, False on stop() or the start
        timeout."""
        board = self.board
        deadline = time.monotonic() + self.start_timeout
        while not self._stop:
            board.wait(0.05)
            board.poll(0.0)
            if board.frames and board.latest[board.n] >= 0.5:
                return True
            if time.monotonic() > deadline:
                return False
        return False

    def _wait_answer(self, before: int, t: float, resend: bool,
                     timeout: float | None = None) -> bool:
        """Lockstep: wait for a frame beyond the first ``before``; True if one came."""
        board = self.board
        deadline = time.monotonic() + (self.answer_timeout if timeout is None else timeout)
        next_resend = time.monotonic() + 0.05
        quiet = 0
        while board.frames <= before:
            if board.wait(0.05):
                board.poll(t)
                if board.frames > before:
                    break
                quiet += 1                      # bytes, but no frame (garbage)
                if quiet < 20:
                    continue
            quiet = 0
            # silence (or only garbage): is there still someone to wait for?
            if time.monotonic() > deadline or self._stop:
                return False
            if not self.alive():
                board.poll(t)                    # whatever it said before it went
                return board.frames > before
            board.poll(t)
            if resend and board.frames <= before and time.monotonic() > next_resend:
                self.relay.resend_last()
                next_resend = time.monotonic() + 0.05
        return True

    def _lockstep(self, n_ticks, values, rec, log):
        board = self.board
        plant = self.plant
        dt = self.dt
        # The flight process is up once its actuator has sent the closed frame.
        start = time.monotonic()
        if not self._wait_answer(0, 0.0, resend=False, timeout=self.start_timeout):
            return 0, "stopped" if self._stop else "no frame from the flight code"
        # A vendor's protocol: its client (the ground relay) must be there before the
        # first frame, which would otherwise go to nobody (the flight's first pose
        # would then never come).
        wait_client = getattr(self.relay, "wait_client", None)
        if wait_client is not None:
            left = self.start_timeout - (time.monotonic() - start)
            while not wait_client(min(max(left, 0.0), 0.1)):
                left = self.start_timeout - (time.monotonic() - start)
                if self._stop or left <= 0.0:
                    return 0, ("stopped" if self._stop
                               else "no motion-capture client came")
        relay = self.relay
        k = 0
        t = 0.0
        if n_ticks > 0:
            s = plant.state
            before = board.frames
            sent = relay.send(t, s[0], s[1], s[2])
            tracked = sent and not relay.in_dropout(t)
        while k < n_ticks:
            if not self._wait_answer(before, t, resend=(k == 0)):
                ended = "flight ended" if not self.alive() else f"no answer at tick {k}"
                return k, ended
            self._apply_board()
            plant.step(t, dt)
            # The next tick's pose goes out before this tick is recorded: the flight
            # computes its tick while the shim records (the round trip is the wait)
            if k + 1 < n_ticks:
                t_next = (k + 1) * dt
                before = board.frames
                try:
                    sent_next = relay.send(t_next, s[0], s[1], s[2])
                except BaseException:
                    # this tick was flown (its command applied, the plant stepped):
                    # on record before the failure goes on up
                    self._record(rec, values, k, t, sent, tracked)
                    if log is not None:
                        log.append(rec)
                    self.ticks = k + 1
                    raise
                tracked_next = sent_next and not relay.in_dropout(t_next)
            self._record(rec, values, k, t, sent, tracked)
            if log is not None:
                log.append(rec)
            k += 1
            self.ticks = k
            if k < n_ticks:
                t, sent, tracked = t_next, sent_next, tracked_next
        return k, "duration"

    def _lockstep_flights(self, values, rec, log):
        """Lockstep, ``self.flights`` flights one after the other on one world (module
        docstring); each ends when it stops answering, or at ``duration_s``."""
        board = self.board
        plant = self.plant
        dt = self.dt
        n = board.n
        cap = self.duration
        k = 0
        ended = "duration"
        for flight in range(self.flights):
            k_start = k
            why = "duration"
            while (k - k_start) * dt < cap:
                # each flight's clock (its pose stamps, the scenario's time) from 0: a
                # lockstep flight's ticks are its poses' stamps, from its first
                t = (k - k_start) * dt
                s = plant.state
                before = board.frames
                sent = self.relay.send(t, s[0], s[1], s[2])
                tracked = sent and not self.relay.in_dropout(t)
                if k == k_start:
                    answered = self._flight_start(t)
                    if not answered:
                        why = "stopped" if self._stop else "no frame from the flight code"
                        break
                elif not self._wait_answer(before, t, resend=False):
                    why = "stopped" if self._stop else "flight ended"
                    break
                self._apply_board()
                plant.step(t, dt)
                self._record(rec, values, k, k * dt, sent, tracked)   # (the world's time)
                if log is not None:
                    log.append(rec)
                k += 1
                self.ticks = k
                if k == values.shape[0]:
                    values = np.concatenate([values, np.zeros_like(values)])
                if board.latest[n] < 0.5:
                    # SAFE's frame (the air bearing off): the flight is over. No pose
                    # more: one stamped late in this flight could reach the next (the
                    # pose sockets share the port, SO_REUSEPORT, and the two processes
                    # overlap for a moment), and be its next tick's time
                    why = "flight ended"
                    break
            if k == k_start:                     # no flight came
                if flight == 0:
                    return 0, values, why
                ended = why
                break
            self.flight_ends.append({"ended": why, "ticks": k - k_start})
            ended = why
            if self._stop:
                ended = "stopped"
                break
        return k, values, ended

    def _flight_start(self, t: float) -> bool:
        """Flights back to back: the first pose of a flight (sent) repeated every 50 ms
        until a frame with the air bearing on answers it (the new flight's ARMED
        tick; the frames with it off are the last flight's going and the new one's
        actuator being made), for up to ``start_timeout_s``."""
        board = self.board
        n = board.n
        deadline = time.monotonic() + self.start_timeout
        next_resend = time.monotonic() + 0.05
        seen = board.frames
        while not self._stop:
            board.wait(0.05)
            board.poll(t)
            if board.frames > seen:
                seen = board.frames
                if board.latest[n] >= 0.5:
                    return True
            now = time.monotonic()
            if now > deadline:
                return False
            if now > next_resend:
                self.relay.resend_last()
                next_resend = now + 0.05
        return False

    def _realtime(self, n_ticks, values, rec, log):
        from flightsw.io import MonotonicClock
        from flightsw.host import RateLoop

        board = self.board
        plant = self.plant
        state = {"k": 0, "t_prev": 0.0, "ended": "duration", "values": values}
        clock = MonotonicClock()
        loop = RateLoop(clock, self.cfg.loop.rate_hz,
                        capacity=n_ticks + 10 if n_ticks is not None else 1 << 18)
        quiet_s = board.watchdog_s + 0.5

        def tick(t, late):
            k = state["k"]
            if n_ticks is not None and k >= n_ticks:
                return False
            if k >= len(state["values"]):       # no cap: twice the rows (rarely)
                state["values"] = np.concatenate([state["values"],
                                                  np.zeros_like(state["values"])])
            if self._stop:
                state["ended"] = "stopped"
                return False
            if k % 50 == 0 and k and state.get("t_dead") is None and not self.alive():
                state["t_dead"] = t
            # After the flight process has gone, fly on past the board's watchdog
            # (a real board would), then stop.
            if state.get("t_dead") is not None and t - state["t_dead"] > board.watchdog_s + 0.5:
                state["ended"] = "flight ended"
                return False
            board.poll(t)
            # Served by hand: the flight has ended when its frames stop (it sends one
            # every period while its loop runs, whatever its state).
            if (self.until_flight_ends and board.last_frame_t is not None
                    and t - board.last_frame_t > quiet_s):
                state["ended"] = "flight ended"
                return False
            self._apply_board()
            if k:
                plant.step(state["t_prev"], t - state["t_prev"])
            state["t_prev"] = t
            s = plant.state
            sent = self.relay.send(t, s[0], s[1], s[2], stamp=time.time())
            tracked = sent and not self.relay.in_dropout(t)
            self._record(rec, state["values"], k, t, sent, tracked)
            if log is not None:
                log.append(rec)
            state["k"] = k + 1
            self.ticks = k + 1
            return True

        loop.run(tick)
        self.loop_stats = loop.stats()
        return state["k"], state["values"], state["ended"]
