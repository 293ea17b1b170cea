"""The in-process lockstep runner: the flight pipeline and the plant, tick by tick.

On a virtual clock ``t_k = k dt`` (dt = the flight configuration's loop period), every
tick:

1. the plant's pose at ``t_k`` (x, y, theta only, theta wrapped into (-pi, pi] as a
   motion-capture system sends it, plus the scenario's noise) goes to the pipeline as
   a pose packet would: sequence number ``k + 1``, capture time ``t_k``;
2. the pipeline runs one tick (``Pipeline.tick(t_k)``), exactly the code that flies,
   with its safety monitor (flightsw.tick.safety) in place, as on every host;
3. what its valves stage commands (the record's ``valve_<i>``, then the air bearing)
   goes through its actuator port, :class:`PlantValves`, to the valve model and the
   plant (as ``hil serve`` applies a valve frame), and the plant steps to ``t_{k+1}``.
   A fault closes the valves (and lands the platform unless
   ``safety.air_bearing_in_safe``) in the tick it is raised, here as in flight.

The valve model is ideal (thrust = duty x F_max, the thesis' simulations), so the
valves stage runs as ``hil bench-run`` runs it for ideal valves
(hil.bench.wire.bench_config): PWM at the loop rate, no minimum on-time
(:func:`ideal_valves_config`); it then passes allocation's duties on tick by tick.

With numba (the ``sim`` extra) steps 1 and 3 and the recording run compiled
(hil.model.compiled: its pose source and actuator port stand in for LockstepPoses
and PlantValves, one call per tick does the rest), the same numbers to the bit.

This is PX4's lockstep: the simulator steps only after the flight code has answered.
Time series go into arrays allocated before the run; the cyclic GC is off during it.

Requirements (tests/hil/test_runner.py): RUN-1 deterministic (same inputs, identical
arrays); RUN-2 the flight code receives only x, y, theta; RUN-3 gc does not run
during a run; RUN-4 the plant receives exactly what the valves stage commands, and a
fault closes the valves.
"""

from __future__ import annotations

import array
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from flightsw.config import FlightConfig, with_overrides
from flightsw.tick import ActuatorBase, Fault, Pipeline, SafetyMonitor, State
from flightsw.tick import LockstepPoses, RecordLayout
from flightsw.host import gc_paused

from hil.model import compiled
from hil.model.metrics import TrackingMetrics, tracking_error, tracking_metrics
from hil.model.fan import Fan
from hil.model.plant import Perturbation, Plant
from hil.model.scenario import PoseNoise, Scenario
from hil.model.valves import IdealValves

__all__ = ["RunResult", "run_scenario", "TRUE_STATE_NAMES", "make_plant", "PlantValves",
           "ideal_valves_config"]

TRUE_STATE_NAMES = ("x", "y", "theta", "vx", "vy", "omega")
_TWO_PI = 2.0 * math.pi


@dataclass
class RunResult:
    """One simulated run.

    Attributes (N = number of ticks):
        scenario, controller: what ran
        dt: tick period, s
        t: (N,) tick times, s
        true: (N, 6) plant state at each tick time (x m, y m, theta rad, vx, vy m/s,
              omega rad/s), before that tick's command acts
        force: (N, 3) table-frame force and torque on the plant during the tick
               (nozzles and perturbation; N, N, N m)
        record: (N, W) the pipeline's tick records; columns ``names``
        names: record field names
        error_m: (N,) tracking error R_e, eq. (4.4), of the true position, m
        metrics: transient and steady-state statistics of error_m
        wall_s: wall-clock time of the loop, s
        info: ``impulse_ns`` (the nozzles' total impulse, N s), ``state`` and
              ``faults`` (the safety monitor's at the end: "running" unless a fault
              ended the run; fault names), ``t_safe`` (tick time of SAFE, or None),
              ``engine`` (what flew the world: "compiled" or "python"), with
              ``time_ticks`` ``tick_s``
    """

    scenario: Scenario
    controller: str
    dt: float
    t: np.ndarray
    true: np.ndarray
    force: np.ndarray
    record: np.ndarray
    names: tuple[str, ...]
    error_m: np.ndarray
    metrics: TrackingMetrics
    wall_s: float
    info: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        """A record column by field name, or a true-state column as ``true_<name>``."""
        if name.startswith("true_"):
            return self.true[:, TRUE_STATE_NAMES.index(name[5:])]
        return self.record[:, self.names.index(name)]

    def last(self, name: str) -> float:
        return float(self.column(name)[-1])


