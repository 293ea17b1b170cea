"""``hil sweep bench``: what a sweep's scale-out costs and gains, measured (here in
hil.bench: it flies the wire bench too).

The same sweep (``tasks`` points of the nominal scenario, one trial each per task, the
proportional gain varied a hair so that every point is its own) flown three ways, each
into a fresh folder: one local process, two local processes, and a Dask cluster of two
single-threaded workers on loopback (hil.study.sweep.cluster), each of which has
loaded numba before the timing, as the local pool's parent has. Printed per way: the
trials, the wall time, trials per second, and the scaling efficiency (trials per
second over the one process's, per worker), with the in-process trial's own time
(its loop, over the run's simulated time: times real time). With ``trial``, one
180 s trial's time in process and over the wire in lockstep (sleeping on the sockets,
and busy-polling them): :func:`trial_times`. Figures, not assertions: they are this
machine's.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from flightsw.config import FlightConfig

from hil.study.sweep.run import run_sweep
from hil.study.sweep.spec import parse_sweep
from hil.study.sweep.store import ResultStore

__all__ = ["bench_spec", "run_bench", "format_bench", "trial_times", "format_trial_times"]


def bench_spec(tasks: int, duration_s: float) -> str:
    kps = ", ".join(f"{0.023 + 1e-6 * i:.6f}" for i in range(tasks))
    return (f'[sweep]\nname = "bench"\nscenario = "nominal"\ncontrollers = ["pd"]\n'
            f'trials = 1\nduration_s = {duration_s!r}\n[[sweep.parameter]]\n'
            f'key = "config.control.pd.kp"\nvalues = [{kps}]\n')


def _warm(address: str) -> None:
    """Each worker of the cluster loads numba and the compiled world once before the
    timing, as the local pool's parent does before it forks (a long sweep pays that
    second once per worker; a 12-task bench would show it as lost efficiency)."""
    from distributed import Client

    from hil.model import compiled

    with Client(address, timeout="20s") as client:
        client.run(compiled.usable)


def run_bench(cfg: FlightConfig, tasks: int = 12, duration_s: float = 60.0,
              dask: bool = True, say=lambda line: None) -> dict:
    spec = parse_sweep(bench_spec(tasks, duration_s), "bench")
    ways = [("local, 1 process", {"jobs": 1}, 1), ("local, 2 processes", {"jobs": 2}, 2)]
    out = {"tasks": tasks, "duration_s": duration_s, "ways": []}
    with tempfile.TemporaryDirectory(prefix="hil-sweep-bench-") as tmp:
        cluster = None
        if dask:
            from hil.study.sweep.cluster import LoopbackCluster

            cluster = LoopbackCluster(2, log=Path(tmp) / "cluster.log").__enter__()
            _warm(cluster.address)
            ways.append(("Dask, 2 workers (loopback)", {"scheduler": cluster.address}, 2))
        try:
            for i, (name, kw, workers) in enumerate(ways):
                folder = Path(tmp) / f"way{i}"
                say(f"sweep bench: {name}: {tasks} trials of {duration_s:g} s")
                t0 = time.perf_counter()
                run = run_sweep(spec, cfg, folder, **kw)
                wall = time.perf_counter() - t0
                walls = ResultStore(folder).table().column("wall_s").to_pylist()
                out["ways"].append({"way": name, "workers": workers, "trials": run.flown,
                                    "failed": len(run.failed), "wall_s": round(wall, 3),
                                    "trials_per_s": round(run.flown / wall, 4),
                                    "trial_loop_s": round(statistics.median(walls), 4)})
        finally:
            if cluster is not None:
                cluster.stop()
    base = out["ways"][0]["trials_per_s"]
    for w in out["ways"]:
        w["efficiency"] = round(w["trials_per_s"] / (base * w["workers"]), 3)
    return out


def _timer_cost_us(n: int = 90000) -> float:
    """What ``time_ticks``' timer adds per tick (its wrapper around a tick that does
    nothing), in us: it is counted in the "around" figure."""
    from hil.lockstep.runner import _timed

    acc = [0.0]
    timed = _timed(lambda t: None, acc)
    plain = lambda t: None                      # noqa: E731 - the same call, untimed
    t0 = time.perf_counter()
    for k in range(n):
        plain(0.0)
    base = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(n):
        timed(0.0)
    return max(0.0, (time.perf_counter() - t0 - base) / n * 1e6)


def trial_times(cfg: FlightConfig, duration_s: float = 180.0, repeats: int = 2,
                say=lambda line: None) -> dict:
    """One trial, off-nominal PD for ``duration_s``, before and after, in one run:

    - in process: the Python world (engine "python", before) and the compiled one
      (hil.model.compiled, after), each flown ``repeats`` times, alternating, the
      fastest kept (a shared machine's neighbours only ever slow a run); the whole
      call, its loop, the seconds inside the flight's ticks (``time_ticks``) and the
      world around them per tick;
    - over the wire in lockstep over UDP (hil bench-run: the shim and an unmodified
      flightsw run): sleeping on the sockets (before) and busy-polling them (after).

    Seconds of wall time; per-tick figures in us."""
    from hil.bench.wire import bench_run
    from hil.lockstep.runner import run_scenario
    from hil.model import compiled
    from hil.model.scenario import builtin_scenarios

    scen = builtin_scenarios()["off-nominal"]
    out = {"duration_s": duration_s, "timer_us": round(_timer_cost_us(), 3)}
    engines = ["python"] + (["compiled"] if compiled.AVAILABLE else [])
    if compiled.AVAILABLE:
        run_scenario(cfg, scen, "pd", duration_s=0.1, engine="compiled")   # numba's load
    best: dict[str, dict] = {}
    for i in range(repeats):
        for engine in engines:
            say(f"sweep bench: one in-process trial of {duration_s:g} s, {engine} world "
                f"({i + 1} of {repeats})")
            t0 = time.perf_counter()
            r = run_scenario(cfg, scen, "pd", duration_s=duration_s, engine=engine,
                             time_ticks=True)
            call = time.perf_counter() - t0
            n = len(r.t)
            m = {"call_s": round(call, 3), "loop_s": round(r.wall_s, 3),
                 "ticks_s": round(r.info["tick_s"], 3),
                 "tick_us": round(r.info["tick_s"] / n * 1e6, 2),
                 "around_us": round((r.wall_s - r.info["tick_s"]) / n * 1e6, 2),
                 "steady_max_mm": r.metrics.steady.max_mm}
            if engine not in best or m["call_s"] < best[engine]["call_s"]:
                best[engine] = m
    out["in_process"] = best
    with tempfile.TemporaryDirectory(prefix="hil-sweep-bench-wire-") as tmp:
        for name, busy in (("sleeping", False), ("busy_poll", True)):
            say(f"sweep bench: one lockstep trial over UDP of {duration_s:g} s"
                + (", busy-polling" if busy else ", sleeping"))
            r = bench_run(cfg, scen, "pd", duration_s=duration_s, out_dir=Path(tmp) / name,
                          busy_poll=busy)
            out.setdefault("wire", {})[name] = {"wall_s": r.get("wall_s")}
    return out


def format_bench(b: dict) -> str:
    lines = [f"hil sweep bench: {b['tasks']} trials of {b['duration_s']:g} s (nominal, PD), "
             f"one per task",
             f"{'':<30}{'trials':>7}{'wall':>9}{'trials/s':>10}{'efficiency':>12}"
             f"{'loop/trial':>12}{'x real time':>13}"]
    for w in b["ways"]:
        lines.append(f"{w['way']:<30}{w['trials']:>7}{w['wall_s']:>8.2f}s{w['trials_per_s']:>10.3f}"
                     f"{w['efficiency'] * 100:>11.0f}%{w['trial_loop_s']:>11.3f}s"
                     f"{b['duration_s'] / w['trial_loop_s']:>12.0f}x")
    t = b.get("trial")
    if t:
        lines += format_trial_times(t)
    return "\n".join(lines)


def format_trial_times(t: dict) -> list[str]:
    """The before-and-after table of :func:`trial_times`."""
    d = t["duration_s"]
    ip, wire = t["in_process"], t["wire"]

    def x(s):
        return f"{s:7.2f} s {d / s:5.0f}x" if s else f"{'-':>16}"

    lines = [f"one trial, off-nominal PD, {d:g} s{'':<14}{'before':>20}{'after':>20}",
             f"  in process{'':<28}{'(Python world)':>20}{'(compiled world)':>20}"]
    py, co = ip.get("python"), ip.get("compiled")
    rows = [("the whole trial", "call_s", x), ("its loop", "loop_s", x),
            ("in the flight's ticks, per tick", "tick_us", lambda v: f"{v:13.2f} us"),
            ("the world around them, per tick", "around_us", lambda v: f"{v:13.2f} us")]
    for label, key, f in rows:
        lines.append(f"    {label:<36}{f(py[key]):>20}"
                     + (f"{f(co[key]):>20}" if co else f"{'(no numba)':>20}"))
    lines.append(f"    (the tick timer's own cost, in 'around': {t['timer_us']:.2f} us a tick; "
                 f"steady max {py['steady_max_mm']:.3f} mm both)")
    lines.append(f"  over the wire, lockstep UDP{'':<11}{'(sleeping)':>20}{'(--busy-poll)':>20}")
    lines.append(f"    {'the whole trial':<36}{x(wire['sleeping']['wall_s']):>20}"
                 f"{x(wire['busy_poll']['wall_s']):>20}")
    return lines
