"""The simulated world of one in-process run, compiled: the plant, the ideal valves,
eq. (4.3)'s perturbation, chapter 5's fan, the motion capture's noise and latency,
and the recording of every tick, in one numba function called once per tick.

It is the same arithmetic as the Python models it stands in for, operation for
operation, so a run gives the same numbers to the bit (tests/hil/test_compiled.py):

- :class:`hil.model.plant.Plant` (explicit Euler, sub-steps, landed when the air
  bearing is off) with :class:`hil.model.valves.IdealValves` (thrust = duty x F_max,
  from the valves stage's command of the tick);
- :class:`hil.model.plant.Perturbation`;
- :class:`hil.model.fan.Fan`: its trial draws are the Python object's own (it is built
  first and read here); its gusts use the standard normals that object's generator
  would have drawn, drawn in Python beforehand in the order the plant asks for them
  (once per floating sub-step), so the stream is the same;
- the lockstep runner's pose of each tick (hil.lockstep.runner): the plant's pose of
  ``delay`` ticks ago plus the noise of the tick, its attitude wrapped into (-pi, pi]
  with CPython's ``math.remainder`` (:func:`_remainder`, its algorithm; numba has no
  ``math.remainder``); and the runner's velocity kicks.

Why: a 180 s trial is 90,000 ticks. The flight tick (Python, unmodified, 11 to 30 us
with the machine) is what a trial must cost; the Python plant, valve model, pose and row copies around
it cost as much again. Here they cost one call, mostly numba's dispatch of its two
arrays: 2.5 to 3.5 us a tick around the flight's, against 10 to 14 for the Python
models (``hil sweep bench --trial-times``, this 2-vCPU VM).

numba is in the ``sim`` extra: without it :data:`AVAILABLE` is False and the runner
flies the Python models (hil.lockstep.runner, ``engine``). The function is compiled
on first use (about 6 s, once: ``cache=True`` keeps the machine code beside this file,
or in numba's user cache when that is read-only); a process after that loads it in
under a second (the process pools load it before they fork their workers).

Requirements (tests/hil/test_compiled.py): COMP-1 every built-in scenario, both
controllers, gives the Python models' run to the bit (record, true state, force),
the fan's whole schedule included; COMP-2 so do sub-steps, pose noise, latency, pose
offsets and velocity kicks; COMP-3 so does a run a fault ends (the valves shut, the
platform landed or floating as safety.air_bearing_in_safe says, the fan's gusts drawn
only while it floats; a command after close() flies again); COMP-4 the attitude wrap
is CPython's math.remainder, ties, signed zeros, NaNs of either sign and infinities
(ValueError) included; COMP-5 a command that is not the record's valve group, an
unknown engine, and 'compiled' without numba are refused with a clear error.

Arrays (float64, parts of one arena, :attr:`CompiledWorld.mem`): ``work`` the world's state (the ``W_*`` offsets), ``par`` its
constants (``P_*``, then per nozzle bx, by, bt, F_max/100, then the kicks), ``noise``
(N, 3 + substeps) per tick the pose noise (x m, y m, theta rad) and the fan's gust
normals, ``record`` (N, W), ``tf`` (N, 9) the true state (x, y, theta, vx, vy, omega)
before the tick's command acts and the table-frame force (fx, fy N, tau N m) during it.
"""

from __future__ import annotations

import array
import importlib.util
import math
import threading

import numpy as np

from flightsw.tick import ActuatorBase, PoseSourceBase

__all__ = ["AVAILABLE", "CompiledWorld", "CompiledPoses", "CompiledValves", "kernel"]

# numba is the sim extra's; it is imported (0.5 s) and the kernel compiled or loaded
# from numba's cache only when a compiled world is first made (kernel())
AVAILABLE = importlib.util.find_spec("numba") is not None

_TWO_PI = 2.0 * math.pi

# work: the world's state
W_X, W_Y, W_TH, W_VX, W_VY, W_W = range(6)
W_FX, W_FY, W_TAU = 6, 7, 8            # the last sub-step's force
W_FLOATING = 9                         # 1.0: the air bearing is on
W_CLOSED = 10                          # 1.0: the actuator was closed (valves shut, landed)
W_GUST = 11                            # the fan's gust process g
W_LEVEL = 12                           # the fan's level (N), after the motor
W_SETTING = 13                         # OFF, LOW, MEDIUM (0, 1, 2)
W_DRAWS = 14                           # gust normals used so far
W_HIST_I = 15                          # the latency ring's next slot
W_KICK_I = 16                          # the next kick
W_POSE = 17                            # 7: the pose group (fresh, seq, t, x, y, th, q)
W_THRUST = 24                          # n: the valves' thrusts, N
# then the latency ring, 3 x delay: (x, y, theta) of the last ``delay`` ticks

