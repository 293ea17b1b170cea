"""A campaign's trials from the platform's collected logs: each run's series on the
common time base of :mod:`ground.campaign.stats`, then the same statistics, files and
figures as ``hil campaign``.

A trial flown on the platform has no truth: its series are the onboard estimate's,
as the thesis' own experiments had only the motion capture: the tracking error is the
record's ``track_err`` (eq. 4.4 on the estimate), the position relative to the target
``est_x``/``est_y`` less the run's circle centre (its ``config.toml``), SAC's K_e the
record's. Time is from the first RUNNING tick. The samples are taken at every
``every_s`` on [0, T) by linear interpolation between ticks, T the shortest running
time of the trials, so that every trial has a value at every sample.

Requirements (tests/e2e/test_ground_campaign.py): CLOG-1 a trial's series are its
log's columns at the sample times; CLOG-2 the statistics over several logs are numpy's
over the same series.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightsw.config import ConfigError, load_config_text
from flightsw.io import read_log

from ground.campaign.stats import KE_FIELDS, SERIES, Campaign, ControllerStats, Trial
from ground.report import report

__all__ = ["LoggedRun", "read_run", "trials_on_grid", "campaign_from_logs", "final_pose",
           "first_pose"]

_RUNNING = 2.0


@dataclass
class LoggedRun:
    """One collected run: its name, controller, time from RUNNING ``t`` (M,) s, the
    raw series (len(SERIES), M) at every running tick, and ``report``'s figures."""

    name: str
    controller: str
    t: np.ndarray
    raw: np.ndarray
    report: dict


def _running(folder: Path):
    log = read_log(folder / "flight.fswlog")
    running = log.column("state") == _RUNNING
    if not running.any():
        raise ConfigError(f"run {folder.name}: expected a log with RUNNING ticks, got none "
                          f"(it never flew)")
    return log, running


def read_run(folder: Path) -> LoggedRun:
    """A collected run's series (module docstring); ConfigError (one line) if it has no
    log or never ran."""
    folder = Path(folder)
    rep = report(folder)                           # (checks the run and its log)
    meta = json.loads((folder / "run.json").read_text())
    cfg = load_config_text((folder / "config.toml").read_text(), source=f"{folder.name}/config.toml")
    cx, cy = cfg.guidance.center_m
    log, running = _running(folder)
    t = log.column("t")[running]
    rows = [log.column("track_err")[running] * 1e3, log.column("est_x")[running] - cx,
            log.column("est_y")[running] - cy]
    rows += [log.column(f)[running] for f in KE_FIELDS]
    return LoggedRun(folder.name, meta["controller"], t - t[0], np.vstack(rows), rep)


def trials_on_grid(runs: list[LoggedRun], every_s: float = 0.05):
    """(t, trials): the sample times (T,) s on [0, shortest running time) and each
    run as a :class:`Trial` sampled there (seed: its place in ``runs``)."""
    if not runs:
        raise ValueError("trials_on_grid: expected at least one run, got none")
    end = min(float(r.t[-1]) for r in runs)
    n = max(1, int(math.floor(end / every_s + 1e-9)) + 1)
    t = np.arange(n) * every_s
    trials = []
    for i, r in enumerate(runs):
        series = np.vstack([np.interp(t, r.t, row) for row in r.raw])
        rep = r.report
        trials.append(Trial(i, r.controller, t.copy(), series, rep.get("steady_max_mm"),
                            rep.get("steady_rms_mm"), rep.get("transient_max_mm"),
                            list(rep.get("faults") or []), float(rep.get("running_s") or 0.0)))
    return t, trials


def campaign_from_logs(scenario: str, folders_by_controller: dict[str, list[Path]],
                       every_s: float = 0.05, spec: dict | None = None) -> Campaign:
    """The campaign of the collected runs ``folders_by_controller`` ({"pd": [...], ...}),
    every controller on one time base (the shortest of all the runs)."""
    runs = {c: [read_run(f) for f in fs] for c, fs in folders_by_controller.items() if fs}
    if not runs:
        raise ValueError("campaign_from_logs: expected at least one run, got none")
    everything = [r for rs in runs.values() for r in rs]
    t, trials = trials_on_grid(everything, every_s)
    stats, i = {}, 0
    for c, rs in runs.items():
        stats[c] = ControllerStats.of(c, trials[i:i + len(rs)])
        i += len(rs)
    info = {"source": "platform logs", "every_s": every_s,
            "runs": {c: [r.name for r in rs] for c, rs in runs.items()}, **(spec or {})}
    return Campaign(scenario, 0, info, t, stats, 0.0, 1)


def _pose_at(folder: Path, which: int):
    log, running = _running(Path(folder))
    k = np.flatnonzero(running)[which]
    rec = log.records[k]
    idx = {n: i for i, n in enumerate(log.fields)}
    return (float(rec[idx["est_x"]]), float(rec[idx["est_y"]]), float(rec[idx["est_theta"]]))


def first_pose(folder: Path):
    """(x m, y m, theta rad) estimated at a run's first RUNNING tick."""
    return _pose_at(folder, 0)


def final_pose(folder: Path):
    """(x m, y m, theta rad) estimated at a run's last RUNNING tick."""
    return _pose_at(folder, -1)
