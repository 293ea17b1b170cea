"""The review's hang, as a fuzz test: streams of finite but absurd poses delivered
straight to the tick (flightsw.tick.ports.LockstepPoses: no pose source at the door to
refuse them), ``fuzz_n`` ticks in all (tests/conftest.py: ``--fuzz N``).

The review found that 1,122 of 9,000 such streams hung a tick for over 0.1 s (theta
= 1e8 cost 0.36 s a tick, 1e17 never returned). Here every tick runs under a 1 s
alarm that fails the test if it fires: a hang detector, not a timing (a tick takes
tens of microseconds); and after every tick the record is checked: every valve
command and thrust finite and within its range, the estimate finite, the run either
flying or in SAFE with the valves closed.
"""

from __future__ import annotations

import math
import random
import signal

from flightsw.tick.pipeline import Pipeline
from flightsw.tick.ports import LockstepPoses
from flightsw.tick.safety import SafetyMonitor

NASTY = [1e17, -1e17, 1e308, -1e308, 5e-324, -5e-324, 1e8, -1e8, 1e3, 3.0e38, 0.0,
         math.pi, -math.pi, 2.2250738585072014e-308]


class Hung(Exception):
    pass


def _alarm(signum, frame):
    raise Hung("a tick ran for more than 1 s")


def test_no_stream_of_finite_poses_hangs_a_tick_or_opens_a_valve_it_should_not(cfg, fuzz_n):
    rng = random.Random(8)
    poses = LockstepPoses()
    pipe = Pipeline(cfg, poses, controller="sac")
    n = pipe.thruster_layout.n
    v, i = pipe.values, pipe.layout.index
    first_valve, first_thrust = i["valve_0"], i["thrust_0"]
    duty_max = cfg.thrusters.duty_max_percent
    caps = [nz.max_thrust_n * duty_max / 100.0 for nz in cfg.thrusters.nozzle]
    old = signal.signal(signal.SIGALRM, _alarm)
    ticks = streams = safe = 0
    try:
        while ticks < fuzz_n:
            streams += 1
            pipe.reset()
            monitor = SafetyMonitor(cfg, pipe, duration_s=60.0)
            pipe.set_monitor(monitor)
            t = 0.0
            tc = rng.choice([0.0, 1e9, 5e-324])
            x, y, th = 1.752, 0.406, math.pi / 2
            seq = 1
            for k in range(20):
                r = rng.random()
                if r < 0.3:
                    th = rng.choice(NASTY) * rng.choice([1.0, -1.0])
                elif r < 0.45:
                    x = rng.choice(NASTY + [1.75, 3.7, -0.4])
                elif r < 0.6:
                    y = rng.choice(NASTY + [0.4, 2.4, 2.9])
                else:
                    th = th + rng.uniform(-4, 4)
                tc = tc + rng.choice([0.002, 0.002, 0.0, 1e-300, 1e-9, 1e-4, 3.0, 1e12])
                seq += rng.choice([1, 1, 1, 0, -1, 1000, 2**31])
                if math.isfinite(tc):
                    poses.put(float(seq), tc, x, y, th)
                signal.setitimer(signal.ITIMER_REAL, 1.0)
                pipe.tick(t)
                signal.setitimer(signal.ITIMER_REAL, 0.0)
                ticks += 1
                t += 0.002
                valves = [v[first_valve + j] for j in range(n)]
                thrusts = [v[first_thrust + j] for j in range(n)]
                assert all(0.0 <= d <= duty_max for d in valves), (k, valves)
                assert all(0.0 <= f <= c for f, c in zip(thrusts, caps)), (k, thrusts)
                assert all(math.isfinite(v[i[f]]) for f in (
                    "est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega"))
                if monitor.done:
                    safe += 1
                    assert valves == [0.0] * n
                    break
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
    print(f"fuzz_tick: {ticks} ticks in {streams} streams, {safe} ended in SAFE")
    assert streams > fuzz_n // 20 and safe > 0
