"""``flightsw selftest``: is this release fit to fly? Run on a new release before it
becomes ``current`` (the daemon rolls back when it fails), and by hand.

Checks, each reported: every module imports; the shipped configuration loads and
equals itself written out and read back; a pipeline flies 2 s of a simulated
nominal run (lockstep, in-process) and closes in on the circle; its ticks allocate
nothing; every valve command stays in [0, 100] %. Exit 0 when all pass.
"""

from __future__ import annotations

import importlib
import json
import sys
import time

__all__ = ["selftest"]

MODULES = ("flightsw.config", "flightsw.pipeline", "flightsw.wire", "flightsw.posein",
           "flightsw.flight", "flightsw.telemetry", "flightsw.scheduler", "flightsw.safety",
           "flightsw.actuators.serial_board", "flightsw.actuators.udp", "flightsw.link",
           "flightsw.daemon", "hil.runner", "ground.cli")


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
        from flightsw.config import default_config
        from hil.runner import run_scenario
        from hil.scenario import builtin_scenarios

        r = run_scenario(default_config(), builtin_scenarios()["nominal"], "sac",
                         duration_s=2.0)
        first = float(r.error_m[0])
        last = float(r.error_m[-1])
        if not last < first:
            raise AssertionError(f"no closer to the circle after 2 s ({first:.3f} -> {last:.3f} m)")
        first_valve = r.names.index("valve_0")
        valves = r.record[:, first_valve:first_valve + 8]
        if valves.min() < 0.0 or valves.max() > 100.0:
            raise AssertionError("a valve command outside [0, 100] %")
        return f"2 s simulated: {first * 1000:.0f} -> {last * 1000:.0f} mm from the circle"

    def allocation():
        from flightsw.bench import run_bench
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
