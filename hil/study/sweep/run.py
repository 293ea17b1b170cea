"""Flying a sweep: the missing trials, grouped into tasks, on a local process pool or
on a Dask cluster, the results recorded as they arrive.

The one unit of work is a campaign's trial (:func:`hil.study.campaign.run_trial`,
seed by seed): a task is some trials of one point and one controller, and returns
their rows. Tasks are grouped (``group`` trials each; by default a point's trials
for a controller, at most 8) so that a task takes seconds against the milliseconds a
scheduler spends on it.

Where they run:

- no scheduler: a process pool of ``jobs`` processes here (concurrent.futures), the
  embedded default;
- ``scheduler="tcp://HOST:8786"``: a Dask cluster (``distributed``) started by the
  user (``dask scheduler``; ``dask worker tcp://HOST:8786`` on each machine, with the
  project installed there). A worker lost mid-task is the scheduler's to recover: its
  tasks go to another worker; what comes back twice is recorded once (the store).

A task that fails (raises, or is lost more often than the scheduler allows) is
counted and named; the sweep goes on, and a re-run flies what is missing.

Requirements (tests/e2e/test_sweep_dask.py): SWP-5 a sweep on a real Dask cluster
(a scheduler and two worker processes on loopback) gives, trial by trial, the local
pool's results; SWP-6 a worker killed mid-sweep (SIGKILL), the sweep completes with
every trial exactly once; an interrupted sweep resumed flies only what is missing.

At scale (a design of up to a million points, hil.study.sweep.spec.MAX_POINTS): at
most WINDOW_PER_WORKER tasks per worker are in flight, on the pool and on the
cluster, the rest submitted as tasks come back; rows are written in parts of up to
FLUSH_ROWS, at least every FLUSH_S seconds, and whatever ends a run (its end, an
error, Ctrl-C) what came back is written first.

Requirements (tests/hil/test_sweep_scale.py): SWP-8 the tasks in flight on a local
pool never exceed WINDOW_PER_WORKER per process; SWP-9 a task whose rows came back
before a lost worker broke the pool is not flown again on the new one; SWP-10 rows
go into parts of at most FLUSH_ROWS, and an interrupted run has written every row
that came back.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from flightsw.config import FlightConfig

from hil.model import compiled
from hil.model.scenario import Scenario
from hil.study.campaign import CampaignSpec, run_trial
from hil.study.sweep.spec import Point, SweepSpec, code_version, trial_key
from hil.study.sweep.store import ResultStore

__all__ = ["Task", "SweepRun", "plan_tasks", "run_task", "run_sweep"]

DEFAULT_GROUP_MAX = 8


@dataclass(frozen=True)
class Task:
    """Trials ``seeds`` of one point for one controller; what a worker needs, all of
    it picklable."""

    sweep: str
    point: str
    index: int
    values: dict
    scenario: Scenario
    cfg: FlightConfig
    controller: str
    seeds: tuple[int, ...]
    spec: CampaignSpec
    code: str

    @property
    def name(self) -> str:
        return f"{self.sweep}-{self.point}-{self.controller}-{self.seeds[0]}"


def run_task(task: Task) -> list[dict]:
    """Fly a task's trials (run_trial, the campaign's); one row each (the store's
    columns). A worker whose code is not the sweep's refuses (its results would be
    recorded under the sweep's version)."""
    mine = code_version()
    if mine != task.code:
        raise RuntimeError(f"this worker's code ({mine}) is not the sweep's ({task.code}): "
                           f"install the same build on every worker")
    rows = []
    for seed in task.seeds:
        tr = run_trial(task.cfg, task.scenario, task.controller, seed, task.spec)
        row = {"sweep": task.sweep, "point": task.point, "point_index": task.index,
               "trial_key": trial_key(task.point, task.controller, seed),
               "controller": task.controller, "seed": int(seed)}
        row.update(task.values)
        row.update({"steady_max_mm": _f(tr.steady_max_mm), "steady_rms_mm": _f(tr.steady_rms_mm),
                    "transient_max_mm": _f(tr.transient_max_mm),
                    "impulse_ns": _f(tr.info.get("impulse_ns")),
                    "force_saturated_s": _f(tr.info.get("force_saturated_s")),
                    "torque_saturated_s": _f(tr.info.get("torque_saturated_s")),
                    "faults": ",".join(map(str, tr.faults)), "wall_s": float(tr.wall_s),
                    "code": task.code})
        rows.append(row)
    return rows


def _f(x) -> float:
    return math.nan if x is None else float(x)