# par: the world's constants
(P_N, P_V0, P_SUB, P_DELAY, P_INV_M, P_INV_J, P_AX, P_AY,
 P_PERT, P_BIAS, P_AMP, P_OMEGA, P_PHASE, P_UX, P_UY, P_START,
 P_FAN, P_F_LEVEL_SCALE, P_F_ON, P_F_C, P_F_D, P_F_START, P_F_CX, P_F_CY, P_F_X0, P_F_Y0,
 P_F_COS_AIM, P_F_SIN_AIM, P_F_TAU, P_F_SD, P_F_LOW, P_F_MEDIUM, P_F_SPINUP,
 P_F_SPINDOWN, P_F_DREF, P_F_FALLOFF, P_F_FLOOR, P_NKICK,
 # where the rest of the arena lies (see CompiledWorld)
 P_PAR_LEN, P_WORK_AT, P_WORK_LEN, P_NOISE_AT, P_NOISE_COLS, P_RECORD_AT, P_TF_AT,
 P_TICKS, P_WIDTH, P_DT) = range(48)
P_NOZZLES = 48                         # 4 x n, then 4 per kick (tick, dvx, dvy, domega)


def _remainder(x, y):
    """CPython's ``math.remainder`` for finite ``y > 0`` (Modules/mathmodule.c,
    m_remainder): exact, as IEEE 754's remainder is; a NaN is returned as it is (its
    sign bit too), an infinity raises ValueError("math domain error") as Python's."""
    if math.isnan(x):
        return x
    if math.isinf(x):
        raise ValueError("math domain error")
    absx = abs(x)
    absy = abs(y)
    m = np.fmod(absx, absy)
    c = absy - m
    if m < c:
        r = m
    elif m > c:
        r = -c
    else:
        r = m - 2.0 * np.fmod(0.5 * (absx - m), absy)
    return math.copysign(1.0, x) * r


