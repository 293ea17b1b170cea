"""``hil sweep bench``: what a sweep's scale-out costs and gains, measured (here in
hil.bench: it flies the wire bench too).

The same sweep (``tasks`` points of the nominal scenario, one trial each per task, the
proportional gain varied a hair so that every point is its own) flown three ways, each
into a fresh folder: one local process, two local processes, and a Dask cluster of two
single-threaded workers on loopback (hil.study.sweep.cluster). Printed per way: the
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

__all__ = ["bench_spec", "run_bench", "format_bench"]


def bench_spec(tasks: int, duration_s: float) -> str:
    kps = ", ".join(f"{0.023 + 1e-6 * i:.6f}" for i in range(tasks))
    return (f'[sweep]\nname = "bench"\nscenario = "nominal"\ncontrollers = ["pd"]\n'
            f'trials = 1\nduration_s = {duration_s!r}\n[[sweep.parameter]]\n'
            f'key = "config.control.pd.kp"\nvalues = [{kps}]\n')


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


def trial_times(cfg: FlightConfig, duration_s: float = 180.0, say=lambda line: None) -> dict:
    """One trial's time, off-nominal PD for ``duration_s``: in process (the campaign's
    run_trial: its loop and the whole call) and over the wire in lockstep over UDP
    (hil bench-run: the shim and an unmodified flightsw run), sleeping on the sockets
    and busy-polling them. Seconds of wall time."""
    from hil.bench.wire import bench_run
    from hil.model.scenario import builtin_scenarios
    from hil.study.campaign import CampaignSpec, run_trial

    scen = builtin_scenarios()["off-nominal"]
    out = {"duration_s": duration_s}
    say(f"sweep bench: one in-process trial of {duration_s:g} s")
    t0 = time.perf_counter()
    tr = run_trial(cfg, scen, "pd", 0, CampaignSpec(duration_s=duration_s))
    out["in_process_s"] = round(time.perf_counter() - t0, 3)
    out["in_process_loop_s"] = round(tr.wall_s, 3)
    with tempfile.TemporaryDirectory(prefix="hil-sweep-bench-wire-") as tmp:
        for name, busy in (("wire_sleeping_s", False), ("wire_busy_poll_s", True)):
            say(f"sweep bench: one lockstep trial over UDP of {duration_s:g} s"
                + (", busy-polling" if busy else ""))
            r = bench_run(cfg, scen, "pd", duration_s=duration_s, out_dir=Path(tmp) / name,
                          busy_poll=busy)
            out[name] = r.get("wall_s")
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
        d = t["duration_s"]
        lines.append(f"one trial, off-nominal PD, {d:g} s:")
        for label, key in (("in process (run_trial)", "in_process_s"),
                           ("  its loop", "in_process_loop_s"),
                           ("over the wire, lockstep UDP, sleeping", "wire_sleeping_s"),
                           ("over the wire, lockstep UDP, --busy-poll", "wire_busy_poll_s")):
            v = t.get(key)
            if v:
                lines.append(f"  {label:<44}{v:>8.2f} s{d / v:>8.0f}x real time")
    return "\n".join(lines)
