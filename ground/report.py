"""``ground report RUN``: what a collected run shows.

From the onboard log: the tracking error of the estimate (eq. 4.4: the record's
``track_err``) over the transient (the first 15 s of RUNNING) and the steady state
(from 30 s), the run's end (state, faults), loop figures (slips, lateness), pose
counts, saturation; and from ``run.json`` the live stream's counts. With matplotlib,
``report.png`` (or .pdf, .svg: ``formats``) in the run's folder: the trajectory of the
estimate against the circle and the error against time, the steady state shaded, in
the style of hil's figures (:mod:`ground.figstyle`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightsw.config import ConfigError, load_config_text
from flightsw.tick import Fault
from flightsw.io import read_log

from ground import figstyle

__all__ = ["report", "format_report", "report_figure", "TRANSIENT_END_S", "STEADY_START_S"]

# The windows of the statistics (s from the start of RUNNING): the transient [0, 15),
# the steady state [30, end], as the simulator's (hil.model.metrics, which ground may
# not import; tests/hil/test_figure_style.py holds the two equal). The figure marks
# the steady state from here too.
TRANSIENT_END_S = 15.0
STEADY_START_S = 30.0

# The figure's samples: at most this rate (a 500 Hz log decimated; a PDF or SVG of
# every tick of a 180 s run would be megabytes of points no one can see).
_FIGURE_RATE_HZ = 100.0


def report(folder: Path, figures: bool = False, formats=("png",)) -> dict:
    folder = Path(folder)
    if not (folder / "run.json").is_file():
        raise ConfigError(f"run: expected a run on record, got {folder.name!r}")
    meta = json.loads((folder / "run.json").read_text())
    logfile = folder / "flight.fswlog"
    if not logfile.is_file():
        raise ConfigError(f"run {folder.name}: expected its log collected "
                          f"(state {meta.get('state')}), got none yet")
    log = read_log(logfile)
    t = log.column("t")
    state = log.column("state")
    running = state == 2.0
    out = {"run": meta["run"], "platform": meta["platform"], "controller": meta["controller"],
           "scenario": meta.get("scenario"), "release": meta.get("release"),
           "ticks": int(log.records.shape[0]), "log_complete": log.complete,
           "log_sha256": (meta.get("log") or {}).get("sha256"),
           "live": meta.get("live")}
    if running.any():
        t0 = t[running][0]
        tr = t[running] - t0
        err = log.column("track_err")[running] * 1000.0
        for name, sel in (("transient", tr < TRANSIENT_END_S),
                          ("steady", tr >= STEADY_START_S - 1e-9)):
            e = err[sel]
            out[f"{name}_max_mm"] = round(float(e.max()), 3) if e.size else None
            out[f"{name}_rms_mm"] = round(float(np.sqrt(np.mean(e * e))), 3) if e.size else None
        out["running_s"] = round(float(tr[-1] + (t[1] - t[0] if len(t) > 1 else 0.0)), 3)
    last = log.records[-1]
    idx = {n: i for i, n in enumerate(log.fields)}
    out["faults"] = Fault.names(int(last[idx["faults"]]))
    out["slips"] = int(last[idx["slips"]])
    out["lateness_max_us"] = round(float(log.column("late").max() * 1e6), 1)
    out["poses_accepted"] = int(last[idx["pose_accepted"]])
    out["pose_missing_ticks"] = int(last[idx["pose_missing"]])
    out["poses_invalid"] = int(last[idx["pose_invalid"]])
    # the Kalman filter's gate (logs of releases before it have no such field)
    out["poses_gated"] = int(last[idx["pose_gated"]]) if "pose_gated" in idx else None
    out["force_saturated_ticks"] = int(last[idx["sat_force"]])
    if figures:
        paths = _figures(folder, log, meta, formats)
        out["figure"] = paths[0] if paths else None       # the first (as before: the PNG)
        out["figures"] = paths
    return out


def report_figure(folder: Path, log, meta: dict):
    """The run's figure (a matplotlib Figure, not saved), or None if it never ran:
    the estimate's trajectory against the circle of the run's ``config.toml`` (none
    drawn without one) and its tracking error from the end of the transient, the
    steady state shaded; ``log`` a LogData, ``meta`` the run's run.json."""
    try:
        cfg = load_config_text((Path(folder) / "config.toml").read_text())
        center, r = cfg.guidance.center_m, cfg.guidance.radius_m
    except (OSError, ConfigError):
        center, r = (0.0, 0.0), 0.0
    running = log.column("state") == 2.0
    if not running.any():
        return None
    t = log.column("t")[running]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    every = max(1, int(round(1.0 / (_FIGURE_RATE_HZ * dt)))) if dt > 0 else 1
    sel = slice(None, None, every)
    track = figstyle.Track(meta["controller"], (t - t[0])[sel], log.column("est_x")[running][sel],
                           log.column("est_y")[running][sel],
                           log.column("track_err")[running][sel])
    return figstyle.tracking_figure(f"{meta['run']} ({meta.get('scenario') or 'no scenario'})",
                                    [track], center, r, panel_start_s=TRANSIENT_END_S,
                                    steady_start_s=STEADY_START_S)


def _figures(folder: Path, log, meta, formats) -> list[str]:
    """report.<format> written for each of ``formats``; none without matplotlib."""
    if not figstyle.available():
        return []
    fig = report_figure(folder, log, meta)
    if fig is None:
        return []
    return [str(p) for p in figstyle.save(fig, Path(folder) / "report", formats)]


def format_report(r: dict) -> str:
    lines = [f"run {r['run']} on {r['platform']}: {r['controller'].upper()}, "
             f"scenario {r.get('scenario') or '-'}, release {r.get('release')}",
             f"  {r['ticks']} ticks, running {r.get('running_s', 0)} s, faults "
             f"{', '.join(r['faults']) or 'none'}, {r['slips']} slips"]
    if r.get("steady_max_mm") is not None:
        lines.append(f"  tracking error from {STEADY_START_S:g} s: "
                     f"max {r['steady_max_mm']:.2f} mm, RMS {r['steady_rms_mm']:.2f} mm")
    if r.get("transient_max_mm") is not None:
        lines.append(f"  first {TRANSIENT_END_S:g} s: max {r['transient_max_mm']:.1f} mm")
    if r.get("poses_accepted") is not None:
        gated = r.get("poses_gated")
        lines.append(f"  poses: {r['poses_accepted']} accepted, {r.get('poses_invalid', 0)} "
                     f"invalid, {'-' if gated is None else gated} refused by the gate, "
                     f"{r.get('pose_missing_ticks', 0)} ticks without one")
    live = r.get("live") or {}
    sent = f" of {live['sent']} sent ({live['missing']} missing)" if "sent" in live else ""
    lines.append(f"  live telemetry: {live.get('frames', 0)} frames{sent}, "
                 f"{live.get('lost', 0)} lost in {live.get('gaps', 0)} gaps")
    if r.get("figures"):
        lines.append(f"  figure{'s' if len(r['figures']) > 1 else ''}: {', '.join(r['figures'])}")
    elif r.get("figures") == [] and not figstyle.available():
        lines.append(f"  figures: none: {figstyle.missing_message()}")
    return "\n".join(lines)
