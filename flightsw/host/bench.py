"""``flightsw bench``: what one tick costs, stage by stage, and what it allocates.

The pipeline is fed synthetic poses of a chaser flying the guidance circle 5 mm
outside it, with 0.1 mm of noise, so every stage does its real work (nothing
saturates, SAC adapts). Poses are precomputed; feeding them is outside the timing.

Three passes after a warm-up:

1. whole ticks, timed with ``perf_counter_ns`` around ``Pipeline.tick`` (the figures
   ``tick_median_us``, ``tick_p99_us``);
2. the same stages called one by one from ``Pipeline.stages`` with a timestamp
   between each (per-stage medians and p99; their sum exceeds the whole tick by the
   timer calls);
3. allocation, with flightsw.host.allocprobe (tracemalloc, with the free lists of
   tuples, dicts and lists emptied before every tick, so that even a tuple made and
   dropped shows): the most any tick made beyond an empty function measured the same
   way (``alloc_bytes_per_tick``, 0 when the tick allocates nothing).

Figures are measured, never asserted: tests check the shape of the output only.
"""

from __future__ import annotations

import array
import math
import platform
import time

import numpy as np

from flightsw.host.allocprobe import AllocProbe, excess_bytes
from flightsw.tick.ports import (POSE_FRESH, POSE_QUALITY, POSE_SEQ, POSE_THETA, POSE_TIME,
                                 POSE_X, POSE_Y)
from flightsw.config import FlightConfig
from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import ActuatorBase, LockstepPoses, PoseSourceBase
from flightsw.host.rt import gc_paused

__all__ = ["run_bench", "format_bench"]


def _poses(cfg: FlightConfig, n: int, seed: int = 1) -> tuple[list, list, list, list]:
    g = cfg.guidance
    dt = cfg.period_s
    w = (1.0 if g.direction == "ccw" else -1.0) * 2.0 * math.pi / g.period_s
    t = np.arange(n) * dt
    phi = -0.5 * math.pi + w * t
    r = g.radius_m + 0.005
    rng = np.random.default_rng(seed)
    x = g.center_m[0] + r * np.cos(phi) + rng.normal(0.0, 1e-4, n)
    y = g.center_m[1] + r * np.sin(phi) + rng.normal(0.0, 1e-4, n)
    th = np.remainder(phi + math.pi + math.pi, 2 * math.pi) - math.pi
    return t.tolist(), x.tolist(), y.tolist(), th.tolist()


def _stats_us(ns: array.array) -> tuple[float, float, float]:
    a = np.frombuffer(ns, dtype=np.int64) / 1000.0
    return float(np.median(a)), float(np.percentile(a, 99)), float(a.max())


