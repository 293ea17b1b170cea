"""``hil bench-ground``: the ground station's figures, measured on this machine.

A station on loopback (:mod:`hil.bench.station`: a platform daemon, a ground daemon, ``hil
serve`` in real time standing in for the hardware) and two measurements:

- **deploy round trip**: ``ground deploy`` of a wheel built beforehand (the build is
  not counted), from the CLI's start to its answer: the upload in 256 KiB chunks over
  the command link, the sha256 check, unpacking into a new release, its selftest and
  the switch of ``current``. Reported as the CLI's wall time and the ground daemon's
  own figure (deploy_begin to the answer of deploy_commit);
- **live telemetry loss**: a real-time run per live rate (``telemetry.rate_hz``), the
  frames the flight process sent (its summary's ``live_frames``) against those the
  ground daemon received for the run (its ``run.json``), with the gaps in their
  sequence numbers.

The figures go to stdout (``--json`` for a document); the station's folder, with
every process's log, is kept with ``--keep``.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from hil.bench.station import Station, checkout_wheel, wait_for

__all__ = ["bench_ground", "format_bench"]


def bench_ground(wheel: Path | None = None, deploys: int = 5, rates=(50.0, 500.0),
                 duration_s: float = 60.0, scenario: str = "nominal",
                 controller: str = "sac", folder: Path | None = None,
                 progress=print) -> dict:
    tmp = None
    if folder is None:
        tmp = tempfile.TemporaryDirectory(prefix="flightsw-station-")
        folder = Path(tmp.name)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict = {"folder": str(folder)}
    try:
        if wheel is None:
            progress("building a wheel of the checkout (not counted) ...")
            wheel = checkout_wheel(folder / "wheel")
        out["wheel"] = {"name": Path(wheel).name, "bytes": Path(wheel).stat().st_size}
        # a real-time station: the platform's clock is its own, poses come at 500 Hz
        st = Station(folder / "station", clock="monotonic",
                     overrides={"safety.max_consecutive_slips": 1000}).start()
        try:
            out["deploy"] = _deploys(st, Path(wheel), deploys, progress)
            out["live"] = [_live(st, rate, duration_s, scenario, controller, progress)
                           for rate in rates]
        finally:
            st.stop()
    finally:
        if tmp is not None:
            tmp.cleanup()
    return out


def _deploys(st: Station, wheel: Path, n: int, progress) -> dict:
    walls, daemons, uploads, tests = [], [], [], []
    for i in range(n):
        t0 = time.perf_counter()
        _, text, _ = st.ground("--json", "deploy", "red", str(wheel))
        walls.append(time.perf_counter() - t0)
        r = json.loads(text)
        daemons.append(r["seconds"])
        uploads.append(r["upload_seconds"])
        tests.append(r["selftest"]["seconds"])
        progress(f"deploy {i + 1}/{n}: {walls[-1]:.3f} s")
    return {"count": n, "wall_s": _stats(walls), "daemon_s": _stats(daemons),
            "upload_s": _stats(uploads), "selftest_s": _stats(tests)}


def _stats(xs: list[float]) -> dict:
    return {"median": round(statistics.median(xs), 3), "min": round(min(xs), 3),
            "max": round(max(xs), 3)}


def _live(st: Station, rate: float, duration_s: float, scenario: str, controller: str,
          progress) -> dict:
    from flightsw.config import dumps, load_config, with_overrides

    p = st.platforms["red"]
    cfg = with_overrides(load_config(p.flight_cfg), **{"telemetry.rate_hz": rate})
    # the plant flies on a little past the run, which starts once its process is up:
    # the run ends on its duration, not on poses that stopped
    serve = p.serve(scenario, duration_s + 15.0, timing="realtime")
    progress(f"live at {rate:g} Hz: a {duration_s:g} s real-time run ...")
    r = st.call("run", platform="red", controller=controller, scenario=scenario,
                duration=duration_s, config_text=dumps(cfg), wait=True)
    if not r.get("ok"):
        raise RuntimeError(f"the run at {rate:g} Hz failed: {r.get('error')}")
    serve.terminate()
    serve.communicate(timeout=60)
    meta = wait_for(lambda: _meta(st, r["run"]), timeout=60, what="the run's record")
    live, summary = meta["live"], meta.get("summary") or {}
    sent = int(summary.get("live_frames", 0))
    received = live["frames"] - live["repeated"]
    return {"rate_hz": rate, "run": r["run"], "sent": sent, "received": received,
            "lost": sent - received, "loss_pct": round(100.0 * (sent - received) / max(1, sent), 4),
            "gaps": live["gaps"], "repeated": live["repeated"],
            "faults": summary.get("faults"), "slips": summary.get("slips")}


def _meta(st: Station, run: str) -> dict | None:
    meta = json.loads((st.runs / run / "run.json").read_text())
    return meta if meta["state"] == "collected" else None


def format_bench(r: dict) -> str:
    d = r["deploy"]
    lines = [f"deploy round trip on loopback ({d['count']} deploys of {r['wheel']['name']}, "
             f"{r['wheel']['bytes'] / 1024:.0f} KiB; the build not counted):",
             f"  ground deploy (CLI wall time): median {d['wall_s']['median']:.3f} s "
             f"(min {d['wall_s']['min']:.3f}, max {d['wall_s']['max']:.3f})",
             f"  in the ground daemon (upload, install, selftest, switch): median "
             f"{d['daemon_s']['median']:.3f} s, of which the upload "
             f"{d['upload_s']['median']:.3f} s and the selftest {d['selftest_s']['median']:.3f} s",
             "live telemetry (real-time runs, frames sent by the flight process against "
             "frames the ground daemon received):"]
    for x in r["live"]:
        lines.append(f"  {x['rate_hz']:>5g} Hz: sent {x['sent']}, received {x['received']}, "
                     f"lost {x['lost']} ({x['loss_pct']:.3f} %) in {x['gaps']} gaps; "
                     f"run faults {x['faults'] or 'none'}, {x['slips']} slips")
    return "\n".join(lines)
