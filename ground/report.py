"""``ground report RUN``: what a collected run shows.

From the onboard log: the tracking error of the estimate (eq. 4.4: the record's
``track_err``) over the transient (the first 15 s of RUNNING) and the steady state
(from 30 s), the run's end (state, faults), loop figures (slips, lateness), pose
counts, saturation; and from ``run.json`` the live stream's counts. With matplotlib,
``report.png`` in the run's folder: the trajectory against the circle and the error
against time.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightsw.config import ConfigError, load_config_text
from flightsw.tick import Fault
from flightsw.io import read_log

__all__ = ["report", "format_report"]


def report(folder: Path, figures: bool = False) -> dict:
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
        for name, sel in (("transient", tr < 15.0), ("steady", tr >= 30.0 - 1e-9)):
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
    out["force_saturated_ticks"] = int(last[idx["sat_force"]])
    if figures:
        out["figure"] = _figure(folder, log, meta)
    return out


def _figure(folder: Path, log, meta) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    try:
        cfg = load_config_text((folder / "config.toml").read_text())
        (cx, cy), r = cfg.guidance.center_m, cfg.guidance.radius_m
    except (OSError, ConfigError):
        (cx, cy), r = (0.0, 0.0), 0.0
    running = log.column("state") == 2.0
    x, y = log.column("est_x")[running], log.column("est_y")[running]
    t = log.column("t")[running]
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 5))
    phi = np.linspace(0, 2 * np.pi, 721)
    a.plot(r * np.sin(phi), r * np.cos(phi), "k--", lw=1, label="desired")
    a.plot(y - cy, x - cx, lw=1.2, label=meta["controller"].upper())
    a.invert_yaxis()
    a.set_aspect("equal")
    a.set_xlabel("y relative to target [m]")
    a.set_ylabel("x relative to target [m]")
    a.legend()
    b.plot(t - t[0], log.column("track_err")[running] * 1000.0, lw=0.8)
    b.set_xlabel("time [s]")
    b.set_ylabel("tracking error [mm]")
    b.set_ylim(0, None)
    fig.suptitle(f"{meta['run']} ({meta.get('scenario') or 'no scenario'})")
    fig.tight_layout()
    path = folder / "report.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def format_report(r: dict) -> str:
    lines = [f"run {r['run']} on {r['platform']}: {r['controller'].upper()}, "
             f"scenario {r.get('scenario') or '-'}, release {r.get('release')}",
             f"  {r['ticks']} ticks, running {r.get('running_s', 0)} s, faults "
             f"{', '.join(r['faults']) or 'none'}, {r['slips']} slips"]
    if r.get("steady_max_mm") is not None:
        lines.append(f"  tracking error from 30 s: max {r['steady_max_mm']:.2f} mm, "
                     f"RMS {r['steady_rms_mm']:.2f} mm")
    if r.get("transient_max_mm") is not None:
        lines.append(f"  first 15 s: max {r['transient_max_mm']:.1f} mm")
    live = r.get("live") or {}
    sent = f" of {live['sent']} sent ({live['missing']} missing)" if "sent" in live else ""
    lines.append(f"  live telemetry: {live.get('frames', 0)} frames{sent}, "
                 f"{live.get('lost', 0)} lost in {live.get('gaps', 0)} gaps")
    if r.get("figure"):
        lines.append(f"  figure: {r['figure']}")
    return "\n".join(lines)