def run_bench(cfg: FlightConfig, controller: str | None = None, ticks: int = 50_000,
              warmup: int = 2_000, alloc_ticks: int = 10_000) -> dict:
    """Measure; returns the figures as a dict (the ``--json`` document)."""
    if ticks < 1 or warmup < 200 or alloc_ticks < 1:
        raise ValueError(f"run_bench: expected ticks >= 1, warmup >= 200, alloc_ticks >= 1, "
                         f"got {ticks}, {warmup}, {alloc_ticks}")
    total = warmup + max(ticks, alloc_ticks)
    ts, xs, ys, ths = _poses(cfg, total)
    poses = LockstepPoses()
    pipe = Pipeline(cfg, poses, controller=controller)
    put = poses.put
    tick = pipe.tick
    clock = time.perf_counter_ns

    for k in range(warmup):
        put(k + 1, ts[k], xs[k], ys[k], ths[k])
        tick(ts[k])

    # 1. Whole ticks.
    whole = array.array("q", bytes(8 * ticks))
    with gc_paused():
        for k in range(warmup, warmup + ticks):
            put(k + 1, ts[k], xs[k], ys[k], ths[k])
            t = ts[k]
            a = clock()
            tick(t)
            whole[k - warmup] = clock() - a

    # 2. Stage by stage: the same calls, in the same order, from Pipeline.stages.
    pipe.reset()
    for k in range(warmup):
        put(k + 1, ts[k], xs[k], ys[k], ths[k])
        tick(ts[k])
    names = [name for name, _ in pipe.stages]
    fns = [fn for _, fn in pipe.stages]
    per = [array.array("q", bytes(8 * ticks)) for _ in fns]
    n_st = len(fns)
    with gc_paused():
        for k in range(warmup, warmup + ticks):
            put(k + 1, ts[k], xs[k], ys[k], ths[k])
            t = ts[k]
            i = 0
            a = clock()
            while i < n_st:
                fns[i](t)
                b = clock()
                per[i][k - warmup] = b - a
                a = b
                i += 1

    # 3. Allocation, against an empty function, under the probe.
    pipe.reset()
    for k in range(warmup):
        put(k + 1, ts[k], xs[k], ys[k], ths[k])
        tick(ts[k])
    ks = list(range(warmup, warmup + alloc_ticks))
    feed = [(k + 1, ts[k], xs[k], ys[k], ths[k]) for k in ks]

    def fed_tick(row):
        put(row[0], row[1], row[2], row[3], row[4])
        tick(row[1])

    def fed_empty(row):
        put(row[0], row[1], row[2], row[3], row[4])

    probe = AllocProbe()
    with gc_paused():
        base = probe.run(fed_empty, feed)
        seen = probe.run(fed_tick, feed)
    pipe_bytes = excess_bytes(seen, base)

    med, p99, mx = _stats_us(whole)
    stages = {}
    stages_p99 = {}
    for name, ns in zip(names, per):
        s_med, s_p99, _ = _stats_us(ns)
        stages[name] = round(s_med, 3)
        stages_p99[name] = round(s_p99, 3)
    return {
        "controller": pipe.controller,
        "ticks": ticks,
        "warmup_ticks": warmup,
        "tick_median_us": round(med, 3),
        "tick_p99_us": round(p99, 3),
        "tick_max_us": round(mx, 3),
        "alloc_bytes_per_tick": pipe_bytes,
        "alloc_ticks": alloc_ticks,
        "stages": stages,
        "stages_p99": stages_p99,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "budget_us": round(1e6 * cfg.period_s, 1),
    }


def format_bench(r: dict) -> str:
    lines = [
        f"flightsw bench: {r['controller']} controller, {r['ticks']} ticks after "
        f"{r['warmup_ticks']} warm-up (Python {r['python']}, numpy {r['numpy']}, "
        f"{r['machine']})",
        "",
        f"{'stage':<12}{'median us':>11}{'p99 us':>10}",
    ]
    for name, med in r["stages"].items():
        lines.append(f"{name:<12}{med:>11.2f}{r['stages_p99'][name]:>10.2f}")
    lines += [
        "-" * 33,
        f"{'tick':<12}{r['tick_median_us']:>11.2f}{r['tick_p99_us']:>10.2f}"
        f"   max {r['tick_max_us']:.1f} us, budget {r['budget_us']:g} us",
        "",
        f"allocated per tick: {r['alloc_bytes_per_tick']:g} bytes at most "
        f"(over {r['alloc_ticks']} ticks, free lists emptied, against an empty function)",
    ]
    return "\n".join(lines)