def plan_tasks(spec: SweepSpec, points: list[Point], done: set[str],
               version: str | None = None) -> list[Task]:
    """The tasks for every trial not in ``done`` (trial keys), point by point."""
    version = version or code_version()
    group = spec.group or max(1, min(spec.trials, DEFAULT_GROUP_MAX))
    seeds = [spec.seed + i for i in range(spec.trials)]
    cspec = spec.campaign_spec()
    tasks = []
    for p in points:
        for c in spec.controllers:
            missing = [s for s in seeds if trial_key(p.key, c, s) not in done]
            for i in range(0, len(missing), group):
                tasks.append(Task(spec.name, p.key, p.index, p.values, p.scenario, p.cfg, c,
                                  tuple(missing[i:i + group]), cspec, version))
    return tasks


@dataclass
class SweepRun:
    """What a run of a sweep did: trials in the design, on record before, flown now,
    and the tasks that failed (name: why)."""

    points: int
    trials: int
    before: int
    flown: int = 0
    failed: dict = field(default_factory=dict)
    wall_s: float = 0.0
    where: str = ""

    def summary(self) -> dict:
        return {"points": self.points, "trials": self.trials, "on_record_before": self.before,
                "flown": self.flown, "failed_tasks": self.failed, "wall_s": round(self.wall_s, 3),
                "where": self.where}