def _fan_force(ts, h, x, y, th, work, par, noise, k):
    """hil.model.fan.Fan.force, on ``work``'s fan state: (fx, fy) N."""
    # the gust (Fan.step_gust): one normal per call, floating or not the air moves
    a = math.exp(-h / par[P_F_TAU])
    j = int(work[W_DRAWS])
    work[W_DRAWS] = j + 1
    sub = int(par[P_SUB])
    z = noise[j // sub, 3 + j % sub]
    g = a * work[W_GUST] + par[P_F_SD] * math.sqrt(1.0 - a * a) * z
    work[W_GUST] = g
    # the setting (Fan.setting)
    if ts < par[P_F_ON]:
        setting = 0
    else:
        b = (math.atan2(y - par[P_F_CY], x - par[P_F_CX]) - par[P_F_START]) % _TWO_PI
        c, d = par[P_F_C], par[P_F_D]
        if c <= d:
            lo, hi = c, d
        else:
            lo, hi = d, c
        inside = lo <= b < hi
        medium = inside if c <= d else not inside
        setting = 2 if medium else 1
    work[W_SETTING] = setting
    want = 0.0 if setting == 0 else (par[P_F_MEDIUM] if setting == 2 else par[P_F_LOW])
    level = work[W_LEVEL]
    tau = par[P_F_SPINUP] if want > level else par[P_F_SPINDOWN]
    if tau > 0.0:
        level += (want - level) * (1.0 - math.exp(-h / tau))
    else:
        level = want
    work[W_LEVEL] = level
    if setting == 0 or level <= 0.0:
        return 0.0, 0.0
    dx = x - par[P_F_X0]
    dy = y - par[P_F_Y0]
    dd = math.sqrt(dx * dx + dy * dy)
    if dd <= 0.0:
        return 0.0, 0.0
    ux, uy = dx / dd, dy / dd
    ca, sa = par[P_F_COS_AIM], par[P_F_SIN_AIM]
    ux, uy = ca * ux - sa * uy, sa * ux + ca * uy
    alpha = math.atan2(uy, ux) - th
    f = (level * par[P_F_LEVEL_SCALE] * (par[P_F_DREF] / dd) ** par[P_F_FALLOFF]
         * (abs(math.cos(alpha)) + abs(math.sin(alpha))) * max(par[P_F_FLOOR], 1.0 + g))
    return f * ux, f * uy


def _step(t, dt, work, par, noise, k):
    """hil.model.plant.Plant.step from ``t`` to ``t + dt`` (s), ideal valves."""
    if work[W_FLOATING] == 0.0:        # landed: friction holds it where it is
        work[W_VX] = 0.0
        work[W_VY] = 0.0
        work[W_W] = 0.0
        work[W_FX] = 0.0
        work[W_FY] = 0.0
        work[W_TAU] = 0.0
        return
    n = int(par[P_N])
    x, y, th = work[W_X], work[W_Y], work[W_TH]
    vx, vy, w = work[W_VX], work[W_VY], work[W_W]
    inv_m = par[P_INV_M]
    inv_j = par[P_INV_J]
    sub = int(par[P_SUB])
    h = dt / sub
    fx = fy = tau = 0.0
    for s in range(sub):
        ts = t + s * h
        fbx = 0.0
        fby = 0.0
        tau = 0.0
        for i in range(n):
            fi = work[W_THRUST + i]
            fbx += par[P_NOZZLES + i] * fi
            fby += par[P_NOZZLES + n + i] * fi
            tau += par[P_NOZZLES + 2 * n + i] * fi
        c = math.cos(th)
        sn = math.sin(th)
        fx = c * fbx - sn * fby
        fy = sn * fbx + c * fby
        if par[P_PERT] != 0.0:
            if ts < par[P_START]:
                p = 0.0
            else:
                p = par[P_BIAS] + par[P_AMP] * math.sin(par[P_OMEGA] * (ts - par[P_START])
                                                        + par[P_PHASE])
            fx += p * par[P_UX]
            fy += p * par[P_UY]
        if par[P_FAN] != 0.0:
            efx, efy = _fan_force(ts, h, x, y, th, work, par, noise, k)
            fx += efx
            fy += efy
        ax = fx * inv_m + par[P_AX]
        ay = fy * inv_m + par[P_AY]
        x += h * vx
        y += h * vy
        th += h * w
        vx += h * ax
        vy += h * ay
        w += h * tau * inv_j
    work[W_X] = x
    work[W_Y] = y
    work[W_TH] = th
    work[W_VX] = vx
    work[W_VY] = vy
    work[W_W] = w
    work[W_FX] = fx
    work[W_FY] = fy
    work[W_TAU] = tau


def _pose(k, t, work, par, noise):
    """The pose delivered at tick ``k`` (time ``t``): the plant's of ``delay`` ticks
    ago (then the ring holds the plant's of now), plus tick ``k``'s noise."""
    delay = int(par[P_DELAY])
    if delay > 0:
        n = int(par[P_N])
        i = int(work[W_HIST_I])
        r = W_THRUST + n + 3 * i
        px, py, pth = work[r], work[r + 1], work[r + 2]
        work[r] = work[W_X]
        work[r + 1] = work[W_Y]
        work[r + 2] = work[W_TH]
        work[W_HIST_I] = (i + 1) % delay
    else:
        px, py, pth = work[W_X], work[W_Y], work[W_TH]
    work[W_POSE] = 1.0
    work[W_POSE + 1] = k + 1
    work[W_POSE + 2] = t
    work[W_POSE + 3] = px + noise[k, 0]
    work[W_POSE + 4] = py + noise[k, 1]
    work[W_POSE + 5] = _remainder(pth + noise[k, 2], _TWO_PI)
    work[W_POSE + 6] = 1.0


def _world_tick(k, t, dt, values, record, tf, work, par, noise):
    """After the flight's tick ``k`` at ``t`` (s): record it, apply its valve command,
    step the plant to ``t + dt``, and stage the pose of tick ``k + 1``."""
    nw = values.shape[0]
    for j in range(nw):
        record[k, j] = values[j]
    for j in range(6):
        tf[k, j] = work[j]
    n = int(par[P_N])
    if work[W_CLOSED] == 0.0:
        # PlantValves.write, every tick: the valves stage's command, which the pipeline
        # hands its actuator from the record's valve group (checked at bind)
        v0 = int(par[P_V0])
        for i in range(n):
            work[W_THRUST + i] = values[v0 + i] * par[P_NOZZLES + 3 * n + i]
        work[W_FLOATING] = 1.0 if values[v0 + n] >= 0.5 else 0.0
    ki = int(work[W_KICK_I])
    if ki < par[P_NKICK]:
        q = P_NOZZLES + 4 * n + 4 * ki
        if par[q] == k:                # the platform bumped after this tick
            work[W_VX] += par[q + 1]
            work[W_VY] += par[q + 2]
            work[W_W] += par[q + 3]
            work[W_KICK_I] = ki + 1
    _step(t, dt, work, par, noise, k)
    tf[k, 6] = work[W_FX]
    tf[k, 7] = work[W_FY]
    tf[k, 8] = work[W_TAU]
    if k + 1 < record.shape[0]:
        _pose(k + 1, (k + 1) * dt, work, par, noise)


def _views(mem):
    """The arena's parts: par, work, noise (N, 3 + substeps), record (N, W), tf (N, 9)."""
    par = mem[:int(mem[P_PAR_LEN])]
    wo = int(par[P_WORK_AT])
    work = mem[wo:wo + int(par[P_WORK_LEN])]
    nt = int(par[P_TICKS])
    nc = int(par[P_NOISE_COLS])
    o = int(par[P_NOISE_AT])
    noise = mem[o:o + nt * nc].reshape((nt, nc))
    nw = int(par[P_WIDTH])
    o = int(par[P_RECORD_AT])
    record = mem[o:o + nt * nw].reshape((nt, nw))
    o = int(par[P_TF_AT])
    tf = mem[o:o + nt * 9].reshape((nt, 9))
    return par, work, noise, record, tf


def after_tick(k, t, values, mem):
    """The call per tick, after the flight's tick ``k`` at ``t`` (s): ``values`` the
    pipeline's record (W,), ``mem`` the world's arena (:attr:`CompiledWorld.mem`).
    Two arrays, because numba's dispatch costs per argument (about 0.3 us each)."""
    par, work, noise, record, tf = _views(mem)
    _world_tick(k, t, par[P_DT], values, record, tf, work, par, noise)


def first_pose(mem):
    """Stage the pose of tick 0 (before the first tick)."""
    par, work, noise, record, tf = _views(mem)
    _pose(0, 0.0, work, par, noise)


_PYTHON = {name: globals()[name] for name in (
    "_remainder", "_fan_force", "_step", "_pose", "_world_tick", "_views", "after_tick",
    "first_pose")}
_KERNEL = None
_KERNEL_LOCK = threading.Lock()
_UNUSABLE: str | None = None           # why numba, though installed, cannot be used


def usable() -> bool:
    """Whether the compiled world can fly here: numba installed *and* importable (an
    installed numba can fail to import, e.g. beside a NumPy newer than it supports).
    The first failure is warned about once; "auto" then flies the Python models."""
    global _UNUSABLE
    if not AVAILABLE:
        return False
    if _UNUSABLE is None:
        try:
            kernel()
        except Exception as exc:       # noqa: BLE001 - any import failure: Python models
            _UNUSABLE = f"{type(exc).__name__}: {exc}"
            import warnings
            warnings.warn(f"hil.model.compiled: numba is installed but cannot be used "
                          f"({_UNUSABLE}); the Python models fly instead", RuntimeWarning,
                          stacklevel=2)
            return False
        _UNUSABLE = ""
    return not _UNUSABLE


def kernel():
    """The compiled per-tick call, ``after_tick(k, t, values, mem)``: the functions
    above, compiled by numba on first use in this process (or loaded from its cache:
    the machine code of ``cache=True`` is kept beside this file, or in numba's user
    cache when that folder is read-only). Each function is compiled as the module's
    global of its name, so that the others call the compiled one."""
    global _KERNEL
    with _KERNEL_LOCK:                 # (a Dask worker may run tasks in threads)
        if _KERNEL is None:
            if not AVAILABLE:
                raise RuntimeError("hil.model.compiled needs numba: pip install "
                                   "'flightsw[sim]'")
            import numba
            jit = numba.njit(cache=True, nogil=True)
            g = globals()
            for name, fn in _PYTHON.items():     # (from the Python functions: again
                g[name] = jit(fn)                # after a reset, never jit of a jit)
            _KERNEL = g["after_tick"]
    return _KERNEL


class CompiledWorld:
    """The world of one run, built from the Python models it replaces.

    Args:
        plant: the :class:`~hil.model.plant.Plant` (its state is the start; its
            perturbation and fan, a :class:`~hil.model.fan.Fan` or None, are read)
        fmax: (n,) the ideal valves' F_max / 100 per nozzle (IdealValves' own)
        n_ticks: N, the run's ticks
        noise: (x, y, theta) sequences of N pose noise values (m, m, rad)
        delay: the motion capture's latency, ticks
        kicks: {tick: (dvx, dvy, domega)} velocity changes after a tick
        width: W, the size of the pipeline's record (flightsw.tick.record.RecordLayout)
        dt: the tick, s

    Everything lives in one float64 arena, :attr:`mem`: par, work, noise, record, tf
    (the module docstring), so that the call per tick passes two arrays. The ports
    (:class:`CompiledPoses`, :class:`CompiledValves`) are made from it, the pipeline
    from them, then :meth:`bind` gives it the pipeline's record. Per tick,
    ``after_tick(k, t, pipeline.values, world.mem)``; :attr:`pose` (7,) is the pose the
    next tick's pose source delivers; :attr:`record`, :attr:`true`, :attr:`force` the
    recordings (N, W), (N, 6), (N, 3).
    """

    def __init__(self, plant, fmax, n_ticks: int, noise, delay: int, kicks: dict,
                 width: int, dt: float):
        kernel()                        # numba, before anything is built
        n = plant.n
        sub = plant.substeps
        self.n, self.n_ticks, self.width = n, n_ticks, width
        kick_rows = sorted((k, *v) for k, v in kicks.items() if 0 <= k < n_ticks)
        fan = plant.external
        cols = 3 + (sub if fan is not None else 0)
        n_par = P_NOZZLES + 4 * n + 4 * len(kick_rows)
        n_work = W_THRUST + n + 3 * delay
        at = np.cumsum([0, n_par, n_work, n_ticks * cols, n_ticks * width, n_ticks * 9])
        mem = np.empty(int(at[-1]))
        mem[:at[3]] = 0.0               # par, work, noise: the record and tf are written
        self.mem = mem
        par = mem[:n_par]
        work = mem[at[1]:at[2]]
        self.noise = mem[at[2]:at[3]].reshape(n_ticks, cols)
        self.record = mem[at[3]:at[4]].reshape(n_ticks, width)
        self.tf = mem[at[4]:at[5]].reshape(n_ticks, 9)
        par[P_PAR_LEN], par[P_WORK_AT], par[P_WORK_LEN] = n_par, at[1], n_work
        par[P_NOISE_AT], par[P_NOISE_COLS] = at[2], cols
        par[P_RECORD_AT], par[P_TF_AT] = at[3], at[4]
        par[P_TICKS], par[P_WIDTH], par[P_DT] = n_ticks, width, dt
        par[P_N], par[P_SUB], par[P_DELAY] = n, sub, delay
        par[P_V0] = -1                  # until bind
        par[P_INV_M], par[P_INV_J] = plant._inv_m, plant._inv_j
        par[P_AX], par[P_AY] = plant._ax, plant._ay
        pert = plant.perturbation
        if pert is not None:
            par[P_PERT] = 1.0
            par[P_BIAS], par[P_AMP], par[P_OMEGA] = pert.bias, pert.amplitude, pert.w
            par[P_PHASE], par[P_UX], par[P_UY] = pert.phase, pert.ux, pert.uy
            par[P_START] = pert.start
        for j, col in enumerate(noise):
            self.noise[:, j] = col
        if fan is not None:
            s = fan.spec
            par[P_FAN] = 1.0
            par[P_F_LEVEL_SCALE], par[P_F_ON] = fan.level_scale, fan.on_s
            par[P_F_C], par[P_F_D], par[P_F_START] = fan._c, fan._d, fan.start
            par[P_F_CX], par[P_F_CY], par[P_F_X0], par[P_F_Y0] = fan.cx, fan.cy, fan.fx0, fan.fy0
            par[P_F_COS_AIM], par[P_F_SIN_AIM] = fan._cos_aim, fan._sin_aim
            par[P_F_TAU], par[P_F_SD] = s.gust_tau_s, s.gust_sd
            par[P_F_LOW], par[P_F_MEDIUM] = s.low_n, s.medium_n
            par[P_F_SPINUP], par[P_F_SPINDOWN] = s.spinup_s, s.spindown_s
            par[P_F_DREF], par[P_F_FALLOFF], par[P_F_FLOOR] = (
                s.reference_distance_m, s.falloff, s.gust_floor)
            # the normals the fan's own generator would draw, one per sub-step, in
            # that order (a landed plant asks for none: the kernel counts its draws)
            gauss = fan._gauss
            if n_ticks:
                self.noise[:, 3:] = np.array([gauss(0.0, 1.0) for _ in range(n_ticks * sub)]
                                             ).reshape(n_ticks, sub)
        par[P_NOZZLES:P_NOZZLES + n] = plant._bx
        par[P_NOZZLES + n:P_NOZZLES + 2 * n] = plant._by
        par[P_NOZZLES + 2 * n:P_NOZZLES + 3 * n] = plant._bt
        par[P_NOZZLES + 3 * n:P_NOZZLES + 4 * n] = fmax
        par[P_NKICK] = len(kick_rows)
        for i, row in enumerate(kick_rows):
            q = P_NOZZLES + 4 * n + 4 * i
            par[q:q + 4] = row
        self.par = par
        work[:6] = plant.state_np
        work[W_FLOATING] = 1.0 if plant.floating else 0.0
        if fan is not None:
            work[W_GUST], work[W_LEVEL] = fan.g, fan.level
        for i in range(delay):          # the ring starts full of the start pose
            r = W_THRUST + n + 3 * i
            work[r:r + 3] = plant.state_np[:3]
        self.work = work
        self.pose = work[W_POSE:W_POSE + 7]
        self.values = None
        if n_ticks:
            first_pose(mem)             # (the global: compiled, since kernel())

    def bind(self, values: np.ndarray, valve0: int, command) -> None:
        """The pipeline's record, (W,) (its numpy view), the index of ``valve_0`` in it
        and the command the pipeline writes its actuator (``Pipeline.valves``): it must
        be the record's n duties then the air bearing, at ``valve0``, as the world
        reads them there after every tick (ValueError otherwise)."""
        got = np.frombuffer(command, dtype=np.float64)
        if values.shape != (self.width,) or got.shape != (self.n + 1,) \
                or got.ctypes.data != values[valve0:].ctypes.data:
            raise ValueError("CompiledWorld.bind: expected the record's valve group "
                             f"(n + 1 = {self.n + 1} values at valve_0 = {valve0} of "
                             f"{self.width}) as the command; the compiled world cannot "
                             "read the valves stage's command")
        self.values = values
        self.par[P_V0] = valve0

    def after_tick(self, k: int, t: float) -> None:
        """The module's :func:`after_tick` on this world (for tests; the runner calls
        the function itself)."""
        kernel()(k, t, self.values, self.mem)

    @property
    def true(self) -> np.ndarray:
        return self.tf[:, :6]

    @property
    def force(self) -> np.ndarray:
        return self.tf[:, 6:]

    @property
    def gust_draws(self) -> int:
        """The fan's gust normals used (sub-steps flown floating)."""
        return int(self.work[W_DRAWS])


class CompiledPoses(PoseSourceBase):
    """The pose source of a compiled run: every tick delivers the pose the world
    staged for it (:attr:`CompiledWorld.pose`), as hil.lockstep.runner's ``put``
    then LockstepPoses' ``poll`` deliver it (fresh, seq k + 1, t_k, x, y, theta
    wrapped, quality 1). The rest of the port is the base's (nothing to count, to
    forget or to release)."""

    def __init__(self, world: CompiledWorld):
        self._slot = memoryview(world.pose)

    def poll(self, out) -> None:
        out[0:7] = self._slot


class CompiledValves(ActuatorBase):
    """The actuator port of a compiled run: the world reads the command from the
    record after each tick (:meth:`CompiledWorld.bind` checked it is that memory), so
    ``write`` only counts; ``close()`` closes every valve and lands the platform.
    ``counters``: commands taken, 0, 0 (as PlantValves)."""

    def __init__(self, world: CompiledWorld):
        self._work = world.work
        self._n = world.n
        self._closed = False
        self.counters = array.array("d", bytes(24))

    def write(self, command) -> None:
        if self._closed:               # a command after close() flies, as PlantValves'
            self._closed = False
            self._work[W_CLOSED] = 0.0
        c = self.counters
        c[0] = c[0] + 1.0

    def close(self) -> None:
        w = self._work
        self._closed = True
        w[W_CLOSED] = 1.0
        w[W_THRUST:W_THRUST + self._n] = 0.0
        w[W_FLOATING] = 0.0