def run_loop_bench(cfg: FlightConfig, seconds: float, realtime: bool = True,
                   watchdog: bool = True) -> dict:
    """The scheduler alone at ``loop.rate_hz`` for ``seconds``: an empty tick, so what
    is measured is the wake-up lateness the platform gives the loop. With ``watchdog``
    (as every flight has), the tick watchdog's thread runs beside it and watches each
    tick (its cost on the lateness is what ``--no-watchdog`` compares)."""
    from flightsw.io.clock import MonotonicClock
    from flightsw.host.rtsetup import (memory_status, minor_faults, prepare_threads, restore,
                                       setup_realtime, summary, thread_stacks)
    from flightsw.host.scheduler import RateLoop
    from flightsw.host.watchdog import TickWatchdog

    # before the watchdog's thread starts, as in a flight
    steps = prepare_threads(cfg.loop) if realtime else []
    rate = cfg.loop.rate_hz
    n = int(seconds * rate)
    loop = RateLoop(MonotonicClock(), rate, cfg.loop.busy_wait_us * 1e-6, capacity=n + 10)
    left = [n]
    wd = TickWatchdog(cfg.loop.watchdog_s, lambda: None,
                      priority=min(99, cfg.loop.priority + 1) if realtime and cfg.loop.priority
                      else 0) if watchdog else None
    begin = wd.begin if wd else (lambda: None)
    end = wd.end if wd else (lambda: None)

    # The page faults of the loop after its first second (the warm-up: in a flight,
    # the ARMED ticks), taken in the tick that ends it: a comparison per tick.
    warm = min(n - 1, int(rate))
    faults = [None, None]

    def tick(t, late):
        begin()
        left[0] -= 1
        if left[0] == n - warm:
            faults[0] = (minor_faults(), minor_faults(thread=True))
        elif left[0] == 0:      # (the process's count taken around the thread's)
            thread = minor_faults(thread=True)
            faults[1] = (minor_faults(), thread)
        end()
        return left[0] > 0

    try:
        if wd:
            wd.interrupt = False
            wd.start()
        steps += setup_realtime(cfg.loop) if realtime else []
        stacks = thread_stacks()
        with gc_paused():
            loop.run(tick)
        mem = memory_status()
    finally:
        if wd:
            wd.stop()
        if realtime:
            restore()
    f0, f1 = faults
    mem["minor_faults"] = f1[0] - f0[0] if f0 and f1 else None
    mem["minor_faults_loop_thread"] = f1[1] - f0[1] if f0 and f1 else None
    mem["thread_stacks"] = stacks
    s = loop.stats()
    return {"rate_hz": rate, "seconds": seconds, "ticks": s["ticks"], "slips": s["slips"],
            "lateness_p50_us": s["lateness_p50_us"], "lateness_p99_us": s["lateness_p99_us"],
            "lateness_p999_us": s["lateness_p999_us"], "lateness_max_us": s["lateness_max_us"],
            "busy_wait_us": cfg.loop.busy_wait_us, "realtime": summary(steps), "memory": mem,
            "watchdog": watchdog, "watchdog_tripped": bool(wd and wd.tripped),
            "python": platform.python_version(), "machine": platform.machine()}


def format_loop_bench(r: dict) -> str:
    from flightsw.host.rtsetup import format_memory

    on = [k for k, v in r["realtime"].items() if v["ok"]]
    off = [k for k, v in r["realtime"].items() if not v["ok"]]
    return "\n".join([
        f"flightsw bench --loop: {r['ticks']} ticks at {r['rate_hz']:g} Hz "
        f"({r['seconds']:g} s, busy-wait {r['busy_wait_us']:g} us)",
        f"lateness p50 {r['lateness_p50_us']:.1f} us, p99 {r['lateness_p99_us']:.1f} us, "
        f"p99.9 {r['lateness_p999_us']:.1f} us, max {r['lateness_max_us']:.1f} us; "
        f"{r['slips']} slips",
        f"real-time set-up in effect: {', '.join(on) or 'none'}; "
        f"not: {', '.join(off) or 'none'}; tick watchdog "
        f"{'on' if r.get('watchdog') else 'off'}"
        + (" (it tripped: a tick ran past loop.watchdog_s)" if r.get("watchdog_tripped")
           else ""),
        format_memory(r["memory"], "in the loop after its first second"),
    ])


# ----------------------------------------------------------------------------------
# flightsw bench --watchdog: how long a stuck tick keeps the valves open