def run_sweep(spec: SweepSpec, cfg: FlightConfig, out: Path, *, jobs: int | None = None,
              scheduler: str | None = None, scenarios: dict | None = None,
              progress: Callable[[str], None] | None = None,
              stop_after: int | None = None) -> SweepRun:
    """Fly what is missing of ``spec`` into ``out`` (its store, spec.json, points.json);
    ``stop_after``: stop once that many tasks are recorded (a test's interruption)."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    points = spec.points(cfg, scenarios)
    store = ResultStore(out)
    store.lock()
    try:
        return _run(spec, points, store, out, t0, jobs, scheduler, progress, stop_after)
    finally:
        store.unlock()


FLUSH_ROWS = 1024      # rows held before they are written as one part file...
FLUSH_S = 2.0          # ...or seconds since the last write: what a crash can lose


def _run(spec, points, store, out, t0, jobs, scheduler, progress, stop_after) -> SweepRun:
    _write_meta(out, spec, points)
    done = store.done()
    total = len(points) * len(spec.controllers) * spec.trials
    tasks = plan_tasks(spec, points, done)
    missing = sum(len(t.seeds) for t in tasks)
    run = SweepRun(len(points), total, total - missing)
    say = progress or (lambda line: None)
    say(f"sweep {spec.name}: {len(points)} points, {total} trials, {run.before} on record, "
        f"{missing} to fly in {len(tasks)} tasks")
    if not tasks:
        run.wall_s = time.perf_counter() - t0
        return run
    recorded = 0
    # Rows are written in parts of up to FLUSH_ROWS, none held longer than FLUSH_S: a
    # part per task would be 100,000 files for a large sweep (and its resume reads
    # every one); a sweep killed loses at most FLUSH_S of results. A thread writes
    # what has waited FLUSH_S while no task comes back (a long task, a slow cluster).
    held: list[dict] = []            # rows back, not yet in a part file
    since = [0.0]                    # when the oldest held row came back (monotonic)
    lock = threading.Lock()
    stop = threading.Event()
    failure: list[BaseException] = []

    def flush():                     # (under the lock)
        if held:
            run.flown += store.write(held)
            held.clear()

    def flusher():
        while not stop.wait(FLUSH_S / 4):
            with lock:
                if held and time.monotonic() - since[0] >= FLUSH_S and not failure:
                    try:
                        flush()
                    except BaseException as exc:  # the run's thread raises it
                        failure.append(exc)

    def got(task, rows=None, error=None):
        nonlocal recorded
        with lock:
            if failure:
                raise failure[0]
            if error is not None:
                run.failed[task.name] = error
                say(f"task {task.name}: FAILED: {error}")
                return
            if not held:
                since[0] = time.monotonic()
            held.extend(rows)
            recorded += 1
            if len(held) >= FLUSH_ROWS or time.monotonic() - since[0] >= FLUSH_S:
                flush()
            say(f"[{run.before + run.flown + len(held)}/{total}] point {task.index} "
                f"{task.controller} seeds {task.seeds[0]}..{task.seeds[-1]}")

    writer = threading.Thread(target=flusher, name="hil-sweep-flush", daemon=True)
    writer.start()
    try:
        if scheduler:
            run.where = f"dask {scheduler}"
            _on_dask(scheduler, tasks, got, stop_after=stop_after)
        else:
            jobs = max(1, min(jobs or os.cpu_count() or 1, len(tasks)))
            run.where = f"local pool of {jobs}"
            if jobs == 1:
                for task in tasks:
                    try:
                        got(task, run_task(task))
                    except Exception as exc:  # noqa: BLE001 - named, counted, goes on
                        got(task, error=f"{type(exc).__name__}: {exc}")
                    if stop_after is not None and recorded >= stop_after:
                        break
            else:
                _on_pool(jobs, tasks, got, lambda: recorded, stop_after, say)
    finally:
        stop.set()
        writer.join()
        with lock:
            flush()                  # whatever ends the run: what came back is kept
            # (a write that failed in the thread stopped the run at the next task;
            # its rows were held, and are written here or this raises)
    run.wall_s = time.perf_counter() - t0
    return run


POOL_REBUILDS = 3       # a local worker lost (killed, out of memory): a new pool, so often


WINDOW_PER_WORKER = 4   # tasks in flight per worker: enough to keep it busy, and a
                        # million-task sweep is not a million futures at once


def _on_pool(jobs, tasks, got, recorded, stop_after, say, fn=None) -> None:
    """The tasks on a local process pool, at most WINDOW_PER_WORKER x ``jobs`` in
    flight; a pool broken by a lost worker is rebuilt (up to POOL_REBUILDS times) and
    the tasks not yet back go to the new one (those back are not flown again).
    ``fn``: what a worker runs (run_task)."""
    from concurrent.futures.process import BrokenProcessPool

    fn = fn or run_task
    left = list(tasks)
    window = WINDOW_PER_WORKER * jobs
    for attempt in range(POOL_REBUILDS + 1):
        broken = False
        back = set()
        compiled.usable()     # numba loaded once here: forked workers inherit it
        with ProcessPoolExecutor(jobs) as pool:
            queue = iter(left)
            futs: dict = {}

            def top_up():
                while len(futs) < window:
                    t = next(queue, None)
                    if t is None:
                        return
                    futs[pool.submit(fn, t)] = t
            top_up()
            try:
                while futs and not broken:
                    finished, _ = wait(futs, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        t = futs.pop(fut)
                        try:
                            rows = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        except Exception as exc:  # noqa: BLE001 - named, counted, goes on
                            got(t, error=f"{type(exc).__name__}: {exc}")
                        else:
                            got(t, rows)
                        back.add(id(t))
                        if stop_after is not None and recorded() >= stop_after:
                            return
                    if not broken:
                        top_up()
            finally:
                for f in futs:
                    f.cancel()
        if not broken:
            return
        left = [t for t in left if id(t) not in back]
        if attempt < POOL_REBUILDS:
            say(f"a local worker was lost: a new pool for the {len(left)} tasks left")
    for t in left:
        got(t, error="BrokenProcessPool: local workers lost "
                     f"{POOL_REBUILDS + 1} times; run the sweep again")


CONNECT_TIMEOUT_S = 20.0
WINDOW_REFRESH_S = 1.0  # the cluster's threads asked again at most this often (as
                        # tasks come back, failed or not): workers that join are used


def _on_dask(address: str, tasks, got, stop_after=None) -> None:
    try:
        from distributed import Client, as_completed as dask_completed
    except ImportError:
        raise RuntimeError("hil sweep --scheduler needs Dask: pip install 'flightsw[sweep]'") \
            from None
    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
    except OSError as exc:
        raise ConnectionError(f"--scheduler: cannot reach {address} ({exc}): is `dask "
                              f"scheduler` running there?") from None
    with client:
        queue = iter(tasks)
        futs: dict = {}
        flowing = dask_completed()

        def window() -> int:
            # the cluster's threads now (workers come and go): so many tasks each
            return WINDOW_PER_WORKER * max(1, sum(client.nthreads().values()))

        def top_up(limit: int):
            while len(futs) < limit:
                t = next(queue, None)
                if t is None:
                    return
                f = client.submit(run_task, t, pure=False, key=f"hil-sweep-{t.name}")
                futs[f] = t
                flowing.add(f)
        limit = window()
        asked = time.monotonic()
        top_up(limit)
        n = 0
        try:
            for fut in flowing:
                t = futs.pop(fut)
                try:
                    got(t, fut.result())
                    n += 1
                except Exception as exc:  # noqa: BLE001 - KilledWorker too
                    got(t, error=f"{type(exc).__name__}: {exc}")
                if stop_after is not None and n >= stop_after:
                    break
                if time.monotonic() - asked >= WINDOW_REFRESH_S:
                    limit, asked = window(), time.monotonic()
                top_up(limit)
        finally:
            client.cancel(list(futs))


def _write_meta(out: Path, spec: SweepSpec, points: list[Point]) -> None:
    """spec.json: the sweep as flown (its parameters, designs, points and their keys),
    for the report and for a reader of the results."""
    meta = {"name": spec.name, "scenario": spec.scenario, "design": spec.design,
            "controllers": list(spec.controllers), "trials": spec.trials, "seed": spec.seed,
            "duration_s": spec.duration_s, "parameters": [p.key for p in spec.parameters],
            "fixed": dict(spec.fixed),
            "code": code_version(),
            "points": [{"index": p.index, "key": p.key, "values": p.values} for p in points]}
    tmp = out / ".spec.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, out / "spec.json")
