"""``flightsw selftest``: is this release fit to fly? Run on a new release before it
becomes ``current`` (the daemon rolls back when it fails), and by hand.

Checks, each reported: every module imports; the shipped configuration loads and
equals itself written out and read back; a pipeline flies 2 s of a simulated
nominal run (lockstep, in-process, the small plant of flightsw.service.qualify: a flight
release never needs the simulator package) and closes in on the circle; its ticks
allocate nothing; every valve command stays in [0, 100] %. Exit 0 when all pass.

This is the release judging itself. The daemon does not take its word alone: it
also flies the release through its real interfaces with its own code
(flightsw.service.qualify) before the release may become current.
"""

from __future__ import annotations

import importlib
import json
import sys
import time

__all__ = ["selftest"]

MODULES = ("flightsw.config", "flightsw.tick.pipeline", "flightsw.wire", "flightsw.io.posein",
           "flightsw.host.flight", "flightsw.io.telemetry", "flightsw.host.scheduler", "flightsw.tick.safety",
           "flightsw.host.watchdog", "flightsw.io.actuators.serial_board", "flightsw.io.actuators.udp",
           "flightsw.service.link", "flightsw.service.daemon", "flightsw.service.qualify")


def selftest() -> dict:
    results = {}
    t0 = time.perf_counter()

    def check(name, fn):
        try:
            detail = fn()
            results[name] = {"ok": True, "detail": detail}
        except Exception as exc:       # every failure is a report, not a crash
            results[name] = {"ok": False, "detail": f"{type(exc).__name__}: {exc}"}

    def imports():
        for m in MODULES:
            importlib.import_module(m)
        return f"{len(MODULES)} modules"

    def config():
        from flightsw.config import default_config, dumps, load_config_text

        cfg = default_config()
        if load_config_text(dumps(cfg)) != cfg:
            raise AssertionError("the configuration does not read back equal")
        return f"{len(cfg.thrusters.nozzle)} nozzles, {cfg.loop.rate_hz:g} Hz"

    def flight():
        import math

        from flightsw.config import default_config
        from flightsw.tick.pipeline import Pipeline
        from flightsw.tick.ports import LockstepPoses
        from flightsw.service.qualify import Plant

        cfg = default_config()
        g = cfg.guidance
        poses = LockstepPoses()
        pipe = Pipeline(cfg, poses, controller="sac")
        # the thesis' nominal start: 0.35 m inside the circle, on -y of the centre
        plant = Plant(cfg, g.center_m[0], g.center_m[1] - g.radius_m + 0.35, math.pi / 2)
        n = pipe.thruster_layout.n
        valves = pipe.valves
        lo, hi = 0.0, 0.0
        errors = []
        dt = cfg.period_s
        for k in range(int(2.0 / dt)):
            s = plant.state
            errors.append(abs(g.radius_m - math.hypot(s[0] - g.center_m[0],
                                                      s[1] - g.center_m[1])))
            poses.put(k + 1, k * dt, s[0], s[1], math.remainder(s[2], 2 * math.pi))
            pipe.tick(k * dt)
            duties = list(valves[:n])
            lo, hi = min(lo, *duties), max(hi, *duties)
            plant.step(duties, dt)
        first, last = errors[0], errors[-1]
        if not last < first:
            raise AssertionError(f"no closer to the circle after 2 s ({first:.3f} -> {last:.3f} m)")
        if lo < 0.0 or hi > 100.0:
            raise AssertionError(f"a valve command outside [0, 100] % ({lo:g} .. {hi:g})")
        if hi == 0.0:
            raise AssertionError("no valve ever opened")
        return f"2 s simulated: {first * 1000:.0f} -> {last * 1000:.0f} mm from the circle"

    def allocation():
        from flightsw.host.bench import run_bench
        from flightsw.config import default_config

        r = run_bench(default_config(), ticks=1000, warmup=500, alloc_ticks=2000)
        if r["alloc_bytes_per_tick"] != 0:
            raise AssertionError(f"{r['alloc_bytes_per_tick']} bytes allocated per tick")
        return f"0 bytes per tick, {r['tick_median_us']:.0f} us median"

    check("imports", imports)
    check("config", config)
    check("flight", flight)
    check("allocation", allocation)
    return {"ok": all(r["ok"] for r in results.values()), "checks": results,
            "wall_s": round(time.perf_counter() - t0, 3)}


def main() -> int:
    r = selftest()
    print(json.dumps(r, indent=2))
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