class _StuckPoses(PoseSourceBase):
    """A pose source that hovers at the start point and gets stuck in its ``stuck_at``-th
    poll: in pure Python ("loop", as the old estimator was in an unwrap loop) or in a
    blocking system call ("syscall")."""

    def __init__(self, cfg: FlightConfig, stuck_at: int, how: str):
        g = cfg.guidance
        self._x = g.center_m[0]
        self._y = g.center_m[1] - g.radius_m
        self._stuck_at = stuck_at
        self._how = how
        self.k = 0
        self.stuck_since = None

    def poll(self, out) -> None:
        self.k += 1
        if self.k == self._stuck_at:
            self.stuck_since = time.monotonic()
            if self._how == "loop":
                x = 1e17
                while x > math.pi:           # never ends: 1e17 - 2 pi == 1e17
                    x = x - 2.0 * math.pi
            else:
                time.sleep(3600.0)
        out[POSE_FRESH] = 1.0
        out[POSE_SEQ] = float(self.k)
        out[POSE_TIME] = self.k * 0.002
        out[POSE_X] = self._x
        out[POSE_Y] = self._y
        out[POSE_THETA] = math.pi / 2
        out[POSE_QUALITY] = 1.0


class _TimedValves(ActuatorBase):
    """An actuator that notes when it was closed (the first time)."""

    def __init__(self):
        self.closed_at = None
        self.counters = array.array("d", bytes(24))

    def write(self, command) -> None:
        pass

    def close(self) -> None:
        if self.closed_at is None:
            self.closed_at = time.monotonic()


def run_watchdog_bench(cfg: FlightConfig, trips: int = 20) -> dict:
    """``trips`` runs of each kind of stuck tick, each a new Flight on the monotonic
    clock (no real-time set-up, no log, no live stream); per kind, the time from the
    moment the tick got stuck to the valves closed (by the watchdog thread) and to
    the run's end (the loop unwound, SAFE). Must run in the main thread."""
    from flightsw.host.flight import Flight

    out = {"watchdog_s": cfg.loop.watchdog_s, "trips": trips, "kinds": {},
           "python": platform.python_version(), "machine": platform.machine()}
    for how in ("loop", "syscall"):
        closed, ended, ok = [], [], 0
        for k in range(trips):
            poses = _StuckPoses(cfg, 50 + k, how)
            valves = _TimedValves()
            f = Flight(cfg, duration_s=60.0, actuator=valves, poses=poses, log_dir=False,
                       live=False, realtime=False)
            s = f.run()
            end = time.monotonic()
            if s["faults"] == ["watchdog"] and valves.closed_at is not None:
                ok += 1
                closed.append((valves.closed_at - poses.stuck_since) * 1000.0)
                ended.append((end - poses.stuck_since) * 1000.0)
        c = np.array(closed or [math.nan])
        e = np.array(ended or [math.nan])
        out["kinds"][how] = {
            "tripped": ok,
            "closed_ms_p50": round(float(np.median(c)), 3),
            "closed_ms_max": round(float(c.max()), 3),
            "ended_ms_p50": round(float(np.median(e)), 3),
            "ended_ms_max": round(float(e.max()), 3)}
    return out


def format_watchdog_bench(r: dict) -> str:
    lines = [f"flightsw bench --watchdog: loop.watchdog_s = {r['watchdog_s'] * 1000:g} ms, "
             f"{r['trips']} stuck ticks of each kind (Python {r['python']}, {r['machine']})",
             "",
             f"{'stuck in':<14}{'tripped':>8}{'valves closed after (p50 / max)':>36}"
             f"{'run ended after (p50 / max)':>32}"]
    for how, k in r["kinds"].items():
        label = {"loop": "a Python loop", "syscall": "a system call"}[how]
        lines.append(f"{label:<14}{k['tripped']:>5}/{r['trips']:<2}"
                     f"{k['closed_ms_p50']:>20.1f} / {k['closed_ms_max']:.1f} ms"
                     f"{k['ended_ms_p50']:>17.1f} / {k['ended_ms_max']:.1f} ms")
    return "\n".join(lines)
