"""SWP-8..11: hil sweep at scale: a bounded window of tasks in flight, a broken pool's
finished tasks not flown again, rows written in bounded parts and kept on an
interruption, a configuration built once per distinct override set."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import hil.study.sweep.run as sweep_run
import hil.study.sweep.spec as sweep_spec
from flightsw.config import default_config
from hil.study.sweep import ResultStore, parse_sweep, run_sweep

# -- SWP-8, SWP-9: _on_pool with stand-in work (module level: the pool pickles it) --


def mark_and_return(task):
    """A task: (name, folder, kill_once). Counts its runs in the folder; the task with
    kill_once set exits its worker the first time (a lost worker: the pool breaks);
    a task named "bad..." raises."""
    name, folder, kill_once = task
    runs = Path(folder) / f"{name}.runs"
    with open(runs, "a") as f:
        f.write("x")
    if kill_once and runs.stat().st_size == 1:
        os._exit(1)
    if name.startswith("bad"):
        raise ValueError(f"{name} fails")
    return [{"trial_key": name}]


class CountingPool(sweep_run.ProcessPoolExecutor):
    """ProcessPoolExecutor that notes the most futures outstanding at once."""

    most = 0

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self._out = 0

    def submit(self, fn, *args, **kwargs):
        fut = super().submit(fn, *args, **kwargs)
        self._out += 1
        CountingPool.most = max(CountingPool.most, self._out)

        def done(_):
            self._out -= 1
        fut.add_done_callback(done)
        return fut


def test_the_pool_has_a_bounded_window_in_flight(tmp_path, monkeypatch):
    """SWP-8: 40 tasks on 2 processes, at most 4 per process outstanding."""
    monkeypatch.setattr(sweep_run, "ProcessPoolExecutor", CountingPool)
    CountingPool.most = 0
    tasks = [(f"t{i}", str(tmp_path), False) for i in range(40)]
    back = []
    sweep_run._on_pool(2, tasks, lambda t, rows=None, error=None: back.append((t, rows, error)),
                       lambda: len(back), None, lambda line: None, fn=mark_and_return)
    assert sorted(t[0] for t, _, _ in back) == sorted(t[0] for t in tasks)
    assert all(e is None for _, _, e in back)
    assert 2 <= CountingPool.most <= sweep_run.WINDOW_PER_WORKER * 2


def test_a_task_back_before_the_pool_broke_is_not_flown_again(tmp_path):
    """SWP-9: the 12th task exits its worker the first time: the pool breaks and a new
    one takes what had not come back. Every task that had come back ran once; every
    task is back once, with its rows."""
    tasks = [(f"t{i:02d}", str(tmp_path), i == 11) for i in range(24)]
    tasks[1] = ("bad01", str(tmp_path), False)       # back (failed) long before the break
    events = []                       # ("back", name) and ("lost", line), in order
    sweep_run._on_pool(2, tasks,
                       lambda t, rows=None, error=None: events.append(("back", t[0], rows, error)),
                       lambda: sum(e[0] == "back" for e in events), None,
                       lambda line: events.append(("lost", line)), fn=mark_and_return)
    lost = [i for i, e in enumerate(events) if e[0] == "lost"]
    assert len(lost) == 1 and "a local worker was lost" in events[lost[0]][1]
    back = [e for e in events if e[0] == "back"]
    assert sorted(e[1] for e in back) == sorted(t[0] for t in tasks)     # once each
    assert [e[1] for e in back if e[3] is not None] == ["bad01"]
    assert "ValueError: bad01 fails" in next(e[3] for e in back if e[1] == "bad01")
    assert all(e[3] is None and e[2] == [{"trial_key": e[1]}] for e in back if e[1] != "bad01")
    runs = {t[0]: (tmp_path / f"{t[0]}.runs").stat().st_size for t in tasks}
    assert runs["bad01"] == 1
    before = [e[1] for e in events[:lost[0]]]
    assert before and all(runs[n] == 1 for n in before), (before, runs)
    assert runs["t11"] == 2 and max(runs.values()) <= 2


# -- SWP-10: the store's parts -----------------------------------------------------

SMALL = ('[sweep]\nname = "p"\nscenario = "nominal"\ntrials = 1\ngroup = 1\n'
         '[[sweep.parameter]]\nkey = "config.control.pd.kp"\n'
         'values = [0.020, 0.021, 0.022, 0.023, 0.024]\n')


def _fake_run_task(task):
    return [{"sweep": task.sweep, "point": task.point, "trial_key":
             sweep_run.trial_key(task.point, task.controller, s), "controller": task.controller,
             "seed": s, "steady_max_mm": 1.0} for s in task.seeds]


def _ctrl_c_in_task(n: int):
    """run_task's stand-in: Ctrl-C in the n-th task (1-based), _fake_run_task before."""
    calls = []

    def interrupted(task):
        calls.append(task)
        if len(calls) == n:
            raise KeyboardInterrupt
        return _fake_run_task(task)
    return interrupted