def make_plant(cfg: FlightConfig, scenario: Scenario, valves, substeps: int = 1) -> Plant:
    """The plant of ``scenario`` with the nozzles of ``cfg`` (true thrust scaled)."""
    noz = cfg.thrusters.nozzle
    pert = None
    if scenario.perturbation is not None:
        p = scenario.perturbation
        pert = Perturbation(p.amplitude_n, p.bias_n, p.period_s, p.direction_deg,
                            p.phase_deg, p.start_s)
    fan = None
    if scenario.fan is not None:
        # C and D are bearings about the circle's centre; the chaser's start bearing
        # orients the arc between them (which of the two it meets first)
        (cx, cy), (x0, y0) = cfg.guidance.center_m, scenario.initial_position_m
        fan = Fan(scenario.fan, cfg.guidance.center_m,
                  math.degrees(math.atan2(y0 - cy, x0 - cx)))
    plant = Plant(scenario.mass(cfg), scenario.inertia(cfg), scenario.slope(cfg),
                  [n.direction for n in noz], [n.position_m for n in noz], valves,
                  pert, substeps, external=fan)
    vx, vy = scenario.initial_velocity_mps
    plant.set_state(*scenario.initial_position_m, scenario.initial_attitude_rad, vx, vy,
                    math.radians(scenario.initial_rate_dps))
    return plant


class PlantValves(ActuatorBase):
    """The in-process host's actuator port: the plant's end of the valves.

    ``write(command)`` (the pipeline's actuate stage, every tick: the valves stage's n
    duties in %, then the air bearing) commands ``model`` at :attr:`t` and floats or
    lands ``plant``; ``close()`` closes every valve and lands it. ``counters``:
    commands taken, 0, 0.
    """

    def __init__(self, model, plant: Plant, n: int):
        self._command = model.command
        self._close = model.close
        self._plant = plant
        self._n = n
        self.t = 0.0                 # tick time of the next command, set by the host
        self.counters = array.array("d", bytes(24))

    def write(self, command) -> None:
        self._command(self.t, command)
        self._plant.floating = command[self._n] >= 0.5
        c = self.counters
        c[0] = c[0] + 1.0

    def close(self) -> None:
        self._close()
        self._plant.floating = False


def ideal_valves_config(cfg: FlightConfig) -> FlightConfig:
    """``cfg`` with the valves stage set for ideal valves, as ``hil bench-run`` sets it:
    PWM at the loop rate, no minimum on-time (the duties then go on tick by tick,
    clamped to [0, duty_max])."""
    return with_overrides(cfg, **{"actuator.pwm_hz": cfg.loop.rate_hz,
                                  "actuator.min_on_time_s": 0.0})


def _noise(noise: PoseNoise | None, n: int) -> tuple[list, list, list]:
    if noise is None:
        z = [0.0] * n
        return z, z, z
    rng = np.random.default_rng(noise.seed)
    sx, sy = noise.position_m
    # Drawn in one go, as Python floats: the loop then only indexes lists.
    return (rng.normal(0.0, sx, n).tolist(), rng.normal(0.0, sy, n).tolist(),
            rng.normal(0.0, noise.attitude_rad, n).tolist())


def _timed(tick, acc: list, _clock=time.perf_counter):
    """``tick`` timed: its seconds added to ``acc[0]`` (no allocation: a float)."""
    def timed(t: float) -> None:
        a = _clock()
        tick(t)
        acc[0] += _clock() - a
    return timed


