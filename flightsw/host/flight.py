"""``flightsw run``: the platform's real-time host, and the one place its real ports are
wired: the clock, the UDP pose source, the valves, the telemetry (live stream and
onboard log), the pipeline, its safety monitor and the fixed-rate loop.

Order matters and is fixed here:

1. the actuator is made first: every valve driven closed before anything else;
2. with the real-time set-up, bounded thread stacks and one malloc arena before any
   thread starts (flightsw.host.rtsetup.prepare_threads); the pose socket, the
   telemetry (its log writer's thread), the pipeline and its monitor;
3. signal handlers (SIGTERM, SIGINT: a SAFE request acted on at the next tick;
   SIGUSR1: an abort, the same with the abort fault; SIGUSR2: the daemon's link-loss
   failsafe, with the link_lost fault; SIGALRM: the tick watchdog's interrupt), the tick watchdog (flightsw.host.watchdog), the real-time set-up, the GC
   paused;
4. the loop runs ARMED -> RUNNING -> SAFE (flightsw.tick.safety);
5. whatever ended it (normal end, a fault, a signal, an exception in the tick, a tick
   the watchdog gave up on), the valves are closed, the memory read, the log flushed
   and fsynced, the status line (on a terminal) erased, and a summary is returned.
   Each step of the way out runs whatever the one before
   it raised, and what went wrong is in the summary (``cleanup_errors``): a full disk
   or a failing socket never costs the summary.

With ``status_fd`` (the platform daemon's pipe) the run reports on it, one byte each:
``R`` once its signal handlers are in place (an abort can be delivered), ``h`` every
0.1 s from the watchdog thread while no tick is stuck (the daemon's heartbeat), ``E``
when the loop has ended and the valves are closed (the log is being closed).

Past a SIGKILL, the daemon (and systemd's ExecStopPost) run ``flightsw valves-off``,
and the PWM board's own 2 s watchdog closes the valves.

Requirements (tests/flightsw/host/test_flight.py): FLIGHT-1 every step of the way out
runs whatever the one before it raised, the valves first, and the summary says what
went wrong; FLIGHT-2 a full disk under the log ends no flight: the run flies to its
end and its summary counts what the log dropped; FLIGHT-3 the faults the safety
monitor raises itself from the record end the run as flightsw.tick.safety requires: a
NaN command closes every valve in its tick.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from flightsw.io.actuators import make_actuator
from flightsw.io.clock import LockstepClock, MonotonicClock, capture_offset_from_env
from flightsw.config import FlightConfig
from flightsw.wire import RELEASE_ENV
from flightsw.tick.pipeline import Pipeline
from flightsw.io.posein import RX_FIELDS, UdpPoseSource
from flightsw.tick.record import RecordLayout, offsets
from flightsw.host.rt import gc_paused
from flightsw.host.rtsetup import (format_memory, memory_status, minor_faults,
                                   prepare_threads, restore, setup_realtime,
                                   summary as rt_summary, thread_stacks)
from flightsw.tick.safety import Fault, SafetyMonitor, State
from flightsw.host.scheduler import RateLoop
from flightsw.host.steady import STEADY_START_S, mm_text
from flightsw.io.telemetry import LiveStream, LogWriter, Telemetry
from flightsw.host.watchdog import TickOverrun, TickWatchdog

__all__ = ["Flight", "new_run_id"]

_RUNNING, _SAFE = State.RUNNING, State.SAFE

# The loop's statistics, written into the record's "loop" group before every tick
# (offsets bound from the record: a field missing from the group fails at import).
(RECORD_T,) = offsets("time", "t")          # the record starts with its "time" group
LOOP_LATE, LOOP_COMPUTE_PREV, LOOP_COMPUTE_MAX, LOOP_SLIPS = offsets(
    "loop", "late", "compute_prev", "compute_max", "slips")


def new_run_id(controller: str) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + f"-{controller}"


class Flight:
    """One run of the platform.

    Args:
        cfg: the validated configuration.
        controller: "pd" or "sac" (default: ``control.position``).
        duration_s: run length once RUNNING (default ``run.duration_s``); None with
            ``until_stopped=True`` runs until a signal or a fault.
        clock, actuator, poses: ports to use instead of the real ones (tests, HIL).
            ``clock="lockstep"``: simulated time from the simulator's pose packets
            (flightsw.io.clock.LockstepClock); the log then holds no wall-clock time, so
            that the same simulation gives the same bytes.
        lockstep_timeout_s: with the lockstep clock, how long (real time) to wait for
            the simulator before ending the run in SAFE.
        log_dir: where the onboard log goes (default ``telemetry.log_dir``); False: no log.
        live: False: no live stream.
        realtime: apply the real-time set-up (SCHED_FIFO, mlockall, affinity).
        config_text: the configuration file's text, stored in the log header.
        status_fd: a pipe to report on (see the module docstring), or -1.
        status_line: show the run's state on stderr (a terminal: flightsw.host.status),
            from a thread of its own; the tick does nothing for it.
    """

    def __init__(self, cfg: FlightConfig, *, controller: str | None = None,
                 duration_s: float | None = None, until_stopped: bool = False,
                 clock=None, actuator=None, poses=None, log_dir=None, live: bool = True,
                 realtime: bool = True, run_id: str | None = None,
                 config_text: str | None = None, lockstep_timeout_s: float = 5.0,
                 telemetry_token: int = 0, status_fd: int = -1, status_line: bool = False,
                 busy_poll: bool = False):
        self.cfg = cfg
        # 1. Valves closed before anything else happens.
        self.actuator = actuator if actuator is not None else make_actuator(cfg)
        self.rt_steps = []
        try:
            if realtime:
                # before the log writer's thread starts (its stack, its malloc arena)
                self.rt_steps = prepare_threads(cfg.loop)
            self.controller = controller or cfg.control.position
            self.run_id = run_id or new_run_id(self.controller)
            self.lockstep = clock == "lockstep"
            if self.lockstep:
                self.poses = poses if poses is not None else UdpPoseSource(
                    cfg.pose, None, limits=cfg.pose_limits)
                self.clock = LockstepClock(self.poses.sock, cfg.period_s, lockstep_timeout_s,
                                           jump_s=cfg.pose.timeout_s + cfg.period_s,
                                           source=self.poses, busy_poll=busy_poll)
                self.poses.set_capture_clock(self.clock.capture_time)
            else:
                # the capture clock carries the injected offset (FLIGHTSW_CAPTURE_CLOCK_
                # OFFSET_S, as the daemon's clock answers do): pose.max_age_s judges
                # capture times on the clock the ground measured
                self.clock = clock if clock is not None else MonotonicClock(
                    capture_offset_from_env())
                self.poses = poses if poses is not None else UdpPoseSource(
                    cfg.pose, self.clock.capture_time, limits=cfg.pose_limits)
            layout = RecordLayout(len(cfg.thrusters.nozzle))
            live_stream = (LiveStream(layout, cfg.telemetry.host, cfg.telemetry.port,
                                      cfg.telemetry.rate_hz, cfg.loop.rate_hz,
                                      telemetry_token) if live else None)
            self.log_path = None
            log = None
            if log_dir is not False:
                folder = Path(log_dir if log_dir is not None else cfg.telemetry.log_dir)
                self.log_path = folder / f"{self.run_id}.fswlog"
                # the release the platform daemon ran this from (its id, through the
                # environment: a release built before the variable ignores it); "none"
                # for a run started by hand. LogWriter adds flightsw_version.
                header = {"run": self.run_id,
                          "release": os.environ.get(RELEASE_ENV) or "none",
                          "controller": self.controller, "rate_hz": cfg.loop.rate_hz,
                          "clock": "lockstep" if self.lockstep else "monotonic",
                          "config": config_text or ""}
                if self.lockstep:
                    header["started_utc"] = None
                log = LogWriter(self.log_path, layout, header,
                                block_records=cfg.telemetry.block_records)
            self.telemetry = Telemetry(live_stream, log)
            self.pipeline = Pipeline(cfg, self.poses, self.actuator, self.telemetry,
                                     controller=self.controller)
            if duration_s is None and not until_stopped:
                duration_s = cfg.run.duration_s
            self.duration = duration_s
            self.monitor = SafetyMonitor(cfg, self.pipeline, duration_s)
            self.pipeline.set_monitor(self.monitor)
            capacity = (int(duration_s * cfg.loop.rate_hz + cfg.pose.start_timeout_s
                            * cfg.loop.rate_hz) + 1000 if duration_s is not None else 1 << 18)
            self.loop = RateLoop(self.clock, cfg.loop.rate_hz,
                                 cfg.loop.busy_wait_us * 1e-6, min(capacity, 1 << 22))
        except BaseException:
            self.actuator.close()
            if realtime:
                restore()               # the thread stack size, as it was
            raise
        self.realtime = realtime
        self.status_fd = status_fd
        self.status_line = None
        if status_line:
            from flightsw.host.status import StatusLine

            idx = self.pipeline.layout.index
            self.status_line = StatusLine(self.monitor, self.pipeline.values, RECORD_T,
                                          idx["track_err"], f"{cfg.pose.bind}:{cfg.pose.port}",
                                          self.duration, cfg.pose.start_timeout_s)
        if status_fd >= 0:
            os.set_blocking(status_fd, False)     # a report never stops the loop
        # The watchdog's thread runs above the loop's SCHED_FIFO priority, when the loop
        # asks for one (and is allowed it): it must preempt a stuck loop on one CPU.
        wd_priority = min(99, cfg.loop.priority + 1) if realtime and cfg.loop.priority else 0
        self.watchdog = TickWatchdog(cfg.loop.watchdog_s, self.actuator.close,
                                     self._on_watchdog, heartbeat_fd=status_fd,
                                     priority=wd_priority)
        self._wd_begin = self.watchdog.begin
        self._wd_end = self.watchdog.end
        self._loop_group = self.pipeline.group("loop")     # taken once
        self._tick_pipeline = self.pipeline.tick
        # The flying phase's page faults (the summary's "memory"), taken when the state
        # changes: a comparison per tick, a getrusage per change. The rest of "memory"
        # (/proc/self/status: a file read, allocations) is read once the loop has ended,
        # off the tick's path, in the SAFE the loop ended in.
        self._state_seen = self.monitor.state
        self._faults_running = None      # (process, loop thread) at RUNNING
        self._faults_safe = None         # ... at SAFE
        self._memory = {}                # memory_status() after the loop
        self._thread_stacks = {}         # the flight's threads' stacks, once they run
        self.error: BaseException | None = None
        self.cleanup_errors: list[str] = []
        self.pose_kernel_drops: dict | None = None

    def abort(self) -> None:
        """Ask for SAFE (an abort command); acted on at the next tick."""
        self.monitor.request(Fault.ABORT)

    def _on_watchdog(self) -> None:
        # From the watchdog thread, after it closed the valves: SAFE at the next tick
        # the loop reaches (or at once, when the interrupt unwinds the stuck one).
        self.monitor.request(Fault.WATCHDOG)

    def _tick(self, t: float, late: float) -> bool:
        self._wd_begin()
        try:
            rec = self._loop_group
            loop = self.loop
            rec[LOOP_LATE] = late
            rec[LOOP_COMPUTE_PREV] = loop.last_compute
            rec[LOOP_COMPUTE_MAX] = loop.longest
            rec[LOOP_SLIPS] = loop.slips
            self.monitor.consecutive_slips = loop.consecutive_slips
            self._tick_pipeline(t)
            state = self.monitor.state
            if state is not self._state_seen:
                self._state_changed(state)
            return state is not _SAFE
        finally:
            self._wd_end()

    def _state_changed(self, state) -> None:
        self._state_seen = state
        # (the process's count taken around the thread's: it never reads fewer)
        if state is _RUNNING:
            self._faults_running = (minor_faults(), minor_faults(thread=True))
        elif state is _SAFE:
            thread = minor_faults(thread=True)
            self._faults_safe = (minor_faults(), thread)

    def _read_memory(self) -> None:
        self._memory = memory_status()

    def _report(self, byte: bytes) -> None:
        if self.status_fd >= 0:
            try:
                os.write(self.status_fd, byte)
            except OSError:
                pass                # the daemon is gone or behind: never the loop's problem

    def _step(self, what: str, fn, *args) -> None:
        """One step of the way out: whatever it raises is noted, and the next runs."""
        try:
            fn(*args)
        except BaseException as exc:     # noqa: BLE001 - every way out must go on
            self.cleanup_errors.append(f"{what}: {type(exc).__name__}: {exc}")

    def run(self) -> dict:
        """Fly; returns the summary (also when the run ends in SAFE by a fault)."""
        old = {}
        wd = self.watchdog

        def on_signal(signum, frame):
            # SIGUSR1 is the daemon's abort, SIGUSR2 its link-loss failsafe; SIGTERM and
            # SIGINT are a stop from outside
            self.monitor.request(Fault.ABORT if signum == signal.SIGUSR1 else
                                 Fault.LINK_LOST if signum == signal.SIGUSR2 else Fault.SIGNAL)

        def on_alarm(signum, frame):
            # The watchdog's interrupt: unwind the tick it gave up on (valves already
            # closed by its thread). Outside a stuck tick it means nothing.
            if wd.tripped and wd.in_tick:
                raise TickOverrun(f"tick stuck for more than {wd.timeout:g} s")

        for sig, handler in ((signal.SIGTERM, on_signal), (signal.SIGINT, on_signal),
                             (signal.SIGUSR1, on_signal), (signal.SIGUSR2, on_signal),
                             (signal.SIGALRM, on_alarm)):
            try:
                old[sig] = signal.signal(sig, handler)
            except ValueError:      # not the main thread: the owner handles signals
                pass
        # Without our SIGALRM handler an interrupt would kill the process: the
        # watchdog then only closes the valves and asks for SAFE.
        wd.interrupt = signal.SIGALRM in old
        self._report(b"R")
        try:
            wd.start()
            if self.status_line is not None:     # before SCHED_FIFO: it must not inherit it
                self.status_line.start()
            if self.realtime:
                self.rt_steps += setup_realtime(self.cfg.loop)
            self._thread_stacks = thread_stacks()      # (the log writer's, the watchdog's)
            with gc_paused():
                self.loop.run(self._tick)
        except TickOverrun:                 # the watchdog's: its fault is requested
            self.monitor.update(float(self.pipeline.values[RECORD_T]))
        except BaseException as exc:        # an exception in the tick
            self.error = exc
            self.monitor.request(Fault.EXCEPTION)
            self.monitor.update(float(self.pipeline.values[RECORD_T]))
        finally:
            # every way out: valves closed first, then each step whatever the last did
            self._step("watchdog", wd.stop)
            self._step("actuator", self.actuator.close)
            if self._state_seen is not _SAFE:     # ended outside a tick (an exception)
                self._step("memory", self._state_changed, _SAFE)
            self._step("memory", self._read_memory)
            self._report(b"E")
            self._step("telemetry", self.telemetry.close)
            # (a full disk: the log kept what fitted and counted the rest; say so)
            self.cleanup_errors.extend(f"telemetry: {e}" for e in self.telemetry.errors)
            # after the log is closed, so that a terminal that does not read could never
            # keep the log open (it does not wait now: flightsw.host.status); erased
            # before the summary is printed
            if self.status_line is not None:
                self._step("status line", self.status_line.stop)
            # (every port has these: flightsw.tick.ports, checked by the pipeline)
            self._step("pose source", self._read_kernel_drops, self.poses.kernel_drops)
            self._step("pose source", self.poses.close)
            if self.lockstep:
                self._step("clock", self.clock.close)
            if self.realtime:
                self._step("real-time set-up", restore)
            for sig, handler in old.items():
                self._step("signals", signal.signal, sig, handler)
        return self.summary()

    def _read_kernel_drops(self, fn) -> None:
        self.pose_kernel_drops = fn()

    def summary(self) -> dict:
        m = self.monitor
        v = self.pipeline.values
        idx = self.pipeline.layout.index
        stats = self.loop.stats()
        mem = dict(self._memory or memory_status())
        f0, f1 = self._faults_running, self._faults_safe
        mem["minor_faults"] = f1[0] - f0[0] if f0 and f1 else None
        mem["minor_faults_loop_thread"] = f1[1] - f0[1] if f0 and f1 else None
        mem["thread_stacks"] = self._thread_stacks
        out = {
            "run": self.run_id,
            "controller": self.controller,
            "state": State(m.state).name.lower(),
            "ended": m.ended,
            "guidance": self.cfg.guidance.kind,
            # the hold: ended on arrival within its tolerances (False: on duration)
            "settled": m.settled if self.cfg.guidance.kind == "hold" else None,
            "faults": Fault.names(m.faults),
            "error": repr(self.error) if self.error is not None else None,
            "running_s": (round(m.t_safe - m.t_running, 3)
                          if m.t_running is not None and m.t_safe is not None else 0.0),
            **stats,
            "pose": {name[3:]: int(v[idx[name]]) for name in RX_FIELDS},
            "pose_missing_ticks": int(v[idx["pose_missing"]]),
            # what the estimator made of the poses the source passed on
            "estimator": {"kind": self.cfg.estimator.kind,
                          "accepted": int(v[idx["pose_accepted"]]),
                          "repeated": int(v[idx["pose_repeated"]]),
                          "invalid": int(v[idx["pose_invalid"]]),
                          "gated": int(v[idx["pose_gated"]])},
            "force_saturated_ticks": int(v[idx["sat_force"]]),
            "tracking_error_max_mm": round(m.err_max * 1000.0, 3),
            "steady_max_mm": round(m.err_steady_max * 1000.0, 3) if m.err_steady_n else None,
            "steady_rms_mm": (round((m.err_steady_sq / m.err_steady_n) ** 0.5 * 1000.0, 3)
                              if m.err_steady_n else None),
            "log": str(self.log_path) if self.log_path else None,
            "log_dropped_records": (int(self.telemetry.log.dropped_records)
                                    if self.telemetry.log else 0),
            "log_error": self.telemetry.log.error if self.telemetry.log else None,
            "live_frames": int(self.telemetry.live.sent) if self.telemetry.live else 0,
            "actuator": {"sent": int(self.actuator.counters[0]),
                         "dropped": int(self.actuator.counters[1]),
                         "errors": int(self.actuator.counters[2])},
            "realtime": rt_summary(self.rt_steps),
            "memory": mem,
            "pose_filtering": self.poses.filtering,
            # how signed poses' tags are checked ("libcrypto", "hashlib", "off"); None:
            # not a network source
            "pose_signing": getattr(self.poses, "signing_backend", None),
            "pose_kernel_drops": self.pose_kernel_drops,
            "clock": "lockstep" if self.lockstep else type(self.clock).__name__,
            "watchdog": self.watchdog.summary(),
            "cleanup_errors": list(self.cleanup_errors),
        }
        return out


# The share of the poses refused by the Kalman filter's gate past which the summary
# warns that the configured pose noise is too low.
GATED_WARN_FRACTION = 0.01


def format_summary(s: dict) -> str:
    faults = ", ".join(s["faults"]) or "none"
    lines = [
        f"run {s['run']} ({s['controller']}): {s['state']}"
        + (" at the end of the run" if s["ended"] else "") + f", faults: {faults}",
        f"  ran {s['running_s']:.1f} s, {s['ticks']} ticks, {s['slips']} slips, longest tick "
        f"{s['longest_tick_us']:.0f} us",
    ]
    if "lateness_p50_us" in s:
        lines.append(f"  lateness p50 {s['lateness_p50_us']:.1f} us, p99 {s['lateness_p99_us']:.1f}"
                     f" us, p99.9 {s['lateness_p999_us']:.1f} us, max {s['lateness_max_us']:.1f} us")
        lines.append(f"  compute  p50 {s['compute_p50_us']:.1f} us, p99 {s['compute_p99_us']:.1f}"
                     f" us, max {s['compute_max_us']:.1f} us")
    p = s["pose"]
    rejected = sum(v for k, v in p.items() if k not in ("datagrams", "accepted", "superseded"))
    lines.append(f"  poses: {p['accepted']} accepted of {p['datagrams']} datagrams, "
                 f"{rejected} rejected, {s['pose_missing_ticks']} ticks without a new pose")
    e = s.get("estimator")
    if e:
        lines.append(f"  estimator ({e['kind']}): {e['accepted']} taken, {e['invalid']} "
                     f"implausible, {e['repeated']} repeated, {e['gated']} refused by the gate")
        judged = e["accepted"] + e["gated"]
        if judged and e["gated"] > GATED_WARN_FRACTION * judged:
            # a 6-sigma gate refuses 2e-9 of good poses: this many means the mocap is
            # noisier than estimator.position_noise_m says, and the filter then lets
            # its noise through (README, Estimator)
            lines.append(f"  warning: the gate refused {100.0 * e['gated'] / judged:.1f} % of "
                         f"the poses: the motion capture looks noisier than "
                         f"estimator.position_noise_m / attitude_noise_rad; measure it with "
                         f"flightsw log noise {s['log'] or 'LOG'}")
    if s["steady_max_mm"] is not None:
        lines.append(f"  tracking error (from {STEADY_START_S:g} s): max "
                     f"{mm_text(s['steady_max_mm'])}, RMS {mm_text(s['steady_rms_mm'])}")
    elif s["running_s"]:        # (hil's words for the same: flightsw.host.steady)
        lines.append(f"  tracking error: max {mm_text(None)}")
    if s["log"]:
        lines.append(f"  log: {s['log']}" + (f" ({s['log_dropped_records']} records dropped)"
                                             if s["log_dropped_records"] else ""))
    rt = [f"{k} {'on' if v['ok'] else 'off'}" for k, v in s["realtime"].items()]
    if rt:
        lines.append("  real-time: " + ", ".join(rt))
    mem = s.get("memory") or {}
    if mem:
        lines.append("  " + format_memory(mem, "while flying"))
    wd = s.get("watchdog") or {}
    if wd.get("tripped"):
        lines.append(f"  watchdog: a tick stuck for {wd['stuck_s'] * 1000:.1f} ms"
                     + (f" in {wd['where']}" if wd.get("where") else "")
                     + f"; valves closed by the watchdog in {wd['close_s'] * 1000:.2f} ms")
    if s["error"]:
        lines.append(f"  error: {s['error']}")
    for e in s.get("cleanup_errors") or ():
        lines.append(f"  on the way out: {e}")
    return "\n".join(lines)