def test_rows_go_into_bounded_parts(tmp_path, monkeypatch):
    """SWP-10: ten trials (five points, two controllers), parts of at most 4 rows."""
    monkeypatch.setattr(sweep_run, "run_task", _fake_run_task)
    monkeypatch.setattr(sweep_run, "FLUSH_ROWS", 4)
    monkeypatch.setattr(sweep_run, "FLUSH_S", 1e9)
    run = run_sweep(parse_sweep(SMALL), default_config(), tmp_path / "out", jobs=1)
    assert run.flown == 10 and run.failed == {}
    store = ResultStore(tmp_path / "out")
    import pyarrow.parquet as pq

    sizes = sorted(pq.read_table(p).num_rows for p in store.parts())
    assert sizes == [2, 4, 4]
    assert len(store.done()) == 10


def test_an_interrupted_run_has_written_what_came_back(tmp_path, monkeypatch):
    """SWP-10: Ctrl-C in the fourth task: the three before it are on record, though no
    part was due yet; the run again flies only the seven others."""
    monkeypatch.setattr(sweep_run, "run_task", _ctrl_c_in_task(4))
    monkeypatch.setattr(sweep_run, "FLUSH_S", 1e9)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(parse_sweep(SMALL), default_config(), tmp_path / "out", jobs=1)
    assert len(ResultStore(tmp_path / "out").done()) == 3
    monkeypatch.setattr(sweep_run, "run_task", _fake_run_task)
    again = run_sweep(parse_sweep(SMALL), default_config(), tmp_path / "out", jobs=1)
    assert (again.before, again.flown) == (3, 7)


# -- SWP-11: configurations built once per distinct override set ------------------

def test_a_grids_configurations_are_built_once_each(monkeypatch):
    """SWP-11: 3 PWM frequencies x 4 periods: 3 configurations built, 12 points, the
    points of one frequency sharing one; the keys as with a configuration per point."""
    spec = parse_sweep('[sweep]\nname = "g"\nscenario = "off-nominal"\n'
                       '[[sweep.parameter]]\nkey = "config.actuator.pwm_hz"\n'
                       'values = [10.0, 20.0, 40.0]\n'
                       '[[sweep.parameter]]\nkey = "scenario.perturbation.period_s"\n'
                       'values = [5.0, 7.0, 10.0, 30.0]\n')
    real = sweep_spec.with_overrides
    built = []

    def counting(cfg, **over):
        built.append(over)
        return real(cfg, **over)

    monkeypatch.setattr(sweep_spec, "with_overrides", counting)
    pts = spec.points(default_config(), version="1")
    assert len(pts) == 12 and len(built) == 3
    by_hz = {}
    for p in pts:
        by_hz.setdefault(p.values["config.actuator.pwm_hz"], set()).add(id(p.cfg))
    assert {hz: len(ids) for hz, ids in by_hz.items()} == {10.0: 1, 20.0: 1, 40.0: 1}
    assert [p.cfg.actuator.pwm_hz for p in pts[:4]] == [10.0] * 4
    assert len({p.key for p in pts}) == 12


def test_rows_do_not_wait_for_the_next_task(tmp_path, monkeypatch):
    """SWP-10: the first task's rows are on disk while the second is still flying
    (FLUSH_S 0.2 s here; the second task waits for them, up to 30 s)."""
    import time

    out = tmp_path / "out"
    seen = []

    def slow_second(task):
        if seen:                                   # the second task and later
            deadline = time.monotonic() + 30.0
            while not ResultStore(out).parts() and time.monotonic() < deadline:
                time.sleep(0.02)
            seen.append(len(ResultStore(out).done()))
        else:
            seen.append(0)
        return _fake_run_task(task)

    monkeypatch.setattr(sweep_run, "run_task", slow_second)
    monkeypatch.setattr(sweep_run, "FLUSH_S", 0.2)
    run_sweep(parse_sweep(SMALL), default_config(), out, jobs=1)
    assert seen[1] == 1                # the first task's row, written by the thread


def test_a_batch_with_a_row_twice_counts_it_once(tmp_path, monkeypatch):
    """SWP-10: the rows written are the store's count, a trial key once."""
    def twice(task):
        rows = _fake_run_task(task)
        return rows + rows

    monkeypatch.setattr(sweep_run, "run_task", twice)
    run = run_sweep(parse_sweep(SMALL), default_config(), tmp_path / "out", jobs=1)
    assert run.flown == 10 and len(ResultStore(tmp_path / "out").table()) == 10


def test_on_record_before_counts_trials_not_tasks(tmp_path, monkeypatch):
    """SWP-10: trials 3 in groups of 2 (a point's tasks: seeds 0-1, then 2); after an
    interruption in the third task, the run again finds the first two tasks' 3 trials
    on record, not 2 (the tasks) and flies the 27 others."""
    spec = SMALL.replace("trials = 1\ngroup = 1", "trials = 3\ngroup = 2")
    monkeypatch.setattr(sweep_run, "run_task", _ctrl_c_in_task(3))
    with pytest.raises(KeyboardInterrupt):
        run_sweep(parse_sweep(spec), default_config(), tmp_path / "out", jobs=1)
    monkeypatch.setattr(sweep_run, "run_task", _fake_run_task)
    again = run_sweep(parse_sweep(spec), default_config(), tmp_path / "out", jobs=1)
    assert (again.trials, again.before, again.flown) == (30, 3, 27)