def run_scenario(cfg: FlightConfig, scenario: Scenario, controller: str | None = None, *,
                 duration_s: float | None = None, pose_noise: PoseNoise | None = None,
                 substeps: int = 1, valves: str = "ideal",
                 latency_s: float = 0.0, pose_offsets=(), impulses=(),
                 progress: Callable[[int, int], None] | None = None,
                 engine: str = "auto", time_ticks: bool = False) -> RunResult:
    """Fly ``scenario`` with ``cfg`` (``controller`` overrides ``control.position``).

    ``pose_noise`` overrides the scenario's pose noise; ``substeps`` splits each plant
    step; ``valves`` names the valve model (only "ideal" here; the valves stage is set
    for it, :func:`ideal_valves_config`). The run lasts ``duration_s`` (default: the
    scenario's) unless a fault ends it in SAFE first; the ticks after that still run
    (valves closed), as the plant goes on.

    The motion capture's and the world's events, for the estimator's tests:

    - ``latency_s``: each pose is the plant's of that long ago (rounded to ticks),
      stamped at the tick it is delivered, as the wire relay does (hil.wire.mocap);
    - ``pose_offsets``: (t s, dx m, dy m, dtheta rad), added to the pose delivered at
      the tick nearest t (an outlier, a glitch);
    - ``impulses``: (t s, dvx m/s, dvy m/s, domega rad/s), added to the plant's
      velocity after the tick nearest t (the platform bumped by hand).

    ``progress(k, n)`` is called after every 500 ticks (1 s simulated at 500 Hz) and at
    the end, with the ticks done and the run's; it costs nothing per tick (the loop runs
    in chunks between calls).

    ``engine``: what flies the world around the flight tick. "python": the Python
    models (hil.model.plant, valves, fan), the reference; "compiled": the same
    arithmetic compiled (hil.model.compiled, numba from the ``sim`` extra), the same
    numbers to the bit, 2.5 to 3.5 us per tick around the flight's instead of 10 to 14
    (``hil sweep bench --trial-times``); "auto" (the default): compiled when numba is
    installed and imports. The flight tick is the same either way.

    ``time_ticks``: also time each flight tick (perf_counter around ``Pipeline.tick``),
    into ``info["tick_s"]``, the loop's seconds inside the flight's ticks: the rest of
    ``wall_s`` is the world around them (with the timer's own cost, a few tenths of a
    microsecond a tick). For the benchmark (``hil sweep bench --trial-times``).
    """
    if valves != "ideal":
        raise ValueError(f"run_scenario: valves: expected 'ideal', got {valves!r}")
    if engine not in ("auto", "python", "compiled"):
        raise ValueError(f"run_scenario: engine: expected 'auto', 'python' or 'compiled', "
                         f"got {engine!r}")
    if engine == "compiled" and not compiled.AVAILABLE:
        raise ValueError("run_scenario: engine: 'compiled' needs numba (pip install "
                         "'flightsw[sim]'), which is not installed")
    # "auto": compiled if numba imports here (an installed numba that does not import
    # is warned about once, and the Python models fly)
    use_compiled = engine == "compiled" or (engine == "auto" and compiled.usable())
    cfg = ideal_valves_config(cfg)
    dt = cfg.period_s
    duration = duration_s if duration_s is not None else scenario.duration(cfg)
    n = int(round(duration / dt))
    max_thrust = [nz.max_thrust_n * scenario.thrust_scale for nz in cfg.thrusters.nozzle]
    model = IdealValves(max_thrust)
    plant = make_plant(cfg, scenario, model, substeps)
    nx, ny, nth = _noise(pose_noise if pose_noise is not None else scenario.pose_noise, n)
    if pose_offsets:
        nx, ny, nth = list(nx), list(ny), list(nth)     # (the no-noise lists are shared)
        for t_o, dx, dy, dth in pose_offsets:
            k = int(round(t_o / dt))
            if 0 <= k < n:
                nx[k] += dx
                ny[k] += dy
                nth[k] += dth
    kicks = {}          # tick -> velocity change (two on the same tick add up)
    for t_i, dvx, dvy, dw in impulses:
        k = int(round(t_i / dt))
        a, b, c = kicks.get(k, (0.0, 0.0, 0.0))
        kicks[k] = (a + dvx, b + dvy, c + dw)
    delay = int(round(latency_s / dt))
    if delay < 0:
        raise ValueError(f"run_scenario: latency_s: expected >= 0, got {latency_s!r}")
    t_arr = np.arange(n) * dt
    chunk = 500 if progress is not None else max(n, 1)
    in_ticks = [0.0]

    if use_compiled:
        world = compiled.CompiledWorld(plant, model._fmax, n, (nx, ny, nth), delay, kicks,
                                       RecordLayout(len(max_thrust)).size, dt)
        actuator = compiled.CompiledValves(world)
        pipe = Pipeline(cfg, compiled.CompiledPoses(world), actuator, controller=controller)
        monitor = SafetyMonitor(cfg, pipe, None)
        pipe.set_monitor(monitor)
        world.bind(pipe.values, pipe.layout.index["valve_0"], pipe.valves)
        record, true, force = world.record, world.true, world.force
        tick = _timed(pipe.tick, in_ticks) if time_ticks else pipe.tick
        after = compiled.kernel()
        values, mem = pipe.values, world.mem
        t0 = time.perf_counter()
        with gc_paused():
            for first in range(0, n, chunk):
                for k in range(first, min(n, first + chunk)):
                    t = k * dt
                    tick(t)
                    after(k, t, values, mem)   # record, command, step, the next pose
                if progress is not None:
                    progress(min(n, first + chunk), n)
    else:
        poses = LockstepPoses()
        actuator = PlantValves(model, plant, len(max_thrust))
        pipe = Pipeline(cfg, poses, actuator, controller=controller)
        # The run's length is the loop's (n ticks): the monitor watches for faults only.
        monitor = SafetyMonitor(cfg, pipe, None)
        pipe.set_monitor(monitor)
        # the plant's poses of the last ``delay`` ticks (x, y, theta), oldest first:
        # each tick appends its own and takes the one ``delay`` ticks old
        history = [(plant.state[0], plant.state[1], plant.state[2])] * delay
        width = pipe.layout.size
        record = np.empty((n, width))
        true = np.empty((n, 6))
        force = np.empty((n, 3))
        state = plant.state
        state_np = plant.state_np
        force_np = np.frombuffer(plant.force, dtype=np.float64)
        values = pipe.values
        put = poses.put
        tick = _timed(pipe.tick, in_ticks) if time_ticks else pipe.tick
        step = plant.step
        remainder = math.remainder
        t0 = time.perf_counter()
        with gc_paused():
            for first in range(0, n, chunk):
                for k in range(first, min(n, first + chunk)):
                    t = k * dt
                    if delay:
                        history.append((state[0], state[1], state[2]))
                        px, py, pth = history.pop(0)
                    else:
                        px, py, pth = state[0], state[1], state[2]
                    put(k + 1, t, px + nx[k], py + ny[k], remainder(pth + nth[k], _TWO_PI))
                    actuator.t = t
                    tick(t)              # its actuate stage commands the valve model
                    true[k] = state_np
                    record[k] = values
                    if kicks and k in kicks:
                        dvx, dvy, dw = kicks[k]
                        state[3] += dvx
                        state[4] += dvy
                        state[5] += dw
                    step(t, dt)
                    force[k] = force_np
                if progress is not None:
                    progress(min(n, first + chunk), n)
    wall = time.perf_counter() - t0
    actuator.close()                 # every way out of a run, as on every host

    c = cfg.guidance.center_m
    err = tracking_error(true[:, 0], true[:, 1], c, cfg.guidance.radius_m)
    # The nozzles' total impulse (N s): what the valve model was commanded (the valves
    # stage's command), at the true thrust; the air a run costs.
    first = pipe.layout.index["valve_0"]
    impulse = float((record[:, first:first + len(max_thrust)] @ np.asarray(max_thrust))
                    .sum() * dt / 100.0)
    info = {"impulse_ns": impulse, "state": State(monitor.state).name.lower(),
            "faults": Fault.names(monitor.faults), "t_safe": monitor.t_safe,
            "engine": "compiled" if use_compiled else "python"}
    if time_ticks:
        info["tick_s"] = in_ticks[0]
    return RunResult(scenario=scenario, controller=pipe.controller, dt=dt, t=t_arr,
                     true=true, force=force, record=record, names=pipe.layout.names,
                     error_m=err, metrics=tracking_metrics(t_arr, err), wall_s=wall,
                     info=info)
